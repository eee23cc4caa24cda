"""The Zenoh output: heading and pose at the fixed rate, nodes after their commit, the status, a
queryable map and a liveliness token, under ``skynav/<vehicle>/`` (docs/zenoh.md).

A Zenoh session that cannot be opened (a port another process holds, a router not reachable in
client mode) is one error line and the degraded mode ``zenoh_down``: the daemon runs on with its
other outputs and retries the session with backoff (``RETRY_FIRST_S`` doubling to
``RETRY_MAX_S``), until it opens (one line says so) or the daemon stops. With
``zenoh.required = true`` the same failure at start is a start-up error instead (one line, exit
status 2): for a unit whose consumers must not find a stranger on the port. A security setting
that is wrong (a missing certificate, an unreadable key: ``zenoh_session``) is a configuration
error either way: the daemon never runs less protected than it was told to. Defaults: loopback
only, no scouting.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from typing import Any

from skynav.drivers.device import DeviceState

from ..bus import Bus
from ..component import Component, StartupError
from ..config import Config, ConfigError
from ..core_runner import CoreRunner
from ..estimates import Degraded, NavEstimate, NodeUpdate, StatusReport
from ..outputs.base import Output
from ..outputs.zenoh_output import MapSnapshot, ZenohOutput, ZenohOutputError
from ..registry import BuildContext, register

log = logging.getLogger("skynav.zenoh")


RETRY_FIRST_S = 1.0  # first wait before opening the session again (s); doubles each failure
RETRY_MAX_S = 60.0  # longest wait between two attempts (s)


class ZenohComponent(Output):
    """The Zenoh output as a part of the daemon; ``required``: a session that cannot be opened at
    start is a :class:`StartupError` instead of ``Degraded.ZENOH_DOWN`` with retries."""

    def __init__(self, bus: Bus, output: ZenohOutput, required: bool = False,
                 retry_first_s: float = RETRY_FIRST_S, retry_max_s: float = RETRY_MAX_S) -> None:
        super().__init__("zenoh", bus)
        self.output = output
        self.required = required
        self.retry_first_s = retry_first_s
        self.retry_max_s = retry_max_s
        self.errors = 0
        self.open_attempts = 0
        self.open_failures = 0
        self._retry: asyncio.Task[None] | None = None
        self._opening: asyncio.Future[None] | None = None

    async def start(self) -> None:
        try:
            await self._open()
        except ZenohOutputError as exc:
            if self.required:
                raise StartupError(f"zenoh: {exc} (zenoh.required = true)") from None
            log.error("zenoh: %s; running without Zenoh (degraded: zenoh_down), retrying in "
                      "%.0f s", exc, self.retry_first_s)
            self._state = DeviceState.UNAVAILABLE
            self._retry = asyncio.create_task(self._retry_open(), name="zenoh-retry")
            return
        await super().start()

    async def _open(self) -> None:
        self.open_attempts += 1
        # shielded: a stop while the worker thread opens waits for it (stop()), so that a session
        # opened after all is closed rather than leaked
        self._opening = asyncio.get_running_loop().run_in_executor(None, self.output.open)
        try:
            await asyncio.shield(self._opening)
        except ZenohOutputError:
            self.open_failures += 1
            raise
        finally:
            if self._opening.done():
                self._opening = None

    async def _retry_open(self) -> None:
        """Open the session again with backoff until it opens; then start publishing."""
        delay = self.retry_first_s
        while True:
            await asyncio.sleep(delay)
            try:
                await self._open()
            except ZenohOutputError as exc:
                delay = min(2.0 * delay, self.retry_max_s)
                log.debug("zenoh: still cannot open the session (%s); next try in %.0f s",
                          exc, delay)
                continue
            log.warning("zenoh: session open after %d attempts; publishing again",
                        self.open_attempts)
            self._retry = None
            await super().start()
            return

    async def stop(self) -> None:
        if self._retry is not None:
            self._retry.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._retry
            self._retry = None
        if self._opening is not None:
            with contextlib.suppress(Exception):
                await self._opening  # bounded by open_timeout_s (ZenohOutput.open)
            self._opening = None
        await super().stop()
        await asyncio.get_running_loop().run_in_executor(None, self.output.close)

    def degraded(self, now: float) -> Degraded:
        return Degraded.ZENOH_DOWN if self._state == DeviceState.UNAVAILABLE else Degraded.NONE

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
        out["zenoh_open_attempts"] = self.open_attempts
        out["zenoh_open_failures"] = self.open_failures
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
    zc = cfg["zenoh"]
    if zc.get("required", False) and not zc["enabled"]:
        raise ConfigError("zenoh.required = true needs zenoh.enabled = true")
    if zc["enabled"]:
        make_output(cfg)


@register("zenoh", order=41, check=check)
def build(ctx: BuildContext) -> list[Component]:
    if not ctx.cfg["zenoh"]["enabled"]:
        return []
    snapshot = MapSnapshot()
    core: CoreRunner | None = ctx.shared.get("core")
    if core is not None:
        core.add_map_listener(snapshot.update)
    time_source = ctx.shared["time"]
    # the daemon's own UTC (null in the payloads while it is not trusted)
    output = make_output(ctx.cfg, map_provider=snapshot,
                         unix_clock=lambda: time_source.unix_time(time.monotonic()))
    ctx.shared["zenoh_output"] = output  # its session carries the ROS 2 output (ros2.py)
    return [ZenohComponent(ctx.bus, output,
                           required=bool(ctx.cfg["zenoh"].get("required", False)))]
