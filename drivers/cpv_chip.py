"""What a CPV chip computes per window: self-windows, the 3D wedge mask, frontier points.

The one implementation of the chip's algorithm: the simulated firmware
(``sim_backends.cpv_firmware``), the in-process emulator (``drivers.cpv_emulator``, behind
``sim://`` boards) and the host-side software board (``drivers.opencv_board``) all run it.
Pure functions of the frames given: no clock, no protocol.

Per frame, with ``S`` the binary frame (``grey >= threshold``) and, for each configured window:

* self-window mode NONE: ``P = S`` inside the configured rectangle, every frame;
* 2D or 3D: ``W = rect`` on the first frame after START / REACQUIRE (flag REACQUIRING), else
  ``W = dilate(T_prev, r)`` (square ``(2r+1)^2`` element, as ``drivers.cpv_emulator.CpvEmulator``);
  ``P = W AND S``.  The window follows the target anywhere on the sensor: the rectangle is only
  its starting (and re-acquisition) region (SPEC.md CONFIGURE).
* 3D with a mask in force (``docs/tracking-math.md`` section 9 steps 4-5, SPEC.md C4.6): ``T = P AND M``
  with ``M`` the wedge between the two lines that holds P's centroid, each line first moved
  ``dilation_px`` away from that centroid.  Otherwise ``T = P``.
* ``T`` is the next frame's ``T_prev``; the moments are those of ``T``, exact integers.
* Frontier points (3D mode, an epipole known): over T's pixels, the extreme angles of
  ``(u - e_u, v - e_v)`` measured from the direction of T's centroid (so they never wrap).

Defined edge cases (documented for the firmware team, tested):

* an empty pattern (``m00 == 0``): LOST, frontier points NO_POINT; a self-window stays empty until
  REACQUIRE (the chip never re-acquires on its own, like ``CpvEmulator``).  A mask in force on an
  empty pattern still sets MASKED (the mask was applied; it found nothing).
* the epipole inside the image is fine for the mask (it is two half-planes, wherever their apex
  lies).  When the epipole lies on or inside the convex hull of the pattern (its pixels span an
  angle of pi or more about it, or it is the centroid) no tangent lines exist: frontier points
  NO_POINT, and the moments are still sent.
* a centroid exactly on one of the lines: that line does not restrict (neither side can be said to
  hold the centroid, and cutting the target in half would be worse than not masking).
* ties between pixels of equal extreme angle (as the C library's ``atan2`` computes it): the first
  in row-major order (row, then column).  Pixels on one line through the epipole may come out an
  ulp apart; whichever is reported, the host draws the same epipolar line through it.

The per-pixel work runs in compiled kernels (below; the rules they follow are ``drivers.kernels``'):
a lab's loop never waits for a compiler inside a cycle.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from drivers.kernels import kernel
from drivers.types import EpipolarMask
from firmware_protocol import NO_POINT, WindowFlags

U8 = NDArray[np.uint8]

#: frontier value of "no point": (NO_POINT, NO_POINT, NO_POINT, NO_POINT).
NO_FRONTIER: tuple[int, int, int, int] = (NO_POINT, NO_POINT, NO_POINT, NO_POINT)

# Flag bits as plain ints: IntFlag arithmetic costs about a microsecond a frame.
_REACQUIRING = int(WindowFlags.REACQUIRING)
_MASKED = int(WindowFlags.MASKED)
_LOST = int(WindowFlags.LOST)


def _wedge_parameters(mask: EpipolarMask, out: NDArray[np.float64]) -> NDArray[np.float64]:
    """The mask as the chip kernels take it, written into ``out`` (9 floats) and returned:
    ``a1 b1 c1 1/|(a1, b1)| a2 b2 c2 1/|(a2, b2)| dilation``.  Only for a mask without a
    ``problem()``."""
    (a1, b1, c1), (a2, b2, c2) = mask.line1, mask.line2
    inverse1, inverse2 = 1.0 / math.hypot(a1, b1), 1.0 / math.hypot(a2, b2)
    out[:] = (a1, b1, c1, inverse1, a2, b2, c2, inverse2, mask.dilation_px)
    return out


def mask_keep(
    mask: EpipolarMask, x0: int, y0: int, width: int, height: int, centroid: tuple[float, float]
) -> U8:
    """0/1 mask (height x width) of the region at column ``x0``, row ``y0``: the dilated wedge that
    holds ``centroid``."""
    keep = np.empty((height, width), dtype=np.uint8)
    _keep_mask(_wedge_parameters(mask, np.empty(9)), x0, y0, centroid[0], centroid[1], keep)
    return keep


class WindowTracker:
    """One tracking window of the chip.  ``process`` once per captured frame, in order.

    ``rect`` is the configured window ``(x0, y0, x1, y1)``, half-open (SPEC.md C4.3), inside the
    ``width`` x ``height`` sensor (else ``ValueError``).  A pixel of a frame is target (in ``S``)
    when its value is ``>= threshold``: the chip's grey threshold, or 1 for frames that are
    already 0/1.  The kernels index without bounds checks, so both are checked here.
    """

    def __init__(
        self,
        rect: tuple[int, int, int, int],
        width: int,
        height: int,
        mode: int,
        dilation: int,
        threshold: int = 1,
    ):
        x0, y0, x1, y1 = rect
        if not (0 <= x0 < x1 <= width and 0 <= y0 < y1 <= height):
            raise ValueError(f"window {rect} is not inside the {width} x {height} sensor")
        self.mode = mode  # SelfWindowMode value: 0 NONE, 1 2D, 2 3D
        self.dilation = dilation
        self.threshold = threshold
        self.reacquire_next = True
        self._rect = np.array(rect, dtype=np.int64)
        self._target = np.zeros((height, width), dtype=np.uint8)  # T_prev, full frame
        self._scratch = np.zeros((height, width), dtype=np.uint8)  # P, then T, of the frame being processed
        self._box = np.zeros(5, dtype=np.int64)  # has_box, then T_prev's box u0 u1 v0 v1, inclusive
        self._wedge = np.zeros(9)
        self._epipole = np.zeros(2)
        self._out = np.zeros(11, dtype=np.int64)  # flags, 6 moments, 4 frontier coordinates

    def target(self) -> U8:
        """T of the last processed frame, 0/1, full frame (a copy)."""
        return self._target.copy()

    def process(
        self, frame: U8, wedge: EpipolarMask | None, epipole: tuple[float, float] | None
    ) -> tuple[int, tuple[int, int, int, int, int, int], tuple[int, int, int, int]]:
        """``(flags, (m00, m10, m01, m20, m11, m02), (f_max_u, f_max_v, f_min_u, f_min_v))`` of a frame.

        ``frame`` is the full frame (uint8, height x width, else ``ValueError``); ``wedge`` the
        mask in force for this frame (3D mode), or None; ``epipole`` the one frontier points are
        measured from (None: NO_POINT).
        """
        if frame.shape != self._target.shape:
            height, width = self._target.shape
            raise ValueError(f"a {frame.shape} frame for a {height} x {width} sensor")
        frame = np.ascontiguousarray(frame)  # the kernel's layout; a no-op for rendered frames
        if wedge is not None:
            _wedge_parameters(wedge, self._wedge)
        if epipole is not None:
            self._epipole[0], self._epipole[1] = epipole
        _window_step(
            frame,
            self.threshold,
            self._rect,
            self.mode,
            self.reacquire_next,
            self.dilation,
            self._target,
            self._scratch,
            self._box,
            self._wedge,
            wedge is not None,
            self._epipole,
            epipole is not None,
            self._out,
        )
        if self.mode != 0:
            self.reacquire_next = False
        o = self._out.tolist()
        return o[0], (o[1], o[2], o[3], o[4], o[5], o[6]), (o[7], o[8], o[9], o[10])


def frontier_points(
    pattern: U8, x0: int, y0: int, centroid: tuple[float, float], epipole: tuple[float, float]
) -> tuple[int, int, int, int]:
    """``(f_max_u, f_max_v, f_min_u, f_min_v)`` of the pattern's pixels about ``epipole``.

    ``docs/tracking-math.md`` section 9 step 2.  Angles are measured from the direction
    epipole -> centroid, in (-pi, pi]: no wrap for any pattern that lies in a half-plane
    through the epipole.  NO_POINT when the pattern is empty or the epipole lies on or inside
    its convex hull (module docstring).
    """
    out = np.empty(4, dtype=np.int64)
    _frontier(pattern, x0, y0, centroid[0], centroid[1], epipole[0], epipole[1], out)
    f_max_u, f_max_v, f_min_u, f_min_v = out.tolist()
    return (f_max_u, f_max_v, f_min_u, f_min_v) if f_max_u != NO_POINT else NO_FRONTIER


# ------------------------------------------------------------------------------------ the kernels
# See drivers.kernels.  Pixel order is row-major throughout, which is what makes the frontier ties
# "the first in row-major order".


@kernel()
def _wedge_coefficients(wedge, cu, cv):
    """``(ka, kb, kc)`` of both lines: a pixel is in the dilated wedge iff ``(kb v + kc) + ka u >= 0``
    for each (``s (a u + b v + c) + dilation``, ``s`` the unit normal's sign towards the
    centroid).  A line through the centroid gets zeros: it does not restrict."""
    d = wedge[8]
    out = [0.0] * 6
    for k in range(2):
        a, b, c, inverse_norm = wedge[4 * k], wedge[4 * k + 1], wedge[4 * k + 2], wedge[4 * k + 3]
        side = a * cu + b * cv + c
        if side != 0.0:
            s = inverse_norm if side > 0.0 else -inverse_norm
            out[3 * k], out[3 * k + 1], out[3 * k + 2] = s * a, s * b, s * c + d
    return out[0], out[1], out[2], out[3], out[4], out[5]


@kernel("void(float64[::1], int64, int64, float64, float64, uint8[:, ::1])")
def _keep_mask(wedge, x0, y0, cu, cv, keep):
    ka1, kb1, kc1, ka2, kb2, kc2 = _wedge_coefficients(wedge, cu, cv)
    for i in range(keep.shape[0]):
        v = float(y0 + i)
        for j in range(keep.shape[1]):
            u = float(x0 + j)
            keep[i, j] = (kb1 * v + kc1) + ka1 * u >= 0.0 and (kb2 * v + kc2) + ka2 * u >= 0.0


_FRONTIER_SIGNATURE = "void(uint8[:, :], int64, int64, float64, float64, float64, float64, int64[::1])"
_STEP_SIGNATURE = (
    "void(uint8[:, ::1], int64, int64[::1], int64, boolean, int64, uint8[:, ::1], uint8[:, ::1],"
    " int64[::1], float64[::1], boolean, float64[::1], boolean, int64[::1])"
)


@kernel(_FRONTIER_SIGNATURE)
def _frontier(pattern, x0, y0, cu, cv, eu, ev, out):
    """``frontier_points`` into ``out``; ``out[0] == NO_POINT`` for none."""
    out[:] = NO_POINT
    ru, rv = cu - eu, cv - ev
    if ru == 0.0 and rv == 0.0:
        return
    found = False
    a_max = a_min = 0.0
    for i in range(pattern.shape[0]):
        dv = float(y0 + i) - ev
        for j in range(pattern.shape[1]):
            if pattern[i, j] == 0:
                continue
            du = float(x0 + j) - eu
            angle = math.atan2(ru * dv - rv * du, ru * du + rv * dv)
            if not found or angle > a_max:
                a_max, out[0], out[1] = angle, x0 + j, y0 + i
            if not found or angle < a_min:
                a_min, out[2], out[3] = angle, x0 + j, y0 + i
            found = True
    if not found or a_max - a_min >= math.pi:
        out[:] = NO_POINT


@kernel()
def _near_target(target, x, y, r):
    """Whether ``target`` has a pixel within Chebyshev distance ``r`` of ``(x, y)``: the square
    (2r+1)^2 dilation at one pixel.  The pixel itself first: inside the target it is the answer."""
    if target[y, x]:
        return True
    height, width = target.shape
    for yy in range(max(0, y - r), min(height, y + r + 1)):
        for xx in range(max(0, x - r), min(width, x + r + 1)):
            if target[yy, xx]:
                return True
    return False


@kernel()
def _moments_and_box(pattern, x0, x1, y0, y1):
    """``(m00, m10, m01, m20, m11, m02, u_min, u_max, v_min, v_max)`` of the 0/1 ``pattern`` in the
    region, exact integers (row sums first); the box is (width, -1, height, -1) when empty."""
    m00 = m10 = m01 = m20 = m11 = m02 = 0
    u_min, u_max, v_min, v_max = pattern.shape[1], -1, pattern.shape[0], -1
    for y in range(y0, y1):
        s0 = s1 = s2 = 0
        for x in range(x0, x1):
            p = np.int64(pattern[y, x])
            s0 += p
            s1 += p * x
            s2 += p * x * x
        if s0:
            m00 += s0
            m10 += s1
            m01 += y * s0
            m20 += s2
            m11 += y * s1
            m02 += y * y * s0
            v_min, v_max = min(v_min, y), y
            first = x0
            while pattern[y, first] == 0:
                first += 1
            last = x1 - 1
            while pattern[y, last] == 0:
                last -= 1
            u_min, u_max = min(u_min, first), max(u_max, last)
    return m00, m10, m01, m20, m11, m02, u_min, u_max, v_min, v_max


@kernel(_STEP_SIGNATURE)
def _window_step(
    frame,
    threshold,
    rect,
    mode,
    reacquire,
    r,
    target,
    scratch,
    box,
    wedge,
    has_wedge,
    epipole,
    has_epipole,
    out,
):
    """One frame of one window (the module docstring's algorithm); results into ``out``:
    flags, m00 m10 m01 m20 m11 m02, f_max_u f_max_v f_min_u f_min_v.  ``target`` (T_prev, then T)
    and ``box`` (has_box, u0 u1 v0 v1 of T) are the window's state; ``scratch`` is full-frame
    work space."""
    height, width = target.shape
    flags = 0
    x0, y0, x1, y1 = rect[0], rect[1], rect[2], rect[3]
    windowed = False  # W = dilate(T_prev, r) rather than the configured rectangle
    have_pattern = True
    if mode == 0:
        pass
    elif reacquire:
        flags |= _REACQUIRING
    elif box[0] == 0:
        have_pattern = False  # an empty self-window stays empty until REACQUIRE
    else:
        # The region holds every pixel within r of T_prev, so W restricted to it is all of W.
        x0, x1 = max(0, box[1] - r), min(width, box[2] + r + 1)
        y0, y1 = max(0, box[3] - r), min(height, box[4] + r + 1)
        windowed = True
    if has_wedge:
        flags |= _MASKED
    m00 = m10 = m01 = m20 = m11 = m02 = 0
    u_min, u_max, v_min, v_max = width, -1, height, -1
    if have_pattern:
        # P = W AND S into scratch[region]; W only where S is set (T_prev is read, not written)
        for y in range(y0, y1):
            for x in range(x0, x1):
                scratch[y, x] = frame[y, x] >= threshold and (not windowed or _near_target(target, x, y, r))
        m00, m10, m01, m20, m11, m02, u_min, u_max, v_min, v_max = _moments_and_box(scratch, x0, x1, y0, y1)
        if m00 and has_wedge:
            # T = P AND M, the wedge's side chosen by P's centroid (C4.6); then T's moments
            ka1, kb1, kc1, ka2, kb2, kc2 = _wedge_coefficients(wedge, m10 / m00, m01 / m00)
            for y in range(y0, y1):
                v = float(y)
                for x in range(x0, x1):
                    u = float(x)
                    if not ((kb1 * v + kc1) + ka1 * u >= 0.0 and (kb2 * v + kc2) + ka2 * u >= 0.0):
                        scratch[y, x] = 0
            m00, m10, m01, m20, m11, m02, u_min, u_max, v_min, v_max = _moments_and_box(
                scratch, x0, x1, y0, y1
            )
    out[7:] = NO_POINT
    if m00 and mode == 2 and has_epipole:
        _frontier(scratch[y0:y1, x0:x1], x0, y0, m10 / m00, m01 / m00, epipole[0], epipole[1], out[7:])
    if mode != 0:
        if box[0] and not windowed:
            target[box[3] : box[4] + 1, box[1] : box[2] + 1] = 0  # T_prev outside the new region
        if have_pattern:
            target[y0:y1, x0:x1] = scratch[y0:y1, x0:x1]  # T is zero outside its box: all at once
        box[0], box[1], box[2], box[3], box[4] = m00 != 0, u_min, u_max, v_min, v_max
    if m00 == 0:
        flags |= _LOST
    out[0], out[1], out[2], out[3], out[4], out[5], out[6] = flags, m00, m10, m01, m20, m11, m02


def pack_rows(binary: U8) -> bytes:
    """The frame bit-packed per SPEC.md C4.7: ceil(width / 8) bytes a row, pixel u = bit u mod 8 (LSB)."""
    return np.packbits(binary.astype(bool), axis=1, bitorder="little").tobytes()


def unpack_rows(data: bytes, width: int, rows: int) -> U8:
    """Inverse of ``pack_rows`` for ``rows`` rows of ``width`` pixels (0/1 uint8)."""
    packed = np.frombuffer(data, dtype=np.uint8).reshape(rows, (width + 7) // 8)
    return np.unpackbits(packed, axis=1, bitorder="little")[:, :width]


def _warm_up() -> None:
    """Call the kernels once at import: a dispatcher's first call fills its type caches (~0.3 ms,
    ``drivers.kernels``), which must not happen inside a 1 ms cycle."""
    tracker = WindowTracker((0, 0, 4, 4), 4, 4, 2, 1)
    frame = np.ones((4, 4), dtype=np.uint8)
    wedge = EpipolarMask((2.0, -100.0), (1.0, 0.0, -2.0), (1.0, 0.01, -1.0), 1)
    for _ in range(2):  # the second frame runs the self-windowed path
        tracker.process(frame, wedge, wedge.epipole)
    frontier_points(frame, 0, 0, (1.5, 1.5), (1.5, -100.0))
    mask_keep(wedge, 0, 0, 4, 4, (1.5, 1.5))


_warm_up()
