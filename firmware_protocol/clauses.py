"""The numbered normative clauses of SPEC.md, and the timing limits they state.

``CLAUSES`` is the single source: SPEC.md's clause lists are generated from
it (``spec.py``; a test fails if they differ), and a conformance suite names
the clause each of its checks tests by its ``id`` (``clause("C7.3")``).
Timing limits are constants here so the suite and a simulated device use
the very numbers the text states.
"""

from __future__ import annotations

from typing import NamedTuple

from firmware_protocol.schema import (
    MAX_ENCODED_BYTES,
    MAX_FRAME_BYTES,
    MAX_PAYLOAD_BYTES,
    MAX_WINDOWS,
    PROTOCOL_VERSION,
    VERSION_BYTE,
)

#: a device answers HELLO (CAPABILITIES or NAK) within this time, s.
HELLO_REPLY_S = 0.050
#: a device answers CONFIGURE / START / STOP (ACK or NAK), and NAKs any refused frame, within this time, s.
COMMAND_REPLY_S = 0.050
#: a device sends TIME_PONG within this time of receiving TIME_PING, s.
PONG_REPLY_S = 0.005
#: the longest gap between two STATUS messages while streaming, s.
STATUS_PERIOD_STREAMING_S = 0.100
#: the longest gap between two STATUS messages after HELLO when not streaming, s.
STATUS_PERIOD_IDLE_S = 1.0
#: the first FEATURE_FRAME follows START's ACK within max(this, 3 frame periods), s.
FIRST_FRAME_S = 0.020
#: a MASK_UPDATE or REACQUIRE takes effect at most this many frames late.
MASK_LATENESS_FRAMES = 2
#: the mean frame period over one second is within this fraction of 1 / frame_rate_hz.
FRAME_RATE_TOLERANCE = 0.01
#: the device clock's rate error bound, parts per million.
CLOCK_TOLERANCE_PPM = 100.0
#: the host resends an unanswered command after this time, s, at most HOST_RETRIES times.
HOST_RETRY_S = 0.100
HOST_RETRIES = 3
#: a MASK_UPDATE line passes through the epipole when its distance from it is at most
#: LINE_EPIPOLE_TOLERANCE_PX + LINE_EPIPOLE_TOLERANCE_REL * (|e_u| + |e_v|), px (C4.6).
LINE_EPIPOLE_TOLERANCE_PX = 0.5
LINE_EPIPOLE_TOLERANCE_REL = 1e-4
#: the frame_id of the RAW_CHUNKs of a capture in CONFIGURED: not a streamed frame (C6.8).
RAW_CAPTURE_FRAME_ID = 0xFFFFFFFF


class Clause(NamedTuple):
    """One normative clause: ``id`` ("C6.4"), a short ``title`` and its ``text``."""

    id: str
    title: str
    text: str


#: section number -> title, in order (SPEC.md numbers its clause sections the same way).
SECTIONS: dict[int, str] = {
    1: "Link and framing",
    2: "Frame and CRC",
    3: "Header",
    4: "Messages",
    5: "Versioning and capabilities",
    6: "Device state machine",
    7: "Device timing",
    8: "Host behaviour",
    9: "Time synchronisation",
}

_P = MAX_PAYLOAD_BYTES

