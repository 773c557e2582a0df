"""3D self-windowing end to end in the mock rig: the occlusion scenario with none, 2D and 3D windows."""

from __future__ import annotations

from dataclasses import replace

import pytest

from runtime.config import RigConfig, mock_rig, with_overrides
from runtime.session import RunOptions, run_rig

# Long enough for the obstacle to cross the left view (t ~ 0.9-1.0 s) and the right (~1.2-1.3 s).
DURATION_S = 1.6


def occlusion_rig(mode: str) -> RigConfig:
    rig = with_overrides(mock_rig(), scenario="occlusion")
    return replace(rig, tracking=replace(rig.tracking, self_window=mode))


@pytest.fixture(scope="module")
def runs() -> dict[str, dict]:
    return {
        mode: run_rig(occlusion_rig(mode), RunOptions(duration_s=DURATION_S, seed=3)).summary
        for mode in ("2d", "3d")
    }


def test_3d_self_windowing_keeps_the_obstacle_out_of_the_estimate(runs: dict[str, dict]) -> None:
    """The reference paper's claim: the conventional window merges target and obstacle once they touch in one
    view and keeps both; the epipolar mask from the other view cuts the obstacle away.  The merged
    blob's estimates (decimetres off) are rejected by the plausibility gate, so in 2D the tracker
    loses its 3D estimate for much of the run; in 3D it keeps nearly every cycle."""
    two, three = runs["2d"], runs["3d"]
    assert three["ok"], three.get("error")
    assert two["counters"]["tracking"]["rejected_shape"] > 0.2 * two["cycles"]  # 641 of 1600
    assert three["counters"]["tracking"]["rejected_shape"] == 0
    assert three["counters"]["tracking"]["estimates"] > 1.5 * two["counters"]["tracking"]["estimates"]
    assert three["position_rms_error_pct"] < 2.0
    counters = three["counters"]["tracking"]
    assert counters["masks_sent"] > 2 * 0.9 * DURATION_S * 1000  # both boards, nearly every cycle
    # only the first frames of each board, before it knew its epipole, fell back to the ellipse
    assert counters["masks_from_ellipse"] <= 4


def test_3d_runs_are_bit_reproducible() -> None:
    rig = occlusion_rig("3d")
    first = run_rig(rig, RunOptions(duration_s=0.3, seed=5)).summary["digest"]
    second = run_rig(rig, RunOptions(duration_s=0.3, seed=5)).summary["digest"]
    assert first == second


def test_whole_frame_mode_tracks_the_default_scenario() -> None:
    rig = replace(mock_rig(), tracking=replace(mock_rig().tracking, self_window="none"))
    summary = run_rig(rig, RunOptions(duration_s=0.5, seed=1)).summary
    assert summary["ok"], summary.get("error")
    assert summary["position_rms_error_pct"] < 2.0
