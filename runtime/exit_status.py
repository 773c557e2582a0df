"""The exit status of every gazeloop command, and the one line an error prints.

===========  ====================================================================================
status       meaning
===========  ====================================================================================
0            success
1            a device failed or the result failed its checks: nothing answers at a well-formed
             address (not plugged in, port closed, node silent), no answer in time, a fault, a
             lost link; a conformance clause failed; a calibration was refused; a run whose
             answer is not trustworthy
2            the input can never work: a malformed file, an unknown key, a value out of range,
             a bad argument, an address that cannot be a device (unknown scheme or option, a
             path that is not a serial port: a regular file, a directory, /dev/null)
128 + N      stopped by signal N (``runtime.stop``): 129 SIGHUP, 130 SIGINT, 143 SIGTERM
===========  ====================================================================================

The README carries the same table.
"""

from __future__ import annotations

from collections.abc import Callable

from drivers.errors import BackendUnavailableError, ConfigurationError, GazeloopError
from runtime.stop import StopRequested, print_to_stderr

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_BAD_INPUT = 2


def status_of(err: GazeloopError) -> int:
    """2 for input that can never work, 1 for a device or a result that failed."""
    return EXIT_BAD_INPUT if isinstance(err, ConfigurationError | BackendUnavailableError) else EXIT_FAILED


def one_line(text: str) -> str:
    """``text`` with its whitespace runs (newlines included) folded to single spaces."""
    return " ".join(text.split())


def report_errors(prog: str, command: Callable[[], int]) -> int:
    """Run ``command``; print an error it raises as one line ``PROG: error: ...`` on stderr and
    return its status from the table above (``StopRequested``: the signal's)."""
    try:
        return command()
    except StopRequested as stopped:
        print_to_stderr(f"{prog}: stopped by {stopped.signal.name}")
        return stopped.exit_status
    except GazeloopError as err:
        print_to_stderr(f"{prog}: error: {one_line(str(err))}")
        return status_of(err)
