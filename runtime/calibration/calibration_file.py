"""The calibration file: one JSON object per calibration, versioned, validated on load.

Layout (version 1; lengths in metres, angles in radians, image quantities in px)::

    {
      "format": "gazeloop-calibration",
      "version": 1,
      "kind": "intrinsics" | "stereo" | "hand-eye" | "pivot",
      "created": {"utc": "...", "by": "gazeloop calibrate ...", "source": "..."},
      "views": 18,                        # views (or poses) the fit used, outliers dropped
      "rms_reprojection_px": 0.07,        # every kind but pivot
      "intrinsics": {"fx", "fy", "cx", "cy", "skew", "width", "height"},   # camera (1)
      "distortion": [k1, k2, p1, p2, k3], # OpenCV order; 4, 5, 8, 12 or 14 coefficients
      "intrinsics_sigma": {"fx", "fy", "cx", "cy"},   # intrinsics kind: 1-sigma, px
      "stereo_sigma": {"rx", "ry", "rz", "tx", "ty", "tz"},  # stereo kind: 1-sigma of the pose,
                                                     # rad (rotation vector, camera 2) and m
      "intrinsics_2": {...}, "distortion_2": [...],   # stereo: camera 2
      "stereo": {"R": 3x3, "t": [3]},     # camera 2 from camera 1: X2 = R X1 + t
      "head_angles_rad": [[pan1, tilt1], [pan2, tilt2]] | null,  # stereo: heads when captured
      "hand_eye": {"R": 3x3, "t": [3]},   # T_head<-cam: X_head = R X_cam + t
      "motion_spread_rad": {"pan": .., "tilt": ..},  # hand-eye: range of the sweep per axis
      "pivot": {"tip_tool_m": [3], "pivot_world_m": [3], "residual_rms_m": .., "condition": ..}
    }

Which sections a kind carries is fixed (``REQUIRED_SECTIONS``); a hand-eye file
also carries the intrinsics it was computed with, so one file per view gives a
rig everything about that camera.  ``Calibration`` validates itself on
construction, so a record built in code and one loaded from a file obey the
same rules; every problem is a one-line ``ConfigurationError``.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from drivers.errors import ConfigurationError
from drivers.geometry import CameraIntrinsics, Pose
from runtime.text_file import read_json_file

Matrix = NDArray[np.float64]

CALIBRATION_FORMAT = "gazeloop-calibration"
CALIBRATION_VERSION = 1
KINDS = ("intrinsics", "stereo", "hand-eye", "pivot")
REQUIRED_SECTIONS: dict[str, tuple[str, ...]] = {
    "intrinsics": ("intrinsics", "distortion"),
    "stereo": ("intrinsics", "distortion", "intrinsics_2", "distortion_2", "stereo"),
    "hand-eye": ("intrinsics", "distortion", "hand_eye"),
    "pivot": ("pivot",),
}
# The coefficient counts cv2 accepts: k1 k2 p1 p2 [k3 [k4 k5 k6 [s1 s2 s3 s4 [tau_x tau_y]]]].
DISTORTION_LENGTHS = (4, 5, 8, 12, 14)
_ROTATION_TOLERANCE = 1e-6


class PivotResult(NamedTuple):
    """A pivot calibration: the tip in the tool frame and the fixed point in the tracker frame."""

    tip_tool_m: Matrix  # p_tool, (3,)
    pivot_world_m: Matrix  # p_world, (3,)
    residual_rms_m: float  # RMS over poses of |R_k p_tool + t_k - p_world|
    condition: float  # smallest / largest singular value of the stacked system


@dataclass(frozen=True, eq=False)
class Calibration:
    """One calibration result, as written to and read from a calibration file (see module doc)."""

    kind: str
    views: int
    rms_reprojection_px: float | None = None
    intrinsics: CameraIntrinsics | None = None
    distortion: tuple[float, ...] | None = None
    intrinsics_sigma: Mapping[str, float] | None = None
    intrinsics_2: CameraIntrinsics | None = None
    distortion_2: tuple[float, ...] | None = None
    stereo: Pose | None = None
    stereo_sigma: Mapping[str, float] | None = None
    head_angles_rad: tuple[tuple[float, float], tuple[float, float]] | None = None
    hand_eye: Pose | None = None
    motion_spread_rad: tuple[float, float] | None = None
    pivot: PivotResult | None = None
    created: Mapping[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ConfigurationError(f"kind {self.kind!r}: must be one of {', '.join(KINDS)}")
        if isinstance(self.views, bool) or not isinstance(self.views, int) or self.views < 0:
            raise ConfigurationError(f"views = {self.views!r}: must be an integer >= 0")
        for name in REQUIRED_SECTIONS[self.kind]:
            if getattr(self, name) is None:
                raise ConfigurationError(f"a {self.kind} calibration needs {name!r}")
        if self.kind != "pivot" and self.rms_reprojection_px is None:
            raise ConfigurationError(f"a {self.kind} calibration needs 'rms_reprojection_px'")
        for name in ("distortion", "distortion_2"):
            coefficients = getattr(self, name)
            if coefficients is not None and len(coefficients) not in DISTORTION_LENGTHS:
                raise ConfigurationError(
                    f"{name}: {len(coefficients)} coefficients, OpenCV takes"
                    f" {', '.join(map(str, DISTORTION_LENGTHS))}"
                )
        for name in ("stereo", "hand_eye"):
            pose = getattr(self, name)
            if pose is not None:
                _check_rotation(pose.rotation, f"{name}.R")

    def camera_matrix(self, second: bool = False) -> Matrix:
        """``K`` of camera 1 (or of camera 2 with ``second``)."""
        intrinsics = self.intrinsics_2 if second else self.intrinsics
        if intrinsics is None:
            raise ConfigurationError(f"a {self.kind} calibration has no intrinsics")
        return intrinsics.matrix()

    def distortion_array(self, second: bool = False) -> Matrix:
        """The distortion coefficients of camera 1 (or 2) as cv2 takes them."""
        coefficients = self.distortion_2 if second else self.distortion
        if coefficients is None:
            raise ConfigurationError(f"a {self.kind} calibration has no distortion coefficients")
        return np.array(coefficients, dtype=np.float64)


def _check_rotation(rotation: Matrix, where: str) -> None:
    r = np.asarray(rotation, dtype=float)
    if r.shape != (3, 3) or not np.all(np.isfinite(r)):
        raise ConfigurationError(f"{where}: must be a finite 3 x 3 matrix")
    if np.abs(r.T @ r - np.eye(3)).max() > _ROTATION_TOLERANCE or np.linalg.det(r) <= 0.0:
        raise ConfigurationError(f"{where}: not a rotation (R^T R != I or det R <= 0)")


# ---- writing ----------------------------------------------------------------------------------


def _intrinsics_json(k: CameraIntrinsics) -> dict[str, Any]:
    return {
        "fx": float(k.fx),
        "fy": float(k.fy),
        "cx": float(k.cx),
        "cy": float(k.cy),
        "skew": float(k.skew),
        "width": int(k.width),
        "height": int(k.height),
    }


def _pose_json(pose: Pose) -> dict[str, Any]:
    return {"R": np.asarray(pose.rotation, float).tolist(), "t": np.asarray(pose.translation, float).tolist()}


def calibration_to_json(cal: Calibration) -> dict[str, Any]:
    """The file's JSON object for ``cal`` (absent sections are left out)."""
    out: dict[str, Any] = {
        "format": CALIBRATION_FORMAT,
        "version": CALIBRATION_VERSION,
        "kind": cal.kind,
        "created": dict(cal.created),
        "views": cal.views,
    }
    if cal.rms_reprojection_px is not None:
        out["rms_reprojection_px"] = float(cal.rms_reprojection_px)
    if cal.intrinsics is not None:
        out["intrinsics"] = _intrinsics_json(cal.intrinsics)
    if cal.distortion is not None:
        out["distortion"] = [float(c) for c in cal.distortion]
    for key in ("intrinsics_sigma", "stereo_sigma"):
        table = getattr(cal, key)
        if table is not None:
            out[key] = {k: float(v) for k, v in table.items()}
    if cal.intrinsics_2 is not None:
        out["intrinsics_2"] = _intrinsics_json(cal.intrinsics_2)
    if cal.distortion_2 is not None:
        out["distortion_2"] = [float(c) for c in cal.distortion_2]
    if cal.stereo is not None:
        out["stereo"] = _pose_json(cal.stereo)
    if cal.kind == "stereo":
        out["head_angles_rad"] = (
            None
            if cal.head_angles_rad is None
            else [[float(a) for a in pair] for pair in cal.head_angles_rad]
        )
    if cal.hand_eye is not None:
        out["hand_eye"] = _pose_json(cal.hand_eye)
    if cal.motion_spread_rad is not None:
        out["motion_spread_rad"] = {"pan": cal.motion_spread_rad[0], "tilt": cal.motion_spread_rad[1]}
    if cal.pivot is not None:
        p = cal.pivot
        out["pivot"] = {
            "tip_tool_m": np.asarray(p.tip_tool_m, float).tolist(),
            "pivot_world_m": np.asarray(p.pivot_world_m, float).tolist(),
            "residual_rms_m": float(p.residual_rms_m),
            "condition": float(p.condition),
        }
    return out


