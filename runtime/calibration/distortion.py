"""The lens distortion models an intrinsics calibration can fit, by name (light: no OpenCV).

``runtime.calibration.intrinsics`` maps each name to OpenCV's flags; the command line offers
the names (``runtime.calibration.cli_arguments``).
"""

DISTORTION_MODEL_NAMES = ("none", "k1", "k1k2", "k1k2p1p2", "k1k2p1p2k3")
"""From no distortion to three radial and two tangential terms, in the order they are added."""
DEFAULT_DISTORTION = "k1k2"
"""Two radial terms, no tangential: what a lab lens needs without over-fitting."""
