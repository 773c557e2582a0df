"""Planar calibration targets: their geometry, their appearance, and finding them in an image.

Board frame (both kinds): x along the rows of corners, y along the columns,
z = x cross y pointing away from a camera that sees the printed side, lengths
in metres.  A ``Detection`` pairs corner ids with board and image points, so
two views of one board can be matched corner by corner (stereo) and a board
pose means the same physical frame in every view (hand-eye).

* ``Checkerboard(cols, rows, square_m)``: ``cols x rows`` *inner* corners
  (OpenCV's ``patternSize``), corner ``k`` at ``((k % cols) s, (k // cols) s, 0)``;
  the square between corners 0, 1, cols and cols + 1 is the dark one.  A
  detector may return the corners starting from any end, so ``detect``
  re-orders them: right-handed in the image (the printed side faces the
  camera) and the dark square first.  That fixes the board frame only when
  the board is not symmetric under a half turn, i.e. one of ``cols``, ``rows``
  is odd and the other even (``oriented``): stereo and hand-eye need that.
  (A printed board whose square there is light gets the opposite corner as
  origin, the same one in every view, which is all a calibration needs.)
* ``CharucoTarget``: a ChArUco board (``cv2.aruco``), oriented by its marker
  ids, and seen in part when some corners are hidden.

Detection uses ``cv2.findChessboardCorners`` + ``cornerSubPix`` first and
``findChessboardCornersSB`` only when that finds nothing: on the mock rig's
128 x 128 images both localise corners to ~0.06 px RMS per axis, but SB's
worst corners were 3x further off (0.48 vs 0.16 px) and a 12-view
calibration from them missed fx by 3 % where the first missed it by 1 %.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from functools import cached_property
from typing import NamedTuple

import cv2
import numpy as np
from numpy.typing import NDArray

from drivers.errors import ConfigurationError

Matrix = NDArray[np.float64]

# Grey levels of the printed pattern (the mock renders them; detection does not depend on them).
DARK_LEVEL, LIGHT_LEVEL = 25.0, 225.0
# cornerSubPix: half-window 0.4 x the smallest corner spacing, within these bounds (px).
_SUBPIX_WINDOW_FRACTION, _SUBPIX_WINDOW_PX = 0.4, (2, 5)
_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-3)
# A ChArUco view with fewer corners than this is no view (calibrateCamera and solvePnP need >= 4
# non-collinear points; a few more keep the pose from hanging on a handful of corners).
MIN_CHARUCO_CORNERS = 6


class Detection(NamedTuple):
    """The corners of one target found in one image."""

    ids: NDArray[np.int64]  # (N,) corner ids of the target
    object_points: Matrix  # (N, 3) board frame, m
    image_points: Matrix  # (N, 2) px, pixel centres at integers


def parse_size(text: str, what: str) -> tuple[int, int]:
    """``"6x5"`` -> ``(6, 5)``; a one-line ``ConfigurationError`` otherwise."""
    match = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if match is None:
        raise ConfigurationError(f"{what} {text!r}: expected COLSxROWS, e.g. 6x5")
    return int(match.group(1)), int(match.group(2))


def _grey(image: NDArray[np.uint8]) -> NDArray[np.uint8]:
    if image.dtype != np.uint8 or image.ndim not in (2, 3):
        raise ConfigurationError(f"images must be 8-bit grey or BGR, got {image.dtype} {image.shape}")
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image


@dataclass(frozen=True)
class Checkerboard:
    """A checkerboard of ``cols x rows`` inner corners, squares ``square_m`` on a side."""

    cols: int
    rows: int
    square_m: float

    def __post_init__(self) -> None:
        if self.cols < 3 or self.rows < 3:
            raise ConfigurationError(f"board {self.cols}x{self.rows}: needs >= 3 inner corners each way")
        if not self.square_m > 0:
            raise ConfigurationError(f"square size {self.square_m} m: must be > 0")

    @property
    def name(self) -> str:
        return f"checkerboard {self.cols}x{self.rows} @ {self.square_m:g} m"

    @property
    def oriented(self) -> bool:
        """Whether a detection fixes the board frame (no half-turn symmetry)."""
        return self.cols != self.rows and (self.cols + self.rows) % 2 == 1

    @property
    def corner_count(self) -> int:
        return self.cols * self.rows

    def object_points(self) -> Matrix:
        k = np.arange(self.corner_count)
        return np.stack([(k % self.cols) * self.square_m, (k // self.cols) * self.square_m, 0.0 * k], axis=1)

    def extent(self) -> tuple[float, float, float, float]:
        """``(x0, x1, y0, y1)`` of the printed sheet: the squares and one square of white margin."""
        s = self.square_m
        return -2.0 * s, (self.cols + 1) * s, -2.0 * s, (self.rows + 1) * s

    def shade(self, x: Matrix, y: Matrix) -> Matrix:
        """Grey level of the board points ``(x, y)`` (inside ``extent``)."""
        s = self.square_m
        i, j = np.floor(x / s), np.floor(y / s)
        squares = (i >= -1) & (i <= self.cols - 1) & (j >= -1) & (j <= self.rows - 1)
        dark = squares & ((i + j) % 2 == 0)
        return np.where(dark, DARK_LEVEL, LIGHT_LEVEL)

    def detect(self, image: NDArray[np.uint8]) -> Detection | None:
        """The board's corners in ``image`` (all of them, oriented), or None if not found."""
        grey = _grey(image)
        size = (self.cols, self.rows)
        found, corners = cv2.findChessboardCorners(
            grey, size, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
        )
        if found:
            grid = corners.reshape(self.rows, self.cols, 2)
            spacing = min(
                np.linalg.norm(np.diff(grid, axis=0), axis=2).min(),
                np.linalg.norm(np.diff(grid, axis=1), axis=2).min(),
            )
            half = int(np.clip(round(_SUBPIX_WINDOW_FRACTION * spacing), *_SUBPIX_WINDOW_PX))
            corners = cv2.cornerSubPix(grey, corners, (half, half), (-1, -1), _SUBPIX_CRITERIA)
        else:
            found, corners = cv2.findChessboardCornersSB(
                grey, size, flags=cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY
            )
            if not found:
                return None
        grid = self._orient(corners.reshape(self.rows, self.cols, 2).astype(np.float64), grey)
        if grid is None:
            return None
        return Detection(np.arange(self.corner_count), self.object_points(), grid.reshape(-1, 2))

    def _orient(self, grid: Matrix, grey: NDArray[np.uint8]) -> Matrix | None:
        """``grid`` (rows x cols x 2) re-ordered into the board frame's order (see module doc).

        None for a grid with no handedness (collapsed to a line: not a board).
        """
        candidates = [grid, grid[:, ::-1], grid[::-1, :], grid[::-1, ::-1]]
        handed = [g for g in candidates if _right_handed(g)]
        if not handed:
            return None
        if not self.oriented:
            return handed[0]
        # The two right-handed orders differ by a half turn, which swaps the colours of the squares.
        return min(handed, key=lambda g: _even_square_contrast(g, grey))


