"""skynav as a ROS 2 node over rmw_zenoh, checked on the loopback: a Zenoh router configured as
rmw_zenohd, skynav's Zenoh session as a client of it (as rviz on another host joins a robot), and
a ROS 2 peer written from rmw_zenoh's design document (tests/ros2_testkit.py) that discovers the
graph from the liveliness tokens, subscribes as rmw_zenoh does and decodes every message type
with rosbags.

Reference values, each from ROS 2 itself:

* ``nav_msgs/msg/Odometry``'s type hash ``RIHS01_3cc97dc7...`` as ROS 2 Jazzy publishes it (the
  value quoted in skynav's issue on ROS 2 support, from a running rmw_zenoh graph);
* ``std_msgs/msg/String``'s ``RIHS01_df668c74...`` and the ``talker``/``listener`` tokens and QoS
  strings: the examples of ros2/rmw_zenoh ``docs/design.md`` ("Topic and Service name mapping",
  "Graph Cache"), captured from ``demo_nodes_cpp``.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from ros2_testkit import (
    Entity,
    Ros2Peer,
    has_advanced_pubsub,
    ros_node_session,
    router_session,
)
from rosbags.typesys import Stores, get_typestore
from skynav.estimates import Degraded, MapEdge, MapNode, NavEstimate, StatusReport
from skynav.outputs import ros2_graph as graph
from skynav.outputs import ros2_messages as msgs
from skynav.outputs.ros2_output import TOPICS, Ros2Output, Ros2Settings
from skynav.outputs.zenoh_output import ZenohOutput
from skynav.outputs.zenoh_session import ZenohSessionConfig
from zenoh_testkit import free_port, vehicle_id, wait_until

ODOMETRY_HASH = "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0"
STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
DOMAIN = 7
NAMESPACE = "/rover1"
UNIX = 1_767_000_000.25


def estimate(i: int = 0, heading_deg: float = 90.0, **kw) -> NavEstimate:
    values = dict(t_mono=100.0 + i * 0.02, heading_rad=math.radians(heading_deg),
                  heading_var_rad2=0.0004, heading_valid=True, x_m=10.0 + i, y_m=-4.0, z_m=0.5,
                  position_var_m2=2.25, position_valid=True, speed_mps=1.2, yaw_rate_rps=0.05,
                  reset_counter=0, degraded=Degraded.NONE, unix_time_s=UNIX + i * 0.02,
                  roll_rad=0.0, pitch_rad=0.0)
    values.update(kw)
    return NavEstimate(**values)


NODES = [MapNode(i, 3.0 * i, 1.0 * i, 0.0, 0.0, i, 0.0) for i in range(4)]
EDGES = [MapEdge(i, i + 1, 3.0, 1.0, 0.0, 0.3) for i in range(3)]
STATUS = StatusReport(t_mono=100.0, degraded=Degraded.NO_SKY | Degraded.RELOCALIZING,
                      mode="navigating", counters={"core_steps": 42, "zenoh_errors": 0})


# ------------------------------------------------------------------ reference values from ROS 2


def test_type_hashes_are_the_ones_ros2_publishes() -> None:
    messages = msgs.Ros2Messages("jazzy")
    assert messages.type_hash("nav_msgs/msg/Odometry") == ODOMETRY_HASH
    assert messages.type_hash("std_msgs/msg/String") == STRING_HASH
    # Kilted's definitions of every type skynav sends are Jazzy's, so are their hashes
    kilted = msgs.Ros2Messages("kilted")
    for ros_type in msgs.MESSAGE_TYPES:
        assert kilted.type_hash(ros_type) == messages.type_hash(ros_type)


def test_keys_and_tokens_match_the_design_document_examples() -> None:
    # docs/design.md: demo_nodes_cpp's talker, domain 2
    assert graph.topic_key(0, "/chatter", "std_msgs/msg/String", STRING_HASH) == (
        "0/chatter/std_msgs::msg::dds_::String_/" + STRING_HASH)
    assert graph.topic_key(0, "/robot1/chatter", "std_msgs/msg/String", STRING_HASH) == (
        "0/robot1/chatter/std_msgs::msg::dds_::String_/" + STRING_HASH)
    zid = "8b20917502ee955ac4476e0266340d5c"
    assert graph.node_token(2, "aac3178e146ba6f1fc6e6a4085e77f21", 0, "", "", "listener") == (
        "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener")
    assert graph.publisher_token(2, zid, 0, 10, "", "", "talker", "/chatter",
                                 "std_msgs/msg/String", STRING_HASH,
                                 graph.QosProfile(depth=7)) == (
        f"@ros2_lv/2/{zid}/0/10/MP/%/%/talker/%chatter/std_msgs::msg::dds_::String_/"
        f"{STRING_HASH}/::,7:,:,:,,")
    # the listener's subscription (depth 10) in the same document
    assert graph.QosProfile(depth=10).keyexpr() == "::,10:,:,:,,"


def test_attachment_layout() -> None:
    gid = bytes(range(16))
    data = graph.attachment(3, 1_700_000_000_123_456_789, gid)
    assert len(data) == 33
    assert int.from_bytes(data[0:8], "little", signed=True) == 3
    assert int.from_bytes(data[8:16], "little", signed=True) == 1_700_000_000_123_456_789
    assert data[16] == 16 and data[17:] == gid


# ------------------------------------------------------------------------------------- frames


def _yaw(q) -> float:
    return math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y * q.y + q.z * q.z))


def test_heading_east_is_enu_yaw_zero_and_north_is_ninety() -> None:
    m = msgs.Ros2Messages()
    east = m.odometry(estimate(heading_deg=90.0), UNIX).pose.pose.orientation
    assert _yaw(east) == pytest.approx(0.0, abs=1e-12)
    north = m.odometry(estimate(heading_deg=0.0), UNIX).pose.pose.orientation
    assert _yaw(north) == pytest.approx(math.pi / 2, abs=1e-12)
    west = m.imu(estimate(heading_deg=270.0), UNIX).orientation
    assert abs(_yaw(west)) == pytest.approx(math.pi, abs=1e-12)
    # NED (north 10, east -4, down 0.5) is ENU (east -4, north 10, up -0.5)
    p = m.odometry(estimate(), UNIX).pose.pose.position
    assert (p.x, p.y, p.z) == (-4.0, 10.0, -0.5)


def _rotate(q: tuple[float, float, float, float], v: np.ndarray) -> np.ndarray:
    x, y, z, w = q
    r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                  [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                  [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
    return r @ v


@pytest.mark.parametrize("heading_deg,roll_deg,pitch_deg",
                         [(30.0, 0.0, 0.0), (200.0, 10.0, -5.0), (315.0, -20.0, 15.0)])
def test_tilted_orientation_points_the_body_axes_where_ned_says(
        heading_deg: float, roll_deg: float, pitch_deg: float) -> None:
    """Independent reference: the FRD body axes rotated to NED by the Z-Y-X matrix of (roll,
    pitch, heading), then written in ENU, must be the FLU axes rotated by the ENU quaternion."""
    h, r, p = (math.radians(a) for a in (heading_deg, roll_deg, pitch_deg))
    rz = np.array([[math.cos(h), -math.sin(h), 0], [math.sin(h), math.cos(h), 0], [0, 0, 1]])
    ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
    rx = np.array([[1, 0, 0], [0, math.cos(r), -math.sin(r)], [0, math.sin(r), math.cos(r)]])
    ned_of_frd = rz @ ry @ rx
    enu_of_ned = np.array([[0, 1, 0], [1, 0, 0], [0, 0, -1]])
    frd_of_flu = np.diag([1, -1, -1])
    expected = enu_of_ned @ ned_of_frd @ frd_of_flu
    q = msgs.enu_orientation(h, r, p)
    for axis in np.eye(3):
        assert _rotate(q, axis) == pytest.approx(expected @ axis, abs=1e-12)


def test_covariances_come_from_the_declared_variances() -> None:
    m = msgs.Ros2Messages()
    odom = m.odometry(estimate(), UNIX)
    cov = np.asarray(odom.pose.covariance).reshape(6, 6)
    assert cov[0, 0] == cov[1, 1] == 2.25
    assert cov[5, 5] == 0.0004
    assert cov[3, 3] == cov[4, 4] == msgs.UNKNOWN_VARIANCE
    assert np.count_nonzero(cov - np.diag(np.diag(cov))) == 0
    imu = m.imu(estimate(), UNIX)
    assert np.asarray(imu.orientation_covariance).reshape(3, 3)[2, 2] == 0.0004
    assert imu.angular_velocity_covariance[0] == -1.0  # "no estimate", per sensor_msgs/Imu


# ------------------------------------------------------------- through a router, on the loopback


@pytest.fixture(scope="module")
def ros_graph():
    """Router (as rmw_zenohd), skynav's output as a client of it, the map published before any
    subscriber exists, then a design-document peer that discovers and subscribes, then five
    estimates and a status."""
    port = free_port()
    router = router_session(port)
    zenoh_out = ZenohOutput(vehicle_id(), ZenohSessionConfig(
        mode="client", connect=(f"tcp/127.0.0.1:{port}",), listen=()))
    zenoh_out.open()
    ros = Ros2Output(Ros2Settings(domain_id=DOMAIN, namespace=NAMESPACE), hardware_id="rover1")
    ros.open(zenoh_out.session)
    ros.publish_map(NODES, EDGES)  # before anyone listens: only the transient-local cache has it
    peer = Ros2Peer(ros_node_session(port), domain_id=DOMAIN)
    entities = peer.wait_graph(lambda es: sum(e.kind == "MP" for e in es) >= len(TOPICS))
    for entity in entities:
        if entity.kind == "MP":
            peer.subscribe(entity)
    time.sleep(1.0)  # the subscriptions reach the router and the client
    for i in range(5):
        ros.publish_estimate(estimate(i))
        time.sleep(0.02)
    ros.publish_status(STATUS)
    wait_until(lambda: all(peer.messages(ros.fully_qualified(leaf)) for leaf in TOPICS)
               and len(peer.messages(ros.fully_qualified("odom"))) >= 5, 5.0)
    yield ros, peer, entities
    peer.close()
    ros.close()
    peer.session.close()
    zenoh_out.close()
    router.close()


def test_graph_shows_the_node_and_every_publisher(ros_graph) -> None:
    ros, _peer, entities = ros_graph
    nodes = [e for e in entities if e.kind == "NN"]
    assert [(n.namespace, n.node_name) for n in nodes] == [(NAMESPACE, "skynav")]
    publishers = {e.topic: e for e in entities if e.kind == "MP"}
    assert set(publishers) == {"/rover1/skynav/odom", "/rover1/skynav/pose",
                               "/rover1/skynav/imu", "/rover1/skynav/map", "/tf", "/diagnostics"}
    store = get_typestore(Stores.ROS2_JAZZY)
    for entity in publishers.values():
        assert entity.node_name == "skynav" and entity.namespace == NAMESPACE
        assert entity.zid == nodes[0].zid and entity.node_id == nodes[0].node_id
        assert entity.type_hash == store.hash_rihs01(entity.ros_type)
    assert publishers["/rover1/skynav/map"].transient_local
    assert not publishers["/rover1/skynav/odom"].transient_local


def test_no_sample_failed_to_decode(ros_graph) -> None:
    _ros, peer, _ = ros_graph
    assert peer.errors == []


def test_attachments_count_from_one_with_one_gid_per_publisher(ros_graph) -> None:
    ros, peer, _ = ros_graph
    odom = peer.messages(ros.fully_qualified("odom"))
    assert [r.sequence for r in odom] == list(range(1, len(odom) + 1))
    assert len({r.gid for r in odom}) == 1
    imu = peer.messages(ros.fully_qualified("imu"))
    assert imu[0].gid != odom[0].gid
    # the source timestamp is the estimate's UTC stamp, as is the header's
    stamp = odom[0].message.header.stamp
    assert odom[0].timestamp_ns == pytest.approx((stamp.sec * 1e9 + stamp.nanosec), abs=1)
    assert stamp.sec + stamp.nanosec * 1e-9 == pytest.approx(UNIX, abs=1e-6)


def test_odometry(ros_graph) -> None:
    ros, peer, _ = ros_graph
    got = [r.message for r in peer.messages(ros.fully_qualified("odom"))]
    assert [m.pose.pose.position.y for m in got][:5] == [10.0, 11.0, 12.0, 13.0, 14.0]
    first = got[0]
    assert first.header.frame_id == "map" and first.child_frame_id == "base_link"
    assert _yaw(first.pose.pose.orientation) == pytest.approx(0.0, abs=1e-12)  # 90 deg true
    assert first.twist.twist.linear.x == 1.2
    assert first.twist.twist.angular.z == -0.05  # clockwise in NED is negative about ENU up


def test_imu(ros_graph) -> None:
    ros, peer, _ = ros_graph
    imu = peer.messages(ros.fully_qualified("imu"))[0].message
    assert imu.header.frame_id == "base_link"
    assert _yaw(imu.orientation) == pytest.approx(0.0, abs=1e-12)
    assert imu.orientation_covariance[8] == 0.0004


def test_pose_with_covariance(ros_graph) -> None:
    ros, peer, _ = ros_graph
    pose = peer.messages(ros.fully_qualified("pose"))[0].message
    assert pose.header.frame_id == "map"
    assert (pose.pose.pose.position.x, pose.pose.pose.position.y) == (-4.0, 10.0)
    assert pose.pose.covariance[0] == 2.25 and pose.pose.covariance[35] == 0.0004


def test_tf(ros_graph) -> None:
    ros, peer, _ = ros_graph
    tf = peer.messages("/tf")[0].message
    (t,) = tf.transforms
    assert (t.header.frame_id, t.child_frame_id) == ("map", "base_link")
    assert (t.transform.translation.x, t.transform.translation.y) == (-4.0, 10.0)


def test_diagnostics(ros_graph) -> None:
    _ros, peer, _ = ros_graph
    (status,) = peer.messages("/diagnostics")[0].message.status
    assert status.level == 1  # WARN: something is degraded
    assert status.hardware_id == "rover1"
    values = {kv.key: kv.value for kv in status.values}
    assert values["mode"] == "navigating"
    assert values["degraded"] == "no_sky relocalizing"
    assert int(values["degraded_bits"]) == int(Degraded.NO_SKY | Degraded.RELOCALIZING)
    assert values["core_steps"] == "42"


@pytest.mark.skipif(not has_advanced_pubsub(),
                    reason="this Zenoh binding has no advanced pub/sub: no transient local")
def test_map_markers_reach_a_late_subscriber(ros_graph) -> None:
    ros, peer, _ = ros_graph
    received = peer.messages(ros.fully_qualified("map"))
    assert len(received) == 1  # published once, before the subscriber existed
    nodes, edges = received[0].message.markers
    assert nodes.type == 7 and edges.type == 5  # SPHERE_LIST, LINE_LIST
    assert [(p.x, p.y) for p in nodes.points] == [(1.0 * i, 3.0 * i) for i in range(4)]
    assert len(edges.points) == 2 * len(EDGES)


def test_invalid_heading_and_position_are_not_sent_as_measurements() -> None:
    """Through a peer-to-peer session pair: nothing but what is valid leaves."""
    port = free_port()
    router = router_session(port)
    zenoh_out = ZenohOutput(vehicle_id(), ZenohSessionConfig(
        mode="client", connect=(f"tcp/127.0.0.1:{port}",), listen=()))
    zenoh_out.open()
    ros = Ros2Output(Ros2Settings(domain_id=DOMAIN + 1))
    ros.open(zenoh_out.session)
    peer = Ros2Peer(ros_node_session(port), domain_id=DOMAIN + 1)
    try:
        entities = peer.wait_graph(lambda es: sum(e.kind == "MP" for e in es) >= len(TOPICS))
        for entity in entities:
            if entity.kind == "MP" and not entity.transient_local:
                peer.subscribe(entity)
        time.sleep(1.0)
        ros.publish_estimate(estimate(heading_valid=False))
        ros.publish_estimate(estimate(position_valid=False))
        assert wait_until(lambda: peer.messages("/skynav/imu") and peer.messages("/tf"), 5.0)
        time.sleep(0.3)
        assert len(peer.messages("/skynav/odom")) == 1
        assert len(peer.messages("/skynav/imu")) == 1
        odom = peer.messages("/skynav/odom")[0].message
        assert odom.pose.covariance[35] == msgs.UNKNOWN_VARIANCE
        assert ros.stats()["skipped"] == 2
    finally:
        peer.close()
        ros.close()
        peer.session.close()
        zenoh_out.close()
        router.close()


def test_closing_withdraws_the_node_from_the_graph() -> None:
    port = free_port()
    router = router_session(port)
    zenoh_out = ZenohOutput(vehicle_id(), ZenohSessionConfig(
        mode="client", connect=(f"tcp/127.0.0.1:{port}",), listen=()))
    zenoh_out.open()
    ros = Ros2Output(Ros2Settings(domain_id=DOMAIN + 2, node_name="nav"))
    ros.open(zenoh_out.session)
    peer = Ros2Peer(ros_node_session(port), domain_id=DOMAIN + 2)
    try:
        seen = peer.wait_graph(lambda es: any(e.kind == "NN" for e in es))
        assert [e.node_name for e in seen if e.kind == "NN"] == ["nav"]
        ros.close()
        left = peer.wait_graph(lambda es: not es)
        assert left == []
    finally:
        peer.session.close()
        zenoh_out.close()
        router.close()


def test_entity_parser_reads_the_design_document_example() -> None:
    """The test peer itself, on the design document's own token."""
    e = Entity.parse("@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/"
                     f"std_msgs::msg::dds_::String_/{STRING_HASH}/::,7:,:,:,,")
    assert (e.topic, e.ros_type, e.node_name, e.transient_local) == (
        "/chatter", "std_msgs/msg/String", "talker", False)


