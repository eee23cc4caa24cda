"""The camera: DepthAI (OAK-D), OpenCV/V4L2, a recording, or the simulator's camera of
``skynav run --simulate`` (``ctx.simulator``), all behind the same camera interface; frames to
``CAMERA_FRAME``. What its absence degrades: NO_CAMERA (no new map nodes)."""

from __future__ import annotations

import logging
from typing import Any

from ..component import Absent, Component, DeviceComponent
from ..config import Config, ConfigError
from ..estimates import Degraded
from ..registry import BuildContext, register
from ..topics import CAMERA_FRAME

log = logging.getLogger("skynav.camera")


def make_camera(cfg: Config, simulator: Any = None):
    """The camera source the configuration names (None for "none"); opens nothing."""
    cam = cfg.camera
    src = cam.source
    if src == "none":
        return None
    if src == "depthai":
        from skynav.drivers.camera.oak import DepthAICamera, require_depthai

        require_depthai()  # an optional extra: without it, no camera (CameraError, one line)
        return DepthAICamera(cam.width, cam.height, cam.fps)
    if src == "opencv":
        from skynav.drivers.camera import OpenCVCamera

        dev = cam.device
        return OpenCVCamera(int(dev) if dev.isdigit() else dev, cam.width, cam.height, cam.fps)
    if src == "recorded":
        from skynav.drivers.camera import RecordedCamera

        return RecordedCamera(cam.device, fps=cam.fps)
    return simulator.camera(cam.fps)


def check(cfg: Config, simulated: bool) -> None:
    """The camera's own checks, opening nothing (run by `config check` and at start)."""
    if cfg.camera.source == "simulated":
        if not simulated:
            raise ConfigError("camera.source = 'simulated' needs `skynav run --simulate`")
        return
    from skynav.drivers.camera import CameraError

    try:
        make_camera(cfg)
    except ValueError as exc:
        raise ConfigError(f"[camera] gives an unusable setting: {exc}") from None
    except CameraError as exc:
        # A library missing is not a configuration error: the daemon runs without a camera.
        # (`run --simulate` replaces the configured camera by the simulator's: nothing to say.)
        if not simulated:
            log.warning("camera: %s; the daemon will run without a camera", exc)


@register("camera", order=51, check=check)
def build(ctx: BuildContext) -> list[Component]:
    from skynav.drivers.camera import CameraError

    check(ctx.cfg, ctx.simulator is not None)
    try:
        source = make_camera(ctx.cfg, ctx.simulator)
    except (CameraError, ImportError) as exc:
        # the daemon still provides the heading; the mode says no_camera
        log.error("camera: %s; running without a camera", exc)
        source = None
    if source is None:
        return [Absent("camera", Degraded.NO_CAMERA)]
    source.on_frame = ctx.bus[CAMERA_FRAME].publish
    return [DeviceComponent(source, Degraded.NO_CAMERA)]