def _right_handed(grid: Matrix) -> bool:
    x = (grid[:, -1] - grid[:, 0]).mean(axis=0)
    y = (grid[-1, :] - grid[0, :]).mean(axis=0)
    return bool(x[0] * y[1] - x[1] * y[0] > 0.0)


def _even_square_contrast(grid: Matrix, grey: NDArray[np.uint8]) -> float:
    """Mean grey of the squares with even ``i + j`` minus that of the odd ones (bilinear at centres)."""
    centres = 0.25 * (grid[:-1, :-1] + grid[1:, :-1] + grid[:-1, 1:] + grid[1:, 1:])
    maps = centres.astype(np.float32)
    levels = cv2.remap(grey, maps[..., 0], maps[..., 1], cv2.INTER_LINEAR).astype(float)
    i, j = np.indices(levels.shape)
    even = (i + j) % 2 == 0
    return float(levels[even].mean() - levels[~even].mean())


@dataclass(frozen=True)
class CharucoTarget:
    """A ChArUco board: ``squares_x x squares_y`` squares with ArUco markers in the light ones."""

    squares_x: int
    squares_y: int
    square_m: float
    marker_m: float
    dictionary: str = "DICT_4X4_50"
    # Texture resolution the mock renders the board from (px per square).
    texture_px_per_square: int = 64

    def __post_init__(self) -> None:
        if self.squares_x < 3 or self.squares_y < 3:
            raise ConfigurationError(
                f"ChArUco {self.squares_x}x{self.squares_y}: needs >= 3 squares each way"
            )
        if not 0 < self.marker_m < self.square_m:
            raise ConfigurationError(
                f"ChArUco marker {self.marker_m} m must lie in (0, square {self.square_m} m)"
            )
        if not self.dictionary.startswith("DICT_") or not hasattr(cv2.aruco, self.dictionary):
            raise ConfigurationError(f"unknown ArUco dictionary {self.dictionary!r} (e.g. DICT_4X4_50)")

    @property
    def name(self) -> str:
        return f"ChArUco {self.squares_x}x{self.squares_y} @ {self.square_m:g} m ({self.dictionary})"

    @property
    def oriented(self) -> bool:
        return True

    @cached_property
    def board(self) -> cv2.aruco.CharucoBoard:
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard(
            (self.squares_x, self.squares_y), self.square_m, self.marker_m, dictionary
        )

    @cached_property
    def _texture(self) -> NDArray[np.uint8]:
        n = self.texture_px_per_square
        return self.board.generateImage((self.squares_x * n, self.squares_y * n), marginSize=0)

    @property
    def corner_count(self) -> int:
        return (self.squares_x - 1) * (self.squares_y - 1)

    def object_points(self) -> Matrix:
        return np.asarray(self.board.getChessboardCorners(), dtype=np.float64).reshape(-1, 3)

    def extent(self) -> tuple[float, float, float, float]:
        s = self.square_m
        return -s, (self.squares_x + 1) * s, -s, (self.squares_y + 1) * s

    def shade(self, x: Matrix, y: Matrix) -> Matrix:
        n = self.texture_px_per_square
        col = np.floor(x / self.square_m * n).astype(np.int64)
        row = np.floor(y / self.square_m * n).astype(np.int64)
        on_board = (col >= 0) & (col < self.squares_x * n) & (row >= 0) & (row < self.squares_y * n)
        texture = self._texture[
            np.clip(row, 0, self.squares_y * n - 1), np.clip(col, 0, self.squares_x * n - 1)
        ]
        level = DARK_LEVEL + (LIGHT_LEVEL - DARK_LEVEL) * texture / 255.0
        return np.where(on_board, level, LIGHT_LEVEL)

    def detect(self, image: NDArray[np.uint8]) -> Detection | None:
        """The ChArUco corners seen in ``image`` (at least ``MIN_CHARUCO_CORNERS``), or None.

        The detector's corners are refined again with a ``cornerSubPix`` window
        that stays inside the white margin around the markers: a wider one sees
        the marker edges and pulls the corner (0.2 px RMS instead of 0.1 px on
        the mock's 256 px test camera).
        """
        grey = _grey(image)
        corners, ids, _, _ = cv2.aruco.CharucoDetector(self.board).detectBoard(grey)
        if ids is None or len(ids) < MIN_CHARUCO_CORNERS:
            return None
        if self.board.checkCharucoCornersCollinear(ids):
            return None
        ids = ids.ravel().astype(np.int64)
        corners = corners.reshape(-1, 1, 2).astype(np.float32)
        margin_px = (
            self._spacing_px(ids, corners.reshape(-1, 2))
            * (self.square_m - self.marker_m)
            / (2 * self.square_m)
        )
        half = int(np.clip(math.floor(margin_px), *_SUBPIX_WINDOW_PX))
        corners = cv2.cornerSubPix(grey, corners, (half, half), (-1, -1), _SUBPIX_CRITERIA)
        return Detection(ids, self.object_points()[ids], corners.reshape(-1, 2).astype(np.float64))

    def _spacing_px(self, ids: NDArray[np.int64], points: Matrix) -> float:
        """The smallest image distance between two detected neighbours along a row of corners."""
        per_row = self.squares_x - 1
        where = {int(i): k for k, i in enumerate(ids)}
        gaps = [
            float(np.linalg.norm(points[where[i + 1]] - points[k]))
            for i, k in where.items()
            if (i + 1) % per_row != 0 and i + 1 in where
        ]
        return min(gaps) if gaps else 0.0


Target = Checkerboard | CharucoTarget


def require_oriented(target: Target, purpose: str) -> None:
    """Refuse a symmetric checkerboard where the board frame must be the same in every view."""
    if not target.oriented:
        raise ConfigurationError(
            f"{target.name} looks the same after a half turn, so {purpose} cannot tell its corners apart:"
            " use one odd and one even inner-corner count (e.g. 6x5)"
        )
