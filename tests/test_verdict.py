"""A run's verdict from its counters: a device still down, the commonest cause of missing estimates."""

from __future__ import annotations

import pytest

from runtime.pipeline import NO_ESTIMATE_CAUSES
from runtime.verdict import MIN_ESTIMATE_SHARE, Verdict, verdict

HEALTHY = {"board left": None, "board right": None, "head left": None, "head right": None}


def _counters(**counts: int) -> dict[str, int]:
    """A tracking counter table: every cause at 0 unless given, plus a view counter to be ignored."""
    table = {"estimates": 0, **dict.fromkeys(NO_ESTIMATE_CAUSES, 0), "left.lost_frames": 10_000}
    table.update(counts)
    return table


def test_a_run_with_estimates_in_half_its_cycles_is_ok() -> None:
    assert verdict(1000, _counters(estimates=500, no_frame=500), HEALTHY) == Verdict(True, None)
    assert MIN_ESTIMATE_SHARE == 0.5


def test_too_few_estimates_name_the_commonest_cause_with_its_count() -> None:
    ok, error = verdict(2000, _counters(estimates=12, no_solution=1900, lost_target=80, no_frame=8), HEALTHY)
    assert not ok
    assert error is not None and error.startswith(
        "3D estimates in only 12 of 2000 cycles, most often no_solution"
    )
    assert "(1900 cycles)" in error and NO_ESTIMATE_CAUSES["no_solution"] in error
    assert "lost_target" not in error  # the view counter of 10000 lost frames is not a cause either


@pytest.mark.parametrize("cause", list(NO_ESTIMATE_CAUSES))
def test_every_cause_can_be_the_one_named(cause: str) -> None:
    ok, error = verdict(100, _counters(estimates=10, **{cause: 90}), HEALTHY)
    assert not ok and error is not None and f"most often {cause} (90 cycles)" in error


def test_rejected_estimates_outnumbering_lost_frames_are_named() -> None:
    """A lost target was what the old line always blamed; the rejections here are the real reason."""
    ok, error = verdict(1000, _counters(estimates=300, rejected_ray_gap=600, lost_target=100), HEALTHY)
    assert not ok and error is not None and "most often rejected_ray_gap (600 cycles)" in error


def test_equal_counts_name_the_first_cause_of_the_table() -> None:
    causes = list(NO_ESTIMATE_CAUSES)
    _, error = verdict(100, _counters(**{causes[3]: 50, causes[1]: 50}), HEALTHY)
    assert error is not None and f"most often {causes[1]} " in error


def test_no_cause_counted_says_only_the_share() -> None:
    assert verdict(100, {"estimates": 3}, HEALTHY) == Verdict(False, "3D estimates in only 3 of 100 cycles")


def test_a_device_down_at_the_end_fails_the_run_even_with_every_estimate() -> None:
    down = HEALTHY | {"board left": "link to serial:///dev/pts/5 lost at 2.31 s (nothing received for 0.5 s)"}
    ok, error = verdict(1000, _counters(estimates=1000), down)
    assert not ok
    assert error == (
        "board left: link to serial:///dev/pts/5 lost at 2.31 s (nothing received for 0.5 s),"
        " not back by the end of the run"
    )


def test_every_device_down_is_named() -> None:
    down = {"board left": "link to A lost", "board right": "link to B lost", "head left": None}
    _, error = verdict(10, _counters(estimates=0, no_frame=10), down)
    assert error == (
        "board left: link to A lost, not back by the end of the run;"
        " board right: link to B lost, not back by the end of the run"
    )
