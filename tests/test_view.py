"""The live view, watched by a client written from the Foxglove WebSocket protocol
(foxglove/ws-protocol, ``docs/spec.md``): subprotocol ``foxglove.websocket.v1`` (foxglove-sdk
selects ``foxglove.sdk.v1`` for the same messages); the server sends
``serverInfo`` and ``advertise`` (channels with topic, encoding, schema name and schema); the
client sends ``subscribe``; each message arrives as a binary frame: opcode 0x01, uint32 LE
subscription id, uint64 LE timestamp (ns), payload. Protobuf payloads are decoded from the
advertised schema (a base64 FileDescriptorSet) with Google's protobuf, JSON ones with json."""

from __future__ import annotations

import base64
import json
import math
import struct
import time

import cv2
import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from skynav.core.compass import HeadingFix
from skynav.estimates import Degraded, MapEdge, MapNode, NavEstimate, StatusReport
from skynav.outputs.foxglove_view import FoxgloveView
from websockets.sync.client import connect

# The protocol's subprotocol, and the name foxglove-sdk's server (0.30) selects for the same
# messages; Foxglove offers both.
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
UNIX = 1_767_000_000.5


def _estimate(i: int) -> NavEstimate:
    return NavEstimate(t_mono=10.0 + i, heading_rad=math.radians(90.0), heading_var_rad2=1e-4,
                       heading_valid=True, x_m=5.0 + i, y_m=2.0, z_m=0.0, position_var_m2=1.0,
                       position_valid=True, speed_mps=1.0, yaw_rate_rps=0.0, reset_counter=0,
                       degraded=Degraded.NONE, unix_time_s=UNIX + i)


class Client:
    """The protocol's client side, as the spec describes it."""

    def __init__(self, ws) -> None:
        self.ws = ws
        assert ws.subprotocol in SUBPROTOCOLS
        self.channels: dict[int, dict] = {}
        self.server_info: dict = {}
        self.by_subscription: dict[int, dict] = {}
        self.received: dict[str, list] = {}

    def handshake(self, topics: int) -> None:
        deadline = time.monotonic() + 5
        while len(self.channels) < topics and time.monotonic() < deadline:
            message = json.loads(self.ws.recv(timeout=5))
            if message["op"] == "serverInfo":
                self.server_info = message
            elif message["op"] == "advertise":
                self.channels.update({c["id"]: c for c in message["channels"]})

    def subscribe_all(self) -> None:
        subs = [{"id": k, "channelId": cid} for k, cid in enumerate(self.channels, start=1)]
        self.by_subscription = {s["id"]: self.channels[s["channelId"]] for s in subs}
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def _decoder(self, channel: dict):
        if channel["encoding"] == "json":
            return lambda data: json.loads(data)
        assert channel["encoding"] == "protobuf"
        files = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"]))
        pool = descriptor_pool.DescriptorPool()
        for f in files.file:
            pool.Add(f)
        cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"]))
        return cls.FromString

    def collect(self, seconds: float) -> None:
        decoders = {sid: self._decoder(c) for sid, c in self.by_subscription.items()}
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            try:
                frame = self.ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            if isinstance(frame, str):
                continue  # status or a later advertise
            opcode, sid, _ts = struct.unpack_from("<BIQ", frame)
            assert opcode == 0x01
            topic = self.by_subscription[sid]["topic"]
            self.received.setdefault(topic, []).append(decoders[sid](frame[13:]))


@pytest.fixture()
def view():
    v = FoxgloveView(port=0, image_rate_hz=100.0)
    v.open()
    yield v
    v.close()


