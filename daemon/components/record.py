"""The recorder's builder: ``[record] path`` (``skynav run --record FILE.mcap`` sets it) records the
run as an MCAP file of the ROS 2 messages the ROS 2 output sends (names under ``[ros2]
namespace``), plus the camera's left image as ``sensor_msgs/CompressedImage`` (JPEG) at
``image_rate_hz``. Needs the ``ros2`` extra (rosbags, mcap). docs/ros2.md, "Recordings".
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from typing import Any

from skynav.drivers.samples import CameraFrame

from ..bus import Bus
from ..component import Component
from ..config import Config, ConfigError
from ..core_runner import CoreRunner
from ..estimates import MapEdge, MapNode, NavEstimate, NodeUpdate, StatusReport
from ..outputs.base import Output
from ..registry import BuildContext, register
from ..topics import CAMERA_FRAME

log = logging.getLogger("skynav.record")

IMAGE_TOPIC = "skynav/camera/compressed"


def _modules() -> tuple[Any, Any, Any]:
    """recording, ros2_output, ros2_messages: imported only when recording (the ros2 extra)."""
    try:
        from .. import recording
        from ..outputs import ros2_messages, ros2_output
    except ImportError as exc:
        raise ConfigError(f'record: recording needs pip install "skynav[ros2]" ({exc})') from None
    return recording, ros2_output, ros2_messages


class McapRecorder(Output):
    """Records estimates, status, the map and camera images (see the module docstring)."""

    def __init__(self, bus: Bus, path: str, namespace: str, frames: Any,
                 image_rate_hz: float, hardware_id: str) -> None:
        super().__init__("record", bus)
        self.path = path
        self.image_period_s = 1.0 / image_rate_hz if image_rate_hz > 0 else math.inf
        self._recording_mod, self._ros2, self._msgs = _modules()
        self._namespace = namespace
        self.messages = self._msgs.Ros2Messages("jazzy", frames, hardware_id)
        self._background: Any = None
        self._last_image_t = -math.inf
        self._unsubscribe_camera: Callable[[], None] | None = None

    def _topic(self, leaf: str) -> str:
        return self._ros2.graph.fully_qualified(self._namespace, leaf)

    async def start(self) -> None:
        try:
            recording = self._recording_mod.McapRecording(self.path, self.messages)
        except OSError as exc:
            raise ConfigError(f"record: {exc}") from None
        self._background = self._recording_mod.BackgroundRecording(recording)
        self._unsubscribe_camera = self.bus[CAMERA_FRAME].subscribe(self._on_frame)
        log.info("recording the run to %s", self.path)
        await super().start()

    async def stop(self) -> None:
        await super().stop()
        if self._unsubscribe_camera is not None:
            self._unsubscribe_camera()
            self._unsubscribe_camera = None
        background, self._background = self._background, None
        if background is not None:
            background.close()
            counts = background.recording.counts
            log.info("recorded %d messages on %d topics to %s (%d dropped)",
                     sum(counts.values()), len(counts), self.path, background.dropped)

    def _submit(self, leaf: str, build: Callable[[float], Any], stamp: float) -> None:
        if self._background is None:
            return
        spec = self._ros2.TOPICS[leaf]
        topic = self._topic(spec.name)

        def job(rec: Any) -> None:
            rec.write(topic, spec.ros_type, build(stamp), int(stamp * 1e9),
                      time.time_ns(), spec.qos)

        self._background.submit(job)

    def publish_estimate(self, est: NavEstimate) -> None:
        stamp = est.unix_time_s if math.isfinite(est.unix_time_s) else time.time()
        m = self.messages
        if est.position_valid:
            self._submit("odom", lambda s: m.odometry(est, s), stamp)
            self._submit("pose", lambda s: m.pose(est, s), stamp)
            self._submit("tf", lambda s: m.tf(est, s), stamp)
        if est.heading_valid:
            self._submit("imu", lambda s: m.imu(est, s), stamp)

    def publish_node(self, update: NodeUpdate) -> None:
        """Nodes are recorded as the whole map, from the core's snapshots."""

    def publish_status(self, status: StatusReport) -> None:
        self._submit("diagnostics", lambda s: self.messages.diagnostics(status, s), time.time())

    def publish_map(self, nodes: list[MapNode], edges: list[MapEdge]) -> None:
        self._submit("map", lambda s: self.messages.markers(nodes, edges, s), time.time())

    def _on_frame(self, frame: CameraFrame) -> None:
        if self._background is None or frame.t_mono - self._last_image_t < self.image_period_s:
            return
        self._last_image_t = frame.t_mono
        image, stamp, topic = frame.left.copy(), time.time(), self._topic(IMAGE_TOPIC)
        m = self.messages

        def job(rec: Any) -> None:
            import cv2

            ok, jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 80])
            if not ok:
                raise ValueError("JPEG encoding failed")
            message = m.make("sensor_msgs/msg/CompressedImage",
                             header=m.header(stamp, "camera"), format="jpeg",
                             data=jpeg.reshape(-1))
            rec.write(topic, "sensor_msgs/msg/CompressedImage", message, int(stamp * 1e9),
                      time.time_ns(), self._ros2.QosProfile(depth=1))

        self._background.submit(job)

    def stats(self) -> dict[str, int]:
        background = self._background
        if background is None:
            return {}
        return {"record_messages": sum(background.recording.counts.values()),
                "record_dropped": background.dropped, "record_errors": background.errors}


def check(cfg: Config, simulated: bool) -> None:
    if cfg["record"]["path"]:
        _modules()


@register("record", order=43, check=check)
def build(ctx: BuildContext) -> list[Component]:
    section = ctx.cfg["record"]
    if not section["path"]:
        return []
    _, ros2_output, ros2_messages = _modules()
    ros2 = ctx.cfg["ros2"]
    frames = ros2_messages.Frames(world=ros2["world_frame"], body=ros2["body_frame"])
    recorder = McapRecorder(ctx.bus, section["path"], ros2["namespace"], frames,
                            section["image_rate_hz"], ctx.cfg.vehicle.name)
    core: CoreRunner | None = ctx.shared.get("core")
    if core is not None:
        core.add_map_listener(recorder.publish_map)
    return [recorder]
