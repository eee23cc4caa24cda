"""The live view: heading, pose, path, map nodes, the sky fix and the camera, served to Foxglove
through foxglove-sdk's WebSocket server (the Foxglove WebSocket protocol), on the loopback by
default (``[view]``, ``skynav run --view``; docs/ros2.md, "Live view").

Channels (positions ENU in the ``map`` frame, as the ROS 2 output's, :mod:`.ros2_messages`):

=========================  =================================  ===============================
topic                      schema (encoding)                  when
=========================  =================================  ===============================
``/skynav/heading``        JSON (heading, validity, sigma)    10 Hz
``/skynav/pose``           foxglove.PoseInFrame (protobuf)    10 Hz, with a valid position
``/tf``                    foxglove.FrameTransforms           10 Hz, map -> base_link
``/skynav/path``           foxglove.PosesInFrame              1 Hz, the last ``path_length``
``/skynav/map``            foxglove.SceneUpdate               on map change (nodes, edges)
``/skynav/sky_fix``        JSON (the compass's fix)           every skylight fix
``/skynav/status``         JSON (mode, degraded, counters)    1 Hz
``/skynav/camera``         foxglove.CompressedImage (JPEG)    ``image_rate_hz``
=========================  =================================  ===============================

Nothing here blocks the event loop: logging to a channel hands the message to the server's own
threads (and skips the encoding while no client subscribes); the JPEG encoding runs on one
worker thread, and a frame arriving while it is busy is skipped.
"""

from __future__ import annotations

import collections
import concurrent.futures
import math
import time
from collections.abc import Sequence
from typing import Any

import foxglove
from foxglove.channels import (
    CompressedImageChannel,
    FrameTransformsChannel,
    PoseInFrameChannel,
    PosesInFrameChannel,
    SceneUpdateChannel,
)
from foxglove.messages import (
    Color,
    CompressedImage,
    FrameTransform,
    FrameTransforms,
    LinePrimitive,
    LinePrimitiveLineType,
    Point3,
    Pose,
    PoseInFrame,
    PosesInFrame,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    SpherePrimitive,
    Timestamp,
    Vector3,
)
from skynav.estimates import MapEdge, MapNode, NavEstimate, StatusReport
from skynav.outputs.ros2_messages import enu_orientation, enu_position

_JSON_SCHEMA = {"type": "object"}


def _stamp(t: float) -> Timestamp:
    sec = math.floor(t)
    return Timestamp(sec=int(sec), nsec=min(int((t - sec) * 1e9), 999_999_999))


def _enu(x_ned: float, y_ned: float, z_ned: float, heading_rad: float, roll: float = 0.0,
         pitch: float = 0.0) -> tuple[Vector3, Quaternion]:
    """A NED position and FRD attitude as the ENU position and FLU orientation."""
    x, y, z = enu_position(x_ned, y_ned, z_ned)
    qx, qy, qz, qw = enu_orientation(heading_rad, roll, pitch)
    return Vector3(x=x, y=y, z=z), Quaternion(x=qx, y=qy, z=qz, w=qw)


def _pose(*args: float) -> Pose:
    position, orientation = _enu(*args)
    return Pose(position=position, orientation=orientation)