CLAUSES: tuple[Clause, ...] = (
    # 1 -------------------------------------------------------------- link and framing
    Clause(
        "C1.1",
        "COBS frames delimited by 0x00",
        "Both directions carry a byte stream of frames. Each frame is sent COBS-encoded and followed by "
        "exactly one 0x00 byte; a frame's encoding contains no 0x00.",
    ),
    Clause(
        "C1.2",
        "Canonical COBS",
        "A sender emits the canonical COBS encoding (append a 0x00, encode, drop the final 0x00; a run of "
        "254 non-zero bytes gets code 0xFF and the next code follows). A receiver also accepts the variant "
        "that omits a final 0x01 code after a 0xFF block.",
    ),
    Clause(
        "C1.3",
        "Resynchronisation",
        "A receiver starts a new frame at the byte after every 0x00, whatever came before. Bytes between two "
        "0x00 that do not decode to a valid frame are discarded; they never affect the next frame.",
    ),
    Clause(
        "C1.4",
        "Empty frames",
        "A receiver ignores empty frames (consecutive 0x00 bytes) without counting an error. A sender may "
        "send a 0x00 at any time between frames, e.g. after reset, to end a receiver's partial frame.",
    ),
    Clause(
        "C1.5",
        "Bounded frame buffer",
        f"A receiver never buffers more than {MAX_ENCODED_BYTES} encoded bytes of one frame. When a frame "
        "grows past that before its 0x00, the receiver discards it, ignores bytes up to the next 0x00 and "
        "counts one oversized frame (a device also answers NAK OVERSIZED, C6.11), whether or not the bytes "
        "it held were valid COBS: the encoded size is the first check (§8).",
    ),
    # 2 -------------------------------------------------------------- frame and CRC
    Clause(
        "C2.1",
        "Frame layout",
        f"A decoded frame is a 12-byte header, a payload of 0 to {_P} bytes and a 4-byte CRC: "
        f"{MAX_FRAME_BYTES} bytes at most and 16 at least. All multi-byte integers are little-endian, "
        "unsigned.",
    ),
    Clause(
        "C2.2",
        "CRC-32",
        "The CRC is CRC-32/ISO-HDLC (the IEEE 802.3 / zlib CRC): polynomial 0x04C11DB7, reflected input and "
        "output, initial value 0xFFFFFFFF, final XOR 0xFFFFFFFF; check value 0xCBF43926 for the ASCII "
        "bytes '123456789'. It covers header and payload and is appended little-endian.",
    ),
    Clause(
        "C2.3",
        "CRC first",
        "A receiver checks the CRC before it acts on any byte of the frame. A frame that fails COBS decoding "
        "or the CRC changes no state; it is counted (and NAKed BAD_CRC by a device, C6.11).",
    ),
    Clause(
        "C2.4",
        "Value encodings",
        "f32 fields are IEEE 754 binary32, little-endian. Text fields are UTF-8 padded with 0x00 to their "
        "size (the value ends at the first 0x00). Bits and values marked reserved are sent as 0 and ignored "
        "by receivers.",
    ),
    # 3 -------------------------------------------------------------- header
    Clause(
        "C3.1",
        "Version byte",
        "Header byte 0 is the protocol version the frame is encoded in: major in bits 7-4, minor in bits "
        f"3-0. This specification is version {PROTOCOL_VERSION[0]}.{PROTOCOL_VERSION[1]} "
        f"(0x{VERSION_BYTE:02X}).",
    ),
    Clause(
        "C3.2",
        "Type byte",
        "Header byte 1 is the message type id. 0x00 is never used; 0x01-0x3F are host-to-device messages, "
        "0x40-0x7F device-to-host, 0x80-0xEF are reserved for later versions and 0xF0-0xFF for vendors.",
    ),
    Clause(
        "C3.3",
        "Sequence number",
        "Header bytes 2-3 are the sender's sequence number: each sender adds 1 for every frame it sends "
        "(including resent commands), wrapping from 0xFFFF to 0. Its value after reset is arbitrary.",
    ),
    Clause(
        "C3.4",
        "Time field",
        "Header bytes 4-11 are the sender's clock in microseconds when the frame was sent: the device's "
        "free-running clock in device-to-host frames (never reset by HELLO, non-decreasing from frame to "
        "frame), the host's clock in host-to-device frames.",
    ),
    # 4 -------------------------------------------------------------- messages
    Clause(
        "C4.1",
        "Payload layout",
        "A payload holds, in order: the message's fixed fields as listed in §4's tables; the group count "
        "(u8) if the message has a repeated group; the blob length (u16) if it has a blob; the group's "
        "items; the blob bytes.",
    ),
    Clause(
        "C4.2",
        "Length and counts",
        "A receiver refuses (BAD_LENGTH) a payload shorter than the layout its counts and lengths imply, or "
        "longer than it when the frame's minor version is not newer than its own (C5.2). A group count "
        "above the table's maximum is refused BAD_VALUE.",
    ),
    Clause(
        "C4.3",
        "Windows",
        f"A window is the half-open pixel rectangle x0 <= u < x1, y0 <= v < y1 with u the column and v the "
        f"row, origin at the top-left pixel. CONFIGURE carries 1 to max_windows (<= {MAX_WINDOWS}) windows "
        "(a window_count of 0 is refused BAD_VALUE), each non-empty (x0 < x1, y0 < y1) and inside the "
        "sensor.",
    ),
    Clause(
        "C4.4",
        "Feature frames",
        "A FEATURE_FRAME carries one entry per configured window, in CONFIGURE's order: the raw moments "
        "m_ij = sum u^i v^j I(u, v) over the window's tracked pixels (I = 1 for a set pixel in binary "
        "format, the grey value in grey8), in full-image coordinates; the flags; and, in 3D mode, the "
        "frontier points about the epipole of the newest MASK_UPDATE applied to the window since START "
        "(REACQUIRE keeps that epipole). Frontier coordinates are 0xFFFF when not in 3D mode, when LOST, "
        "when no MASK_UPDATE has been applied to the window since START (no epipole is known yet), and "
        "when the epipole lies on or inside the convex hull of the window's pixels.",
    ),
    Clause(
        "C4.5",
        "Window flags",
        "SATURATED (1) is set when an accumulator overflowed (the moments are then unusable); LOST (2) when "
        "m00 = 0; MASKED (4) when a MASK_UPDATE's wedge was applied to the window in this frame; "
        "REACQUIRING (8) when the window was reset to its configured rectangle for this frame or (1.1) for "
        "a frame dropped since the previous FEATURE_FRAME sent (C7.9): a dropped frame's REACQUIRING is "
        "carried to the next frame sent. Bits 4-7 are reserved.",
    ),
    Clause(
        "C4.6",
        "3D self-window mask",
        "MASK_UPDATE's lines a*u + b*v + c = 0 both pass through the epipole (e_u, e_v): (a, b) != (0, 0) "
        "and |a*e_u + b*e_v + c| / sqrt(a^2 + b^2) <= "
        f"{LINE_EPIPOLE_TOLERANCE_PX:g} px + {LINE_EPIPOLE_TOLERANCE_REL:g} * (|e_u| + |e_v|). After "
        "moving each line dilation_px pixels away from the window's centroid, the device keeps only the "
        "pixels of the window in the wedge between the two lines that contains the centroid of the "
        "window's pixels before masking; the frontier points are computed on those pixels.",
    ),
    Clause(
        "C4.7",
        "Raw frames",
        "The RAW_CHUNKs answering one RAW_REQUEST share one frame_id, cover rows 0 .. sensor_height - 1 "
        "exactly once in increasing first_row, and each has data_len = rows * ceil(width_px / 8). Pixel u of "
        "a row is bit (u mod 8) of the row's byte u div 8 (bit 0 = least significant); padding bits are 0.",
    ),
    # 5 -------------------------------------------------------------- versioning
    Clause(
        "C5.1",
        "Major version",
        "A frame whose major version differs from the receiver's is not decoded further. A device answers "
        "NAK UNSUPPORTED_VERSION (and stays in its state); a host reports the device as incompatible.",
    ),
    Clause(
        "C5.2",
        "Newer minor version",
        "A frame of the same major and a newer minor version is accepted: the receiver reads the fields it "
        "knows and ignores any payload bytes after them.",
    ),
    Clause(
        "C5.3",
        "What a minor version may change",
        "A minor version may only add message types, append fields at the end of a payload (after any "
        "group items and blob), define reserved bits, and define what the previous minor version left "
        "open. A receiver relies on what a minor version added only from a sender of that minor version "
        "or newer (a host: CAPABILITIES.protocol_minor). Any other change needs a new major version.",
    ),
    Clause(
        "C5.4",
        "Capabilities bind the host",
        "The host sends only what the device's CAPABILITIES allow: frame rates up to max_frame_rate_hz, at "
        "most max_windows windows, self-window modes and RAW_REQUEST only if the matching feature bit is "
        "set, and no message type newer than the device's minor version.",
    ),
    # 6 -------------------------------------------------------------- state machine
    Clause(
        "C6.1",
        "After reset",
        "After reset the device is in AWAIT_HELLO. It should send one 0x00, then sends nothing but NAKs "
        "until it receives HELLO.",
    ),
    Clause(
        "C6.2",
        "HELLO",
        "In every state, a HELLO of the device's major version stops streaming, clears the configuration, "
        "masks and any raw transfer, and is answered by CAPABILITIES; the state becomes IDLE (FAULT stays "
        "FAULT while the fault persists). The major version is the header's (C5.1); HELLO's "
        "protocol_major must repeat it, else the HELLO is NAKed BAD_VALUE and changes nothing; "
        "protocol_minor only informs.",
    ),
    Clause(
        "C6.3",
        "Before HELLO",
        "In AWAIT_HELLO every valid host-to-device message other than HELLO is answered NAK BAD_STATE.",
    ),
    Clause(
        "C6.4",
        "CONFIGURE",
        "In IDLE or CONFIGURED, a CONFIGURE whose values are all valid (frame rate 1 .. max_frame_rate_hz, "
        "a supported self_window_mode, windows as C4.3) replaces the whole configuration, is ACKed and the "
        "state becomes CONFIGURED; otherwise it is NAKed BAD_VALUE and nothing changes. In STREAMING it is "
        "NAKed BAD_STATE.",
    ),
    Clause(
        "C6.5",
        "START",
        "In CONFIGURED, START is ACKed, the state becomes STREAMING and frame ids start at 0. In STREAMING "
        "it is ACKed and changes nothing (frame ids continue). In IDLE it is NAKed BAD_STATE.",
    ),
    Clause(
        "C6.6",
        "STOP",
        "In STREAMING, STOP ends streaming after the frame in progress, is ACKed after the last "
        "FEATURE_FRAME, and the state becomes CONFIGURED with its configuration kept. In IDLE or "
        "CONFIGURED it is ACKed and changes nothing.",
    ),
    Clause(
        "C6.7",
        "MASK_UPDATE and REACQUIRE",
        "In CONFIGURED or STREAMING, MASK_UPDATE (3D mode only) and REACQUIRE (any self-window mode) with a "
        "valid window index and valid values take effect as C7.7 states and are not answered. Otherwise "
        "they are NAKed: BAD_STATE for the wrong mode or state, BAD_VALUE for a bad index, a value that is "
        "not finite, or a line C4.6 does not allow (a = b = 0, or too far from the epipole). A mask stays "
        "in force until replaced, or cleared by REACQUIRE, STOP, CONFIGURE or HELLO.",
    ),
    Clause(
        "C6.8",
        "RAW_REQUEST",
        "With the RAW_FRAMES feature, in CONFIGURED or STREAMING, RAW_REQUEST makes the device send a "
        "captured frame as RAW_CHUNKs (C4.7); while a raw transfer is in progress it is NAKed BUSY. "
        "Streaming, it is the next captured frame, under its frame_id, interleaved with the FEATURE_FRAMEs "
        "(if streaming stops first, a frame captured at once, under the frame_id that frame would have "
        "had). In CONFIGURED the device captures one frame at once; not a streamed frame, it advances "
        "neither frame ids nor self-windows and (1.1) its chunks carry frame_id "
        f"0x{RAW_CAPTURE_FRAME_ID:08X}. Without the feature it is NAKed UNKNOWN_TYPE.",
    ),
    Clause(
        "C6.9",
        "TIME_PING",
        "In every state but AWAIT_HELLO, TIME_PING is answered by TIME_PONG echoing its host_time_us.",
    ),
    Clause(
        "C6.10",
        "One answer",
        "A device answers every host frame at most once: CAPABILITIES, TIME_PONG or RAW_CHUNKs for the "
        "messages that ask for them, ACK for CONFIGURE, START and STOP, NAK for any refused frame, nothing "
        "for an accepted MASK_UPDATE or REACQUIRE. ACK and NAK carry the answered frame's seq and type; "
        "CAPABILITIES carries the HELLO's seq in hello_seq (1.1).",
    ),
    Clause(
        "C6.11",
        "Refused frames change nothing",
        "A refused frame changes no state. The device NAKs it: BAD_CRC for a CRC or COBS failure, "
        "BAD_LENGTH for a frame shorter than 16 bytes or a payload that does not fit, OVERSIZED (C1.5), "
        "UNSUPPORTED_VERSION (C5.1), UNKNOWN_TYPE for an unknown or device-to-host type, and counts it in "
        "STATUS, whether or not the NAK is sent (C6.12): a damaged frame in rx_crc_errors (CRC) or "
        "rx_framing_errors (COBS, too short, oversized), an intact one (1.1) in the rx_ counter of its "
        "NAK code. For damaged frames the NAK carries the seq (bytes 2-3) and type (byte 1) of the frame "
        "after COBS decoding, as far as decoding got (0xFFFF and 0x00 if fewer than 4 bytes decoded).",
    ),
    Clause(
        "C6.12",
        "NAK rate limit",
        "A device may limit NAKs of damaged frames (BAD_CRC, OVERSIZED, BAD_LENGTH of frames shorter than "
        "16 bytes) to one per millisecond; it still counts every such frame.",
    ),
    Clause(
        "C6.13",
        "FAULT",
        "On an internal failure (sensor, accumulator, memory) the device stops streaming and enters FAULT. "
        "In FAULT it sends STATUS, answers HELLO (C6.2) and TIME_PING, and NAKs every other command "
        "BAD_STATE.",
    ),
    # 7 -------------------------------------------------------------- timing
    Clause(
        "C7.1",
        "HELLO answer time",
        f"The device sends CAPABILITIES (or the NAK) within {HELLO_REPLY_S * 1e3:g} ms of receiving the "
        "HELLO's delimiter.",
    ),
    Clause(
        "C7.2",
        "Command answer time",
        f"The device sends the ACK or NAK of CONFIGURE, START and STOP, and the NAK of any refused frame "
        f"(subject to C6.12), within {COMMAND_REPLY_S * 1e3:g} ms of receiving the frame's delimiter.",
    ),
    Clause(
        "C7.3",
        "TIME_PONG",
        f"The device sends TIME_PONG within {PONG_REPLY_S * 1e3:g} ms of receiving the TIME_PING's "
        "delimiter; device_rx_time_us is its clock at that reception, and the pong's header time its clock "
        "when the pong is sent.",
    ),
    Clause(
        "C7.4",
        "Frame rate",
        f"While streaming the device captures frames at frame_rate_hz: the mean period of exposure_time_us "
        f"over any second is within {FRAME_RATE_TOLERANCE:.0%} of 1 / frame_rate_hz. frame_id increases by "
        "exactly 1 per captured frame, exposure_time_us strictly increases, and every FEATURE_FRAME is sent "
        "no later than one frame period after its exposure_time_us.",
    ),
    Clause(
        "C7.5",
        "Start and stop",
        f"The first FEATURE_FRAME follows START's ACK within max({FIRST_FRAME_S * 1e3:g} ms, 3 frame "
        "periods). No FEATURE_FRAME follows STOP's ACK.",
    ),
    Clause(
        "C7.6",
        "Heartbeat",
        f"After HELLO the device sends STATUS at least every {STATUS_PERIOD_STREAMING_S * 1e3:g} ms while "
        f"streaming and every {STATUS_PERIOD_IDLE_S * 1e3:g} ms otherwise.",
    ),
    Clause(
        "C7.7",
        "Mask and reacquire timing",
        "A MASK_UPDATE applies to no frame with frame_id < applies_from_frame. Let F be the larger of "
        "applies_from_frame and the first frame whose exposure_time_us is more than one frame period after "
        "the device received the update's delimiter: the mask applies from frame F + "
        f"{MASK_LATENESS_FRAMES} at the latest, and to every frame after that until replaced. REACQUIRE "
        f"takes effect by frame G + {MASK_LATENESS_FRAMES} at the latest, G the first frame whose "
        "exposure_time_us is more than one frame period after its reception.",
    ),
    Clause(
        "C7.8",
        "Clock",
        f"The device clock counts microseconds, its rate within {CLOCK_TOLERANCE_PPM:g} ppm of true, and is "
        "never stepped or slewed while powered. exposure_time_us is at most the header time of the frame "
        "that carries it.",
    ),
    Clause(
        "C7.9",
        "Dropping, never blocking",
        "Whenever a FEATURE_FRAME cannot be sent in time (C7.4), whatever the cause (a slow link, a busy "
        "CPU, full buffers), the device drops whole frames (never part of one), counts them in "
        "frames_dropped and keeps capturing at the configured rate; frame_id still counts every captured "
        "frame. A host tells these drops (frame_id gaps without a seq gap) from link losses (seq gaps), "
        "not one cause of a drop from another.",
    ),
    # 8 -------------------------------------------------------------- host
    Clause(
        "C8.1",
        "Opening a session",
        "The host opens a session by sending one 0x00 and then HELLO, and checks CAPABILITIES against C5.4 "
        "before it configures the device. It should send a 0x00 before every frame (C1.4): a partial "
        "frame in the device's buffer then costs only itself, never the command that follows.",
    ),
    Clause(
        "C8.2",
        "Resending commands",
        f"The host resends a HELLO, CONFIGURE, START or STOP that was not answered within "
        f"{HOST_RETRY_S * 1e3:g} ms, with a new seq, at most {HOST_RETRIES} times, then reports the device "
        "as not responding. (These commands are idempotent, so a resend after a lost ACK is harmless.) An "
        "answer to any of the attempts answers the command: ACK and NAK name it by seq, and so does a 1.1 "
        "device's CAPABILITIES (hello_seq); a 1.0 device's names none, and the host takes the first one "
        "received after its first HELLO.",
    ),
    Clause(
        "C8.3",
        "Tolerance",
        "The host counts and otherwise ignores frames it cannot decode, unknown types and host-to-device "
        "types; it detects lost device frames from gaps in seq and lost captured frames from gaps in "
        "frame_id.",
    ),
    # 9 -------------------------------------------------------------- time sync
    Clause(
        "C9.1",
        "Sync samples",
        "The host sends TIME_PING with host_time_us = its clock t0 at send, and on receiving the TIME_PONG "
        "at its time t3 forms the sample (h = (t0 + t3) / 2, d = (rx + tx) / 2) with rx = "
        "device_rx_time_us and tx = the pong's header time, and its round trip r = (t3 - t0) - (tx - rx).",
    ),
    Clause(
        "C9.2",
        "Offset and drift",
        "The host fits d = offset + rate * h by least squares over its recent samples, leaving out those "
        "whose round trip exceeds twice the smallest in the set; drift = rate - 1. A device time t maps to "
        "host time (t - offset) / rate.",
    ),
)

_BY_ID = {c.id: c for c in CLAUSES}


def clause(clause_id: str) -> Clause:
    """The clause with this id (KeyError if none)."""
    return _BY_ID[clause_id]


def section_clauses(section: int) -> tuple[Clause, ...]:
    """The clauses of one section, in order."""
    return tuple(c for c in CLAUSES if c.id.split(".")[0] == f"C{section}")


def _check() -> None:
    assert len(_BY_ID) == len(CLAUSES), "duplicate clause id"
    for s in SECTIONS:
        ids = [c.id for c in section_clauses(s)]
        assert ids == [f"C{s}.{i}" for i in range(1, len(ids) + 1)], (
            f"clauses of section {s} not numbered 1..n"
        )
    assert sum(len(section_clauses(s)) for s in SECTIONS) == len(CLAUSES), "clause outside a section"


_check()
