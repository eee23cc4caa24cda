"""Luxonis OAK-D (DepthAI v3) stereo camera: synchronized, rectified left/right grey frames.

The pipeline is ``Camera(CAM_B) -> StereoDepth.left``, ``Camera(CAM_C) -> StereoDepth.right``,
``StereoDepth.rectifiedLeft/rectifiedRight -> Sync -> host queue``: the rectification (from the
device's factory calibration) and the left/right pairing happen on the device, so the host receives
one message group per stereo pair. The host queue is non-blocking and short: when the host falls
behind, the oldest pairs are discarded on the device side and show up as gaps in the sequence
numbers (``stats["dropped"]``).

The device is found by polling ``Device.getAllAvailableDevices()`` for at most
``probe_timeout_s``; without a device (or without the requested one) ``open()`` raises a one-line
:class:`~skynav.drivers.camera.base.CameraError` instead of waiting for DepthAI's own, much longer,
search timeout. A device that disconnects, or whose queue stays empty for ``stall_timeout_s``,
is lost: closed and reopened with backoff (:meth:`CameraSource.start`).

Telemetry: depthai-core (3.7 and later) sends anonymous usage events to Luxonis unless the
environment variable ``DEPTHAI_TELEMETRY`` is ``0`` (also ``false``/``off``/``no``) when the library
is loaded. This module sets ``DEPTHAI_TELEMETRY=0`` before it imports depthai, unless the variable
is already set (an explicit operator choice is respected). If another module imported depthai
first, the setting may come too late; a warning says so.

Timestamps: DepthAI stamps frames with the device clock mapped onto the host's ``steady_clock``,
which on Linux is ``CLOCK_MONOTONIC``, the clock of ``time.monotonic()``.

Replay without a device: ``replay=(left_video, right_video)`` builds a host-only pipeline of two
DepthAI ``ReplayVideo`` nodes instead (no rectification: the videos are taken to be rectified
already), whose frames are paired by sequence number on the host. It exercises the DepthAI host
queues and the frame conversion without a device; the end of the videos ends the stream (state
``ended``).
"""

from __future__ import annotations

import datetime as _dt
import importlib.util
import math
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from skynav.drivers.camera.base import LOG, CameraError, CameraLost, CameraSource, RawFrame, to_grey

__all__ = ["MISSING_DEPTHAI", "TELEMETRY_ENV", "DepthAICamera", "import_depthai", "require_depthai"]

TELEMETRY_ENV = "DEPTHAI_TELEMETRY"
"""depthai-core's telemetry switch; ``0`` turns it off."""

_QUEUE_SIZE = 4


MISSING_DEPTHAI = (
    "camera.source = 'depthai' needs the depthai package, which is not installed "
    "(it is an extra: pip install 'skynav[oakd]')"
)
"""The one line the daemon logs when the OAK-D's library is missing."""


def require_depthai() -> None:
    """:class:`CameraError` (:data:`MISSING_DEPTHAI`) if depthai cannot be found; imports nothing.

    Looks the package up without importing it (the import is what reads the telemetry switch, and
    it loads a large shared library), so the daemon can decide at build time to run without a
    camera instead of retrying an open that can never succeed.
    """
    try:
        found = importlib.util.find_spec("depthai") is not None
    except (ImportError, ValueError):  # ValueError: sys.modules["depthai"] is None (blocked)
        found = False
    if not found:
        raise CameraError(MISSING_DEPTHAI)


def import_depthai() -> Any:
    """Import depthai with telemetry off; :class:`CameraError` if it is not installed."""
    already = "depthai" in sys.modules
    setting = os.environ.get(TELEMETRY_ENV)
    os.environ.setdefault(TELEMETRY_ENV, "0")
    if already and (setting is None or setting.strip().lower() not in ("0", "false", "off", "no")):
        LOG.warning("depthai was imported before %s=0 was set: telemetry may be on", TELEMETRY_ENV)
    try:
        import depthai
    except ImportError as exc:
        raise CameraError(MISSING_DEPTHAI) from exc
    return depthai