class FoxgloveView:
    """The live view's server and channels (see the module docstring)."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8765, *, world: str = "map",
                 body: str = "base_link", rate_hz: float = 10.0, path_length: int = 2000,
                 image_rate_hz: float = 2.0, name: str = "skynav") -> None:
        self.host, self.port, self.name = host, port, name
        self.world, self.body = world, body
        self.period_s = 1.0 / rate_hz
        self.image_period_s = 1.0 / image_rate_hz if image_rate_hz > 0 else math.inf
        self._path: collections.deque[Pose] = collections.deque(maxlen=path_length)
        self._context = foxglove.Context()  # ours alone: no other part logs into it
        self._server: Any = None
        self._last = {"estimate": -math.inf, "path": -math.inf, "image": -math.inf}
        self._jpeg = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="view-jpeg")
        self._jpeg_busy = False
        ctx = self._context
        self.heading = foxglove.Channel("/skynav/heading", schema=_JSON_SCHEMA,
                                        message_encoding="json", context=ctx)
        self.sky_fix = foxglove.Channel("/skynav/sky_fix", schema=_JSON_SCHEMA,
                                        message_encoding="json", context=ctx)
        self.status = foxglove.Channel("/skynav/status", schema=_JSON_SCHEMA,
                                       message_encoding="json", context=ctx)
        self.pose = PoseInFrameChannel("/skynav/pose", context=ctx)
        self.tf = FrameTransformsChannel("/tf", context=ctx)
        self.path = PosesInFrameChannel("/skynav/path", context=ctx)
        self.map = SceneUpdateChannel("/skynav/map", context=ctx)
        self.camera = CompressedImageChannel("/skynav/camera", context=ctx)
        self.sent: collections.Counter[str] = collections.Counter()

    def open(self) -> None:
        """Start the WebSocket server (port 0: one the OS picks; :attr:`port` then tells)."""
        self._server = foxglove.start_server(name=self.name, host=self.host, port=self.port,
                                             context=self._context)
        self.port = self._server.port

    def close(self) -> None:
        server, self._server = self._server, None
        if server is not None:
            server.stop()
        self._jpeg.shutdown(wait=False, cancel_futures=True)

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    # ------------------------------------------------------------------------------ inputs

    def publish_estimate(self, est: NavEstimate, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        # 1 ms of slack: a 50 Hz tick that lands a hair early must not skip a whole period
        if now - self._last["estimate"] < self.period_s - 1e-3:
            return
        self._last["estimate"] = now
        stamp = est.unix_time_s if math.isfinite(est.unix_time_s) else time.time()
        self.heading.log({
            "heading_deg": math.degrees(est.heading_rad), "valid": est.heading_valid,
            "sigma_deg": math.degrees(math.sqrt(est.heading_var_rad2))
            if est.heading_var_rad2 >= 0 else None,
            "yaw_rate_deg_s": math.degrees(est.yaw_rate_rps), "speed_mps": est.speed_mps,
            "degraded": est.degraded.describe(), "reset_counter": est.reset_counter,
        }, log_time=int(stamp * 1e9))
        self.sent["heading"] += 1
        if not est.position_valid:
            return
        position, orientation = _enu(est.x_m, est.y_m, est.z_m, est.heading_rad, est.roll_rad,
                                     est.pitch_rad)
        pose = Pose(position=position, orientation=orientation)
        ts = _stamp(stamp)
        self.pose.log(PoseInFrame(timestamp=ts, frame_id=self.world, pose=pose))
        translation, rotation = _enu(est.x_m, est.y_m, est.z_m, est.heading_rad, est.roll_rad,
                                     est.pitch_rad)
        self.tf.log(FrameTransforms(transforms=[FrameTransform(
            timestamp=ts, parent_frame_id=self.world, child_frame_id=self.body,
            translation=translation, rotation=rotation)]))
        self.sent["pose"] += 1
        if now - self._last["path"] >= 1.0:
            self._last["path"] = now
            self._path.append(pose)
            self.path.log(PosesInFrame(timestamp=ts, frame_id=self.world,
                                       poses=list(self._path)))
            self.sent["path"] += 1

    def publish_status(self, status: StatusReport) -> None:
        self.status.log({"mode": status.mode, "degraded": status.degraded.describe(),
                         "degraded_bits": int(status.degraded), "counters": status.counters})
        self.sent["status"] += 1

    def publish_sky_fix(self, fix: Any) -> None:
        """A :class:`~skynav.core.compass.HeadingFix` (angles in degrees on the wire)."""
        self.sky_fix.log({
            "heading_deg": math.degrees(fix.psi_rad) if fix.valid else None,
            "sigma_deg": math.degrees(math.sqrt(fix.variance_rad2)) if fix.valid else None,
            "valid": bool(fix.valid), "status": fix.status_name,
            "sun_azimuth_deg": math.degrees(fix.sun_azimuth_rad),
            "sun_altitude_deg": math.degrees(fix.sun_altitude_rad),
            "units_used": int(fix.n_units_used), "resolved_by": fix.resolved_by,
        })
        self.sent["sky_fix"] += 1

    def publish_map(self, nodes: Sequence[MapNode], edges: Sequence[MapEdge]) -> None:
        by_id = {n.node_id: n for n in nodes}

        def point(n: MapNode) -> Point3:
            x, y, z = enu_position(n.x_m, n.y_m, n.z_m)
            return Point3(x=x, y=y, z=z)

        spheres = [SpherePrimitive(pose=_pose(n.x_m, n.y_m, n.z_m, math.pi / 2),
                                   size=Vector3(x=0.4, y=0.4, z=0.4),
                                   color=Color(r=0.1, g=0.6, b=1.0, a=1.0)) for n in nodes]
        points = [p for e in edges if e.src in by_id and e.dst in by_id
                  for p in (point(by_id[e.src]), point(by_id[e.dst]))]
        lines = [LinePrimitive(type=LinePrimitiveLineType.LineList, points=points,
                               thickness=0.1, color=Color(r=0.9, g=0.9, b=0.9, a=0.8))]
        self.map.log(SceneUpdate(entities=[SceneEntity(
            timestamp=_stamp(time.time()), frame_id=self.world, id="skynav_map",
            spheres=spheres, lines=lines if points else [])]))
        self.sent["map"] += 1

    def publish_image(self, image: Any, t_mono: float) -> None:
        """A grey image (uint8 H x W): JPEG-encoded on the worker, at most ``image_rate_hz``."""
        if self._jpeg_busy or t_mono - self._last["image"] < self.image_period_s:
            return
        if not self.camera.has_sinks():
            return  # nobody watches: do not spend the encoding
        self._last["image"] = t_mono
        self._jpeg_busy = True
        frame, stamp = image.copy(), time.time()

        def encode() -> None:
            import cv2

            try:
                ok, jpeg = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, 75])
                if ok:
                    self.camera.log(CompressedImage(timestamp=_stamp(stamp), frame_id="camera",
                                                    data=jpeg.tobytes(), format="jpeg"))
                    self.sent["camera"] += 1
            finally:
                self._jpeg_busy = False

        self._jpeg.submit(encode)

    def stats(self) -> dict[str, int]:
        return dict(self.sent)

