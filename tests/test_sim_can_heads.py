"""sim+can://head/<view>: the mock rig's heads as simulated CiA 402 drives behind the real CAN driver,
and `gazeloop sim pantilt`'s option handling."""

from __future__ import annotations

from dataclasses import replace

import can
import canopen
import pytest

from drivers.errors import ConfigurationError
from runtime.config import RigConfig, mock_rig
from runtime.session import RunOptions, run_rig
from sim_backends.can_heads import AxisTrack, SyncTimes
from sim_backends.cia402 import AxisPhysics, DriveRack
from sim_backends.cia402.direct_link import DirectLink
from sim_backends.pantilt_server import serve


@pytest.fixture(autouse=True)
def quick_rack_close(monkeypatch: pytest.MonkeyPatch) -> None:
    """canopen's notifier checks for its stop once per NOTIFIER_CYCLE (1 s): make it 50 ms."""
    monkeypatch.setattr(canopen.Network, "NOTIFIER_CYCLE", 0.05)


def _can_rig(clock: str) -> RigConfig:
    rig = mock_rig()
    views = tuple(replace(v, head=f"sim+can://head/{v.name}") for v in rig.view)
    return replace(rig, view=views, loop=replace(rig.loop, clock=clock))


def test_sync_times_number_the_loop_cycles_that_sent_a_sync() -> None:
    times = SyncTimes(keep=4)
    for t in (0.0, 0.0, 0.001, 0.002):  # two heads write the cycle at 0.0: one SYNC
        times.cycle(t)
    assert [times.time_of(n) for n in (1, 2, 3)] == [0.0, 0.001, 0.002]
    assert times.time_of(4) is None  # not sent yet
    for t in (0.003, 0.004):
        times.cycle(t)
    assert times.time_of(1) is None and times.time_of(5) == 0.004  # older than kept: unknown


def test_axis_track_interpolates_and_holds_at_both_ends() -> None:
    track = AxisTrack(initial=0.3)
    assert track.at(0.5) == 0.3  # no sample yet: where the drive was powered on
    track.append(0.001, 0.10)
    track.append(0.002, 0.20)
    track.append(0.002, 9.99)  # not later than the last sample: ignored
    assert track.at(0.0) == 0.10
    assert track.at(0.0015) == pytest.approx(0.15)
    assert track.at(0.01) == 0.20


def test_a_virtual_clock_is_refused_with_one_line() -> None:
    with pytest.raises(
        ConfigurationError,
        match=r'^view\[0\]\.head = "sim\+can://head/left": .*run this rig with --clock realtime$',
    ):
        _can_rig("virtual")  # a RigConfig is checked when built: run_rig never sees one


def test_the_mock_rig_tracks_with_its_heads_on_simulated_can_drives() -> None:
    result = run_rig(_can_rig("realtime"), RunOptions(duration_s=1.5))
    s = result.summary
    assert result.ok, s["error"]
    for view in ("left", "right"):
        head = s["counters"][f"head.{view}"]
        assert head["faults"] == 0 and head["tpdos"] > 0
    # The boards saw the drives move: the 3D estimate stays on the target (in-process heads: ~0.73 %).
    assert s["position_rms_error_pct"] < 3.0
    assert s["counters"]["tracking"]["estimates"] > 0.5 * s["cycles"]


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--slcan-pty", "--nodes", "1,1"], "distinct"),
        (["--slcan-pty", "--heartbeat-lost", "9"], "node 9 is not one of the served nodes"),
        (["--slcan-pty", "--tpdo-drop", "1:2.0"], "tpdo_drop_probability must be in [0, 1]"),
        (["--nodes", "1,2"], "--slcan-pty"),
    ],
)
def test_bad_pantilt_options_exit_2_with_one_line(
    argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert serve(argv) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "Traceback" not in err


def test_on_the_direct_link_a_syncs_tpdos_are_waiting_when_send_returns() -> None:
    link = DirectLink()
    rack = DriveRack({5: AxisPhysics()}, bus=link.drives).open()
    master = canopen.Network(link.host)
    master.connect()
    try:
        link.attach(rack.network)
        node = master.add_node(5, rack[5].node.object_dictionary)
        assert node.sdo[0x1000].raw == 0x00020192  # SDO through the link, answered in send()
        node.nmt.state = "OPERATIONAL"
        master.notifier.stop()  # from here the test reads the host end itself
        while link.host.recv(0.0) is not None:
            pass
        link.host.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))  # SYNC
        answered = []
        while (msg := link.host.recv(0.0)) is not None:  # no waiting: handled inside send
            answered.append(msg.arbitration_id)
        assert 0x185 in answered  # TPDO1 of node 5
    finally:
        master.disconnect()
        rack.close()
        link.close()
