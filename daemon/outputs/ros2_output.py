"""The ROS 2 output: skynav as a ROS 2 node over rmw_zenoh, on the daemon's own Zenoh session, with
no ROS 2 installed on the rover.

On :meth:`Ros2Output.open` it declares, on the given session, the node's liveliness token and,
for each topic, a publisher on rmw_zenoh's data key and its ``MP`` token (:mod:`.ros2_graph`),
so that ``ros2 node list``, ``ros2 topic list``, ``echo`` and ``hz`` on a machine running
rmw_zenoh see them. Every sample is CDR (:mod:`.ros2_messages`) with rmw_zenoh's 33-byte
attachment. A transient-local topic (the map) is a zenoh-ext advanced publisher with a cache of
``depth`` samples and publisher detection, as rmw_zenoh declares it (``rmw_publisher_data.cpp``),
so that a late subscriber (rviz opened later) gets the map.

Topics (relative names resolve under ``namespace``):

============================  ======================================  =========================
topic                         type                                    QoS
============================  ======================================  =========================
``skynav/odom``               nav_msgs/Odometry (50 Hz)               reliable, volatile, 10
``skynav/pose``               geometry_msgs/PoseWithCovarianceStamped reliable, volatile, 10
``skynav/imu``                sensor_msgs/Imu (orientation only)      reliable, volatile, 10
``/tf``                       tf2_msgs/TFMessage (world -> body)      reliable, volatile, 100
``/diagnostics``              diagnostic_msgs/DiagnosticArray (1 Hz)  reliable, volatile, 10
``skynav/map``                visualization_msgs/MarkerArray          reliable, transient local, 1
============================  ======================================  =========================

An estimate whose position is invalid sends no odometry, pose or tf; one whose heading is invalid
sends no Imu (and the pose's yaw variance says unknown): a ROS consumer cannot see skynav's
validity flag, so an invalid value must not look like a measurement.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import zenoh
from skynav.estimates import MapEdge, MapNode, NavEstimate, StatusReport
from skynav.outputs import ros2_graph as graph
from skynav.outputs import ros2_messages as msgs
from skynav.outputs.ros2_graph import QosProfile

log = logging.getLogger(__name__)

ODOM, POSE, IMU, TF, DIAGNOSTICS, MAP = "odom", "pose", "imu", "tf", "diagnostics", "map"
_MISS_HEARTBEAT_S = 0.5  # rmw_publisher_data.cpp's SAMPLE_MISS_DETECTION_HEARTBEAT_PERIOD


@dataclass(frozen=True, slots=True)
class TopicSpec:
    name: str  # ROS 2 topic name, relative to the namespace or absolute
    ros_type: str
    qos: QosProfile
    fixed_rate: bool = False


TOPICS: dict[str, TopicSpec] = {
    ODOM: TopicSpec("skynav/odom", msgs.ODOMETRY, QosProfile(depth=10), True),
    POSE: TopicSpec("skynav/pose", msgs.POSE, QosProfile(depth=10), True),
    IMU: TopicSpec("skynav/imu", msgs.IMU, QosProfile(depth=10), True),
    TF: TopicSpec("/tf", msgs.TF, QosProfile(depth=100), True),
    DIAGNOSTICS: TopicSpec("/diagnostics", msgs.DIAGNOSTICS, QosProfile(depth=10)),
    MAP: TopicSpec("skynav/map", msgs.MARKERS,
                   QosProfile(durability=graph.TRANSIENT_LOCAL, depth=1)),
}


class Ros2OutputError(RuntimeError):
    """The ROS 2 output cannot be set up (bad names) or declared on the session."""


@dataclass(frozen=True, slots=True)
class Ros2Settings:
    """The ``[ros2]`` section, typed: ROS domain, node name and namespace, frame ids, whether to
    publish ``/tf`` and which distribution's message definitions (type hashes) to use."""

    domain_id: int = 0
    namespace: str = ""
    node_name: str = "skynav"
    frames: msgs.Frames = field(default_factory=msgs.Frames)
    publish_tf: bool = True
    distro: str = "jazzy"

    def __post_init__(self) -> None:
        try:
            object.__setattr__(self, "namespace", graph.check_namespace(self.namespace))
            graph.check_name(self.node_name)
            graph.check_name(self.frames.world, "frame id")
            graph.check_name(self.frames.body, "frame id")
        except graph.Ros2NameError as exc:
            raise Ros2OutputError(str(exc)) from None
        if not (isinstance(self.domain_id, int) and 0 <= self.domain_id <= 232):
            raise Ros2OutputError(f"domain_id = {self.domain_id!r} must be 0 to 232")
        if self.distro not in msgs.DISTRIBUTIONS:
            raise Ros2OutputError(f"distro = {self.distro!r}: one of "
                                  f"{', '.join(msgs.DISTRIBUTIONS)}")


