"""A self-contained C99 header for firmware, generated from the schema.

``generate()`` returns ``gazeloop_protocol.h``: the constants, the type-id,
NAK-code, flag and state enums, one struct per message, explicit
little-endian pack/unpack functions (portable: no packed structs, no
assumption about the MCU's byte order or alignment), a dispatcher over all
types, and the reference CRC-32 and COBS routines that SPEC.md prints
(``CRC_C`` and ``COBS_C`` are the very same text).  Every function is
``static inline`` so the header can be included in several translation
units.  The test suite compiles it with the system C compiler and
round-trips every test vector against the Python codec.
"""

from __future__ import annotations

from firmware_protocol.schema import (
    C_TYPES,
    HEADER_BYTES,
    MAX_ENCODED_BYTES,
    MAX_FRAME_BYTES,
    MAX_PAYLOAD_BYTES,
    MAX_WINDOWS,
    MESSAGES,
    MIN_FRAME_BYTES,
    NO_POINT,
    PROTOCOL_VERSION,
    VERSION_BYTE,
    DeviceState,
    Field,
    MessageSpec,
    NakCode,
    WindowFlags,
)

#: the reference CRC-32 (bitwise; a 256-entry table or a hardware CRC unit gives the same result).
CRC_C = """\
/* CRC-32/ISO-HDLC (IEEE 802.3, zlib): poly 0x04C11DB7 reflected (0xEDB88320),
 * init 0xFFFFFFFF, final xor 0xFFFFFFFF. Feed successive parts with
 * crc = gzp_crc32_update(crc, part, n) starting from crc = 0. */
static inline uint32_t gzp_crc32_update(uint32_t crc, const uint8_t *p, size_t n)
{
    crc = ~crc;
    while (n--) {
        crc ^= *p++;
        for (int k = 0; k < 8; k++)
            crc = (crc >> 1) ^ (0xEDB88320u & (0u - (crc & 1u)));
    }
    return ~crc;
}

static inline uint32_t gzp_crc32(const uint8_t *p, size_t n) { return gzp_crc32_update(0, p, n); }
"""

#: the reference COBS encoder and decoder.
COBS_C = """\
/* COBS-encode n bytes into out (room for n + 1 + n / 254 bytes); returns the
 * encoded length. The output holds no 0x00; the caller appends the delimiter. */
static inline size_t gzp_cobs_encode(const uint8_t *in, size_t n, uint8_t *out)
{
    size_t code_at = 0, o = 1;
    uint8_t code = 1;
    for (size_t i = 0; i < n; i++) {
        if (in[i] != 0) {
            out[o++] = in[i];
            code++;
        }
        if (in[i] == 0 || code == 0xFF) {
            out[code_at] = code;
            code = 1;
            code_at = o++;
        }
    }
    out[code_at] = code;
    return o;
}

/* Decode n COBS bytes (no delimiter) into out (capacity cap); returns the
 * decoded length, or -1 if the input is empty, holds a 0x00, a code runs past
 * the end, or the output would exceed cap. */
static inline long gzp_cobs_decode(const uint8_t *in, size_t n, uint8_t *out, size_t cap)
{
    size_t i = 0, o = 0;
    if (n == 0)
        return -1;
    while (i < n) {
        uint8_t code = in[i++];
        if (code == 0 || i + code - 1 > n)
            return -1;
        for (uint8_t k = 1; k < code; k++) {
            if (in[i] == 0 || o >= cap)
                return -1;
            out[o++] = in[i++];
        }
        if (code != 0xFF && i < n) {
            if (o >= cap)
                return -1;
            out[o++] = 0;
        }
    }
    return (long)o;
}
"""