def write_calibration(path: str | Path, cal: Calibration) -> None:
    """Write ``cal`` to ``path`` (JSON), atomically: a reader sees the old file or the new one."""
    path = Path(path)
    text = json.dumps(calibration_to_json(cal), indent=2) + "\n"
    partial = path.with_name(path.name + ".partial")
    try:
        partial.write_text(text, encoding="utf-8")
        os.replace(partial, path)
    except OSError as err:
        partial.unlink(missing_ok=True)
        raise ConfigurationError(f"cannot write {path}: {err.strerror or err}") from None


# ---- reading ----------------------------------------------------------------------------------


class _Reader:
    """Typed access to a JSON object, naming the offending key in every error."""

    def __init__(self, table: Mapping[str, Any], where: str = "") -> None:
        self.table = table
        self.where = where

    def _name(self, key: str) -> str:
        return f"{self.where}.{key}" if self.where else key

    def has(self, key: str) -> bool:
        return self.table.get(key) is not None

    def raw(self, key: str) -> Any:
        if key not in self.table:
            raise ConfigurationError(f"{self._name(key)}: missing")
        return self.table[key]

    def number(self, key: str) -> float:
        value = self.raw(key)
        if not _finite_number(value):
            raise ConfigurationError(f"{self._name(key)}: {value!r} is not a finite number")
        return float(value)

    def integer(self, key: str, minimum: int) -> int:
        value = self.raw(key)
        if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
            raise ConfigurationError(f"{self._name(key)}: {value!r} is not an integer >= {minimum}")
        return value

    def child(self, key: str) -> _Reader:
        value = self.raw(key)
        if not isinstance(value, dict):
            raise ConfigurationError(f"{self._name(key)}: must be a JSON object")
        return _Reader(value, self._name(key))

    def array(self, key: str, shape: tuple[int, ...] | None = None) -> Matrix:
        value = self.raw(key)
        want = "x".join(map(str, shape)) if shape else "a list of"
        # Checked by hand: numpy would quietly turn "1" or true into a number.
        if not isinstance(value, list) or not _numeric_tree(value):
            raise ConfigurationError(f"{self._name(key)}: must be {want} finite numbers")
        try:
            out = np.array(value, dtype=np.float64)
        except ValueError:
            raise ConfigurationError(f"{self._name(key)}: must be {want} finite numbers") from None
        if shape is not None and out.shape != shape:
            raise ConfigurationError(f"{self._name(key)}: must be {want} finite numbers")
        return out

    def intrinsics(self, key: str) -> CameraIntrinsics:
        r = self.child(key)
        k = CameraIntrinsics(
            r.number("fx"),
            r.number("fy"),
            r.number("cx"),
            r.number("cy"),
            r.number("skew"),
            r.integer("width", 1),
            r.integer("height", 1),
        )
        if k.fx <= 0 or k.fy <= 0:
            raise ConfigurationError(f"{self._name(key)}: fx and fy must be > 0")
        return k

    def distortion(self, key: str) -> tuple[float, ...]:
        values = self.array(key)
        if values.ndim != 1:
            raise ConfigurationError(f"{self._name(key)}: must be a flat list of numbers")
        return tuple(float(v) for v in values)

    def pose(self, key: str) -> Pose:
        r = self.child(key)
        return Pose(r.array("R", (3, 3)), r.array("t", (3,)))


