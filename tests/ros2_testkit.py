"""A ROS 2 (rmw_zenoh) peer written from ros2/rmw_zenoh's ``docs/design.md`` alone, not from
skynav's code: it stands in for ``ros2 topic echo`` on a machine running rmw_zenoh, and a Zenoh
router configured as rmw_zenohd's default router configuration (``DEFAULT_RMW_ZENOH_ROUTER_CONFIG
.json5``: router mode, gossip scouting on, multicast off, no failover brokering between peers).

From the design document:

* graph: liveliness tokens under ``@ros2_lv/<domain_id>/...``; the chunks are ``<session_id>/
  <node_id>/<entity_id>/<entity_kind>/<mangled_enclave>/<mangled_namespace>/<node_name>`` and,
  for a publisher (``MP``), ``<mangled_qualified_name>/<type_name>/<type_hash>/<qos>``; a mangled
  name has each ``/`` replaced by ``%``;
* data: ``<domain_id>/<fully_qualified_name>/<type_name>/<type_hash>``; the payload is CDR; the
  attachment is 8 bytes sequence number (int64 LE), 8 bytes timestamp (ns since the Unix epoch,
  int64 LE), 1 byte GID length (16), 16 bytes GID;
* TRANSIENT_LOCAL: an advanced subscriber that queries the publishers' caches (late joiners).

Messages are decoded with rosbags' typestore (a second implementation of CDR, not ours).
"""

from __future__ import annotations

import json
import struct
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import zenoh
from rosbags.typesys import Stores, get_typestore


def router_session(port: int) -> zenoh.Session:
    """A Zenoh router on ``tcp/127.0.0.1:port`` configured as rmw_zenohd's default."""
    conf = {
        "mode": "router",
        "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": True}},
        "routing": {"router": {"peers_failover_brokering": False}},
    }
    return zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))


def ros_node_session(port: int) -> zenoh.Session:
    """A session configured as rmw_zenoh's default node session: peer, connect to the router,
    listen on the loopback on a port the OS picks, gossip on, multicast off."""
    conf = {
        "mode": "peer",
        "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
        "listen": {"endpoints": ["tcp/127.0.0.1:0"]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": True}},
    }
    return zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))


def has_advanced_pubsub() -> bool:
    """Whether this Zenoh binding has zenoh-ext's advanced publisher and subscriber."""
    try:
        import zenoh.ext
    except ImportError:
        return False
    return hasattr(zenoh.ext, "declare_advanced_subscriber")


def demangle(chunk: str) -> str:
    return "" if chunk == "%" else chunk.replace("%", "/")


@dataclass
class Entity:
    """One liveliness token, split as the design document describes it."""

    kind: str
    zid: str
    node_id: str
    entity_id: str
    enclave: str
    namespace: str
    node_name: str
    topic: str = ""
    type_name: str = ""
    type_hash: str = ""
    qos: str = ""

    @classmethod
    def parse(cls, key: str) -> Entity:
        chunks = key.split("/")
        assert chunks[0] == "@ros2_lv", key
        entity = cls(kind=chunks[5], zid=chunks[2], node_id=chunks[3], entity_id=chunks[4],
                     enclave=demangle(chunks[6]), namespace=demangle(chunks[7]),
                     node_name=chunks[8])
        if len(chunks) > 9:
            entity.topic, entity.type_name = demangle(chunks[9]), chunks[10]
            entity.type_hash, entity.qos = chunks[11], chunks[12]
        return entity

    @property
    def ros_type(self) -> str:
        """``pkg::msg::dds_::Name_`` -> ``pkg/msg/Name``."""
        pkg, kind, _dds, name = self.type_name.split("::")
        return f"{pkg}/{kind}/{name.removesuffix('_')}"

    @property
    def transient_local(self) -> bool:
        # qos chunk: reliability:durability:history,depth:...; durability 1 = TRANSIENT_LOCAL
        return self.qos.split(":")[1] == "1"


@dataclass
class Received:
    key: str
    message: Any
    sequence: int
    timestamp_ns: int
    gid: bytes
    payload: bytes


@dataclass
class Ros2Peer:
    """Discovers a ROS 2 graph and subscribes to every published topic of a domain."""

    session: zenoh.Session
    domain_id: int = 0
    store: Any = field(default_factory=lambda: get_typestore(Stores.ROS2_JAZZY))
    received: dict[str, list[Received]] = field(default_factory=dict)
    errors: list[str] = field(default_factory=list)
    _lock: threading.Lock = field(default_factory=threading.Lock)
    _subscribers: list[Any] = field(default_factory=list)

    def graph(self, timeout_s: float = 2.0) -> list[Entity]:
        """Every entity of the domain, from a liveliness query (as ``ros2 node list`` starts)."""
        replies = self.session.liveliness().get(f"@ros2_lv/{self.domain_id}/**",
                                                timeout=timeout_s)
        return [Entity.parse(str(reply.ok.key_expr)) for reply in replies if reply.ok]

    def wait_graph(self, predicate, timeout_s: float = 5.0) -> list[Entity]:
        deadline = time.monotonic() + timeout_s
        entities = self.graph()
        while not predicate(entities) and time.monotonic() < deadline:
            time.sleep(0.1)
            entities = self.graph()
        return entities

    def subscribe(self, entity: Entity) -> str:
        """Subscribe to a publisher's topic; returns the data key."""
        key = (f"{self.domain_id}/{entity.topic.strip('/')}/{entity.type_name}/"
               f"{entity.type_hash}")
        ros_type = entity.ros_type

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                attachment = sample.attachment.to_bytes()
                assert len(attachment) == 33, len(attachment)
                sequence, stamp, gid_len = struct.unpack_from("<qqB", attachment)
                assert gid_len == 16
                payload = sample.payload.to_bytes()
                message = self.store.deserialize_cdr(payload, ros_type)
                item = Received(str(sample.key_expr), message, sequence, stamp,
                                attachment[17:], payload)
            except Exception as exc:  # noqa: BLE001 - reported by the test
                with self._lock:
                    self.errors.append(f"{entity.topic}: {exc!r}")
                return
            with self._lock:
                self.received.setdefault(entity.topic, []).append(item)

        if entity.transient_local and has_advanced_pubsub():
            import zenoh.ext

            sub = zenoh.ext.declare_advanced_subscriber(
                self.session, key, on_sample,
                history=zenoh.ext.HistoryConfig(detect_late_publishers=True))
        else:
            sub = self.session.declare_subscriber(key, on_sample)
        self._subscribers.append(sub)
        return key

    def messages(self, topic: str) -> list[Received]:
        with self._lock:
            return list(self.received.get(topic, []))

    def close(self) -> None:
        for sub in self._subscribers:
            sub.undeclare()
        self._subscribers = []
