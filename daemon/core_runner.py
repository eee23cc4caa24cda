"""The core runner: camera frames in, navigation steps in the core thread, the map kept on disk.

    CAMERA_FRAME -> [core thread] Navigator.step -> MapSync.collect -> CORE_STEP
                                                 -> [map-writer thread] MapSync.write -> NODE

Policies that live here, and only here:

* **latest frame**: a frame that arrives while a step runs is dropped (counted), never queued: a
  queue would make every later step late;
* **the map's absolute frame**: in absolute mode, mapping starts at the first valid heading (before
  it there is no direction to dead-reckon in);
* **relocalization**: on a stored map the position is unknown (``Degraded.RELOCALIZING``) until the
  navigator recognises a stored place; then it is said in one log line (with the navigator's
  confidence) and as a ``"relocalized"`` node event;
* **position variance**: the navigator's own uncertainty (docs/model.md, position gate: a floor plus
  a drift per metre driven since the last recognised place), never a second model here;
* **a broken core**: ``CORE_FAILURES_FATAL`` steps failing in a row stop the daemon with a runtime
  fault (systemd restarts it and the map is reloaded) instead of mapping nothing;
* **durability**: a node is announced (``NODE``) only after its commit, so a consumer never hears of
  a node that a power cut would lose.

The navigator's arrays are touched only in the core thread; the map-writer thread only sees copied
batches; the event loop only sees immutable records.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path

from skynav.drivers.samples import CameraFrame
from skynav.drivers.worker import WorkerThread

from .bus import Bus
from .component import Component, StartupError
from .core.navigator import FrameInput, HeadingInput, Navigator, StepOutput
from .core.params import NavParams
from .estimates import Degraded, MapEdge, MapNode, NodeUpdate
from .map_store import MapStore, MapStoreError
from .map_sync import MapSync, MapWriter, SyncResult, node_record
from .topics import CAMERA_FRAME, CORE_STEP, GNSS, NODE, CoreStep

log = logging.getLogger("skynav.core_runner")

CORE_FAILURES_FATAL = 20
GNSS_SPEED_MAX_AGE_S = 1.0
MAP_SNAPSHOT_PERIOD_S = 2.0  # the Zenoh map query answers with a copy at most this old
MOVED_NODES_ANNOUNCED = 50  # per batch; a big relaxation: the map query has the rest
STEP_STOP_TIMEOUT_S = 1.5  # how long stop() waits for the step in flight


@dataclass(frozen=True)
class Position:
    """What the runner knows of the position for the published estimate (NED m, m^2)."""

    x_m: float = 0.0
    y_m: float = 0.0
    z_m: float = 0.0
    speed_mps: float = 0.0
    variance_m2: float = math.inf
    valid: bool = False
    resets: int = 0  # relocalizations so far: a discontinuity for the consumers


class CoreRunner(Component):
    """Runs the navigator on camera frames (see the module docstring)."""

    def __init__(
        self,
        bus: Bus,
        params: NavParams,
        map_path: Path,
        vehicle: str,
        spill_dirs: list[Path],
        max_pending_rows: int,
        heading_at: Callable[[float], HeadingInput],
        unix_time: Callable[[float], float],
        on_fatal: Callable[[], None],
        map_snapshot: Callable[[list[MapNode], list[MapEdge]], None] | None = None,
    ) -> None:
        super().__init__("core")
        self.bus = bus
        self.params = params
        self.map_path = map_path
        self.vehicle = vehicle
        self.spill_dirs = spill_dirs
        self.max_pending_rows = max_pending_rows
        self.heading_at = heading_at
        self.unix_time = unix_time
        self.on_fatal = on_fatal
        self.map_snapshot = map_snapshot
        self._gnss = bus[GNSS]
        self._steps = bus[CORE_STEP]
        self._nodes = bus[NODE]
        # a daemon thread: a step that never returns is abandoned at exit, not joined
        self._core_exec = WorkerThread("core")
        self._inflight: Future | None = None  # the step running in the core thread
        self._unsubscribe: Callable[[], None] | None = None
        self.nav = Navigator(params)
        self.store: MapStore | None = None
        self.sync: MapSync | None = None
        # one writer thread: durable commits take tens of ms and must not delay the core step
        self.writer: MapWriter | None = None
        self.close_result = None  # the store's CloseResult, after stop()
        self.busy = False
        self.busy_since = math.nan  # monotonic start of the step in flight
        self.last_out: StepOutput | None = None
        self.steps = 0
        self.dropped_frames = 0
        self.frames_before_heading = 0
        self.failures = 0  # consecutive
        self.loops = 0
        self.relocalizations = 0
        self.position_valid = True  # False while the rover is lost on a loaded map
        self.step_ms: list[float] = []
        self._heading_seen = params.mode != "absolute"
        self._last_frame_t = math.nan
        self._map_dirty = True
        self._last_snapshot = -math.inf
        self._closing = False
        self._loop: asyncio.AbstractEventLoop | None = None
        self.fatal = False

    # ------------------------------------------------------------------ lifecycle

    def add_map_listener(
        self, listener: Callable[[list[MapNode], list[MapEdge]], None]
    ) -> None:
        """One more consumer of the map snapshots (the Zenoh map queryable, ROS 2, the recorder,
        the live view), called after those added before it."""
        previous = self.map_snapshot
        if previous is None:
            self.map_snapshot = listener
            return

        def both(nodes: list[MapNode], edges: list[MapEdge]) -> None:
            previous(nodes, edges)
            listener(nodes, edges)

        self.map_snapshot = both
    def open_map(self) -> None:
        """Open (or create) the map file and load it; raises StartupError with one clear line.

        Damaged rows (their checksum fails) are reported by the store, quarantined and left out;
        the rest of the map is used (docs/map-store.md)."""
        try:
            self.map_path.parent.mkdir(parents=True, exist_ok=True)
            self.store = MapStore.open(self.map_path, vehicle=self.vehicle,
                                       spill_dirs=self.spill_dirs,
                                       max_pending_rows=self.max_pending_rows)
        except (MapStoreError, OSError) as exc:
            raise StartupError(
                f"{exc}. The file was not modified; move it away or set map.path to start a new "
                "map."
            ) from None
        self.sync = MapSync(self.store)
        try:
            self.sync.restore(self.nav)
        except ValueError as exc:  # a map of another template kind
            self.store.close()
            raise StartupError(f"map {self.map_path}: {exc}") from None
        if self.nav.map.n_nodes:
            self.position_valid = False
            log.info("map %s loaded: %d nodes, %d edges, %d templates; relocalizing",
                     self.map_path, self.nav.map.n_nodes, self.nav.map.n_edges,
                     len(self.nav.templates))
        else:
            log.info("map %s: new map", self.map_path)

    async def start(self) -> None:
        if self.store is None:
            self.open_map()
        self._loop = asyncio.get_running_loop()
        assert self.sync is not None
        loop = self._loop
        self.writer = MapWriter(self.sync,
                                on_result=lambda r: loop.call_soon_threadsafe(self._written, r))
        self.writer.start()
        self._unsubscribe = self.bus[CAMERA_FRAME].subscribe(self.on_frame)
        await super().start()

    async def stop(self) -> None:
        """Finish the step in flight (bounded), write what is left, close the map file."""
        self._closing = True
        if self._unsubscribe is not None:
            self._unsubscribe()
            self._unsubscribe = None
        loop = asyncio.get_running_loop()
        core_idle = True
        step = self._inflight
        if step is not None and not step.done():
            # awaited here, not by blocking a thread of the loop's default executor: a step that
            # never returns would then hold up the loop's own shutdown at exit
            done, _ = await asyncio.wait({asyncio.wrap_future(step)}, timeout=STEP_STOP_TIMEOUT_S)
            if not done:
                core_idle = False
                log.error("core step still running at shutdown; the map keeps what was committed")
        self._core_exec.shutdown(wait=False, cancel_futures=True)
        if self.writer is not None:
            nav = self.nav if core_idle else None
            self.close_result = await loop.run_in_executor(
                None, lambda: self.writer.close(nav, timeout_s=1.5))  # type: ignore[union-attr]
        elif self.store is not None:
            self.close_result = self.store.close()
        await super().stop()

    @property
    def map_exit_code(self) -> int:
        """The exit status the map asks for: 0 when saved; 75 (EX_TEMPFAIL) when unwritten rows
        wait in a journal for the next start; 74 (EX_IOERR) when rows are lost."""
        r = self.close_result
        return 0 if r is None or self.map_saved else r.exit_code

    @property
    def map_saved(self) -> bool:
        """False when rows the map accepted are not in its file at the end (journaled for the
        next start, or lost: the store's log line says which); the daemon then exits with
        :attr:`map_exit_code`."""
        r = self.close_result
        return r is None or (r.committed and not r.not_offered)

    # ------------------------------------------------------------------ frames
    def on_frame(self, frame: CameraFrame) -> None:
        if self._closing:
            return
        if self.busy:
            self.dropped_frames += 1  # latest-frame policy: never queue behind the core
            return
        if not self._heading_seen:
            # The map's frame is absolute (north-up): until the first valid heading there is no
            # direction to dead-reckon in, so mapping waits for it instead of guessing.
            if not self.heading_at(frame.t_mono).valid:
                self.frames_before_heading += 1
                return
            self._heading_seen = True
            log.info("first valid heading: mapping starts")
        inp = self._frame_input(frame)
        self.busy, self.busy_since = True, time.monotonic()
        loop = asyncio.get_running_loop()
        fut = self._core_exec.submit(self._step, inp, frame.t_mono)
        self._inflight = fut
        fut.add_done_callback(lambda f: loop.call_soon_threadsafe(self._step_done, f))

    def _frame_input(self, frame: CameraFrame) -> FrameInput:
        dt = 0.0 if math.isnan(self._last_frame_t) else max(0.0, frame.t_mono - self._last_frame_t)
        self._last_frame_t = frame.t_mono
        speed = None
        g = self._gnss.latest
        if (g is not None and g.fix_type >= 2 and frame.t_mono - g.t_mono < GNSS_SPEED_MAX_AGE_S
                and math.isfinite(g.ground_speed_mps)):
            speed = g.ground_speed_mps
        unix = self.unix_time(frame.t_mono)
        return FrameInput(
            frame.left,
            dt,
            self.heading_at(frame.t_mono),
            speed_mps=speed,
            # node creation times are Unix seconds: the autopilot's UTC when it is trusted, else
            # the host's clock (every node gets a time; only UTC is used for the sun)
            t_s=unix if math.isfinite(unix) else time.time(),
        )

    def _step(self, inp: FrameInput, t_mono: float):
        """Runs in the core thread, the only thread that touches the navigator's arrays."""
        t0 = time.perf_counter()
        out = self.nav.step(inp, timer=time.perf_counter)
        assert self.sync is not None
        batch = self.sync.collect(self.nav)
        if batch is not None:
            self._map_dirty = True
        snapshot = None
        now = time.monotonic()
        if self.map_snapshot is not None and self._map_dirty \
                and now - self._last_snapshot > MAP_SNAPSHOT_PERIOD_S:
            snapshot = self.sync.snapshot_rows(self.nav)
            self._map_dirty = False
            self._last_snapshot = now
        return out, batch, (time.perf_counter() - t0) * 1e3, snapshot, t_mono

    def _step_done(self, fut: Future) -> None:
        self.busy = False
        try:
            out, batch, ms, snapshot, t_frame = fut.result()
        except Exception:  # a bug in the core: logged, kept alive unless it persists
            self.failures += 1
            if self.failures == 1:
                log.exception("core step failed")
            if self.failures >= CORE_FAILURES_FATAL and not self.fatal:
                self.fatal = True
                log.error("the core step failed on %d frames in a row; stopping with a runtime "
                          "fault", self.failures)
                self.on_fatal()
            return
        self.failures = 0
        if snapshot is not None and self.map_snapshot is not None:
            self.map_snapshot(*snapshot)
        if batch is not None and self.writer is not None:
            self.writer.submit(batch)  # while closing, cancelled and taken by the final collect
        self.last_out, self.steps = out, self.steps + 1
        self.step_ms.append(ms)
        if len(self.step_ms) > 1000:
            del self.step_ms[:500]
        self.loops += out.node_event == "closed_loop"
        if out.node_event == "relocalized":
            self.relocalizations += 1
            log.info("relocalized at stored node %d (confidence %.2f): the position is known again",
                     out.node_id, out.place_score)
            # the core thread is idle here (the next frame is submitted from this loop only)
            n = self.nav.map.node(out.node_id)
            self._nodes.publish(NodeUpdate(
                node_record(n.id, (n.x, n.y, n.z, n.psi), n.template_id, n.created_t),
                "relocalized"))
        elif out.localized and not self.position_valid:
            log.info("position known again")
        self.position_valid = out.localized
        self._steps.publish(CoreStep(t_frame, out, ms))

    def _written(self, result: SyncResult) -> None:
        """A batch was committed (or failed and stays queued): now its nodes may be announced."""
        for node in result.created:
            self._nodes.publish(NodeUpdate(node, "created"))
        for node in result.moved[:MOVED_NODES_ANNOUNCED]:
            self._nodes.publish(NodeUpdate(node, "moved"))

    # ------------------------------------------------------------------ what others read
    def position(self) -> Position:
        out = self.last_out
        if out is None:
            return Position(valid=False, resets=self.relocalizations)
        sigma = out.position_sigma_m
        valid = self.position_valid and math.isfinite(sigma)
        return Position(out.x_m, out.y_m, out.z_m, out.speed_mps,
                        sigma * sigma if valid else math.inf, valid, self.relocalizations)

    def stuck(self, now: float, limit_s: float) -> bool:
        """A step has been running for more than ``limit_s`` (the watchdog stops feeding)."""
        return self.busy and now - self.busy_since > limit_s

    def degraded(self, now: float) -> Degraded:
        d = Degraded.NONE
        if not self.position_valid:
            d |= Degraded.RELOCALIZING
        if self.sync is not None and not self.sync.healthy:
            d |= Degraded.MAP_STORE
        return d

    def stats(self) -> dict[str, int]:
        m = self.nav.map
        return {
            "core_steps": self.steps,
            "dropped_frames": self.dropped_frames,
            "frames_before_heading": self.frames_before_heading,
            "nodes": m.n_nodes,
            "edges": m.n_edges,
            "templates": len(self.nav.templates),
            "loops": self.loops,
            "relocalizations": self.relocalizations,
            **(self.sync.stats() if self.sync is not None else {}),
        }
