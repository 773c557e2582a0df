"""A vision board that sees a still disc at the image centre: an example backend plugin.

This module is what the entry point loads: only the declaration, so listing or checking a rig
imports nothing else.  The board itself is in ``gazeloop_testcard.board``.
"""

from drivers.registry import BackendSpec

SPEC = BackendSpec(
    module="gazeloop_testcard.board",
    factory="open_testcard",
    check="check_testcard",
    summary="a still disc at the image centre, one frame a cycle (an example plugin)",
)
