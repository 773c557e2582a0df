"""MASK_UPDATE's fields to and from the wedge they describe: one spelling of its field names.

A wedge is given as plain numbers in the order of ``drivers.types.EpipolarMask`` (``epipole``,
``line1``, ``line2``, ``dilation_px``), so a host with such a mask writes
``mask_update_fields(window, first_frame, *mask)`` and a device rebuilds it with
``EpipolarMask(*mask_update_wedge(msg))``; this module itself imports nothing of gazeloop.
"""

from __future__ import annotations

from typing import Any, Protocol

Line = tuple[float, float, float]
"""``(a, b, c)`` of the line ``a u + b v + c = 0`` in the board's pixel coordinates."""


class _Fields(Protocol):
    def __getitem__(self, name: str, /) -> Any: ...


def mask_update_fields(
    window: int,
    applies_from_frame: int,
    epipole: tuple[float, float],
    line1: Line,
    line2: Line,
    dilation_px: int,
) -> dict[str, Any]:
    """The fields of a MASK_UPDATE for ``window`` from frame ``applies_from_frame`` on: the wedge at
    ``epipole`` between ``line1`` and ``line2``, each moved ``dilation_px`` outward.  Values are
    passed through unchecked: ``message("MASK_UPDATE", **fields)`` checks them."""
    (a1, b1, c1), (a2, b2, c2) = line1, line2
    return {
        "window": window,
        "applies_from_frame": applies_from_frame,
        "epipole_u": epipole[0],
        "epipole_v": epipole[1],
        "line1_a": a1,
        "line1_b": b1,
        "line1_c": c1,
        "line2_a": a2,
        "line2_b": b2,
        "line2_c": c2,
        "dilation_px": dilation_px,
    }


def mask_update_wedge(fields: _Fields) -> tuple[tuple[float, float], Line, Line, int]:
    """The wedge a MASK_UPDATE's ``fields`` (a ``Message`` or a mapping) describe:
    ``(epipole, line1, line2, dilation_px)``, the inverse of ``mask_update_fields``."""
    return (
        (fields["epipole_u"], fields["epipole_v"]),
        (fields["line1_a"], fields["line1_b"], fields["line1_c"]),
        (fields["line2_a"], fields["line2_b"], fields["line2_c"]),
        fields["dilation_px"],
    )
