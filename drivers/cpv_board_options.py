"""The ``?key=value`` options a CPV board's address gives its driver (``drivers.cpv_board``).

``BoardOptions.from_address`` parses them, with the rig's ``tracking.self_window`` from the context,
into what the driver asks of the board (frame rate, threshold, dilation, self-window mode, windows,
reply timeout); what the board can do is checked later, against its CAPABILITIES.  A malformed or
unknown option is a one-line ``ConfigurationError`` naming the address.  Nothing is opened.
"""

from __future__ import annotations

from dataclasses import dataclass

from drivers.cpv_link import BOARD_OPTIONS
from drivers.errors import ConfigurationError
from drivers.registry import DeviceAddress, DeviceContext
from firmware_protocol import SELF_WINDOW_MODE_NAMES, SelfWindowMode

ANSWER_TIMEOUT_S = 0.1
"""C8.2: a HELLO, CONFIGURE, START or STOP unanswered this long is resent."""


@dataclass(frozen=True)
class BoardOptions:
    """What the driver asks of the board: from the address's ``?key=value`` options and the rig.

    Address options: ``rate`` (Hz; default ``1 / period`` capped at the
    board's maximum), ``threshold`` (grey level, default 128), ``dilation`` (px, default 2;
    a simulated board's defaults are its simulator's, given by its backend), ``mode``
    (``none``, ``2d``, ``3d``; default the rig's ``tracking.self_window`` when that is none or 3d,
    else 2d if the board has it, else none; with a 3d rig only 3d is accepted),
    ``windows`` (``x0,y0,x1,y1;...``; default the whole sensor), ``reply_timeout``
    (s per HELLO/command attempt, default 0.1 per C8.2).  A ``serial://`` address also
    takes ``baud`` (``drivers.cpv_link``) and, when its target is a pyserial URL
    (``serial://socket://...``), that URL's own options; any other option is refused.
    """

    frame_rate_hz: int | None = None
    threshold: int = 128
    dilation_px: int = 2
    mode: SelfWindowMode | None = None
    windows: tuple[tuple[int, int, int, int], ...] | None = None
    answer_timeout_s: float = ANSWER_TIMEOUT_S

    @classmethod
    def from_address(
        cls,
        address: DeviceAddress,
        context: DeviceContext | None = None,
        *,
        threshold: int = 128,
        dilation: int = 2,
    ) -> BoardOptions:
        """Parse the options (``threshold`` and ``dilation``: the defaults when the address sets
        none); ``ConfigurationError`` naming the address if one is malformed."""
        opts = address.options
        _check_option_names(address)

        # The rig's tracking.self_window; "2d" (the default) keeps "2d if the board has it, else none".
        rig_mode = getattr(context, "self_window", "2d")
        mode: SelfWindowMode | None = None if rig_mode == "2d" else SELF_WINDOW_MODE_NAMES[rig_mode]
        if "mode" in opts:
            try:
                mode = SELF_WINDOW_MODE_NAMES[opts["mode"].lower()]
            except KeyError:
                raise ConfigurationError(f"{address.text!r}: mode must be none, 2d or 3d") from None
            if rig_mode == "3d" and mode != SelfWindowMode.MODE_3D:
                raise ConfigurationError(
                    f"{address.text!r}: mode={opts['mode']} but the rig's tracking.self_window is 3d"
                )
        windows = None
        if "windows" in opts:
            try:
                windows = tuple(
                    tuple(int(v) for v in part.split(",")) for part in opts["windows"].split(";") if part
                )
                if not windows or any(len(w) != 4 for w in windows):
                    raise ValueError
            except ValueError:
                raise ConfigurationError(f"{address.text!r}: windows must be x0,y0,x1,y1[;...]") from None
        timeout = ANSWER_TIMEOUT_S
        if "reply_timeout" in opts:
            try:
                timeout = float(opts["reply_timeout"])
                if not 0 < timeout <= 10:
                    raise ValueError
            except ValueError:
                raise ConfigurationError(f"{address.text!r}: reply_timeout must be in (0, 10] s") from None
        return cls(
            frame_rate_hz=address.integer_option("rate", None, 1, 0xFFFF),
            threshold=address.integer_option("threshold", threshold, 0, 255) or 0,
            dilation_px=address.integer_option("dilation", dilation, 0, 255) or 0,
            mode=mode,
            windows=windows,  # type: ignore[arg-type]
            answer_timeout_s=timeout,
        )


def _check_option_names(address: DeviceAddress) -> None:
    """Refuse an option that neither the driver, the link nor a pyserial URL handler takes."""
    if address.scheme == "serial" and "://" in address.target:
        return  # a pyserial URL: its handler parses the options the link does not take
    known = BOARD_OPTIONS if address.scheme == "serial" else BOARD_OPTIONS - {"baud"}
    unknown = sorted(set(address.options) - known)
    if unknown:
        raise ConfigurationError(
            f"{address.text!r}: unknown option {', '.join(unknown)} (known: {', '.join(sorted(known))})"
        )
