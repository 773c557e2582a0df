"""The simulated CiA 402 drive as a CANopen master sees it, over python-can's virtual bus.

Every test has its own virtual channel, a canopen master (``Network`` + ``RemoteNode`` with the
drive's EDS, or canopen's own CiA 402 master ``BaseNode402``) and a ``DriveRack``.  SYNCs are sent
by the tests one at a time; waits are bounded polls for the other side's notifier thread.  A few
checks that something does *not* happen (a lost heartbeat, a node that is bus-off) have to let
some time pass; they wait a few heartbeat periods.
"""

from __future__ import annotations

import math
import struct
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import can
import canopen
import pytest
from canopen.objectdictionary import VISIBLE_STRING, ODVariable
from canopen.profiles.p402 import State402
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from sim_backends.cia402 import EDS_PATH, AxisPhysics, DriveRack, FaultSettings, PowerState, SimDrive
from sim_backends.cia402.objects import load_object_dictionary
from sim_backends.cia402.pdo import check_write, read_channel
from sim_backends.cia402.state_machine import Command, decode
from sim_backends.noise import rng_stream

NODE = 5
HEARTBEAT = 0x700 + NODE
EMCY = 0x80 + NODE
TPDO1 = 0x180 + NODE
TPDO2 = 0x280 + NODE
TPDO3 = 0x380 + NODE
TPDO4 = 0x480 + NODE
RPDO1 = 0x200 + NODE
COUNTS_PER_RAD = AxisPhysics().counts_per_rad

SHUTDOWN, SWITCH_ON, ENABLE, DISABLE_VOLTAGE, QUICK_STOP, FAULT_RESET = 0x06, 0x07, 0x0F, 0x00, 0x02, 0x80
STATE_BITS = {  # statusword bits 0-6 per state, as CiA 402 defines them (bit 4: voltage applied)
    PowerState.SWITCH_ON_DISABLED: 0x40,
    PowerState.READY_TO_SWITCH_ON: 0x21,
    PowerState.SWITCHED_ON: 0x33,
    PowerState.OPERATION_ENABLED: 0x37,
    PowerState.QUICK_STOP_ACTIVE: 0x17,
    PowerState.FAULT_REACTION_ACTIVE: 0x1F,
    PowerState.FAULT: 0x08,
}
P402_NAMES = {  # canopen's names, to check our statuswords against its decoder
    PowerState.SWITCH_ON_DISABLED: "SWITCH ON DISABLED",
    PowerState.READY_TO_SWITCH_ON: "READY TO SWITCH ON",
    PowerState.SWITCHED_ON: "SWITCHED ON",
    PowerState.OPERATION_ENABLED: "OPERATION ENABLED",
    PowerState.QUICK_STOP_ACTIVE: "QUICK STOP ACTIVE",
    PowerState.FAULT_REACTION_ACTIVE: "FAULT REACTION ACTIVE",
    PowerState.FAULT: "FAULT",
}
UNLIMITED = 0xFFFFFFFF
UNSIGNED24 = 0x0016  # CiA 301's data type index (canopen names it only from 2.3 on)


def trapezoid(t: float, accel: float = 100.0, speed: float = 3.0) -> float:
    """Position (rad) at ``t`` of a move accelerating at ``accel`` up to ``speed``."""
    t_acc = speed / accel
    if t < t_acc:
        return 0.5 * accel * t * t
    return 0.5 * accel * t_acc * t_acc + speed * (t - t_acc)


def wait_until(predicate: Callable[[], object], what: str, timeout: float = 2.0) -> None:
    """Poll ``predicate`` until it is true; fail after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.001)


def sdo_var(node: canopen.RemoteNode, index: int, sub: int = 0) -> canopen.sdo.SdoVariable:
    entry = node.sdo[index]
    return entry if isinstance(entry, canopen.sdo.SdoVariable) else entry[sub]


def received_emcy(node: canopen.RemoteNode, code: int) -> canopen.emcy.EmcyError:
    """The EMCY ``code`` from the master's EMCY consumer log (waiting for it if need be)."""
    wait_until(lambda: any(e.code == code for e in node.emcy.log), f"EMCY 0x{code:04X}")
    return next(e for e in node.emcy.log if e.code == code)


