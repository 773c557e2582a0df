"""The ROS 2 message types of a recording: gazeloop's own (``msg/``) and the standard ones.

Standard definitions come from ``rosbags``' ROS 2 type store (the same text rosbag2 writes into
its MCAP files), gazeloop's from the ``.msg`` files beside this module, package
``gazeloop_msgs``.  ``schema_text`` gives the ``ros2msg`` schema of a type as MCAP stores it: the
type's own definition, then every type it uses, each after a line of ``=`` and ``MSG: name``.
"""

from __future__ import annotations

import functools
from importlib import resources

from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

PACKAGE = "gazeloop_msgs"
OWN_TYPES = (
    "Window",
    "FeatureFrame",
    "HeadState",
    "BoardRequest",
    "TargetEstimate",
    "TargetTruth",
    "CycleTiming",
)


def own_definition(name: str) -> str:
    """The text of ``msg/NAME.msg``."""
    return resources.files(__package__).joinpath("msg").joinpath(f"{name}.msg").read_text(encoding="utf-8")


@functools.cache
def typestore() -> Typestore:
    """ROS 2 Jazzy's standard types plus gazeloop's, for serialising and reading recordings."""
    store = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for name in OWN_TYPES:
        types.update(get_types_from_msg(own_definition(name), f"{PACKAGE}/msg/{name}"))
    store.register(types)
    return store


def schema_text(typename: str) -> str:
    """The ``ros2msg`` schema of ``typename`` (e.g. ``sensor_msgs/msg/JointState``), as rosbag2 writes it."""
    text, _ = typestore().generate_msgdef(typename, ros_version=2)
    return text
