"""rmw_zenoh's naming on Zenoh: the data key of a topic, the liveliness tokens that make a node and
its publishers visible to ``ros2 node list`` / ``ros2 topic list``, the compact QoS string and the
33-byte attachment every sample carries.

Followed from ros2/rmw_zenoh ``docs/design.md`` ("Topic and Service name mapping to Zenoh key
expressions", "Graph Cache", "Publishers") and its sources: ``liveliness_utils.cpp``
(``TopicInfo`` strips the topic's slashes at both ends; ``Entity`` joins the token's chunks and
mangles every ``/`` inside a chunk to ``%``; ``qos_to_keyexpr`` leaves a slot empty when it equals
the default of ``qos.cpp``) and ``attachment_helpers.cpp``. Standard library only: this is a
naming convention, not a codec (the CDR payloads come from rosbags, :mod:`.ros2_messages`).
"""

from __future__ import annotations

import hashlib
import re
import struct
from dataclasses import dataclass

ADMIN_SPACE = "@ros2_lv"
GID_BYTES = 16
ATTACHMENT_BYTES = 8 + 8 + 1 + GID_BYTES

# rmw/types.h enum values, as they appear in the QoS string.
RELIABLE, BEST_EFFORT = 1, 2
TRANSIENT_LOCAL, VOLATILE = 1, 2
KEEP_LAST, KEEP_ALL = 1, 2
LIVELINESS_AUTOMATIC = 1

_NAME_CHUNK = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


class Ros2NameError(ValueError):
    """A ROS 2 name (namespace, node, topic, frame) is not valid."""


@dataclass(frozen=True, slots=True)
class QosProfile:
    """The QoS a publisher declares (rmw_qos_profile_t's fields rmw_zenoh encodes). Durations
    are not set by skynav (infinite, rmw_zenoh's default)."""

    reliability: int = RELIABLE
    durability: int = VOLATILE
    history: int = KEEP_LAST
    depth: int = 10

    def keyexpr(self) -> str:
        """rmw_zenoh's compact QoS chunk, e.g. ``::,10:,:,:,,`` for reliable, volatile, keep
        last 10. A slot equal to rmw_zenoh's default (reliable, volatile, keep last, depth 42,
        infinite durations, automatic liveliness) is left empty, as ``qos_to_keyexpr`` does."""

        def slot(value: int, default: int) -> str:
            return "" if value == default else str(value)

        return (f"{slot(self.reliability, RELIABLE)}:{slot(self.durability, VOLATILE)}:"
                f"{slot(self.history, KEEP_LAST)},{slot(self.depth, 42)}:,:,:,,")


def check_namespace(namespace: str) -> str:
    """A node namespace: "" or "/" (none) or ``/a/b``; returns it normalised ("" for none)."""
    ns = namespace.strip()
    if ns in ("", "/"):
        return ""
    if not ns.startswith("/") or ns.endswith("/"):
        raise Ros2NameError(f"namespace {namespace!r} must start with '/' and not end with it")
    for chunk in ns[1:].split("/"):
        if not _NAME_CHUNK.fullmatch(chunk):
            raise Ros2NameError(f"namespace {namespace!r}: {chunk!r} is not a ROS name token")
    return ns


def is_name(name: str) -> bool:
    """Whether ``name`` is one ROS name token (a node name, a frame id)."""
    return bool(_NAME_CHUNK.fullmatch(name))


def check_name(name: str, what: str = "node name") -> str:
    """A node name or frame id: one token of letters, digits and underscores."""
    if not _NAME_CHUNK.fullmatch(name):
        raise Ros2NameError(f"{what} {name!r} must be letters, digits and '_' (not first a digit)")
    return name


def fully_qualified(namespace: str, topic: str) -> str:
    """The fully qualified name of a relative ``topic`` in ``namespace`` (``/ns/topic``); an
    absolute topic (``/diagnostics``, ``/tf``) stays as it is, as in ROS 2's name resolution."""
    if topic.startswith("/"):
        return topic
    return f"{check_namespace(namespace)}/{topic}"


def dds_type_name(ros_type: str) -> str:
    """``nav_msgs/msg/Odometry`` -> ``nav_msgs::msg::dds_::Odometry_`` (the name rmw_zenoh puts
    in keys and tokens)."""
    pkg, kind, name = ros_type.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def topic_key(domain_id: int, fq_topic: str, ros_type: str, type_hash: str) -> str:
    """``<domain_id>/<topic, slashes at both ends stripped>/<dds type>/<RIHS01 hash>``."""
    return f"{domain_id}/{fq_topic.strip('/')}/{dds_type_name(ros_type)}/{type_hash}"


def mangle(name: str) -> str:
    """A name as one key chunk: every ``/`` written ``%``; an empty name is ``%``."""
    return name.replace("/", "%") if name else "%"


def node_token(domain_id: int, zid: str, node_id: int, enclave: str, namespace: str,
               node_name: str) -> str:
    """The node's liveliness key (entity kind ``NN``; the entity id is the node id)."""
    return (f"{ADMIN_SPACE}/{domain_id}/{zid}/{node_id}/{node_id}/NN/{mangle(enclave)}/"
            f"{mangle(namespace)}/{mangle(node_name)}")


def publisher_token(domain_id: int, zid: str, node_id: int, entity_id: int, enclave: str,
                    namespace: str, node_name: str, fq_topic: str, ros_type: str,
                    type_hash: str, qos: QosProfile) -> str:
    """A publisher's liveliness key (entity kind ``MP``) with its topic, type, hash and QoS."""
    return (f"{ADMIN_SPACE}/{domain_id}/{zid}/{node_id}/{entity_id}/MP/{mangle(enclave)}/"
            f"{mangle(namespace)}/{mangle(node_name)}/{mangle(fq_topic)}/"
            f"{dds_type_name(ros_type)}/{type_hash}/{qos.keyexpr()}")


def gid_of(token: str) -> bytes:
    """A publisher's 16-byte GID, derived from its liveliness key as rmw_zenoh does. rmw_zenoh
    hashes the key with XXH3-128; a GID is opaque to every consumer (it only tells publishers
    apart), so BLAKE2b-128 from the standard library serves, rather than a new dependency."""
    return hashlib.blake2b(token.encode(), digest_size=GID_BYTES).digest()


def attachment(sequence: int, source_timestamp_ns: int, gid: bytes) -> bytes:
    """The 33-byte attachment: int64 LE sequence number, int64 LE source timestamp (ns since the
    Unix epoch), one byte GID length (16), the GID."""
    if len(gid) != GID_BYTES:
        raise ValueError(f"a GID is {GID_BYTES} bytes, not {len(gid)}")
    return struct.pack("<qqB", sequence, source_timestamp_ns, GID_BYTES) + gid