def test_without_advanced_pubsub_the_map_is_still_published(monkeypatch, caplog) -> None:
    """A binding without zenoh-ext's advanced publisher: a plain publisher and a warning."""
    import builtins

    real_import = builtins.__import__

    def no_ext(name, *args, **kwargs):
        if name == "zenoh.ext":
            raise ImportError("no zenoh.ext")
        return real_import(name, *args, **kwargs)

    port = free_port()
    zenoh_out = ZenohOutput(vehicle_id(), ZenohSessionConfig(listen=(f"tcp/127.0.0.1:{port}",)))
    zenoh_out.open()
    monkeypatch.setattr(builtins, "__import__", no_ext)
    ros = Ros2Output(Ros2Settings(domain_id=DOMAIN + 4))
    try:
        ros.open(zenoh_out.session)
        monkeypatch.setattr(builtins, "__import__", real_import)
        assert "not transient-local" in caplog.text
        ros.publish_map(NODES, EDGES)
        assert ros.stats()["map_published"] == 1
    finally:
        monkeypatch.setattr(builtins, "__import__", real_import)
        ros.close()
        zenoh_out.close()


def test_humble_keys_carry_no_type_hash() -> None:
    ros = Ros2Output(Ros2Settings(distro="humble"))
    assert ros.key("odom") == "0/skynav/odom/nav_msgs::msg::dds_::Odometry_/TypeHashNotSupported"


