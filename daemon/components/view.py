"""The live view's builder: ``[view]`` (``skynav run --view`` turns it on) serves heading, pose,
path, map nodes, the sky fix and the camera to Foxglove over its WebSocket protocol
(foxglove-sdk, the optional extra ``view``; docs/ros2.md, "Live view"). A port in use is one
error line; the daemon runs on without the view."""

from __future__ import annotations

import ipaddress
import logging
from collections.abc import Callable
from typing import Any

from skynav.drivers.device import DeviceState
from skynav.drivers.samples import CameraFrame

from ..bus import Bus
from ..component import Component
from ..config import Config, ConfigError
from ..core_runner import CoreRunner
from ..estimates import MapEdge, MapNode, NavEstimate, NodeUpdate, StatusReport
from ..outputs.base import Output
from ..registry import BuildContext, register
from ..topics import CAMERA_FRAME, SKY_FIX, SkyFix

log = logging.getLogger("skynav.view")


def _view_module() -> Any:
    try:
        from ..outputs import foxglove_view
    except ImportError as exc:
        raise ConfigError(f'view: the live view needs pip install "skynav[view]" ({exc})') from None
    return foxglove_view


class ViewComponent(Output):
    def __init__(self, bus: Bus, view: Any) -> None:
        super().__init__("view", bus)
        self.view = view
        self.errors = 0
        self._more: list[Callable[[], None]] = []

    async def start(self) -> None:
        try:
            self.view.open()
        except Exception as exc:  # noqa: BLE001 - the server's own error (port in use...)
            log.error("view: cannot serve on %s:%s: %s; continuing without the live view",
                      self.view.host, self.view.port, exc)
            self._state = DeviceState.UNAVAILABLE
            return
        self._more = [self.bus[SKY_FIX].subscribe(self._on_fix),
                      self.bus[CAMERA_FRAME].subscribe(self._on_frame)]
        log.info("live view on %s (Foxglove: Open connection, Foxglove WebSocket)", self.view.url)
        if not ipaddress.ip_address(self.view.host).is_loopback:
            log.warning("view: serving on %s, off this machine, with no authentication: anyone "
                        "who reaches the port sees the rover (prefer the loopback and an SSH "
                        "tunnel)", self.view.host)
        await super().start()

    async def stop(self) -> None:
        for unsubscribe in self._more:
            unsubscribe()
        self._more = []
        await super().stop()
        self.view.close()

    def _guard(self, fn: Callable, *args: object) -> None:
        if self._state != DeviceState.OK:
            return
        try:
            fn(*args)
        except Exception as exc:  # noqa: BLE001 - a view fault must not stop the loop
            self.errors += 1
            if self.errors == 1:
                log.warning("view: %s (counting the rest)", exc)

    def publish_estimate(self, est: NavEstimate) -> None:
        self._guard(self.view.publish_estimate, est)

    def publish_node(self, update: NodeUpdate) -> None:
        """The map is sent whole, from the core's snapshots."""

    def publish_status(self, status: StatusReport) -> None:
        self._guard(self.view.publish_status, status)

    def publish_map(self, nodes: list[MapNode], edges: list[MapEdge]) -> None:
        self._guard(self.view.publish_map, nodes, edges)

    def _on_fix(self, fix: SkyFix) -> None:
        self._guard(self.view.publish_sky_fix, fix.fix)

    def _on_frame(self, frame: CameraFrame) -> None:
        self._guard(self.view.publish_image, frame.left, frame.t_mono)

    def stats(self) -> dict[str, int]:
        out = {f"view_{k}": v for k, v in self.view.stats().items()}
        out["view_errors"] = self.errors
        return out


def check(cfg: Config, simulated: bool) -> None:
    if cfg["view"]["enabled"]:
        _view_module()


@register("view", order=44, check=check)
def build(ctx: BuildContext) -> list[Component]:
    section = ctx.cfg["view"]
    if not section["enabled"]:
        return []
    ros2 = ctx.cfg["ros2"]
    view = _view_module().FoxgloveView(
        section["host"], section["port"], world=ros2["world_frame"], body=ros2["body_frame"],
        image_rate_hz=section["image_rate_hz"], name=f"skynav {ctx.cfg.vehicle.name}")
    component = ViewComponent(ctx.bus, view)
    core: CoreRunner | None = ctx.shared.get("core")
    if core is not None:
        core.add_map_listener(component.publish_map)
    return [component]