class FrameLog(can.Listener):
    """Every frame the master's bus receives."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._frames: list[tuple[int, bytes]] = []

    def on_message_received(self, msg: can.Message) -> None:
        with self._lock:
            self._frames.append((msg.arbitration_id, bytes(msg.data)))

    def data(self, cob_id: int) -> list[bytes]:
        with self._lock:
            return [d for c, d in self._frames if c == cob_id]

    def count(self, cob_id: int) -> int:
        return len(self.data(cob_id))


@dataclass
class Bench:
    """A master and a rack of one drive on one virtual channel."""

    net: canopen.Network
    node: canopen.RemoteNode
    rack: DriveRack
    frames: FrameLog

    @property
    def drive(self) -> SimDrive:
        return self.rack[NODE]

    def sync(self, n: int = 1, *, target: int | None = None, controlword: int = ENABLE) -> None:
        """``n`` SYNCs, each after an RPDO1 (``controlword``, ``target``) if a target is given."""
        for _ in range(n):
            if target is not None:
                self.send_rpdo(controlword, target)
            expected = self.drive.sync_count + 1
            self.net.sync.transmit()
            wait_until(lambda e=expected: self.drive.sync_count >= e, "the drive to process a SYNC")

    def send_rpdo(self, controlword: int, target: int) -> None:
        rpdo = self.node.rpdo[1]
        rpdo["Controlword"].raw = controlword
        rpdo["Target position"].raw = target
        rpdo.transmit()

    def go(self, *controlwords: int) -> None:
        for cw in controlwords:
            self.node.sdo[0x6040].raw = cw

    def statusword(self) -> int:
        return self.node.sdo[0x6041].raw

    def operational_csp(self) -> None:
        """Operational, CSP, operation enabled."""
        self.node.sdo[0x6060].raw = 8
        self.node.nmt.state = "OPERATIONAL"
        wait_until(lambda: self.drive.nmt_state == "OPERATIONAL", "operational")
        self.go(SHUTDOWN, SWITCH_ON, ENABLE)
        assert self.drive.state is PowerState.OPERATION_ENABLED

    def move(self, syncs: int, speed: float = 1.0) -> int:
        """Accelerate at 100 rad/s^2 to ``speed`` rad/s from where the axis is; return the last target."""
        start = self.node.sdo[0x6064].raw
        target = start
        for k in range(1, syncs + 1):
            target = start + round(trapezoid(k / 1000.0, speed=speed) * COUNTS_PER_RAD)
            self.sync(target=target)
        return target

    def tpdo1(self) -> list[tuple[int, int]]:
        """(statusword, position actual) of every TPDO1 received."""
        return [struct.unpack("<Hi", d) for d in self.frames.data(TPDO1)]

    def wait_frames(self, cob_id: int, count: int) -> None:
        wait_until(lambda: self.frames.count(cob_id) >= count, f"{count} frames 0x{cob_id:X}")


@pytest.fixture
def channel(request: pytest.FixtureRequest) -> str:
    return f"cia402-{request.node.name}-{uuid.uuid4().hex[:8]}"


def master_network(channel: str) -> canopen.Network:
    net = canopen.Network()
    net.NOTIFIER_CYCLE = 0.02  # disconnect waits out the notifier's read timeout
    return net.connect(interface="virtual", channel=channel)


@contextmanager
def make_bench(
    channel: str, physics: AxisPhysics | None = None, faults: FaultSettings | None = None
) -> Iterator[Bench]:
    net = master_network(channel)
    frames = FrameLog()
    assert net.notifier is not None
    net.notifier.add_listener(frames)
    node = canopen.RemoteNode(NODE, str(EDS_PATH))
    net.add_node(node)
    rack = DriveRack(
        {NODE: physics or AxisPhysics()},
        faults={NODE: faults} if faults else None,
        interface="virtual",
        channel=channel,
    )
    try:
        rack.open()
        wait_until(lambda: frames.data(HEARTBEAT)[:1] == [b"\x00"], "the boot-up message")
        node.tpdo.read()
        node.rpdo.read()
        yield Bench(net, node, rack, frames)
    finally:
        rack.close()
        net.disconnect()


@pytest.fixture
def bench(channel: str) -> Iterator[Bench]:
    with make_bench(channel) as b:
        yield b


# ---------------------------------------------------------------- NMT, SDO, identity


def test_boot_up_then_heartbeat_in_pre_operational(bench: Bench) -> None:
    bench.wait_frames(HEARTBEAT, 3)
    beats = bench.frames.data(HEARTBEAT)
    assert beats[0] == b"\x00"  # boot-up
    assert set(beats[1:]) == {b"\x7f"}  # pre-operational
    assert bench.node.sdo[0x1017].raw == 100
    bench.node.sdo[0x1017].raw = 10
    assert bench.node.sdo[0x1017].raw == 10
    count = bench.frames.count(HEARTBEAT)
    bench.wait_frames(HEARTBEAT, count + 5)
    bench.node.nmt.state = "OPERATIONAL"
    wait_until(lambda: bench.frames.data(HEARTBEAT)[-1] == b"\x05", "an operational heartbeat")


def test_identity_device_name_and_profile(bench: Bench) -> None:
    sdo = bench.node.sdo
    assert sdo[0x1000].raw == 0x00020192
    assert [sdo[0x1018][i].raw for i in range(1, 5)] == [0x475A4C50, 0x04020001, 0x00010000, NODE]
    assert sdo[0x1008].raw == "gazeloop sim drive"  # longer than 4 bytes: a segmented upload
    assert sdo[0x1009].raw == "sim-1"
    assert sdo[0x100A].raw == "0.1.0"
    assert sdo[0x6502].raw & 0x80  # CSP supported
    assert sdo[0x1001].raw == 0
    assert sdo[0x1003][0].raw == 0


def test_configuration_objects_write_and_read_back(bench: Bench) -> None:
    sdo = bench.node.sdo
    settings = {
        (0x6060, 0): 8,
        (0x60C2, 1): 2,
        (0x60C2, 2): -3,
        (0x1017, 0): 50,
        (0x607D, 1): -40000,
        (0x607D, 2): 40000,
        (0x607F, 0): 150000,
        (0x60C5, 0): 5_000_000,
        (0x60C6, 0): 6_000_000,
        (0x605A, 0): 6,
        (0x605D, 0): 2,
        (0x6065, 0): 1234,
        (0x6066, 0): 20,
        (0x6083, 0): 1_000_000,
        (0x6084, 0): 1_500_000,
        (0x6085, 0): 9_000_000,
    }
    for (index, sub), value in settings.items():
        sdo_var(bench.node, index, sub).raw = value
    for (index, sub), value in settings.items():
        assert sdo_var(bench.node, index, sub).raw == value
    assert sdo[0x6061].raw == 8
    bench.sync()
    assert bench.drive.drive_time_s == pytest.approx(0.002)  # the period just configured


REFUSED_WRITES = [  # (index, sub-index, value, SDO abort code)
    (0x6060, 0, 1, 0x06090030),  # profile position: not supported
    (0x605A, 0, 9, 0x06090031),
    (0x605D, 0, 0, 0x06090032),
    (0x60C2, 1, 0, 0x06090032),
    (0x60C2, 2, 1, 0x06090031),
    (0x1003, 0, 3, 0x06090030),  # only 0 (clear the history) may be written
    (0x1005, 0, 0x40000080, 0x06090030),  # the drive does not produce SYNC
    (0x6041, 0, 0, 0x06010002),  # read only
]


def test_refused_writes_abort_with_the_cia_code(bench: Bench) -> None:
    for index, sub, value, code in REFUSED_WRITES:
        with pytest.raises(SdoAbortedError) as err:
            sdo_var(bench.node, index, sub).raw = value
        assert err.value.code == code, f"0x{index:04X}:{sub} = {value}"


def test_stopped_node_answers_only_nmt(bench: Bench) -> None:
    bench.node.nmt.state = "STOPPED"
    wait_until(lambda: bench.frames.data(HEARTBEAT)[-1] == b"\x04", "a stopped heartbeat")
    count = bench.drive.sync_count
    bench.net.sync.transmit()
    with pytest.raises(SdoCommunicationError):
        bench.node.sdo[0x1000].raw  # noqa: B018 (the read is the test)
    assert bench.drive.sync_count == count
    bench.node.nmt.state = "PRE-OPERATIONAL"
    wait_until(lambda: bench.drive.nmt_state == "PRE-OPERATIONAL", "pre-operational")
    assert bench.node.sdo[0x1000].raw == 0x00020192


def test_reset_communication_and_reset_node(bench: Bench) -> None:
    sdo = bench.node.sdo
    sdo[0x1017].raw = 500
    sdo[0x6065].raw = 777
    bench.go(SHUTDOWN)
    boots = bench.frames.data(HEARTBEAT).count(b"\x00")
    bench.node.nmt.state = "RESET COMMUNICATION"
    wait_until(lambda: bench.frames.data(HEARTBEAT).count(b"\x00") == boots + 1, "a boot-up")
    wait_until(lambda: bench.drive.nmt_state == "PRE-OPERATIONAL", "pre-operational")
    assert sdo[0x1017].raw == 100  # communication objects restored
    assert sdo[0x6065].raw == 777  # the drive's kept
    assert bench.drive.state is PowerState.READY_TO_SWITCH_ON
    bench.node.nmt.state = "RESET"
    wait_until(lambda: bench.frames.data(HEARTBEAT).count(b"\x00") == boots + 2, "a second boot-up")
    wait_until(lambda: bench.drive.nmt_state == "PRE-OPERATIONAL", "pre-operational")
    assert sdo[0x6065].raw == 2000
    assert bench.drive.state is PowerState.SWITCH_ON_DISABLED


# ---------------------------------------------------------------- PDOs


def test_default_pdo_mapping(bench: Bench) -> None:
    def mapped(pdo: canopen.pdo.PdoMap) -> list[int]:
        return [v.index for v in pdo.map]

    rpdo, tpdo = bench.node.rpdo, bench.node.tpdo
    assert mapped(rpdo[1]) == [0x6040, 0x607A] and rpdo[1].enabled and rpdo[1].trans_type == 1
    assert mapped(tpdo[1]) == [0x6041, 0x6064] and tpdo[1].enabled and tpdo[1].trans_type == 1
    assert mapped(tpdo[2]) == [0x606C, 0x60F4] and tpdo[2].enabled and tpdo[2].trans_type == 1
    assert not any(p.enabled for p in (rpdo[2], rpdo[3], rpdo[4], tpdo[3], tpdo[4]))


def test_pdos_only_in_operational(bench: Bench) -> None:
    bench.sync(3, target=0)
    assert bench.frames.count(TPDO1) == 0
    assert bench.node.sdo[0x6040].raw == 0  # the RPDO's controlword was not taken
    bench.node.nmt.state = "OPERATIONAL"
    wait_until(lambda: bench.drive.nmt_state == "OPERATIONAL", "operational")
    bench.sync(3, target=0, controlword=SHUTDOWN)
    bench.wait_frames(TPDO1, 3)
    bench.wait_frames(TPDO2, 3)
    assert bench.drive.state is PowerState.READY_TO_SWITCH_ON


def test_remap_through_the_masters_pdo_api_then_traffic(bench: Bench) -> None:
    node = bench.node
    tpdo1 = node.tpdo[1]
    tpdo1.clear()
    tpdo1.add_variable(0x6041)
    tpdo1.add_variable(0x6061)
    tpdo1.add_variable(0x6064)
    tpdo1.trans_type = 2  # every second SYNC
    tpdo1.save()
    node.tpdo[2].enabled = False
    node.tpdo[2].save()
    tpdo3 = node.tpdo[3]
    tpdo3.clear()
    tpdo3.add_variable(0x6041)
    tpdo3.trans_type = 255  # on change
    tpdo3.enabled = True
    tpdo3.save()
    tpdo4 = node.tpdo[4]
    tpdo4.clear()
    tpdo4.add_variable(0x6064)
    tpdo4.trans_type = 0  # at SYNC, if changed
    tpdo4.enabled = True
    tpdo4.save()
    rpdo1 = node.rpdo[1]
    rpdo1.clear()
    rpdo1.add_variable(0x6040)
    rpdo1.add_variable(0x6060)
    rpdo1.add_variable(0x607A)
    rpdo1.save()
    node.tpdo.read()  # what the drive now says
    node.rpdo.read()
    assert [v.index for v in node.tpdo[1].map] == [0x6041, 0x6061, 0x6064] and node.tpdo[1].trans_type == 2
    assert [v.index for v in node.rpdo[1].map] == [0x6040, 0x6060, 0x607A]
    assert not node.tpdo[2].enabled and node.tpdo[3].enabled

    node.nmt.state = "OPERATIONAL"
    wait_until(lambda: bench.drive.nmt_state == "OPERATIONAL", "operational")
    bench.wait_frames(TPDO3, 1)  # event-driven: sent on entering operational
    for controlword in (SHUTDOWN, SWITCH_ON, ENABLE):
        node.rpdo[1]["Controlword"].raw = controlword
        node.rpdo[1]["Modes of operation"].raw = 8
        node.rpdo[1]["Target position"].raw = 0
        node.rpdo[1].transmit()
        bench.sync()
    bench.sync(3)
    bench.wait_frames(TPDO1, 3)  # 6 SYNCs, every second one
    statusword, mode, position = struct.unpack("<Hbi", bench.frames.data(TPDO1)[-1])
    assert mode == 8 and statusword & 0x6F == 0x27 and position == 0
    # TPDO3 (on change) followed every state change, starting from switch on disabled
    states = [struct.unpack("<H", d)[0] & 0x6F for d in bench.frames.data(TPDO3)]
    changes = [x for i, x in enumerate(states) if i == 0 or x != states[i - 1]]
    assert changes == [0x40, 0x21, 0x23, 0x27]
    assert bench.frames.count(TPDO2) == 0
    assert bench.frames.data(TPDO4) == [b"\0\0\0\0"]  # the axis has not moved: sent once
    node.rpdo[1]["Target position"].raw = 15
    node.rpdo[1].transmit()
    bench.sync(2)
    bench.wait_frames(TPDO1, 4)
    # TPDOs carry the values sampled at the SYNC, before its motion: the first SYNC after the new
    # target still sees the axis at rest, the second sees it moving
    assert bench.frames.count(TPDO4) == 2


def test_mapping_rules_are_enforced(bench: Bench) -> None:
    sdo = bench.node.sdo
    tpdo1 = bench.node.tpdo[1]

    def aborts(action: Callable[[], object]) -> int:
        with pytest.raises(SdoAbortedError) as err:
            action()
        return err.value.code

    # TPDO1 as statusword + position + velocity would need 80 bits, more than a frame
    tpdo1.clear()
    for index in (0x6041, 0x6064, 0x606C):
        tpdo1.add_variable(index)
    assert aborts(tpdo1.save) == 0x06040042
    comm, mapping = sdo[0x1800], sdo[0x1A00]
    assert aborts(lambda: setattr(mapping[1], "raw", 0x60650020)) == 0x06040041  # not mappable
    mapping[1].raw = 0x60410010
    mapping[0].raw = 1
    assert aborts(lambda: setattr(mapping[2], "raw", 0x60640020)) == 0x06010000  # count not 0
    comm[1].raw = 0x40000180 + NODE  # valid again
    assert aborts(lambda: setattr(mapping[0], "raw", 0)) == 0x06010000  # PDO valid
    assert aborts(lambda: setattr(comm[1], "raw", 0x40000190)) == 0x06090030  # new COB-ID while valid
    assert aborts(lambda: setattr(comm[2], "raw", 252)) == 0x06090030  # RTR only: not supported
    assert aborts(lambda: setattr(sdo[0x1600][1], "raw", 0x60410010)) == 0x06010000
    sdo[0x1400][1].raw = 0x80000200 + NODE
    sdo[0x1600][0].raw = 0
    assert aborts(lambda: setattr(sdo[0x1600][1], "raw", 0x60410010)) == 0x06040041  # RPDO: read-only object


def _node_with(*extra: ODVariable) -> canopen.LocalNode:
    od = load_object_dictionary(NODE)
    for variable in extra:
        od.add_object(variable)
    return canopen.LocalNode(NODE, od)


def test_a_pdo_frame_is_packed_and_unpacked_as_the_dictionary_encodes() -> None:
    # the drive packs a TPDO's values at once and hands an RPDO's bytes to its objects' writes:
    # the same bytes, object by object, as canopen's own encoding of each value
    node = _node_with()
    tpdo, rpdo = read_channel(node, 1, receive=False), read_channel(node, 1, receive=True)
    values = [0x1637, -123456]  # statusword, position actual (UNSIGNED16, INTEGER32)
    data = tpdo.pack(values)
    assert data == b"".join(m.od.encode_raw(v) for m, v in zip(tpdo.objects, values, strict=True))
    unpacked = rpdo.unpack(data + b"extra")  # controlword, target position: the same layout
    assert [(m.index, m.od.decode_raw(raw)) for m, raw in unpacked] == [(0x6040, 0x1637), (0x607A, -123456)]
    with pytest.raises(struct.error):
        tpdo.pack([0x10000, 0])  # beyond UNSIGNED16: refused, never wrapped


def test_only_whole_numbers_are_mapped() -> None:
    # a frame is packed by struct: strings and canopen's odd-sized integers (24 bits here) have no
    # struct layout, so they are not mappable
    text = ODVariable("Name", 0x2100)
    text.data_type, text.access_type, text.pdo_mappable = VISIBLE_STRING, "ro", True
    text.default = b"a"
    wide = ODVariable("Wide", 0x2101)
    wide.data_type, wide.access_type, wide.pdo_mappable = UNSIGNED24, "ro", True
    node = _node_with(text, wide)
    node.data_store[0x1A00] = {0: b"\x00"}  # TPDO1's mapping being rewritten
    for entry in (0x21000008, 0x21010018):
        with pytest.raises(SdoAbortedError) as err:
            check_write(node, 0x1A00, 1, struct.pack("<I", entry))
        assert err.value.code == 0x06040041
    check_write(node, 0x1A00, 1, struct.pack("<I", 0x60410010))  # the statusword is


def test_rpdo_acts_on_the_next_sync_with_its_latest_value(bench: Bench) -> None:
    bench.operational_csp()
    bench.send_rpdo(ENABLE, 10)  # small steps: within the max acceleration 0x60C5
    bench.send_rpdo(ENABLE, 15)
    bench.sync()
    assert bench.node.sdo[0x6062].raw == 15  # position demand: the latest target before the SYNC
    bench.send_rpdo(ENABLE, 25)
    # the SDO request travels behind the RPDO on the bus, so the drive has the RPDO by then
    assert bench.node.sdo[0x6062].raw == 15
    bench.sync()
    assert bench.node.sdo[0x6062].raw == 25


def test_settings_written_between_syncs_act_from_the_next_sync(bench: Bench) -> None:
    # the drive reads its period and limits once and keeps them: a write must still act at once
    sdo = bench.node.sdo
    bench.operational_csp()
    start = sdo[0x6064].raw
    bench.sync(3, target=start)
    assert bench.drive.drive_time_s == pytest.approx(0.003)
    sdo[0x60C2][1].raw = 2  # 2 ms interpolation period
    bench.sync(target=start)
    assert bench.drive.drive_time_s == pytest.approx(0.005)
    sdo[0x607D][2].raw = start + 4  # software limit just past where the axis is
    bench.sync(target=start + 20)
    assert sdo[0x6062].raw == start + 4  # the demand stopped at the new limit
    assert bench.statusword() & 0x0800  # internal limit active


def test_rpdo_of_the_wrong_length_sends_emcy(bench: Bench) -> None:
    bench.node.nmt.state = "OPERATIONAL"
    wait_until(lambda: bench.drive.nmt_state == "OPERATIONAL", "operational")
    bench.net.send_message(RPDO1, b"\x06\x00")
    assert received_emcy(bench.node, 0x8210).register == 0x11
    bench.sync()
    assert bench.drive.state is PowerState.SWITCH_ON_DISABLED  # the short RPDO was not processed


# ---------------------------------------------------------------- state machine

TRANSITIONS = [
    # (path from switch on disabled, quick stop option, command, state after it)
    ((), 2, SHUTDOWN, PowerState.READY_TO_SWITCH_ON),  # 2
    ((SHUTDOWN,), 2, SWITCH_ON, PowerState.SWITCHED_ON),  # 3
    ((SHUTDOWN,), 2, ENABLE, PowerState.OPERATION_ENABLED),  # 3 + 4
    ((SHUTDOWN, SWITCH_ON), 2, ENABLE, PowerState.OPERATION_ENABLED),  # 4
    ((SHUTDOWN, SWITCH_ON, ENABLE), 2, SWITCH_ON, PowerState.SWITCHED_ON),  # 5 disable operation
    ((SHUTDOWN, SWITCH_ON), 2, SHUTDOWN, PowerState.READY_TO_SWITCH_ON),  # 6
    ((SHUTDOWN,), 2, DISABLE_VOLTAGE, PowerState.SWITCH_ON_DISABLED),  # 7
    ((SHUTDOWN,), 2, QUICK_STOP, PowerState.SWITCH_ON_DISABLED),  # 7
    ((SHUTDOWN, SWITCH_ON, ENABLE), 2, SHUTDOWN, PowerState.READY_TO_SWITCH_ON),  # 8
    ((SHUTDOWN, SWITCH_ON, ENABLE), 2, DISABLE_VOLTAGE, PowerState.SWITCH_ON_DISABLED),  # 9
    ((SHUTDOWN, SWITCH_ON), 2, DISABLE_VOLTAGE, PowerState.SWITCH_ON_DISABLED),  # 10
    ((SHUTDOWN, SWITCH_ON), 2, QUICK_STOP, PowerState.SWITCH_ON_DISABLED),  # 10
    ((SHUTDOWN, SWITCH_ON, ENABLE), 6, QUICK_STOP, PowerState.QUICK_STOP_ACTIVE),  # 11, stays
    ((SHUTDOWN, SWITCH_ON, ENABLE), 2, QUICK_STOP, PowerState.SWITCH_ON_DISABLED),  # 11 + 12 at rest
    ((SHUTDOWN, SWITCH_ON, ENABLE), 0, QUICK_STOP, PowerState.SWITCH_ON_DISABLED),  # 11 + 12 coast
    ((SHUTDOWN, SWITCH_ON, ENABLE, QUICK_STOP), 6, DISABLE_VOLTAGE, PowerState.SWITCH_ON_DISABLED),  # 12
    ((SHUTDOWN, SWITCH_ON, ENABLE, QUICK_STOP), 6, ENABLE, PowerState.OPERATION_ENABLED),  # 16
    ((), 2, ENABLE, PowerState.SWITCH_ON_DISABLED),  # no such transition: nothing happens
    ((SHUTDOWN, SWITCH_ON, ENABLE, QUICK_STOP), 6, SHUTDOWN, PowerState.QUICK_STOP_ACTIVE),  # nor here
]


@pytest.mark.parametrize(("path", "option", "command", "expected"), TRANSITIONS)
def test_power_state_machine_transition(
    bench: Bench, path: tuple[int, ...], option: int, command: int, expected: PowerState
) -> None:
    bench.node.sdo[0x605A].raw = option
    bench.go(*path, command)
    assert bench.drive.state is expected
    statusword = bench.statusword()
    assert statusword & 0x7F == STATE_BITS[expected]
    assert statusword & 0x200  # remote
    names = [name for name, (mask, bits) in State402.SW_MASK.items() if statusword & mask == bits]
    assert names == [P402_NAMES[expected]]  # canopen's decoder agrees, unambiguously


def test_controlword_decoding_follows_the_profile_table() -> None:
    assert decode(0x06, 0) is Command.SHUTDOWN
    assert decode(0x0E, 0) is Command.SHUTDOWN  # bit 3 is "x" in shutdown
    assert decode(0x07, 0) is Command.SWITCH_ON
    assert decode(0x0F, 0) is Command.ENABLE_OPERATION
    assert decode(0x0D, 0) is Command.DISABLE_VOLTAGE
    assert decode(0x0B, 0) is Command.QUICK_STOP
    assert decode(0x80, 0x00) is Command.FAULT_RESET
    assert decode(0x80, 0x80) is None  # only the rising edge of bit 7
    assert decode(0x8F, 0x80) is None


def test_fault_reaction_fault_and_fault_reset(bench: Bench) -> None:
    bench.operational_csp()
    target = bench.move(60)
    bench.drive.force_following_error()  # 13: while moving, the reaction ramps first
    assert bench.drive.state is PowerState.FAULT_REACTION_ACTIVE
    assert bench.statusword() & 0x7F == STATE_BITS[PowerState.FAULT_REACTION_ACTIVE]
    received_emcy(bench.node, 0x8611)
    bench.go(FAULT_RESET)  # no effect during the reaction
    for _ in range(200):
        bench.sync(target=target)
        if bench.drive.state is PowerState.FAULT:  # 14
            break
    assert bench.drive.state is PowerState.FAULT
    assert abs(bench.drive.velocity_rad_s) < 0.02
    assert bench.statusword() & 0x207F == STATE_BITS[PowerState.FAULT] | 0x2000  # following error
    bench.go(FAULT_RESET)  # 15 (the RPDOs' controlword 0x0F came before: a rising edge)
    assert bench.drive.state is PowerState.SWITCH_ON_DISABLED
    assert bench.statusword() & 0x2000 == 0
    bench.drive.force_following_error()  # at rest and powered off: straight to fault
    assert bench.drive.state is PowerState.FAULT
    bench.go(FAULT_RESET)  # bit 7 still set from the last reset: no rising edge
    assert bench.drive.state is PowerState.FAULT
    bench.go(DISABLE_VOLTAGE, FAULT_RESET)
    assert bench.drive.state is PowerState.SWITCH_ON_DISABLED
    bench.go(SHUTDOWN, SWITCH_ON, ENABLE)
    assert bench.drive.state is PowerState.OPERATION_ENABLED


@pytest.mark.parametrize(
    ("option", "after"), [(6, PowerState.QUICK_STOP_ACTIVE), (2, PowerState.SWITCH_ON_DISABLED)]
)
def test_quick_stop_ramps_at_the_quick_stop_deceleration(
    bench: Bench, option: int, after: PowerState
) -> None:
    sdo = bench.node.sdo
    sdo[0x605A].raw = option
    deceleration = 50.0  # rad/s^2
    sdo[0x6085].raw = round(deceleration * COUNTS_PER_RAD)
    bench.operational_csp()
    speed = 2.0  # rad/s
    step = round(speed * COUNTS_PER_RAD / 1000.0)
    target = bench.move(60, speed)
    assert bench.drive.velocity_rad_s == pytest.approx(speed, rel=0.05)
    start = bench.drive.position_rad
    bench.sync(target=target, controlword=QUICK_STOP)
    assert bench.drive.state is PowerState.QUICK_STOP_ACTIVE
    for _ in range(300):
        target += step  # ignored while stopping
        bench.sync(target=target, controlword=QUICK_STOP)
        if bench.drive.state is after and abs(bench.drive.velocity_rad_s) < 0.02:
            break
    assert bench.drive.state is after
    travelled = bench.drive.position_rad - start
    assert travelled == pytest.approx(speed**2 / (2 * deceleration), rel=0.1)
    if after is PowerState.QUICK_STOP_ACTIVE:
        assert bench.statusword() & 0x0400  # target reached: stopped
        bench.sync(target=bench.node.sdo[0x6064].raw, controlword=ENABLE)  # 16
        assert bench.drive.state is PowerState.OPERATION_ENABLED


def test_halt_stops_and_holds_until_released(bench: Bench) -> None:
    bench.operational_csp()
    target = bench.move(40)
    assert bench.statusword() & 0x1000  # drive follows the command value
    step = round(COUNTS_PER_RAD / 1000.0)  # the master keeps sending a 1 rad/s ramp
    for _ in range(100):
        target += step
        bench.sync(target=target, controlword=ENABLE | 0x100)
    assert bench.drive.state is PowerState.OPERATION_ENABLED
    statusword = bench.statusword()
    assert statusword & 0x1000 == 0 and statusword & 0x0400  # not following, stopped
    held = bench.node.sdo[0x6064].raw
    assert target - held > 1500  # it stopped in ~10 ms at 100 rad/s^2, the ramp went on for 100 ms
    bench.sync(target=held + 10)
    assert bench.statusword() & 0x1000


# ---------------------------------------------------------------- CSP motion


def test_csp_follows_a_ramp_with_a_small_following_error(bench: Bench) -> None:
    bench.operational_csp()
    seen: list[tuple[float, float]] = []
    bench.drive.on_sync = lambda t, x: seen.append((t, x))
    start = bench.node.sdo[0x6064].raw
    syncs = 400
    for k in range(1, syncs + 1):
        bench.sync(target=start + round(trapezoid(k / 1000.0) * COUNTS_PER_RAD))
    bench.wait_frames(TPDO2, syncs)
    errors = [struct.unpack("<ii", d)[1] for d in bench.frames.data(TPDO2)]
    assert max(abs(e) for e in errors) < 60  # counts (3e-3 rad); about 5 are measured
    # velocity actual comes from encoder counts 125 us apart: single values scatter by a few %
    velocities = [struct.unpack("<ii", d)[0] / COUNTS_PER_RAD for d in bench.frames.data(TPDO2)[-50:]]
    assert sum(velocities) / len(velocities) == pytest.approx(3.0, rel=0.01)
    assert all(v == pytest.approx(3.0, rel=0.1) for v in velocities)
    statusword, position = bench.tpdo1()[-1]
    assert statusword & 0x1000 and not statusword & 0x2000
    # sampled at the last SYNC, before its step: where the trajectory was one period earlier
    assert position == pytest.approx(start + trapezoid((syncs - 1) / 1000.0) * COUNTS_PER_RAD, abs=60)
    history = bench.drive.history
    assert [s.drive_time_s for s in history[-3:]] == pytest.approx([0.398, 0.399, 0.4])
    wait_until(lambda: len(seen) >= syncs, "the on_sync callbacks")
    assert seen == [(s.drive_time_s, s.position_rad) for s in history[-syncs:]]


def test_motion_is_a_function_of_the_sync_and_rpdo_sequence(channel: str) -> None:
    runs = []
    for run in range(2):
        with make_bench(f"{channel}-{run}") as bench:
            bench.operational_csp()
            for k in range(1, 150):
                bench.sync(target=round(trapezoid(k / 1000.0) * COUNTS_PER_RAD))
                if run == 1 and k % 7 == 0:
                    time.sleep(0.002)  # a different wall-clock rhythm must not matter
            bench.wait_frames(TPDO1, 149)
            runs.append((bench.drive.history, bench.frames.data(TPDO1), bench.frames.data(TPDO2)))
    assert runs[0] == runs[1]


# ---------------------------------------------------------------- faults and EMCY


def test_following_error_fault_sends_emcy_8611(bench: Bench) -> None:
    sdo = bench.node.sdo
    for index in (0x607F, 0x60C5, 0x60C6):
        sdo[index].raw = UNLIMITED  # no demand limits: the step reaches the demand at once
    sdo[0x6065].raw = 50
    sdo[0x6066].raw = 2
    bench.operational_csp()
    start = sdo[0x6064].raw
    for _ in range(30):
        bench.sync(target=start + 5000)
        if bench.drive.state is not PowerState.OPERATION_ENABLED:
            break
    assert received_emcy(bench.node, 0x8611).register == 0x21  # generic + device profile
    assert bench.statusword() & 0x2000
    for _ in range(300):
        bench.sync(target=start + 5000)
        if bench.drive.state is PowerState.FAULT:
            break
    assert bench.drive.state is PowerState.FAULT
    assert sdo[0x603F].raw == 0x8611
    assert sdo[0x1001].raw == 0x21
    assert sdo[0x1003][0].raw == 1 and sdo[0x1003][1].raw == 0x8611
    bench.go(FAULT_RESET)
    assert received_emcy(bench.node, 0x0000).register == 0  # error reset
    assert sdo[0x603F].raw == 0 and sdo[0x1001].raw == 0
    assert sdo[0x1003][0].raw == 1  # the history stays
    sdo[0x1003][0].raw = 0
    assert sdo[0x1003][0].raw == 0


def test_limit_switch_faults_with_emcy_8612_and_lets_the_axis_back(channel: str) -> None:
    with make_bench(channel, AxisPhysics(positive_limit_rad=0.05)) as bench:
        bench.operational_csp()
        target = bench.node.sdo[0x6064].raw
        for _ in range(200):
            target += 10  # 0.48 rad/s towards the switch at 0.05 rad
            bench.sync(target=target)
            if bench.drive.state is not PowerState.OPERATION_ENABLED:
                break
        assert received_emcy(bench.node, 0x8612).register == 0x21
        for _ in range(100):
            bench.sync(target=target)
            if bench.drive.state is PowerState.FAULT:
                break
        assert bench.drive.state is PowerState.FAULT
        assert bench.node.sdo[0x60FD].raw == 0x2  # positive limit switch
        bench.go(FAULT_RESET, SHUTDOWN, SWITCH_ON, ENABLE)
        position = bench.node.sdo[0x6064].raw
        bench.sync(target=position)  # holding on the switch is allowed
        assert bench.drive.state is PowerState.OPERATION_ENABLED
        for k in range(1, 100):
            bench.sync(target=position - 10 * k)  # back off the switch
        assert bench.drive.state is PowerState.OPERATION_ENABLED
        assert bench.node.sdo[0x60FD].raw == 0


def test_emcy_on_demand(bench: Bench) -> None:
    bench.drive.emit_emcy(0x4210, b"\x01\x02")
    emcy = received_emcy(bench.node, 0x4210)
    assert emcy.register == 0x09 and emcy.data == b"\x01\x02\x00\x00\x00"
    assert bench.drive.state is PowerState.SWITCH_ON_DISABLED  # a warning: no fault
    bench.drive.emit_emcy(0x2310, fault=True)
    assert received_emcy(bench.node, 0x2310).register == 0x0B  # temperature still active, current too
    assert bench.drive.state is PowerState.FAULT
    assert bench.node.sdo[0x603F].raw == 0x2310
    assert [bench.node.sdo[0x1003][i].raw for i in (1, 2)] == [0x2310, 0x4210]


def test_forced_following_error(bench: Bench) -> None:
    bench.operational_csp()
    bench.drive.force_following_error()
    received_emcy(bench.node, 0x8611)
    assert bench.drive.state is PowerState.FAULT  # at rest: the reaction has nothing to stop
    assert bench.statusword() & 0x2000


def test_lost_heartbeat(bench: Bench) -> None:
    bench.node.sdo[0x1017].raw = 10
    bench.wait_frames(HEARTBEAT, bench.frames.count(HEARTBEAT) + 3)
    bench.drive.update_faults(heartbeat_lost=True)
    count = bench.frames.count(HEARTBEAT)
    time.sleep(0.1)  # ten heartbeat periods
    assert bench.frames.count(HEARTBEAT) <= count + 1  # one may have been on its way
    assert bench.node.sdo[0x1000].raw == 0x00020192  # the node itself still works
    bench.drive.update_faults(heartbeat_lost=False)
    bench.wait_frames(HEARTBEAT, count + 3)


def test_dropped_tpdos_follow_the_seeded_generator(bench: Bench) -> None:
    bench.node.nmt.state = "OPERATIONAL"
    wait_until(lambda: bench.drive.nmt_state == "OPERATIONAL", "operational")
    p, seed, syncs = 0.3, 11, 100
    bench.drive.update_faults(tpdo_drop_probability=p, seed=seed)
    bench.sync(syncs)
    draws = rng_stream(seed, f"cia402 node {NODE}", "tpdo drop").random(2 * syncs)  # TPDO1, TPDO2 per SYNC
    kept = [u >= p for u in draws]
    expected1, expected2 = sum(kept[0::2]), sum(kept[1::2])
    bench.wait_frames(TPDO1, expected1)
    bench.wait_frames(TPDO2, expected2)
    assert (bench.frames.count(TPDO1), bench.frames.count(TPDO2)) == (expected1, expected2)
    assert bench.drive.tpdos_dropped == 2 * syncs - expected1 - expected2
    assert 0.15 < bench.drive.tpdos_dropped / (2 * syncs) < 0.45


def test_late_tpdos_leave_n_syncs_later_in_order(bench: Bench) -> None:
    bench.operational_csp()
    bench.drive.update_faults(tpdo_delay_syncs=3)
    start = bench.node.sdo[0x6064].raw
    for k in range(1, 11):
        bench.sync(target=start + 30 * k)
    bench.wait_frames(TPDO1, 7)
    # A TPDO carries the position sampled at its SYNC, i.e. where the previous SYNC's step ended
    # (the first: where the axis stood, ``start``).
    history = bench.drive.history[-10:]
    expected = [start] + [math.floor(s.position_rad * COUNTS_PER_RAD) for s in history[:6]]
    assert [position for _, position in bench.tpdo1()] == expected
    bench.drive.update_faults(tpdo_delay_syncs=0)
    bench.sync(target=start + 300)
    bench.wait_frames(TPDO1, 8)  # the new frame queues behind the three delayed ones: no overtaking
    bench.sync(2, target=start + 300)
    bench.wait_frames(TPDO1, 13)
    steps = bench.drive.history[-13:-1]
    expected = [start] + [math.floor(s.position_rad * COUNTS_PER_RAD) for s in steps]
    assert [position for _, position in bench.tpdo1()] == expected


def test_bus_off_node_neither_sends_nor_receives(bench: Bench) -> None:
    bench.drive.update_faults(bus_off=True)
    syncs, beats = bench.drive.sync_count, bench.frames.count(HEARTBEAT)
    bench.net.sync.transmit()
    with pytest.raises(SdoCommunicationError):  # takes the SDO timeout: several heartbeat periods
        bench.node.sdo[0x1000].raw  # noqa: B018 (the read is the test)
    assert bench.drive.sync_count == syncs
    assert bench.frames.count(HEARTBEAT) <= beats + 1
    bench.drive.update_faults(bus_off=False)
    assert received_emcy(bench.node, 0x8140).register == 0x11  # recovered from bus off
    assert bench.node.sdo[0x1000].raw == 0x00020192
    bench.wait_frames(HEARTBEAT, beats + 2)
    bench.sync()


def test_faults_can_be_set_at_construction(channel: str) -> None:
    with make_bench(channel, faults=FaultSettings(heartbeat_lost=True)) as bench:
        assert bench.node.sdo[0x1017].raw == 100
        time.sleep(0.3)  # three heartbeat periods
        assert bench.frames.data(HEARTBEAT) == [b"\x00"]  # the boot-up, then nothing


def test_fault_settings_are_validated() -> None:
    with pytest.raises(ValueError):
        FaultSettings(tpdo_drop_probability=1.5)
    with pytest.raises(ValueError):
        FaultSettings(tpdo_delay_syncs=-1)


# ---------------------------------------------------------------- rack


def test_rack_on_a_given_bus_leaves_it_open(channel: str) -> None:
    bus = can.Bus(interface="virtual", channel=channel)
    try:
        with DriveRack([1, 2], bus=bus) as rack:
            assert sorted(rack.drives) == [1, 2]
            assert all(d.nmt_state == "PRE-OPERATIONAL" for d in rack)
        bus.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))  # still usable
    finally:
        bus.shutdown()


def test_rack_rejects_bad_arguments() -> None:
    with pytest.raises(ValueError):
        DriveRack([])
    with pytest.raises(ValueError):
        DriveRack([1])  # neither a bus nor its arguments
    with pytest.raises(ValueError):
        DriveRack([1], faults={2: FaultSettings()}, interface="virtual", channel="x")


# ---------------------------------------------------------------- canopen's own CiA 402 master


def test_canopen_base_node_402_drives_the_simulated_drive(channel: str) -> None:
    net = master_network(channel)
    node = canopen.BaseNode402(NODE, str(EDS_PATH))
    net.add_node(node)
    try:
        with DriveRack([NODE], interface="virtual", channel=channel) as rack:
            node.nmt.wait_for_heartbeat(timeout=2.0)
            node.setup_402_state_machine()
            node.nmt.state = "OPERATIONAL"
            node.rpdo[1].start(0.01)  # RPDO1 is synchronous: it is sent, and acted on, at SYNC rate
            net.sync.start(0.01)
            try:
                node.op_mode = "CYCLIC SYNCHRONOUS POSITION"
                assert node.op_mode == "CYCLIC SYNCHRONOUS POSITION"
                node.state = "OPERATION ENABLED"
                assert node.state == "OPERATION ENABLED"
                target = node.tpdo_values[0x6064] + 2000
                node.rpdo_pointers[0x607A].raw = target
                wait_until(lambda: abs(node.tpdo_values[0x6064] - target) < 20, "the axis at the target")
                rack[NODE].force_following_error()
                wait_until(lambda: node.state == "FAULT", "the fault in the statusword")
                assert node.is_faulted()
                node.reset_from_fault()
                assert node.state == "OPERATION ENABLED"
                node.state = "SWITCH ON DISABLED"
                assert node.state == "SWITCH ON DISABLED"
            finally:
                net.sync.stop()
                node.rpdo[1].stop()
    finally:
        net.disconnect()