class _Publisher:
    """One ROS 2 publisher: the Zenoh (advanced) publisher, its token, GID and sequence."""

    def __init__(self, spec: TopicSpec, key: str, token_key: str, publisher: Any,
                 token: Any) -> None:
        self.spec = spec
        self.key = key
        self.token_key = token_key
        self.publisher = publisher
        self.token = token
        self.gid = graph.gid_of(token_key)
        self.sequence = 0  # rmw_zenoh's first sample is number 1
        self.lock = threading.Lock()  # the map is put from the core's thread, the rest on the loop
        self.published = 0
        self.errors = 0

    def put(self, payload: bytes, stamp_ns: int) -> bool:
        with self.lock:
            self.sequence += 1
            attachment = graph.attachment(self.sequence, stamp_ns, self.gid)
            try:
                self.publisher.put(payload, attachment=attachment)
            except zenoh.ZError as exc:
                self.errors += 1
                if self.errors == 1:
                    log.warning("ros2: put on %s failed: %s (counting the rest)",
                                self.spec.name, exc)
                return False
            self.published += 1
            return True


class Ros2Output:
    """skynav's ROS 2 node on a Zenoh session (see the module docstring).

    ``clock`` gives the stamp (Unix s) of what carries no UTC of its own (an estimate whose
    ``unix_time_s`` is NaN, the status, the map): ROS compares stamps with its system clock.
    """

    def __init__(self, settings: Ros2Settings | None = None, *, hardware_id: str = "skynav",
                 clock: Callable[[], float] = time.time) -> None:
        self.settings = settings or Ros2Settings()
        self.messages = msgs.Ros2Messages(self.settings.distro, self.settings.frames,
                                          hardware_id)
        self._clock = clock
        self._publishers: dict[str, _Publisher] = {}
        self._node_token: Any = None
        self.zid = ""
        self.node_token_key = ""
        self.skipped = 0  # estimates whose invalid parts were not sent

    @property
    def is_open(self) -> bool:
        return self._node_token is not None

    def fully_qualified(self, leaf: str) -> str:
        return graph.fully_qualified(self.settings.namespace, TOPICS[leaf].name)

    def key(self, leaf: str) -> str:
        """The data key of topic ``leaf`` (e.g. ``0/skynav/odom/nav_msgs::msg::dds_::...``)."""
        spec = TOPICS[leaf]
        return graph.topic_key(self.settings.domain_id, self.fully_qualified(leaf),
                               spec.ros_type, self.messages.type_hash(spec.ros_type))

    def open(self, session: zenoh.Session) -> None:
        """Declare the node, its publishers and their tokens on ``session`` (already open)."""
        if self.is_open:
            raise Ros2OutputError("the ROS 2 output is already open")
        s = self.settings
        self.zid = str(session.zid())
        node_id = 0
        self.node_token_key = graph.node_token(s.domain_id, self.zid, node_id, "", s.namespace,
                                               s.node_name)
        try:
            node_token = session.liveliness().declare_token(self.node_token_key)
            for entity_id, leaf in enumerate(TOPICS, start=1):
                if leaf == TF and not s.publish_tf:
                    continue
                self._publishers[leaf] = self._declare(session, leaf, node_id, entity_id)
        except zenoh.ZError as exc:
            self._undeclare()
            raise Ros2OutputError(f"cannot declare the ROS 2 entities: {exc}") from exc
        self._node_token = node_token
        log.info("ros2 output open: node %s/%s, domain %d, %d topics (rmw_zenoh keys)",
                 s.namespace, s.node_name, s.domain_id, len(self._publishers))

    def _declare(self, session: zenoh.Session, leaf: str, node_id: int,
                 entity_id: int) -> _Publisher:
        s, spec = self.settings, TOPICS[leaf]
        type_hash = self.messages.type_hash(spec.ros_type)
        key = self.key(leaf)
        token_key = graph.publisher_token(s.domain_id, self.zid, node_id, entity_id, "",
                                          s.namespace, s.node_name, self.fully_qualified(leaf),
                                          spec.ros_type, type_hash, spec.qos)
        # reliable is Zenoh's default reliability (not passed: older bindings lack the option)
        qos: dict[str, Any] = {"congestion_control": zenoh.CongestionControl.DROP}
        if spec.fixed_rate:
            qos["express"] = True
        publisher: Any
        if spec.qos.durability == graph.TRANSIENT_LOCAL:
            publisher = _advanced_publisher(session, key, spec.qos.depth, qos)
        else:
            publisher = session.declare_publisher(key, **qos)
        token = session.liveliness().declare_token(token_key)
        return _Publisher(spec, key, token_key, publisher, token)

    def _undeclare(self) -> None:
        entities = [p.token for p in self._publishers.values()]
        entities += [p.publisher for p in self._publishers.values()]
        if self._node_token is not None:
            entities.append(self._node_token)
        self._publishers = {}
        self._node_token = None
        for entity in entities:
            try:
                entity.undeclare()
            except zenoh.ZError as exc:  # a closed session took it already
                log.debug("ros2: undeclare failed: %s", exc)

    def close(self) -> None:
        """Undeclare the tokens (ROS tools see the node leave) and the publishers. Idempotent;
        the session is its owner's to close."""
        if self.is_open:
            self._undeclare()
            log.info("ros2 output closed")

    # ------------------------------------------------------------------------------ publish

    def _send(self, leaf: str, message: Any, stamp_s: float) -> None:
        publisher = self._publishers.get(leaf)
        if publisher is None:
            return
        payload = self.messages.serialize(message, publisher.spec.ros_type)
        publisher.put(payload, int(stamp_s * 1e9))

    def publish_estimate(self, est: NavEstimate) -> None:
        """Odometry, pose and tf (with a valid position), Imu (with a valid heading)."""
        if not self.is_open:
            raise Ros2OutputError("the ROS 2 output is not open")
        stamp = est.unix_time_s if math.isfinite(est.unix_time_s) else self._clock()
        if est.position_valid:
            self._send(ODOM, self.messages.odometry(est, stamp), stamp)
            self._send(POSE, self.messages.pose(est, stamp), stamp)
            self._send(TF, self.messages.tf(est, stamp), stamp)
        if est.heading_valid:
            self._send(IMU, self.messages.imu(est, stamp), stamp)
        if not (est.position_valid and est.heading_valid):
            self.skipped += 1

    def publish_status(self, status: StatusReport) -> None:
        if self.is_open:
            stamp = self._clock()
            self._send(DIAGNOSTICS, self.messages.diagnostics(status, stamp), stamp)

    def publish_map(self, nodes: Sequence[MapNode], edges: Sequence[MapEdge]) -> None:
        """The whole map as markers (kept by the transient-local cache for late subscribers)."""
        if self.is_open:
            stamp = self._clock()
            self._send(MAP, self.messages.markers(nodes, edges, stamp), stamp)

    def stats(self) -> dict[str, int]:
        out = {f"{leaf}_published": p.published for leaf, p in self._publishers.items()}
        out["errors"] = sum(p.errors for p in self._publishers.values())
        out["skipped"] = self.skipped
        return out


