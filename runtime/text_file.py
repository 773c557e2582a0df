"""Reading a text file the user named (a rig file, a calibration file, a calibration input)."""

from __future__ import annotations

from pathlib import Path

from drivers.errors import ConfigurationError


def read_text_file(path: str | Path, what: str) -> str:
    """The UTF-8 text of ``path``; a missing or unreadable file is a one-line ``ConfigurationError``
    that starts with the path and names it a ``what`` file (``"rig"``, ``"calibration"``...)."""
    try:
        return Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigurationError(f"{path}: no such {what} file") from None
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigurationError(f"{path}: cannot read {what} file ({err})") from None
