"""The ROS 2 output's builder: ``[ros2]`` (off by default), published through the ``[zenoh]``
session, so with its endpoints and security (docs/ros2.md).

It needs ``[zenoh] enabled``: a configuration with ``[ros2] enabled`` and Zenoh off is an error
at start, not a silent nothing. When the Zenoh session could not be opened the ROS 2 output is
unavailable too (the Zenoh output already said why).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from typing import Any

from skynav.drivers.device import DeviceState

from ..bus import Bus
from ..component import Component
from ..config import Config, ConfigError
from ..core_runner import CoreRunner
from ..estimates import MapEdge, MapNode, NavEstimate, NodeUpdate, StatusReport
from ..outputs.base import Output
from ..outputs.zenoh_output import ZenohOutput
from ..registry import BuildContext, register

log = logging.getLogger("skynav.ros2")

INSTALL_HINT = 'the ROS 2 output needs rosbags: pip install "skynav[ros2]"'


def _ros2_output_module():
    """The ROS 2 output, imported only when ``[ros2]`` is enabled: rosbags (its CDR and type
    hashes) is the optional extra ``ros2``, which a rover without ROS 2 consumers does without."""
    try:
        from ..outputs import ros2_output
    except ImportError as exc:
        raise ConfigError(f"ros2: {INSTALL_HINT} ({exc})") from None
    return ros2_output


class Ros2Component(Output):
    """Runs a :class:`Ros2Output` on the Zenoh output's session."""

    def __init__(self, bus: Bus, output: Any, zenoh_output: ZenohOutput) -> None:
        super().__init__("ros2", bus)
        self.output = output
        self.zenoh_output = zenoh_output
        self.errors = 0

    async def start(self) -> None:
        session = self.zenoh_output.session
        if session is None:
            log.error("ros2: the Zenoh session is not open; continuing without ROS 2 outputs")
            self._state = DeviceState.UNAVAILABLE
            return
        try:
            self.output.open(session)
        except Exception as exc:  # noqa: BLE001 - Ros2OutputError, or a binding's surprise:
            # the daemon runs on without ROS 2, as without any other output
            log.error("ros2: %s; continuing without ROS 2 outputs", exc)
            self._state = DeviceState.UNAVAILABLE
            return
        await super().start()

    async def stop(self) -> None:
        await super().stop()
        self.output.close()

    def _guard(self, fn: Callable, *args: object) -> None:
        if self._state != DeviceState.OK:
            return
        try:
            fn(*args)
        except Exception as exc:  # noqa: BLE001 - an output fault must not stop the loop
            self.errors += 1
            if self.errors == 1:
                log.warning("ros2 publish failed: %s (counting the rest)", exc)

    def publish_estimate(self, est: NavEstimate) -> None:
        self._guard(self.output.publish_estimate, est)

    def publish_node(self, update: NodeUpdate) -> None:
        """Nodes reach ROS 2 as the whole map (from the core's snapshots), not one by one."""

    def publish_status(self, status: StatusReport) -> None:
        self._guard(self.output.publish_status, status)

    def publish_map(self, nodes: Sequence[MapNode], edges: Sequence[MapEdge]) -> None:
        self._guard(self.output.publish_map, nodes, edges)

    def stats(self) -> dict[str, int]:
        out = {f"ros2_{k}": int(v) for k, v in self.output.stats().items()}
        out["ros2_errors"] += self.errors
        return out


def settings_of(cfg: Config) -> Any:
    """The typed ``[ros2]`` section (a ``Ros2Settings``); ConfigError names the first mistake."""
    section = cfg["ros2"]
    ros2 = _ros2_output_module()
    try:
        return ros2.Ros2Settings(
            domain_id=section["domain_id"], namespace=section["namespace"],
            node_name=section["node_name"],
            frames=ros2.msgs.Frames(world=section["world_frame"], body=section["body_frame"]),
            publish_tf=section["publish_tf"], distro=section["distro"])
    except ros2.Ros2OutputError as exc:
        raise ConfigError(f"ros2: {exc}") from None


def check(cfg: Config, simulated: bool) -> None:
    if cfg["ros2"]["enabled"]:
        if not cfg["zenoh"]["enabled"]:
            raise ConfigError("ros2: [ros2] enabled needs [zenoh] enabled (ROS 2 travels on "
                              "the Zenoh session)")
        settings_of(cfg)


@register("ros2", order=42, check=check)
def build(ctx: BuildContext) -> list[Component]:
    if not ctx.cfg["ros2"]["enabled"]:
        return []
    check(ctx.cfg, False)
    zenoh_output: ZenohOutput = ctx.shared["zenoh_output"]
    output = _ros2_output_module().Ros2Output(settings_of(ctx.cfg),
                                              hardware_id=ctx.cfg.vehicle.name)
    component = Ros2Component(ctx.bus, output, zenoh_output)
    core: CoreRunner | None = ctx.shared.get("core")
    if core is not None:
        core.add_map_listener(component.publish_map)
    return [component]
