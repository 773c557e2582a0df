"""Process settings that make a real-time loop keep its deadlines.

Each setting is tried where the OS allows it and, when it fails (not root,
not Linux, no such syscall), falls back with one warning on the
``gazeloop.realtime`` logger, never an exception: a loop that runs a little
less tightly is better than one that does not start.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import gc
import logging
import os
import struct
import sys
from collections.abc import Iterator

from runtime.config import RealtimeSettings

log = logging.getLogger("gazeloop.realtime")

_MCL_CURRENT, _MCL_FUTURE = 1, 2


_RT_RUNTIME = "/proc/sys/kernel/sched_rt_runtime_us"
_PM_QOS = "/dev/cpu_dma_latency"


@contextlib.contextmanager
def realtime_process(options: RealtimeSettings, period_ns: int) -> Iterator[list[str]]:
    """Apply the rig's ``[realtime]`` settings for the block; yield the list of what took effect.

    ``period_ns`` is the loop's period, against which the busy-wait share is judged.
    """
    busy_share = min(1.0, options.spin_us * 1e3 / period_ns)
    applied: list[str] = []
    with contextlib.ExitStack() as stack:
        if options.priority > 0:
            stack.enter_context(_fifo(options.priority, busy_share, applied))
        if options.cpu >= 0:
            stack.enter_context(_affinity(options.cpu, applied))
        if options.cpu_dma_latency_us >= 0:
            stack.enter_context(_cpu_latency(options.cpu_dma_latency_us, applied))
        if options.lock_memory:
            stack.enter_context(_mlockall(applied))
        if options.disable_gc:
            stack.enter_context(_no_gc(applied))
        stack.enter_context(_gil_switch(options.gil_switch_us * 1e-6, applied))
        yield applied


@contextlib.contextmanager
def _fifo(priority: int, busy_share: float, applied: list[str]) -> Iterator[None]:
    try:
        before = os.sched_getscheduler(0), os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (AttributeError, OSError) as err:
        log.warning("SCHED_FIFO priority %d not available (%s); running at normal priority", priority, err)
        yield
        return
    applied.append(f"SCHED_FIFO {priority}")
    if busy_share >= 0.9 and _rt_throttling_on():
        log.warning(
            "SCHED_FIFO with a busy-wait over %.0f%% of each period: the kernel's RT throttling "
            "(%s) will stall the loop about 50 ms every second; set it to -1 or lower spin_us",
            100 * busy_share,
            _RT_RUNTIME,
        )
    try:
        yield
    finally:
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, before[0], before[1])


def _rt_throttling_on() -> bool:
    try:
        with open(_RT_RUNTIME) as f:
            return int(f.read()) >= 0
    except (OSError, ValueError):
        return False


@contextlib.contextmanager
def _affinity(cpu: int, applied: list[str]) -> Iterator[None]:
    try:
        before = os.sched_getaffinity(0)
        os.sched_setaffinity(0, {cpu})
    except (AttributeError, OSError, ValueError) as err:
        log.warning("cannot pin to CPU %d (%s); affinity unchanged", cpu, err)
        yield
        return
    applied.append(f"CPU {cpu}")
    try:
        yield
    finally:
        with contextlib.suppress(OSError):
            os.sched_setaffinity(0, before)


@contextlib.contextmanager
def _cpu_latency(latency_us: int, applied: list[str]) -> Iterator[None]:
    # Linux's PM QoS request: while the file stays open, no CPU enters an idle state that takes
    # longer than latency_us to leave.  At 0 an idle CPU polls.  Why it matters: a reader thread
    # or a child process wakes on a CPU that went idle, and on a VM leaving the halt state is a
    # round trip through the hypervisor; so is the loop's own wake-up after it waited for the GIL.
    # Closing the file (process exit included) withdraws the request.
    fd = -1
    try:
        fd = os.open(_PM_QOS, os.O_WRONLY)  # no O_CREAT: a missing device is an error, not a file
        os.write(fd, struct.pack("=i", latency_us))
    except OSError as err:
        if fd >= 0:
            os.close(fd)
        log.warning("cannot hold %s at %d us (%s); CPUs may sleep between cycles", _PM_QOS, latency_us, err)
        yield
        return
    applied.append(f"CPU latency {latency_us} us")
    try:
        yield
    finally:
        os.close(fd)


@contextlib.contextmanager
def _mlockall(applied: list[str]) -> Iterator[None]:
    name = ctypes.util.find_library("c")
    libc = ctypes.CDLL(name, use_errno=True) if name else None
    if libc is None or not hasattr(libc, "mlockall") or libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
        errno = ctypes.get_errno()
        log.warning(
            "mlockall not available (%s); pages may fault in the loop", os.strerror(errno) or "no libc"
        )
        yield
        return
    applied.append("mlockall")
    try:
        yield
    finally:
        libc.munlockall()


@contextlib.contextmanager
def _gil_switch(interval_s: float, applied: list[str]) -> Iterator[None]:
    # The busy-wait holds the GIL.  A thread that wants it (a board driver's reader with a frame
    # to decode) gets it only once the holder has run for the switch interval: 5 ms by default,
    # five cycles.  With a short interval the reader runs within it and the frame is ready for
    # the next cycle; with no other thread waiting, the interval costs nothing.
    before = sys.getswitchinterval()
    sys.setswitchinterval(interval_s)
    applied.append(f"GIL switch {interval_s * 1e6:g} us")
    try:
        yield
    finally:
        sys.setswitchinterval(before)


@contextlib.contextmanager
def _no_gc(applied: list[str]) -> Iterator[None]:
    was_enabled = gc.isenabled()
    gc.collect()
    gc.freeze()  # objects alive now are never scanned again
    gc.disable()
    applied.append("gc off")
    try:
        yield
    finally:
        gc.unfreeze()
        if was_enabled:
            gc.enable()