def test_a_foxglove_client_sees_every_channel(view: FoxgloveView) -> None:
    with connect(view.url, subprotocols=SUBPROTOCOLS, open_timeout=5) as ws:
        client = Client(ws)
        client.handshake(topics=8)
        topics = {c["topic"]: c for c in client.channels.values()}
        assert set(topics) == {"/skynav/heading", "/skynav/pose", "/tf", "/skynav/path",
                               "/skynav/map", "/skynav/sky_fix", "/skynav/status",
                               "/skynav/camera"}
        assert topics["/skynav/pose"]["schemaName"] == "foxglove.PoseInFrame"
        client.subscribe_all()
        deadline = time.monotonic() + 5
        while not (view.pose.has_sinks() and view.camera.has_sinks()) \
                and time.monotonic() < deadline:
            time.sleep(0.05)
        for i in range(3):
            view.publish_estimate(_estimate(i), now=100.0 + 1.5 * i)
        view.publish_status(StatusReport(1.0, Degraded.NO_SKY, "mapping", {"steps": 3}))
        nodes = [MapNode(i, 2.0 * i, 0.0, 0.0, 0.0, i, 0.0) for i in range(3)]
        view.publish_map(nodes, [MapEdge(0, 1, 2, 0, 0, 0), MapEdge(1, 2, 2, 0, 0, 0)])
        view.publish_sky_fix(HeadingFix(math.radians(91.0), 1e-4, True, 0, "ok",
                                        math.radians(180.0), math.radians(40.0), 3, "cost"))
        image = (np.arange(64 * 32, dtype=np.uint32).reshape(32, 64) % 251).astype(np.uint8)
        view.publish_image(image, 5.0)
        client.collect(1.5)
    got = client.received
    heading = got["/skynav/heading"][0]
    assert heading["heading_deg"] == pytest.approx(90.0) and heading["valid"] is True
    pose = got["/skynav/pose"][0]
    assert pose.frame_id == "map"
    assert (pose.pose.position.x, pose.pose.position.y) == (2.0, 5.0)  # ENU: east, north
    q = pose.pose.orientation
    assert math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y**2 + q.z**2)) == \
        pytest.approx(0.0, abs=1e-12)  # 90 degrees true is ENU yaw 0
    assert pose.timestamp.seconds == int(UNIX)
    tf = got["/tf"][0].transforms[0]
    assert (tf.parent_frame_id, tf.child_frame_id) == ("map", "base_link")
    paths = got["/skynav/path"]
    assert len(paths) == 3 and len(paths[-1].poses) == 3
    (scene,) = got["/skynav/map"]
    assert len(scene.entities[0].spheres) == 3 and len(scene.entities[0].lines[0].points) == 4
    assert got["/skynav/sky_fix"][0]["heading_deg"] == pytest.approx(91.0)
    assert got["/skynav/status"][0]["degraded"] == "no_sky"
    (camera,) = got["/skynav/camera"]
    assert camera.format == "jpeg"
    decoded = cv2.imdecode(np.frombuffer(camera.data, np.uint8), cv2.IMREAD_GRAYSCALE)
    assert decoded.shape == image.shape
    assert np.abs(decoded.astype(int) - image).mean() < 20  # JPEG: close, not equal


def test_estimates_are_thinned_to_the_view_rate(view: FoxgloveView) -> None:
    for k in range(50):  # one second at 50 Hz
        view.publish_estimate(_estimate(0), now=200.0 + 0.02 * k)
    assert view.stats()["heading"] == 10


def test_a_port_in_use_is_an_error_not_a_crash(view: FoxgloveView) -> None:
    second = FoxgloveView(port=view.port)
    with pytest.raises(Exception):  # noqa: B017 - foxglove-sdk's own error type
        second.open()


@pytest.mark.slow
def test_the_simulated_daemon_serves_the_view(tmp_path) -> None:
    """`skynav run --simulate --view`, in process: a protocol client sees the daemon's pose,
    sky fixes and camera images."""
    import asyncio

    from skynav import cli, config
    from skynav.hil.rig import SimRig
    from skynav.hil.rover_sim import SimConfig
    from skynav.hil.simulate import simulated_config
    from skynav.supervisor import Supervisor

    rig = SimRig(SimConfig(seed=4, laps=1, side_m=20.0), tmp_path / "sim")
    cfg = simulated_config(cli._with_section(config.from_dict({}), "view", enabled=True, port=0),
                           rig, tmp_path / "sim")
    sup = Supervisor(cfg, duration_s=12.0, simulator=rig)
    got: dict[str, list] = {}

    def watch(port: int) -> None:
        with connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, open_timeout=5) as ws:
            client = Client(ws)
            client.handshake(topics=8)
            client.subscribe_all()
            client.collect(6.0)
            got.update(client.received)

    async def scenario() -> None:
        task = asyncio.create_task(sup.run())
        view = None
        while view is None and not task.done():
            await asyncio.sleep(0.1)
            view = next((c for c in sup.components if c.name == "view"
                         and c.state.name == "OK"), None)
        assert view is not None, "the view never started"
        await asyncio.to_thread(watch, view.view.port)
        await task

    rig.start()
    try:
        asyncio.run(scenario())
    finally:
        rig.stop()
    print(f"\n[view] {({t: len(v) for t, v in got.items()})}")
    assert len(got["/skynav/heading"]) >= 30  # 10 Hz over the 6 s watched
    assert got["/skynav/pose"] and got["/skynav/sky_fix"] and got["/skynav/camera"]
    assert got["/skynav/status"]