_LE = """\
static inline void gzp_put_u8(uint8_t *p, uint8_t v) { p[0] = v; }
static inline void gzp_put_u16(uint8_t *p, uint16_t v) { p[0] = (uint8_t)v; p[1] = (uint8_t)(v >> 8); }
static inline void gzp_put_u32(uint8_t *p, uint32_t v)
{
    for (int k = 0; k < 4; k++)
        p[k] = (uint8_t)(v >> (8 * k));
}
static inline void gzp_put_u64(uint8_t *p, uint64_t v)
{
    for (int k = 0; k < 8; k++)
        p[k] = (uint8_t)(v >> (8 * k));
}
static inline void gzp_put_f32(uint8_t *p, float v)
{
    uint32_t u;
    memcpy(&u, &v, 4);
    gzp_put_u32(p, u);
}
static inline uint8_t gzp_get_u8(const uint8_t *p) { return p[0]; }
static inline uint16_t gzp_get_u16(const uint8_t *p) { return (uint16_t)(p[0] | p[1] << 8); }
static inline uint32_t gzp_get_u32(const uint8_t *p)
{
    return (uint32_t)p[0] | (uint32_t)p[1] << 8 | (uint32_t)p[2] << 16 | (uint32_t)p[3] << 24;
}
static inline uint64_t gzp_get_u64(const uint8_t *p)
{
    return (uint64_t)gzp_get_u32(p) | (uint64_t)gzp_get_u32(p + 4) << 32;
}
static inline float gzp_get_f32(const uint8_t *p)
{
    uint32_t u = gzp_get_u32(p);
    float v;
    memcpy(&v, &u, 4);
    return v;
}
"""

_FRAME = """\
typedef struct {
    uint8_t version; /* major << 4 | minor */
    uint8_t type;
    uint16_t seq;
    uint64_t time_us;
} gzp_header_t;

/* Build the frame header | payload | CRC, COBS-encode it and append the 0x00
 * delimiter into wire (room for GZP_MAX_ENCODED_BYTES + 1). Returns the number
 * of bytes to send, or 0 if len > GZP_MAX_PAYLOAD_BYTES. */
static inline size_t gzp_frame_encode(const gzp_header_t *h, const uint8_t *payload, size_t len,
                                      uint8_t *wire)
{
    uint8_t frame[GZP_MAX_FRAME_BYTES];
    if (len > GZP_MAX_PAYLOAD_BYTES)
        return 0;
    frame[0] = h->version;
    frame[1] = h->type;
    gzp_put_u16(frame + 2, h->seq);
    gzp_put_u64(frame + 4, h->time_us);
    if (len)
        memcpy(frame + GZP_HEADER_BYTES, payload, len);
    gzp_put_u32(frame + GZP_HEADER_BYTES + len, gzp_crc32(frame, GZP_HEADER_BYTES + len));
    size_t n = gzp_cobs_encode(frame, GZP_HEADER_BYTES + len + 4, wire);
    wire[n] = 0;
    return n + 1;
}

/* Decode one frame: enc holds the n bytes between two delimiters. On success
 * returns 0 and sets *h, and *payload / *len to the payload inside frame
 * (a buffer of GZP_MAX_FRAME_BYTES). Otherwise returns the NAK code, in the
 * order of SPEC.md section 8; *h holds what was found when 4 header bytes
 * were decoded (a hint, see C6.11). */
static inline int gzp_frame_decode(const uint8_t *enc, size_t n, uint8_t *frame, gzp_header_t *h,
                                   const uint8_t **payload, size_t *len)
{
    long m;
    memset(h, 0, sizeof *h);
    h->seq = 0xFFFF;
    if (n > GZP_MAX_ENCODED_BYTES)
        return GZP_NAK_OVERSIZED;
    m = gzp_cobs_decode(enc, n, frame, GZP_MAX_FRAME_BYTES);
    if (m < 0) {
        uint8_t big[GZP_MAX_ENCODED_BYTES];
        /* too long once decoded is OVERSIZED; anything else is damage */
        m = gzp_cobs_decode(enc, n, big, sizeof big);
        return m > GZP_MAX_FRAME_BYTES ? GZP_NAK_OVERSIZED : GZP_NAK_BAD_CRC;
    }
    if (m >= 4) {
        h->type = frame[1];
        h->seq = gzp_get_u16(frame + 2);
    }
    if (m < GZP_MIN_FRAME_BYTES)
        return GZP_NAK_BAD_LENGTH;
    if (gzp_crc32(frame, (size_t)m - 4) != gzp_get_u32(frame + m - 4))
        return GZP_NAK_BAD_CRC;
    h->version = frame[0];
    h->time_us = gzp_get_u64(frame + 4);
    if ((h->version >> 4) != GZP_VERSION_MAJOR)
        return GZP_NAK_UNSUPPORTED_VERSION;
    *payload = frame + GZP_HEADER_BYTES;
    *len = (size_t)m - GZP_MIN_FRAME_BYTES;
    return 0;
}
"""