class DepthAICamera(CameraSource):
    """Rectified, synchronized left/right grey frames from an OAK-D class camera.

    Parameters
    ----------
    width, height
        Size of each mono output (px), e.g. 640 x 400 (the OV9282 sensors' 1/2 binning). In replay
        mode None keeps the videos' size.
    fps
        Frame rate (frames/s).
    mxid
        DepthAI device id (the "MxId" of DepthAI v2, ``DeviceInfo.getDeviceId()`` in v3) of the
        camera to use; None takes the first available one.
    probe_timeout_s
        How long to look for the device before ``open()`` fails (s).
    stall_timeout_s
        No stereo pair for this long (s) -> the device is declared lost (replay: the end).
    replay
        ``(left_video, right_video)``: replay recorded, already rectified videos through a
        host-only DepthAI pipeline instead of opening a device.
    """

    def __init__(
        self,
        width: int | None = 640,
        height: int | None = 400,
        fps: float = 30.0,
        mxid: str | None = None,
        probe_timeout_s: float = 3.0,
        *,
        stall_timeout_s: float = 2.0,
        replay: tuple[str | os.PathLike[str], str | os.PathLike[str]] | None = None,
        name: str | None = None,
        backoff_initial_s: float = 0.5,
        backoff_max_s: float = 10.0,
        monotonic: Callable[[], float] = time.monotonic,
    ) -> None:
        for key, value in (("width", width), ("height", height)):
            if value is None and replay is None:
                raise ValueError(f"{key} = None is only accepted with replay")
            if value is not None and not (isinstance(value, int) and value > 0):
                raise ValueError(f"{key} = {value!r} is invalid; accepted: a positive integer")
        for key, value in (
            ("fps", fps),
            ("probe_timeout_s", probe_timeout_s),
            ("stall_timeout_s", stall_timeout_s),
        ):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{key} = {value!r} is invalid; accepted: a positive number")
        super().__init__(
            name or ("oak-replay" if replay is not None else (mxid or "oak")),
            backoff_initial_s=backoff_initial_s,
            backoff_max_s=backoff_max_s,
            monotonic=monotonic,
        )
        self.width, self.height, self.fps = width, height, float(fps)
        self.mxid = mxid
        self.probe_timeout_s = float(probe_timeout_s)
        self.stall_timeout_s = float(stall_timeout_s)
        self.replay = None if replay is None else (Path(replay[0]), Path(replay[1]))
        self._dai: Any = None
        self._device: Any = None
        self._pipeline: Any = None
        self._queue: Any = None
        self._replay_queues: list[Any] = []

    # -- opening -------------------------------------------------------------------------------
    def _probe(self) -> Any:
        """The DeviceInfo of the camera to open, polling for at most ``probe_timeout_s``."""
        dai = self._dai
        deadline = time.monotonic() + self.probe_timeout_s
        seen: list[str] = []
        while True:
            try:
                infos = list(dai.Device.getAllAvailableDevices())
            except RuntimeError as exc:
                raise CameraError(f"cannot search for OAK devices: {exc}") from exc
            seen = [info.getDeviceId() for info in infos]
            for info in infos:
                if self.mxid is None or info.getDeviceId() == self.mxid:
                    return info
            if time.monotonic() >= deadline:
                break
            if self._closing.wait(0.2):  # closed while searching: stop polling the bus
                raise CameraError("closed while searching for the OAK device")
        if self.mxid is not None and seen:
            raise CameraError(
                f"OAK device {self.mxid} not found within {self.probe_timeout_s:g} s "
                f"(available: {', '.join(seen)})"
            )
        which = f"OAK device {self.mxid} not" if self.mxid else "no OAK device"
        raise CameraError(
            f"{which} found within {self.probe_timeout_s:g} s "
            "(not connected, no USB permission (udev rule), or in use by another process)"
        )

    def _build_live(self, info: Any) -> None:
        dai = self._dai
        try:
            device = dai.Device(info)
        except RuntimeError as exc:
            raise CameraError(f"cannot connect to OAK device {info.getDeviceId()}: {exc}") from exc
        try:
            pipeline = dai.Pipeline(device)
            size = (self.width, self.height)
            left = pipeline.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_B)
            right = pipeline.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_C)
            stereo = pipeline.create(dai.node.StereoDepth)
            left.requestOutput(size, fps=self.fps).link(stereo.left)
            right.requestOutput(size, fps=self.fps).link(stereo.right)
            stereo.setRectification(True)
            sync = pipeline.create(dai.node.Sync)
            # Rectified pairs share one capture time; a third of a period separates neighbours.
            sync.setSyncThreshold(_dt.timedelta(seconds=1.0 / (3.0 * self.fps)))
            stereo.rectifiedLeft.link(sync.inputs["left"])
            stereo.rectifiedRight.link(sync.inputs["right"])
            self._queue = sync.out.createOutputQueue(maxSize=_QUEUE_SIZE, blocking=False)
            pipeline.start()
        except Exception as exc:
            device.close()
            message = f"cannot start the OAK pipeline: {type(exc).__name__}: {exc}"
            raise CameraError(message) from exc
        self._device, self._pipeline = device, pipeline

    def _build_replay(self) -> None:
        dai = self._dai
        assert self.replay is not None
        for path in self.replay:
            if not path.is_file():
                raise CameraError(f"replay video {path} does not exist")
        pipeline = dai.Pipeline(False)  # host only: no implicit device
        queues = []
        for path in self.replay:
            node = pipeline.create(dai.node.ReplayVideo)
            node.setReplayVideoFile(str(path))
            node.setOutFrameType(dai.ImgFrame.Type.GRAY8)
            node.setFps(self.fps)
            node.setLoop(False)
            if self.width is not None and self.height is not None:
                node.setSize(self.width, self.height)
            # Blocking queues: a replay waits for the consumer instead of dropping frames. The
            # two files' frames are paired by sequence number, not by Sync: the replay nodes
            # stamp frames when they emit them, so their timestamps say nothing about pairing.
            queues.append(node.out.createOutputQueue(maxSize=_QUEUE_SIZE, blocking=True))
        self._replay_queues = queues
        try:
            pipeline.start()
        except Exception as exc:
            raise CameraError(f"cannot start the replay pipeline: {exc}") from exc
        self._pipeline = pipeline

    def _read_replay(self) -> RawFrame | None:
        """The next left/right pair of equal sequence number; None at the end of either video."""
        timeout = _dt.timedelta(seconds=self.stall_timeout_s)
        try:
            left = self._replay_queues[0].get(timeout=timeout)
            right = self._replay_queues[1].get(timeout=timeout)
            while left is not None and right is not None:
                ls, rs = left.getSequenceNum(), right.getSequenceNum()
                if ls == rs:
                    break
                if ls < rs:
                    left = self._replay_queues[0].get(timeout=timeout)
                else:
                    right = self._replay_queues[1].get(timeout=timeout)
        except Exception:  # the queues close when the replay nodes reach the end
            return None
        if left is None or right is None:
            return None
        return self._pair(left, right)

    def _open_blocking(self) -> None:
        self._dai = import_depthai()
        if self.replay is not None:
            self._build_replay()
        else:
            self._build_live(self._probe())

    # -- streaming -------------------------------------------------------------------------
    def _read_blocking(self) -> RawFrame | None:
        if self.replay is not None:
            return self._read_replay()
        dai = self._dai
        try:
            group = self._queue.get(timeout=_dt.timedelta(seconds=self.stall_timeout_s))
        except Exception as exc:  # the queue is closed when the device goes away
            raise CameraLost(f"OAK device connection lost: {exc}") from exc
        if self._device is not None and self._device.isClosed():
            raise CameraLost("OAK device disconnected")
        if group is None or not isinstance(group, dai.MessageGroup):
            raise CameraLost(f"OAK device sent no stereo pair for {self.stall_timeout_s:g} s")
        return self._pair(group["left"], group["right"])

    def _pair(self, left: Any, right: Any) -> RawFrame:
        """RawFrame of two DepthAI ImgFrames, stamped with the left frame's time."""
        t = left.getTimestamp().total_seconds()
        now = self._monotonic()
        if not (0.0 <= now - t < 10.0):
            t = now  # not on the host monotonic clock after all: never stamp in the future
        return RawFrame(
            int(left.getSequenceNum()),
            t,
            np.ascontiguousarray(to_grey(left.getCvFrame())),
            np.ascontiguousarray(to_grey(right.getCvFrame())),
        )

    def _close_blocking(self) -> None:
        for action in (
            lambda: self._pipeline is not None and self._pipeline.stop(),
            lambda: self._device is not None and self._device.close(),
        ):
            try:
                action()
            except Exception as exc:  # closing a dead device may fail; it is closed either way
                LOG.debug("camera %s: error while closing: %s", self.name, exc)
        self._pipeline = self._device = self._queue = None
        self._replay_queues = []