def _advanced_publisher(session: zenoh.Session, key: str, depth: int,
                        qos: dict[str, Any]) -> Any:
    """A zenoh-ext advanced publisher with a cache of ``depth`` samples and publisher detection
    (what rmw_zenoh declares for TRANSIENT_LOCAL). Zenoh before 1.1 has none: a plain publisher
    then, and a late subscriber waits for the next map update."""
    ext: Any
    try:
        import zenoh.ext as ext
    except ImportError:
        ext = None
    declare = getattr(ext, "declare_advanced_publisher", None)
    if declare is None:
        log.warning("ros2: this Zenoh has no advanced publisher (zenoh-ext, 1.1+); %s is not "
                    "transient-local", key)
        return session.declare_publisher(key, **qos)
    # Reliable + transient local: rmw_zenoh adds sample-miss detection with a sporadic heartbeat
    # (500 ms), which also sequences the cache by number (no Zenoh timestamping needed).
    try:
        miss = ext.MissDetectionConfig(sporadic_heartbeat=_MISS_HEARTBEAT_S)
    except TypeError:  # a binding without the sporadic heartbeat: the periodic one
        miss = ext.MissDetectionConfig(heartbeat=_MISS_HEARTBEAT_S)
    return declare(session, key, cache=ext.CacheConfig(max_samples=depth),
                   sample_miss_detection=miss, publisher_detection=True, **qos)