def _c_name(spec: MessageSpec) -> str:
    return spec.name.lower()


def _member(f: Field) -> str:
    if f.is_text:
        return f"    char {f.name}[{f.size}]; /* UTF-8, NUL-padded, not NUL-terminated when full */"
    unit = f" [{f.unit}]" if f.unit else ""
    return f"    {C_TYPES[f.code]} {f.name};{' /*' + unit + ' */' if unit else ''}"


def _put(f: Field, src: str, at: str) -> str:
    if f.is_text:
        return f"    memcpy(p + {at}, {src}, {f.size});"
    return f"    gzp_put_{_wire(f)}(p + {at}, {src});"


def _get(f: Field, dst: str, at: str) -> str:
    if f.is_text:
        return f"    memcpy({dst}, p + {at}, {f.size});"
    return f"    {dst} = gzp_get_{_wire(f)}(p + {at});"


def _wire(f: Field) -> str:
    return {"B": "u8", "H": "u16", "I": "u32", "Q": "u64", "f": "f32"}[f.code]


def _message_code(spec: MessageSpec) -> str:
    name = _c_name(spec)
    upper = spec.name
    g, b = spec.group, spec.blob
    lines: list[str] = [f"/* 0x{int(spec.type):02X} {spec.name}: {spec.doc} */"]
    if g:
        lines.append("typedef struct {")
        lines += [_member(f) for f in g.fields]
        lines.append(f"}} gzp_{name}_item_t;")
        lines.append(f"#define GZP_{upper}_MAX_{g.name.upper()} {g.max_count}")
    if b:
        lines.append(f"#define GZP_{upper}_MAX_{b.name.upper()} {spec.max_blob_bytes}")
    lines.append("typedef struct {")
    lines += [_member(f) for f in spec.fields]
    if g:
        lines.append(f"    uint8_t {g.count_field};")
        lines.append(f"    gzp_{name}_item_t {g.name}[GZP_{upper}_MAX_{g.name.upper()}];")
    if b:
        lines.append(f"    uint16_t {b.length_field};")
        lines.append(f"    uint8_t {b.name}[GZP_{upper}_MAX_{b.name.upper()}];")
    if not (spec.fields or g or b):
        lines.append("    uint8_t unused; /* empty payload (C99 has no empty structs) */")
    lines.append(f"}} gzp_{name}_t;")
    lines.append("")
    # pack
    lines.append(
        "/* Pack into p (room for GZP_MAX_PAYLOAD_BYTES) in this version's layout (GZP_VERSION_MINOR):"
    )
    lines.append(" * the payload length, or -GZP_NAK_BAD_VALUE. */")
    lines.append(f"static inline int gzp_pack_{name}(const gzp_{name}_t *m, uint8_t *p)")
    lines.append("{")
    lines.append("    size_t at = 0;")
    if not (spec.fields or g or b):
        lines.append("    (void)m;")
        lines.append("    (void)p;")
    for f in spec.fields:
        lines.append(_put(f, f"m->{f.name}", "at"))
        lines.append(f"    at += {f.size};")
    if g:
        lines.append(f"    if (m->{g.count_field} > GZP_{upper}_MAX_{g.name.upper()})")
        lines.append("        return -GZP_NAK_BAD_VALUE;")
        lines.append(f"    p[at++] = m->{g.count_field};")
    if b:
        lines.append(f"    if (m->{b.length_field} > GZP_{upper}_MAX_{b.name.upper()})")
        lines.append("        return -GZP_NAK_BAD_VALUE;")
        lines.append(f"    gzp_put_u16(p + at, m->{b.length_field});")
        lines.append("    at += 2;")
    if g:
        lines.append(f"    for (unsigned i = 0; i < m->{g.count_field}; i++) {{")
        for f in g.fields:
            lines.append("    " + _put(f, f"m->{g.name}[i].{f.name}", "at"))
            lines.append(f"        at += {f.size};")
        lines.append("    }")
    if b:
        lines.append(f"    memcpy(p + at, m->{b.name}, m->{b.length_field});")
        lines.append(f"    at += m->{b.length_field};")
    lines.append("    return (int)at;")
    lines.append("}")
    lines.append("")
    # unpack
    lines.append("/* Unpack n payload bytes of a frame of minor version frame_minor: a field appended in a")
    lines.append(" * later minor version than the frame's is left 0; extra bytes are ignored only when")
    lines.append(" * frame_minor is newer than GZP_VERSION_MINOR (C5.2). Returns 0 or the NAK code. */")
    signature = f"gzp_unpack_{name}(gzp_{name}_t *m, const uint8_t *p, size_t n, unsigned frame_minor)"
    lines.append(f"static inline int {signature}")
    lines.append("{")
    lines.append(f"    size_t at = 0, need = {spec.fixed_size};")
    lines.append("    memset(m, 0, sizeof *m);")
    appended = [f for f in spec.fields if f.since]
    for minor in sorted({f.since for f in appended}, reverse=True):
        newer = sum(f.size for f in appended if f.since >= minor)
        lines.append(f"    if (frame_minor < {minor})")
        lines.append(f"        need = {spec.fixed_size - newer};")
    if not appended:
        lines.append("    (void)frame_minor;")
    lines.append("    if (n < need)")
    lines.append("        return GZP_NAK_BAD_LENGTH;")
    for f in spec.fields:
        if f.since:
            lines.append(f"    if (frame_minor >= {f.since}) {{")
            lines.append("    " + _get(f, f"m->{f.name}", "at"))
            lines.append(f"        at += {f.size};")
            lines.append("    }")
        else:
            lines.append(_get(f, f"m->{f.name}", "at"))
            lines.append(f"    at += {f.size};")
    if g:
        lines.append(f"    m->{g.count_field} = p[at++];")
        lines.append(f"    if (m->{g.count_field} > GZP_{upper}_MAX_{g.name.upper()})")
        lines.append("        return GZP_NAK_BAD_VALUE;")
        lines.append(f"    need += (size_t)m->{g.count_field} * {g.item_size};")
    if b:
        lines.append(f"    m->{b.length_field} = gzp_get_u16(p + at);")
        lines.append("    at += 2;")
        lines.append(f"    if (m->{b.length_field} > GZP_{upper}_MAX_{b.name.upper()})")
        lines.append("        return GZP_NAK_BAD_LENGTH;")
        lines.append(f"    need += m->{b.length_field};")
    lines.append("    if (n < need || (n > need && frame_minor <= GZP_VERSION_MINOR))")
    lines.append("        return GZP_NAK_BAD_LENGTH;")
    if g:
        lines.append(f"    for (unsigned i = 0; i < m->{g.count_field}; i++) {{")
        for f in g.fields:
            lines.append("    " + _get(f, f"m->{g.name}[i].{f.name}", "at"))
            lines.append(f"        at += {f.size};")
        lines.append("    }")
    if b:
        lines.append(f"    memcpy(m->{b.name}, p + at, m->{b.length_field});")
    if not (spec.fields or g or b):
        lines.append("    (void)p;")
        lines.append("    (void)at;")
    lines.append("    return 0;")
    lines.append("}")
    return "\n".join(lines) + "\n"