def test_a_peer_with_a_loopback_listener_is_reached_as_rmw_zenoh_nodes_are() -> None:
    """The other way to join rmw_zenohd: a peer that connects to the router and listens on the
    loopback, so the ROS nodes (told of it by gossip) connect to it directly."""
    port = free_port()
    router = router_session(port)
    zenoh_out = ZenohOutput(vehicle_id(), ZenohSessionConfig(
        mode="peer", connect=(f"tcp/127.0.0.1:{port}",), listen=(f"tcp/127.0.0.1:{free_port()}",)))
    zenoh_out.open()
    ros = Ros2Output(Ros2Settings(domain_id=DOMAIN + 3))
    ros.open(zenoh_out.session)
    peer = Ros2Peer(ros_node_session(port), domain_id=DOMAIN + 3)
    try:
        for entity in peer.wait_graph(lambda es: sum(e.kind == "MP" for e in es) >= len(TOPICS)):
            if entity.kind == "MP" and entity.topic == "/skynav/odom":
                peer.subscribe(entity)
        time.sleep(1.0)
        for i in range(3):
            ros.publish_estimate(estimate(i))
        assert wait_until(lambda: len(peer.messages("/skynav/odom")) == 3, 5.0)
        assert peer.errors == []
    finally:
        peer.close()
        ros.close()
        peer.session.close()
        zenoh_out.close()
        router.close()
