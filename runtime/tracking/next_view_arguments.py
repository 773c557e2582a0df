"""The arguments of ``gazeloop next-view`` (``add_next_view_parser``), apart from the command.

Defining the parser loads neither the estimator's compiled kernels nor the simulator: every
``gazeloop`` command builds the whole parser before it runs one command, and the command
itself (``runtime.tracking.next_view_cli``) loads them only when ``next-view`` runs.
"""

from __future__ import annotations

import argparse
from typing import Any

from runtime.cli_types import non_negative_float, positive_float, seed


def add_next_view_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``next-view`` command to ``subparsers`` (``ArgumentParser.add_subparsers()``'s result)."""
    parser = subparsers.add_parser(
        "next-view", help="rank head poses by the predicted 3-sigma error-ellipsoid volume (mock rig)"
    )
    parser.add_argument(
        "--mock", action="store_true", required=True, help="the embedded mock rig (the only source for now)"
    )
    parser.add_argument("--seed", type=seed, default=0, help="seed of the frames' pixel noise (0)")
    parser.add_argument(
        "--noise-free", action="store_true", help="estimate from noise-free frames (the noise model stays)"
    )
    parser.add_argument("--grid-deg", type=positive_float, default=2.0, metavar="STEP", help="grid step (2)")
    parser.add_argument(
        "--span-deg", type=non_negative_float, default=10.0, metavar="SPAN", help="grid half-width (10)"
    )
    parser.add_argument(
        "--move",
        choices=("both", "each"),
        default="both",
        help="both heads to every pair of grid poses, or each head alone (both)",
    )
    return parser
