"""The calibration commands' input files: images, head-angle tables, tool-pose lists.

Every problem is a one-line ``ConfigurationError`` naming the file (and line).

* Images: anything ``cv2.imread`` reads, loaded as 8-bit grey; all of one size.
* Angles (hand-eye): CSV, one ``pan,tilt`` pair in radians per image, in the
  images' order; an optional ``pan,tilt`` header, blank lines and ``#``
  comments are ignored.
* Poses (pivot): JSON, a list of ``{"R": 3x3, "t": [x, y, z]}``, each the tool's
  pose in the tracker frame (``X = R X_tool + t``), metres.  ``R`` may be off a
  rotation by up to ``POSE_ROTATION_TOLERANCE`` (printed decimals) and is
  projected onto the nearest rotation.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from drivers.errors import ConfigurationError
from drivers.geometry import Pose
from runtime.text_file import read_json_file, read_text_file

POSE_ROTATION_TOLERANCE = 1e-3


def read_images(paths: Sequence[str | Path]) -> list[NDArray[np.uint8]]:
    """The images at ``paths`` as grey uint8 arrays, checked to share one size."""
    if not paths:
        raise ConfigurationError("no images given")
    images: list[NDArray[np.uint8]] = []
    for path in paths:
        if not Path(path).is_file():
            raise ConfigurationError(f"{path}: no such image file")
        image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if image is None:
            raise ConfigurationError(f"{path}: not an image OpenCV can read")
        if images and image.shape != images[0].shape:
            h, w = image.shape
            h0, w0 = images[0].shape
            raise ConfigurationError(f"{path}: {w}x{h} px, but {paths[0]} is {w0}x{h0} px")
        images.append(image)
    return images


def read_angles(path: str | Path) -> list[tuple[float, float]]:
    """The ``(pan, tilt)`` rows (rad) of an angles CSV file."""
    angles: list[tuple[float, float]] = []
    for number, line in enumerate(read_text_file(path, "angles").splitlines(), start=1):
        text = line.split("#", 1)[0].strip()
        if not text or (not angles and text.replace(" ", "").lower() == "pan,tilt"):
            continue
        fields = [f.strip() for f in text.split(",")]
        try:
            pan, tilt = (float(f) for f in fields)
        except ValueError:
            raise ConfigurationError(f"{path}:{number}: expected 'pan,tilt' in rad, got {text!r}") from None
        if not (math.isfinite(pan) and math.isfinite(tilt)):
            raise ConfigurationError(f"{path}:{number}: angles must be finite, got {text!r}")
        angles.append((pan, tilt))
    if not angles:
        raise ConfigurationError(f"{path}: no 'pan,tilt' rows")
    return angles


def _matrix(value: Any, shape: tuple[int, ...], where: str) -> NDArray[np.float64]:
    def numeric(v: Any) -> bool:
        if isinstance(v, list):
            return all(numeric(x) for x in v)
        return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)

    try:
        out = np.array(value, dtype=np.float64) if numeric(value) else None
    except ValueError:
        out = None
    if out is None or out.shape != shape:
        raise ConfigurationError(f"{where}: must be {'x'.join(map(str, shape))} finite numbers")
    return out


def read_poses(path: str | Path) -> list[Pose]:
    """The tool poses of a pivot-poses JSON file."""
    table = read_json_file(path, "poses")
    if not isinstance(table, list) or not table:
        raise ConfigurationError(f'{path}: expected a non-empty list of {{"R": 3x3, "t": [x, y, z]}}')
    poses: list[Pose] = []
    for k, entry in enumerate(table):
        where = f"{path}: pose {k}"
        if not isinstance(entry, dict) or "R" not in entry or "t" not in entry:
            raise ConfigurationError(f'{where}: expected {{"R": 3x3, "t": [x, y, z]}}')
        rotation = _matrix(entry["R"], (3, 3), f"{where}: R")
        if (
            np.abs(rotation.T @ rotation - np.eye(3)).max() > POSE_ROTATION_TOLERANCE
            or np.linalg.det(rotation) <= 0
        ):
            raise ConfigurationError(f"{where}: R is not a rotation")
        u, _, vt = np.linalg.svd(rotation)
        poses.append(Pose(u @ vt, _matrix(entry["t"], (3,), f"{where}: t")))
    return poses