def _enum(name: str, members: list[tuple[str, int]], hexa: bool = False) -> str:
    body = ",\n".join(f"    {n} = {f'0x{v:02X}' if hexa else v}" for n, v in members)
    return f"enum {name} {{\n{body}\n}};\n"


def _dispatch() -> str:
    union = ["typedef union {"]
    union += [f"    gzp_{_c_name(s)}_t {_c_name(s)};" for s in MESSAGES]
    union.append("} gzp_message_t;")
    unpack = [
        "/* Unpack the payload of any type; returns 0, or GZP_NAK_UNKNOWN_TYPE, BAD_LENGTH, BAD_VALUE. */",
        "static inline int gzp_unpack(uint8_t type, gzp_message_t *m, const uint8_t *p, size_t n,",
        "                             unsigned frame_minor)",
        "{",
        "    switch (type) {",
    ]
    for s in MESSAGES:
        unpack.append(f"    case GZP_TYPE_{s.name}:")
        unpack.append(f"        return gzp_unpack_{_c_name(s)}(&m->{_c_name(s)}, p, n, frame_minor);")
    unpack += ["    default:", "        return GZP_NAK_UNKNOWN_TYPE;", "    }", "}"]
    pack = [
        "/* Pack a message of any type; returns the payload length, or a negative NAK code. */",
        "static inline int gzp_pack(uint8_t type, const gzp_message_t *m, uint8_t *p)",
        "{",
        "    switch (type) {",
    ]
    for s in MESSAGES:
        pack.append(f"    case GZP_TYPE_{s.name}:")
        pack.append(f"        return gzp_pack_{_c_name(s)}(&m->{_c_name(s)}, p);")
    pack += ["    default:", "        return -GZP_NAK_UNKNOWN_TYPE;", "    }", "}"]
    return "\n".join([*union, "", *unpack, "", *pack]) + "\n"


