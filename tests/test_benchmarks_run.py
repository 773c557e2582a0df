"""The benchmark modules run end to end (tiny sizes); their figures are never asserted."""

from __future__ import annotations

from benchmarks import (
    can_cycle,
    drive_sync,
    live,
    loop_lateness,
    pty_latency,
    publish,
    recording,
    stages,
    virtual_speed,
)


def test_benchmarks_produce_their_tables() -> None:
    lateness = loop_lateness.run(0.2)
    assert set(lateness["loops"]) == {"gazeloop busy-wait", "gazeloop sleep+spin", "naive sleep"}
    assert "machine stalls" in loop_lateness.table(lateness)
    stage = stages.run(cycles=40)
    assert stage["cycles_replayed"] > 0 and "TrackingTask.step" in stages.table(stage)
    three = stages.run_3d(cycles=40)
    assert three["cycles_replayed"] > 0 and "3D self-windowing" in stages.table_3d(three)
    speed = virtual_speed.run(duration_s=0.2, repeats=2)
    assert speed["digests_equal"]  # the one property here that is not a timing
    assert "realtime factor" in virtual_speed.table(speed)


def test_pty_latency_benchmark_streams_frames_over_a_real_pty() -> None:
    result = pty_latency.run(0.5)
    assert result["frames"] > 0  # frames went board -> pty -> driver; their latency is not asserted
    assert "CpvBoard.read()" in pty_latency.table(result)


def test_can_cycle_benchmark_drives_a_head_over_every_transport() -> None:
    result = can_cycle.run(cycles=50)
    assert set(result) == {
        "direct link, drives in the loop",
        "virtual bus, drives in process",
        "slcan pty, drives in a child",
    }
    assert "round trip" in can_cycle.table(result)  # the figures themselves are not asserted


def test_drive_sync_benchmark_reports_a_cost_and_a_digest_that_repeats() -> None:
    first, second = drive_sync.run(syncs=200), drive_sync.run(syncs=200)
    assert first["syncs"] == 200 and len(str(first["digest"])) == 16
    assert first["digest"] == second["digest"]  # the drives' frames are a function of what they got
    assert "per SYNC" in drive_sync.table(first)  # the times themselves are not asserted


def test_recording_benchmark_records_replays_and_compares() -> None:
    result = recording.run(duration_s=0.3, pairs=1)
    assert result["replay"]["digests_equal"]  # not a timing: the replay is the recorded run
    assert result["loop_share"]["dropped_cycles"] == 0 and len(result["realtime"]["runs"]) == 2
    assert "loop's share per cycle" in recording.table(result)


def test_live_benchmark_runs_with_and_without_a_slow_client() -> None:
    rows = live.run(duration_s=1.0, pairs=1)
    assert [r["live"] for r in rows] == [True, False]  # the figures are not asserted
    assert "total missed" in live.table(rows)


def test_publish_benchmark_runs_pinned_with_and_without_publishing() -> None:
    result = publish.run(duration_s=1.0, pairs=1, pinned=True)
    assert [r["publish"] for r in result["rows"]] == [True, False]  # the figures are not asserted
    assert "/gazeloop/joint_states" in result["rows"][0]["topics"] and result["bare"] is not None
    assert "total missed" in publish.table(result)
