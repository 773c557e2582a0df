"""The mock rig's geometry: its cameras and where its two heads stand.

One copy for both layers that need it: ``runtime.config`` builds the embedded mock rig's views
(and the camera settings' defaults) from it, and the simulated firmware (``sim_backends``, which
may not import ``runtime``) renders that rig from it.

Both heads stand ``MOCK_HALF_BASELINE_M`` either side of the rig origin on the x axis, looking
along +z, each camera at its head's origin (no hand-eye offset).
"""

from __future__ import annotations

from collections.abc import Mapping

from drivers.geometry import CameraIntrinsics, HeadMount, Pose

#: every mock camera: 200 px focal length, the principal point at the centre of a 128 x 128 sensor
MOCK_INTRINSICS = CameraIntrinsics(200.0, 200.0, 63.5, 63.5, 0.0, 128, 128)

#: half the distance between the two heads' bases, m
MOCK_HALF_BASELINE_M = 0.05

#: each view's head base origin in the rig frame (m), left then right
MOCK_BASE_POSITIONS_M: Mapping[str, tuple[float, float, float]] = {
    "left": (-MOCK_HALF_BASELINE_M, 0.0, 0.0),
    "right": (MOCK_HALF_BASELINE_M, 0.0, 0.0),
}

#: each view's mount: its base at ``MOCK_BASE_POSITIONS_M``, unrotated; the camera at the head's origin
MOCK_MOUNTS: Mapping[str, HeadMount] = {
    name: HeadMount(Pose.from_euler(position, (0.0, 0.0, 0.0)), Pose.identity())
    for name, position in MOCK_BASE_POSITIONS_M.items()
}
