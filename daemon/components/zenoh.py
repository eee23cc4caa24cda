"""The Zenoh output: heading and pose at the fixed rate, nodes after their commit, the status, a
queryable map and a liveliness token, under ``skynav/<vehicle>/`` (docs/zenoh.md).

A Zenoh session that cannot be opened (a bad endpoint, a port in use) is one error line; the daemon
runs on without Zenoh, as it would without any other output. A security setting that is wrong (a
missing certificate, an unreadable key: ``zenoh_session``) is a configuration error instead: the
daemon never runs less protected than it was told to. Defaults: loopback only, no scouting.
"""

from __future__ import annotations

import asyncio
import logging
import time
from typing import Any

from skynav.drivers.device import DeviceState

from ..bus import Bus
from ..component import Component
from ..config import Config, ConfigError
from ..core_runner import CoreRunner
from ..estimates import NavEstimate, NodeUpdate, StatusReport
from ..outputs.base import Output
from ..outputs.zenoh_output import MapSnapshot, ZenohOutput, ZenohOutputError
from ..registry import BuildContext, register

log = logging.getLogger("skynav.zenoh")


class ZenohComponent(Output):
    def __init__(self, bus: Bus, output: ZenohOutput) -> None:
        super().__init__("zenoh", bus)
        self.output = output
        self.errors = 0

    async def start(self) -> None:
        try:
            await asyncio.get_running_loop().run_in_executor(None, self.output.open)
        except ZenohOutputError as exc:
            log.error("zenoh: %s; continuing without Zenoh outputs", exc)
            self._state = DeviceState.UNAVAILABLE
            return
        await super().start()

    async def stop(self) -> None:
        await super().stop()
        await asyncio.get_running_loop().run_in_executor(None, self.output.close)

    def _guard(self, fn, *args) -> None:
        if self._state != DeviceState.OK:
            return
        try:
            fn(*args)
        except Exception as exc:  # noqa: BLE001 - an output fault must not stop the loop
            self.errors += 1
            if self.errors == 1:
                log.warning("zenoh publish failed: %s (counting the rest)", exc)

    def publish_estimate(self, est: NavEstimate) -> None:
        self._guard(self.output.publish_estimate, est)

    def publish_node(self, update: NodeUpdate) -> None:
        self._guard(self.output.publish_node, update.node, update.event)

    def publish_status(self, status: StatusReport) -> None:
        self._guard(self.output.publish_status, status)

    def stats(self) -> dict[str, int]:
        out = {f"zenoh_{k}": int(v) for k, v in self.output.stats().items()}
        out["zenoh_errors"] = self.errors
        return out


def make_output(cfg: Config, **kwargs: Any) -> ZenohOutput:
    """The Zenoh output of ``[zenoh]`` (reads its key and certificate files; opens nothing);
    raises ConfigError with the first mistake, which names the key."""
    try:
        return ZenohOutput.from_section(cfg.vehicle.name, cfg["zenoh"], **kwargs)
    except ZenohOutputError as exc:
        lines = [ln for ln in str(exc).splitlines() if ln.strip()] or ["invalid"]
        more = f" (and {len(lines) - 1} more)" if len(lines) > 1 else ""
        raise ConfigError(f"zenoh: {lines[0]}{more}") from None


def check(cfg: Config, simulated: bool) -> None:
    if cfg["zenoh"]["enabled"]:
        make_output(cfg)


@register("zenoh", order=41, check=check)
def build(ctx: BuildContext) -> list[Component]:
    if not ctx.cfg["zenoh"]["enabled"]:
        return []
    snapshot = MapSnapshot()
    core: CoreRunner | None = ctx.shared.get("core")
    if core is not None:
        core.map_snapshot = snapshot.update
    time_source = ctx.shared["time"]
    # the daemon's own UTC (null in the payloads while it is not trusted)
    output = make_output(ctx.cfg, map_provider=snapshot,
                         unix_clock=lambda: time_source.unix_time(time.monotonic()))
    ctx.shared["zenoh_output"] = output  # its session carries the ROS 2 output (ros2.py)
    return [ZenohComponent(ctx.bus, output)]
