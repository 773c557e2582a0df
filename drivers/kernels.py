"""How gazeloop compiles its per-pixel loops: one decorator, and the rules every kernel follows.

A 128 x 128 frame is small enough that numpy and OpenCV calls spend more time in call overhead
(~1 us each) than in arithmetic, and a simulated drive runs eight servo steps per 1 ms SYNC, so
the loops that touch pixels (the CPV chip's window, ``drivers.cpv_chip``; the simulator's
renderer, ``sim_backends.render``; the moment-noise raster, ``runtime.tracking.uncertainty``) and
the simulated drives' servo loop (``sim_backends.cia402.physics``) are written as plain loops, as a
chip or a drive's firmware would run them, and compiled by numba.  Every kernel is declared with
:func:`kernel`:

* an explicit signature: compiled when its module is imported (or loaded from numba's on-disk
  cache, next to the module), never at a first call inside a 1 ms cycle.  Helpers that only
  kernels call may omit it: they are compiled with their caller;
* ``nogil``: a driver's reader thread keeps running while a kernel does;
* no fastmath: every float operation is IEEE-rounded in the order written, so a virtual-clock
  run gives the same digest on every machine.

A dispatcher's first call from Python still costs ~0.3 ms (type caches), so each module calls its
kernels once at import (its ``_warm_up``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

# numba's first dispatch of an array argument imports numpy.ma (~9 ms): here, at import.
import numpy.ma  # noqa: F401
from numba import njit


def kernel(signature: Any = None) -> Callable[[Callable[..., Any]], Any]:
    """numba's ``njit`` with gazeloop's settings (module docstring): cached, GIL released."""
    return njit(signature, cache=True, nogil=True)  # no signature: compiled with its kernel callers