def generate() -> str:
    """The text of gazeloop_protocol.h."""
    major, minor = PROTOCOL_VERSION
    defines = {
        "GZP_VERSION_MAJOR": major,
        "GZP_VERSION_MINOR": minor,
        "GZP_VERSION_BYTE": f"0x{VERSION_BYTE:02X}",
        "GZP_HEADER_BYTES": HEADER_BYTES,
        "GZP_MIN_FRAME_BYTES": MIN_FRAME_BYTES,
        "GZP_MAX_PAYLOAD_BYTES": MAX_PAYLOAD_BYTES,
        "GZP_MAX_FRAME_BYTES": MAX_FRAME_BYTES,
        "GZP_MAX_ENCODED_BYTES": f"{MAX_ENCODED_BYTES} /* COBS, without the 0x00 delimiter */",
        "GZP_MAX_WINDOWS": MAX_WINDOWS,
        "GZP_NO_POINT": f"0x{NO_POINT:04X}",
    }
    parts = [
        f"/* gazeloop_protocol.h: the CPV wire protocol v{major}.{minor}, generated from "
        "firmware_protocol/schema.py.",
        " * Do not edit: regenerate (gazeloop protocol c-header). Normative text: firmware_protocol/SPEC.md.",
        " * C99, no allocation, no packed structs: fields are packed and unpacked explicitly,",
        " * little-endian. */",
        "#ifndef GAZELOOP_PROTOCOL_H",
        "#define GAZELOOP_PROTOCOL_H",
        "",
        "#include <stddef.h>",
        "#include <stdint.h>",
        "#include <string.h>",
        "",
        *(f"#define {k} {v}" for k, v in defines.items()),
        "",
        _enum("gzp_type", [(f"GZP_TYPE_{s.name}", int(s.type)) for s in MESSAGES], hexa=True),
        _enum("gzp_nak_code", [(f"GZP_NAK_{c.name}", int(c)) for c in NakCode]),
        _enum("gzp_window_flags", [(f"GZP_FLAG_{f.name}", int(f)) for f in WindowFlags if f.value]),
        _enum("gzp_device_state", [(f"GZP_STATE_{s.name}", int(s)) for s in DeviceState]),
        CRC_C,
        COBS_C,
        _LE,
        _FRAME,
        *(_message_code(s) for s in MESSAGES),
        _dispatch(),
        "#endif /* GAZELOOP_PROTOCOL_H */",
        "",
    ]
    return "\n".join(parts)
