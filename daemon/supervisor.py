"""The supervisor: builds the daemon's parts from the configuration, starts them, supervises them
and stops them. It holds no policy of its own (see docs/architecture.md).

    registry (skynav.components.*) -> components, in start order:
        time source -> heading (filter, sky pipeline) -> core runner -> outputs -> devices
    fixed-rate publisher (50 Hz): Estimator -> every Output.publish_estimate, ESTIMATE topic
    health monitor (1 Hz): components' degraded(now) -> STATUS topic, sd_notify, watchdog

Every part meets the others on the typed bus (:mod:`skynav.topics`); the supervisor only wires the
three shared services (the heading filter, the time source, the core runner) into the estimator
and the health monitor, and turns what happened into the exit status (:mod:`skynav.exit_codes`).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
import time
from collections.abc import Callable
from typing import Any

from . import exit_codes
from .bus import Bus
from .component import Component, StartupError
from .config import Config
from .core_runner import CoreRunner
from .estimates import Degraded, NavEstimate
from .estimator import Estimator
from .health import Health
from .health_monitor import HealthMonitor
from .outputs.base import Output
from .publisher import FixedRatePublisher
from .registry import BuildContext, build_all
from .sd_notify import Notifier, Watchdog
from .topics import ATTITUDE, CORE_STEP, ESTIMATE, SKY_FIX, CoreStep

__all__ = ["StartupError", "Supervisor"]

log = logging.getLogger("skynav.supervisor")

CORE_STALL_S = 5.0  # a core step older than this stops the watchdog pings
STOP_TIMEOUT_S = 3.0  # per component


class Supervisor:
    """Runs the daemon until ``stop()`` (signals) or ``duration_s`` elapses; ``run()`` returns
    the exit status.

    ``simulator`` provides the simulated devices of ``skynav run --simulate`` (None on a rover);
    ``on_status`` gets the mode line once a second (the CLI's status line); ``on_step`` gets every
    core step (``CoreStep``; the simulated run scores its nodes with it).
    """

    def __init__(
        self,
        cfg: Config,
        duration_s: float | None = None,
        on_status: Callable[[str], None] | None = None,
        core_stall_s: float = CORE_STALL_S,
        on_step: Callable[[CoreStep], None] | None = None,
        simulator: Any = None,
    ) -> None:
        self.cfg = cfg
        self.duration_s = duration_s
        self.on_status = on_status
        self.on_step = on_step
        self.core_stall_s = core_stall_s
        self.simulator = simulator
        self.bus = Bus()
        self.notifier = Notifier.from_env()
        self.watchdog = Watchdog(self.notifier)
        self.components: list[Component] = []
        self.core: CoreRunner | None = None
        self.publisher: FixedRatePublisher | None = None
        self.monitor: HealthMonitor | None = None
        self.exit_code = exit_codes.OK
        self._stop = asyncio.Event()
        self._started: list[Component] = []

    # ------------------------------------------------------------------ control
    def stop(self) -> None:
        self._stop.set()

    def _fatal(self) -> None:
        """A part failed beyond repair (the core on every frame): stop with a runtime fault."""
        self.exit_code = exit_codes.RUNTIME_FAULT
        self.stop()

    @property
    def degraded(self) -> Degraded:
        return self.monitor.degraded if self.monitor is not None else Degraded.STARTING

    # ------------------------------------------------------------------ running
    async def run(self) -> int:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.add_signal_handler(sig, self.stop)
        self.bus.bind(loop)
        ctx = BuildContext(self.cfg, self.bus, simulator=self.simulator, on_fatal=self._fatal)
        self.components = build_all(ctx)  # StartupError: the CLI exits with CONFIG_ERROR
        self.core = ctx.shared.get("core")
        # every kernel is loaded (or compiled) before any device is opened: nothing compiles
        # while the links run
        await loop.run_in_executor(None, _warm_up)
        try:
            await self._start(ctx)
            self.notifier.ready(self.monitor.mode_line(time.monotonic()) if self.monitor else "")
            self.watchdog.start()
            mc = self.cfg["mavlink"]
            log.info("running (%s)", "MAVLink " + mc["url"] if mc["enabled"] else "MAVLink off")
            if self.duration_s is not None:
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self._stop.wait(), timeout=self.duration_s)
            else:
                await self._stop.wait()
        finally:
            await self._shutdown()
        return self.exit_code

    async def _start(self, ctx: BuildContext) -> None:
        heading = ctx.shared["heading"]
        time_source = ctx.shared["time"]
        outputs = [c for c in self.components if isinstance(c, Output)]
        attitude = self.bus[ATTITUDE]
        estimator = Estimator(heading, self.core, time_source, lambda: self.degraded,
                              attitude=lambda: attitude.latest)
        sinks: list[Callable[[NavEstimate], Any]] = [o.publish_estimate for o in outputs]
        sinks.append(self.bus[ESTIMATE].publish)
        self.publisher = FixedRatePublisher(
            self.cfg.publisher.rate_hz,
            estimator,
            sinks,
            sink_names=[o.name for o in outputs] + ["bus"],
            fine_wait=self.cfg.publisher.fine_wait,
            on_failure=lambda exc: self._fatal(),  # no heading stream: restart, do not linger
        )
        publisher = self.publisher
        # a valid sky fix leaves in the very next tick (docs/publisher.md)
        self.bus[SKY_FIX].subscribe(
            lambda f: publisher.phase_lock(time.monotonic()) if f.fix.valid else None)
        if self.on_step is not None:
            self.bus[CORE_STEP].subscribe(self.on_step)
        self.monitor = HealthMonitor(
            self.bus, self.components, Health(), estimator, self.notifier, self.watchdog,
            self.core, self.core_stall_s, counters=self._counters, on_status=self.on_status)
        for c in self.components:
            await c.start()
            self._started.append(c)
        publisher.start()
        await self.monitor.start()

    def _counters(self) -> dict[str, int]:
        out = self.bus.stats()
        if self.publisher is not None:
            st = self.publisher.stats()
            out["publisher_ticks"] = st.ticks
            out["publisher_missed_deadlines"] = st.missed_deadlines
        return out

    # ------------------------------------------------------------------ shutdown
    async def _shutdown(self) -> None:
        """Stop within a few seconds: publisher, health, then the parts in reverse start order."""
        self.notifier.stopping()
        self.watchdog.stop()
        if self.publisher is not None:
            await self.publisher.stop()
        if self.monitor is not None:
            await self.monitor.stop()
        for c in reversed(self._started):
            try:
                await asyncio.wait_for(c.stop(), STOP_TIMEOUT_S)
            except TimeoutError:
                log.error("%s did not stop within %.0f s", c.name, STOP_TIMEOUT_S)
            except Exception:  # noqa: BLE001 - stop the rest whatever one part does
                log.exception("stopping %s failed", c.name)
        if self.core is not None and not self.core.map_saved:
            self.exit_code = self.core.map_exit_code or exit_codes.RUNTIME_FAULT
        log.info("stopped")


def _warm_up() -> None:
    """Load every kernel from numba's cache into this process (compiling what is missing), then
    watch for stragglers (see :mod:`skynav.warmup`)."""
    from . import warmup

    took = warmup.exercise()
    warmup.watch_late_compiles()
    log.info("core ready in %.2f s", took)

