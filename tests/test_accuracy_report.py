"""``gazeloop report accuracy``: its parameter conventions, its tables, and the command."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from runtime.accuracy_report import (
    PAPER_TABLE2,
    ParameterRecorder,
    ParameterSample,
    ReportSettings,
    accuracy_report,
    axis_angles,
    format_report,
    table2,
)
from runtime.cli import main
from runtime.config import mock_rig
from sim_backends.scene import Scene


@given(st.floats(-1.5, 1.5), st.floats(-1.5, 1.5), st.booleans())
def test_axis_angles_invert_the_estimators_axis_convention(
    theta_z: float, theta_y: float, flip: bool
) -> None:
    """axis = (cos tz cos ty, sin tz cos ty, -sin ty) (runtime.tracking.spheroid), either sign."""
    axis = np.array(
        (math.cos(theta_z) * math.cos(theta_y), math.sin(theta_z) * math.cos(theta_y), -math.sin(theta_y))
    )
    tz, ty = axis_angles(-axis if flip else axis)
    assert tz == pytest.approx(theta_z, abs=1e-9)
    assert ty == pytest.approx(theta_y, abs=1e-9)


def test_the_papers_restored_table_agrees_with_its_error_rates() -> None:
    for name, _, estimate, truth, error_pct in PAPER_TABLE2:
        assert 100 * abs(estimate - truth) / truth == pytest.approx(error_pct, abs=0.05), name


def test_table2_reports_the_error_of_the_mean_and_the_rms_error() -> None:
    recorder = ParameterRecorder(Scene(mock_rig().sim, 0))
    truth = ParameterSample(0.8, 0.7, 0.5, math.pi / 2 - 0.01, 0.1, 0.05)
    for sign in (1.0, -1.0, 1.0, -1.0):
        recorder.truth.append(truth)
        # theta_y wraps past pi/2: +0.02 rad is a small error of a line, not pi - 0.02
        wrapped_ty = math.remainder(truth.theta_y + 0.02, math.pi)
        recorder.estimated.append(truth._replace(distance1=0.8 + sign * 0.01, a_s=0.11, theta_y=wrapped_ty))
        recorder.raw.append(truth._replace(distance1=0.8 + sign * 0.01, a_s=0.12))
    rows = {r.parameter: r for r in table2([recorder])}
    d1 = rows["distance to camera 1"]
    assert d1.estimate == pytest.approx(80.0) and d1.error_pct == pytest.approx(0.0, abs=1e-9)
    assert d1.rms_error == pytest.approx(1.0)  # cm
    assert d1.rms_error_pct == pytest.approx(1.25) and d1.meets_target is False  # target <= 1 %
    assert rows["a_s"].error_pct == pytest.approx(10.0)
    assert rows["a_s"].raw_rms_error == pytest.approx(2.0)  # cm, the unfiltered column
    assert rows["theta_y"].rms_error == pytest.approx(math.degrees(0.02))
    assert rows["theta_y"].meets_target is True  # 1.15 deg <= 3 deg
    assert all(r.meets_target is None for r in table2([recorder], judged=False))
    with pytest.raises(ValueError, match="no estimate"):
        table2([ParameterRecorder(Scene(mock_rig().sim, 0))])


def test_a_short_report_measures_the_mock_rig() -> None:
    settings = ReportSettings(seeds=(0,), duration_s=0.8, scenarios=("static",), occlusion_duration_s=1.6)
    report = accuracy_report(settings)
    rows = {r["parameter"]: r for r in report["table2"]["static"]["rows"]}
    assert rows["distance to camera 1"]["error_pct"] < 2.0
    assert rows["b_s"]["error_pct"] < 2.0
    assert rows["distance to camera 1"]["sigma"] > 0.0  # a covariance was propagated
    assert report["table2"]["static"]["position"]["nees"] > 0.0
    position = report["table2"]["static"]["position"]
    assert 0.0 <= position["worst_at_s"] < 0.8 and position["worst_error_mm"] > 0.0  # the whole run's
    assert "worst estimate of the whole run" in format_report(report)
    occlusion = {r["self_window"]: r for r in report["occlusion"]}
    # the 2D window's merged blob gives implausible estimates, which the gate rejects (so the ones
    # kept are as accurate as 3D's): 3D keeps nearly every cycle (99.9 % against 52.8 % measured)
    assert occlusion["3d"]["estimate_share_pct"] > 1.5 * occlusion["2d"]["estimate_share_pct"]
    text = format_report(report)
    assert "Table 2, static target" in text and "Occlusion scenario" in text and "Sensitivity" in text
    one_degree_y = next(r for r in report["sensitivity"] if r["axis"] == "y" and r["angle_deg"] == 1.0)
    assert one_degree_y["distance1_pct"] < -5.0  # the reference paper's kind of distance error


def test_the_command_prints_one_json_object(capsys) -> None:
    assert main(["report", "accuracy", "--seeds", "1", "--duration", "0.8", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert set(report) >= {"settings", "table2", "occlusion"}
    assert main(["report", "accuracy", "--duration", "0.5"]) == 2
    assert "longer than the 0.5 s left out" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exited:
        main(["report", "accuracy", "--seeds", "0"])
    assert exited.value.code == 2
    assert "must be >= 1" in capsys.readouterr().err