def _finite_number(value: Any) -> bool:
    """Whether ``value`` is a JSON number a float can hold: not a bool, not NaN or infinite, not an
    integer too large for a float (``math.isfinite`` raises OverflowError on those)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return False
    try:
        return math.isfinite(value)
    except OverflowError:
        return False


def _numeric_tree(value: Any) -> bool:
    """Whether ``value`` is a finite number or a non-empty (nested) list of them."""
    if isinstance(value, list):
        return bool(value) and all(_numeric_tree(v) for v in value)
    return _finite_number(value)


def _number_table(r: _Reader, key: str) -> dict[str, float] | None:
    """The optional table ``key`` of numbers (a sigma per calibrated value), or None."""
    if not r.has(key):
        return None
    table = r.child(key)
    return {name: table.number(name) for name in table.table}


def calibration_from_json(table: Any) -> Calibration:
    """Validate a parsed calibration file; raises a one-line ``ConfigurationError``."""
    if not isinstance(table, dict):
        raise ConfigurationError("not a calibration file (the top level is not a JSON object)")
    if table.get("format") != CALIBRATION_FORMAT:
        raise ConfigurationError(f"not a calibration file (format is {table.get('format')!r})")
    version = table.get("version")
    if version != CALIBRATION_VERSION:
        raise ConfigurationError(
            f"calibration file version {version!r}; this gazeloop reads version {CALIBRATION_VERSION}"
        )
    r = _Reader(table)
    kind = r.raw("kind")
    if kind not in KINDS:
        raise ConfigurationError(f"kind: {kind!r} is not one of {', '.join(KINDS)}")
    created = r.raw("created") if r.has("created") else {}
    if not isinstance(created, dict) or not all(isinstance(v, str) for v in created.values()):
        raise ConfigurationError("created: must be an object of strings")
    sigma, stereo_sigma = (_number_table(r, key) for key in ("intrinsics_sigma", "stereo_sigma"))
    head_angles = None
    if r.has("head_angles_rad"):
        a = r.array("head_angles_rad", (2, 2))
        head_angles = ((float(a[0, 0]), float(a[0, 1])), (float(a[1, 0]), float(a[1, 1])))
    spread = None
    if r.has("motion_spread_rad"):
        m = r.child("motion_spread_rad")
        spread = (m.number("pan"), m.number("tilt"))
    pivot = None
    if r.has("pivot"):
        p = r.child("pivot")
        pivot = PivotResult(
            p.array("tip_tool_m", (3,)),
            p.array("pivot_world_m", (3,)),
            p.number("residual_rms_m"),
            p.number("condition"),
        )
    return Calibration(
        kind=kind,
        views=r.integer("views", 0),
        rms_reprojection_px=r.number("rms_reprojection_px") if r.has("rms_reprojection_px") else None,
        intrinsics=r.intrinsics("intrinsics") if r.has("intrinsics") else None,
        distortion=r.distortion("distortion") if r.has("distortion") else None,
        intrinsics_sigma=sigma,
        intrinsics_2=r.intrinsics("intrinsics_2") if r.has("intrinsics_2") else None,
        distortion_2=r.distortion("distortion_2") if r.has("distortion_2") else None,
        stereo=r.pose("stereo") if r.has("stereo") else None,
        stereo_sigma=stereo_sigma,
        head_angles_rad=head_angles,
        hand_eye=r.pose("hand_eye") if r.has("hand_eye") else None,
        motion_spread_rad=spread,
        pivot=pivot,
        created=created,
    )


def load_calibration(path: str | Path, kinds: Iterable[str] | None = None) -> Calibration:
    """Read and validate the calibration file at ``path``.

    ``kinds`` (e.g. ``("intrinsics", "hand-eye")`` for a camera) restricts the
    kinds accepted.  Every problem, a missing file included, is a one-line
    ``ConfigurationError`` that starts with the path.
    """
    path = Path(path)
    table = read_json_file(path, "calibration")
    try:
        cal = calibration_from_json(table)
    except ConfigurationError as err:
        raise ConfigurationError(f"{path}: {err}") from None
    if kinds is not None:
        wanted = tuple(kinds)
        if cal.kind not in wanted:
            raise ConfigurationError(f"{path}: a {cal.kind} calibration, expected {' or '.join(wanted)}")
    return cal
