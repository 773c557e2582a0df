"""ROS 2 names as rmw_zenoh spells them on Zenoh: data keys, liveliness tokens, attachments.

Everything here follows rmw_zenoh's ``docs/design.md`` (docs/ros2.md says which sections and
what could not be checked without ROS).  In short, for a topic ``/ns/name`` of type
``pkg/msg/Type`` in ROS domain ``D``:

* data key: ``D/ns/name/pkg::msg::dds_::Type_/RIHS01_<sha256 hex>``; a subscriber declares
  exactly this key, so a type hash that differs in one byte means no data;
* liveliness tokens (what ``ros2 node list`` and ``ros2 topic list`` see): the node's
  ``@ros2_lv/D/<zid>/<nid>/<nid>/NN/<enclave>/<namespace>/<node>`` and, per publisher,
  ``@ros2_lv/D/<zid>/<nid>/<id>/MP/<enclave>/<namespace>/<node>/<topic>/<dds type>/<hash>/<qos>``,
  with every ``/`` inside a name written ``%`` (the root namespace and enclave are ``%``);
* an attachment on every sample: int64 sequence number (from 1, per publisher), int64 source
  time (ns since the UNIX epoch), the GID's length (one byte, 16) and the 16-byte GID, all
  little-endian: 33 bytes.  A sample without one is dropped by the subscriber.
"""

from __future__ import annotations

import re
import struct
from dataclasses import dataclass

import xxhash

ADMIN_SPACE = "@ros2_lv"
ATTACHMENT = struct.Struct("<qqB")
GID_BYTES = 16
_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


class RosNameError(ValueError):
    """A namespace, node or topic name that ROS 2 would refuse."""


def check_node_name(name: str) -> str:
    """``name`` if it is a valid ROS 2 node name (letters, digits, underscores; not a digit first)."""
    if not _NAME.fullmatch(name):
        raise RosNameError(f"node name {name!r}: letters, digits and '_' only, not starting with a digit")
    return name


def check_namespace(namespace: str) -> str:
    """``namespace`` as ROS 2 writes it: absolute, no trailing ``/`` (``/`` is the root)."""
    if namespace == "/":
        return namespace
    parts = namespace.split("/")
    if not namespace.startswith("/") or not all(_NAME.fullmatch(p) for p in parts[1:]):
        raise RosNameError(f"namespace {namespace!r}: '/' or '/a/b', each name of letters, digits and '_'")
    return namespace


def qualified_topic(namespace: str, topic: str) -> str:
    """The fully qualified name of the absolute ``topic`` (``/gazeloop/estimate``) under ``namespace``."""
    check_namespace(namespace)
    if not topic.startswith("/") or not all(_NAME.fullmatch(p) for p in topic.split("/")[1:]):
        raise RosNameError(f"topic {topic!r}: an absolute name of letters, digits and '_'")
    return topic if namespace == "/" else namespace + topic


def dds_type_name(typename: str) -> str:
    """``pkg/msg/Type`` as DDS (and rmw_zenoh's keys) spell it: ``pkg::msg::dds_::Type_``."""
    package, kind, name = typename.split("/")
    return f"{package}::{kind}::dds_::{name}_"


def data_key(domain_id: int, topic: str, typename: str, type_hash: str) -> str:
    """The Zenoh key a topic's samples are put on (``topic`` fully qualified)."""
    return f"{domain_id}/{topic.strip('/')}/{dds_type_name(typename)}/{type_hash}"


def _mangle(name: str) -> str:
    return name.replace("/", "%")


@dataclass(frozen=True)
class QoS:
    """The QoS of a publisher, the fields a ROS 2 publisher states (rmw's enum values)."""

    reliable: bool = True
    transient_local: bool = False
    keep_all: bool = False
    depth: int = 10

    def token_chunk(self) -> str:
        """The liveliness token's QoS chunk: ``rel:dur:hist,depth:deadline:lifespan:liveliness``,
        every field equal to rmw_zenoh's default (reliable, volatile, keep last, depth 42,
        infinite durations, automatic liveliness) left empty."""
        reliability = "" if self.reliable else "2"  # RMW_QOS_POLICY_RELIABILITY_BEST_EFFORT
        durability = "1" if self.transient_local else ""  # ..._DURABILITY_TRANSIENT_LOCAL
        history = "2" if self.keep_all else ""  # ..._HISTORY_KEEP_ALL
        depth = "" if self.depth == 42 else str(self.depth)
        return f"{reliability}:{durability}:{history},{depth}:,:,:,,"


@dataclass(frozen=True)
class Node:
    """A ROS 2 node as rmw_zenoh announces it: its session's id and its place in the graph."""

    domain_id: int
    zid: str  # the Zenoh session id, as ``str(session.zid())``
    node_id: int
    namespace: str = "/"
    name: str = "gazeloop"
    enclave: str = "/"

    def _prefix(self, entity_id: int, kind: str) -> str:
        return "/".join(
            (
                ADMIN_SPACE,
                str(self.domain_id),
                self.zid,
                str(self.node_id),
                str(entity_id),
                kind,
                _mangle(self.enclave),
                _mangle(self.namespace),
                self.name,
            )
        )

    def token(self) -> str:
        """The node's liveliness token."""
        return self._prefix(self.node_id, "NN")

    def publisher_token(self, entity_id: int, topic: str, typename: str, type_hash: str, qos: QoS) -> str:
        """A publisher's liveliness token (``topic`` fully qualified)."""
        chunks = (_mangle(topic), dds_type_name(typename), type_hash, qos.token_chunk())
        return "/".join((self._prefix(entity_id, "MP"), *chunks))


def gid(token: str) -> bytes:
    """An entity's 16-byte GID, as rmw_zenoh derives it: the XXH3 128-bit hash of its liveliness
    token, low 64 bits then high 64 bits, each little-endian."""
    value = xxhash.xxh3_128_intdigest(token.encode())
    return struct.pack("<QQ", value & 0xFFFF_FFFF_FFFF_FFFF, value >> 64)


def attachment(sequence_number: int, source_time_ns: int, publisher_gid: bytes) -> bytes:
    """The 33 bytes rmw_zenoh expects with every sample."""
    return ATTACHMENT.pack(sequence_number, source_time_ns, GID_BYTES) + publisher_gid
