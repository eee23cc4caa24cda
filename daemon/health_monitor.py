"""The health monitor: once a second, what holds, said everywhere it must be said.

    components' degraded(now)  --OR-->  Health (start-up grace, one log line per change)
        -> STATUS topic (Zenoh status, MAVLink HEARTBEAT), sd_notify STATUS=, the CLI's status line
    event loop alive, core step not stuck  -> the watchdog's liveness checks
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Callable, Sequence

from .bus import Bus
from .component import Component
from .core_runner import CoreRunner
from .estimates import Degraded, StatusReport
from .estimator import Estimator
from .health import Health
from .sd_notify import Notifier, Watchdog
from .topics import STATUS

log = logging.getLogger("skynav.health")

LOOP_STALL_S = 2.0


class HealthMonitor(Component):
    """See the module docstring. ``counters`` adds counters of parts that are not components
    (the publisher); ``on_status`` gets the mode line (the CLI's status line, tests), after its
    ``take_counters(now, counters)`` if it has one."""

    def __init__(
        self,
        bus: Bus,
        components: Sequence[Component],
        health: Health,
        estimator: Estimator,
        notifier: Notifier,
        watchdog: Watchdog,
        core: CoreRunner | None,
        core_stall_s: float,
        counters: Callable[[], dict[str, int]] = dict,
        on_status: Callable[[str], None] | None = None,
        period_s: float = 1.0,
    ) -> None:
        super().__init__("health")
        self.bus = bus
        self.components = list(components)
        self.health = health
        self.estimator = estimator
        self.notifier = notifier
        self.watchdog = watchdog
        self.core = core
        self.core_stall_s = core_stall_s
        self.extra_counters = counters
        self.on_status = on_status
        self.period_s = period_s
        self.degraded = Degraded.STARTING
        self._status = bus[STATUS]
        self._t_start = time.monotonic()
        self._task: asyncio.Task[None] | None = None
        watchdog.register("loop", LOOP_STALL_S)
        watchdog.register("core", core_stall_s)
        watchdog.beat("loop")
        watchdog.beat("core")

    def conditions(self, now: float) -> Degraded:
        d = Degraded.NONE
        for c in self.components:
            try:
                d |= c.degraded(now)
            except Exception:  # a part's bug must not end the health reporting
                log.exception("degraded() of %s failed", c.name)
        return d

    def evaluate(self, now: float) -> Degraded:
        self.degraded = self.health.evaluate(self.conditions(now), now - self._t_start)
        return self.degraded

    def counters(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for c in self.components:
            out.update(c.stats())
        out.update(self.extra_counters())
        return out

    def mode_line(self, now: float) -> str:
        est = self.estimator(now)
        nodes = loops = 0
        if self.core is not None:
            nodes, loops = self.core.nav.map.n_nodes, self.core.loops
        valid = est.heading_valid
        return Health.mode_line(
            self.degraded, valid,
            math.degrees(est.heading_rad) if valid else math.nan,
            math.degrees(math.sqrt(est.heading_var_rad2)) if valid else math.nan,
            nodes, loops)

    def tick(self, now: float) -> None:
        self.watchdog.beat("loop")
        if self.core is None or not self.core.stuck(now, 0.5 * self.core_stall_s):
            # an idle core (no camera frames) is alive; only a step that never returns is stuck
            self.watchdog.beat("core")
        self.evaluate(now)
        text = self.mode_line(now)
        self.notifier.status(text)
        counters = self.counters()
        self._status.publish(StatusReport(now, self.degraded, text, counters))
        if self.on_status is not None:
            # a status line that shows the output rate takes the counters first (the CLI's)
            take_counters = getattr(self.on_status, "take_counters", None)
            if take_counters is not None:
                take_counters(now, counters)
            self.on_status(text)

    async def _run(self) -> None:
        next_t = time.monotonic()
        while True:
            try:
                self.tick(time.monotonic())
            except Exception:  # a fault here must not silently end the health reporting
                log.exception("health tick failed; continuing")
            next_t += self.period_s
            await asyncio.sleep(max(0.0, next_t - time.monotonic()))

    async def start(self) -> None:
        self._t_start = time.monotonic()
        self.evaluate(self._t_start)
        self._task = asyncio.create_task(self._run(), name="health")
        await super().start()

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            await asyncio.gather(self._task, return_exceptions=True)
            self._task = None
        await super().stop()
