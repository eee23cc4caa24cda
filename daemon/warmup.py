"""Compile the numba core ahead of time, in parallel, into the on-disk cache.

numba compiles each kernel on its first call and, with ``cache=True``, stores the machine code in
``NUMBA_CACHE_DIR``. From an empty cache that takes about 30 s of CPU on a two-core x86 machine
(minutes on a small ARM board); from a filled cache, about 2 s. The daemon must never compile while
its links are open (a compile on the event loop stalls every driver: samples are then stamped late,
which looks like a clock step), so it compiles before it opens any device:

* :func:`ensure_compiled` fills the cache when it is cold, in parallel worker processes (one per
  core, up to 2: the parts below are independent), logs each part as a worker reports it finished
  (which part, how long, how many of all), and leaves a marker in the cache directory;
* :func:`exercise` then runs every kernel once in the daemon's own process, with the argument types
  of the real run, so that nothing is left to load or compile after READY;
* :func:`watch_late_compiles` logs any compilation that still happens afterwards (a missing
  warm-up path is a bug: the log line names the kernel).

``skynav warmup`` runs the first step by hand (an install step; the systemd unit runs it too).
Parts are named so that workers split the work without compiling the same kernels twice.
"""

from __future__ import annotations

import logging
import math
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import IO

import numpy as np
from numba.core import event

log = logging.getLogger("skynav.warmup")

MARKER = ".skynav-compiled"


# --------------------------------------------------------------------------------------------------
# The parts: each calls its kernels with the argument types of a real run
# --------------------------------------------------------------------------------------------------


def _head_direction() -> None:
    from .core.head_direction import HeadDirectionNetwork
    from .core.params import NavParams

    p = NavParams()
    hd = HeadDirectionNetwork(n_heading=p.hd_n_heading, n_height=p.hd_n_height)
    hd.reset(0.1, 0.0)
    hd.inject(0.2, 0.0, 0.5)
    hd.inject_cells(1.0, 1.0, 0.1)
    hd.step(0.01, 0.0)
    hd.centre_cells()
    hd.heading_rad()


def _grid_cells() -> None:
    from .core.grid_cells import GridCellNetwork

    gc = GridCellNetwork()
    gc.reset(0.0, 0.0, 0.0)
    gc.inject_cells(1.0, 1.0, 1.0, 0.1)
    gc.step(1.0, 0.0, 0.1, 0.1)
    gc.centre_cells()


def _compass() -> None:
    """The sky pipeline's solve on a real (Rayleigh) daytime sky, through every branch a run takes:
    raw ($PSKYR) units with the sun-side cue and angle ($PSKYA) units, tilted and level, without a
    prior (the confirmation track) and with one (the gyro-propagated heading), and at night."""
    from .core.angles import body_to_nav
    from .core.compass import (
        CompassParams,
        SkyCompass,
        calibrate_channels,
        unit_intensities,
    )
    from .core.skylight import rayleigh_channels, ring_mount, zenith_mount
    from .core.sun import sun_position, sun_vector_ned

    rows = [ring_mount(math.radians(a), math.radians(45.0)) for a in range(0, 360, 45)]
    rows.append(zenith_mount(0.0))
    d = np.array([r[0] for r in rows])
    r1 = np.array([r[1] for r in rows])
    r2 = np.array([r[2] for r in rows])
    k = len(rows)
    offsets, gains = np.zeros((k, 4)), np.ones((k, 4))
    lat, lon, t0 = 45.0, 8.0, 1_652_349_600.0  # 2022-05-12 10:00 UTC: the sun well up
    compass = SkyCompass(d, r1, r2, np.ones(k), CompassParams())
    nan = math.nan
    for i in range(8):
        t = t0 + 0.1 * i
        psi, roll, pitch = 1.0 + 0.01 * i, 0.03, -0.02
        sun = sun_vector_ned(*sun_position(t, lat, lon))
        c_bn = body_to_nav(roll, pitch, psi)
        raw = np.array([rayleigh_channels(sun, c_bn, d[j], r1[j], r2[j]) for j in range(k)])
        phis, dops = calibrate_channels(raw, offsets, gains)
        s0 = unit_intensities(raw, offsets, gains)
        prior = (psi, 0.05) if i >= 4 else (nan, nan)
        compass.update(t, lat, lon, phis, dops, roll, pitch, prior[0], prior[1], s0)
        compass.update(t, lat, lon, phis, dops, 0.0, 0.0, prior[0], prior[1], None)
    compass.update(t0 + 12 * 3600.0, lat, lon, phis, dops, 0.0, 0.0, nan, nan, None)


def _route_image(s_m: float, width: int = 160, height: int = 120) -> np.ndarray:
    """A view that depends only on the distance along a synthetic loop (seeded texture blocks):
    the same place looks the same on every lap, so the warm-up recognises places."""
    block = int(s_m // 2.0)
    img = np.random.default_rng(block).integers(0, 255, (height, width), dtype=np.uint8)
    shift = int((s_m % 2.0) / 2.0 * 16)
    return np.roll(img, -shift, axis=1)


def _drive(nav, laps: float, loop_m: float = 12.0, speed_mps: float = 2.0, dt_s: float = 0.2,
           images: bool = True) -> None:
    from .core.navigator import FrameInput, HeadingInput

    n = int(laps * loop_m / (speed_mps * dt_s))
    for i in range(n):
        s = (i * speed_mps * dt_s) % loop_m
        # a square loop, heading by side (absolute, clockwise from north)
        heading = (int(s // (loop_m / 4)) * 0.5 * math.pi) % (2 * math.pi)
        img = _route_image(s) if images else None
        nav.step(FrameInput(img, dt_s, HeadingInput(heading, 1e-4, True), speed_mps=speed_mps,
                            t_s=1.7e9 + i * dt_s))


def _navigator() -> None:
    """Whole navigation steps as a run makes them, for every descriptor kind: a loop driven twice
    (nodes by distance, sequence matching, loop closures), frames without a heading or an image,
    then a restart on the stored map somewhere along it (relocalization)."""
    from .core.navigator import FrameInput, HeadingInput, Navigator
    from .core.params import TEMPLATE_KINDS, NavParams

    img = _route_image(0.0)
    for kind in TEMPLATE_KINDS:
        params = NavParams(template_kind=kind)
        nav = Navigator(params)
        _drive(nav, 1.8)
        nav.step(FrameInput(img, 0.1, HeadingInput(), speed_mps=1.0))
        nav.step(FrameInput(None, 0.1, HeadingInput(0.3, 1e-4, True), speed_mps=None))
        arrays = nav.map.to_arrays()
        stored = {**arrays, "data": nav.templates.templates, "headings": nav.templates.headings,
                  "tags": nav.templates.tags}
        again = Navigator(params)
        again.load_map(stored, kind, descriptor_kind=kind)
        _drive(again, 0.8)


def _descriptors() -> None:
    """Every descriptor kind's extraction from a camera frame (uint8, C-contiguous, as the drivers
    deliver it), with the navigator's own parameters; the navigator part finds them in the
    cache."""
    from .core.descriptors import is_featureless, make_descriptor
    from .core.params import TEMPLATE_KINDS, NavParams

    img = _route_image(0.0)
    for kind in TEMPLATE_KINDS:
        p = NavParams(template_kind=kind)
        d = make_descriptor(kind, p.template_width, p.template_height, p.patch_size,
                            p.seqslam_patch_px, p.hog_cell_px, p.hog_bins)
        is_featureless(d.extract(img))


# The networks are the longest compiles, and the navigator reuses them from the cache.
PARTS: dict[str, Callable[[], None]] = {
    "grid_cells": _grid_cells,
    "head_direction": _head_direction,
    "compass": _compass,
    "descriptors": _descriptors,
    "navigator": _navigator,
}
# How ensure_compiled splits the parts over two workers (about 15.5 and 14.5 s, cold, on a quiet
# two-core PC; the navigator part after the networks was 19 s against the compass' 13 s). Both
# networks run the same volume kernels (skynav.core.attractor), so they compile in one worker, and
# the navigator, which drives them, after them there. The descriptors go first in the other
# worker: they are in the cache long before the navigator part needs them.
_WORKER_PLAN = (("grid_cells", "head_direction", "navigator"), ("descriptors", "compass"))


PROGRESS_TAG = "skynav-warmup-part"  # a worker's stdout line: TAG PART SECONDS, as a part finishes


class _Progress:
    """Logs each part as a worker reports it finished: which part, how long, how many of all."""

    def __init__(self, total: int) -> None:
        self.total = total
        self.done = 0
        self._lock = threading.Lock()  # one reader thread per worker

    def follow(self, pipe: IO[bytes]) -> None:
        """Read a worker's stdout to its end, logging every progress line in it."""
        for raw in pipe:
            fields = raw.decode(errors="replace").split()
            if len(fields) != 3 or fields[0] != PROGRESS_TAG:
                continue  # anything else a library prints
            try:
                seconds = float(fields[2])
            except ValueError:
                continue
            with self._lock:
                self.done += 1
                log.info("compiled %s in %.1f s (%d of %d)", fields[1], seconds, self.done,
                         self.total)


def exercise(parts: Iterable[str] = PARTS) -> float:
    """Run the named parts in this process (compiling or loading from the cache); seconds taken."""
    t0 = time.perf_counter()
    for name in parts:
        PARTS[name]()
    return time.perf_counter() - t0


# --------------------------------------------------------------------------------------------------
# The cache
# --------------------------------------------------------------------------------------------------


def cache_dir() -> Path | None:
    """numba's cache directory for this process (None: numba's default, next to the sources)."""
    d = os.environ.get("NUMBA_CACHE_DIR")
    return Path(d) if d else None


def sources_stamp() -> str:
    """What numba's cache entries depend on besides the sources' contents (the cache directory's
    tag covers those): where the compiled modules are and their files' mtime and size. numba keys
    its cache by the source file's location and checks its stamp, so a fresh clone, a move or a
    reinstall of the same version misses the cache even though the tag is the same."""
    import hashlib

    from .numba_cache import compiled_sources

    h = hashlib.sha256()
    for p in compiled_sources():
        st = p.stat()
        h.update(f"{p}\0{st.st_mtime_ns}\0{st.st_size}\n".encode())
    return h.hexdigest()[:16]


def is_compiled() -> bool:
    """True when a previous warm-up filled this cache directory for these very source files."""
    d = cache_dir()
    if d is None:
        return False
    try:
        lines = (d / MARKER).read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError):
        return False
    return bool(lines) and lines[0] == f"sources {sources_stamp()}"


def ensure_compiled(jobs: int | None = None, timeout_s: float = 1800.0) -> float:
    """Fill the cache if it is cold: parallel worker processes, then the marker. Returns seconds
    spent (0 when it was warm). Raises RuntimeError with the worker's last line if one fails."""
    if is_compiled():
        return 0.0
    d = cache_dir()
    jobs = max(1, min(jobs or os.cpu_count() or 1, len(_WORKER_PLAN)))
    log.info(
        "compiling the navigation core into %s (first start after an install or upgrade: about "
        "16 s on a two-core PC, minutes on a small ARM board; later starts take about 2 s)",
        d if d is not None else "numba's default cache",
    )
    t0 = time.perf_counter()
    plans = _WORKER_PLAN if jobs > 1 else (tuple(PARTS),)
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "skynav.warmup", *plan],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            env=dict(os.environ),
        )
        for plan in plans
    ]
    progress = _Progress(sum(len(plan) for plan in plans))
    # a reader per pipe: the workers' progress is logged as each part finishes, and neither
    # worker can block on a full pipe while the other is waited for
    readers = [threading.Thread(target=progress.follow, args=(p.stdout,), daemon=True)
               for p in procs]
    errors: list[bytes] = [b""] * len(procs)

    def read_stderr(i: int) -> None:
        errors[i] = procs[i].stderr.read()

    readers += [threading.Thread(target=read_stderr, args=(i,), daemon=True)
                for i in range(len(procs))]
    for r in readers:
        r.start()
    failures = []
    for i, p in enumerate(procs):
        try:
            p.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
            failures.append(f"compilation did not finish within {timeout_s:.0f} s")
            continue
        if p.returncode != 0:
            readers[len(procs) + i].join()  # the pipe ends with the worker
            lines = errors[i].decode(errors="replace").strip().splitlines()
            failures.append(lines[-1] if lines else f"exit status {p.returncode}")
    for r in readers:
        r.join()
    for p in procs:
        p.stdout.close()
        p.stderr.close()
    if failures:
        raise RuntimeError("compiling the navigation core failed: " + "; ".join(failures))
    took = time.perf_counter() - t0
    if d is not None:
        d.mkdir(parents=True, exist_ok=True)
        (d / MARKER).write_text(f"sources {sources_stamp()}\ncompiled in {took:.1f} s\n")
    log.info("navigation core compiled in %.1f s", took)
    return took


class _LateCompileLogger(event.Listener):
    """A compilation after warm-up is logged: it stalls whatever thread it happens on."""

    def on_start(self, ev: event.Event) -> None:
        disp = ev.data.get("dispatcher")
        name = getattr(getattr(disp, "py_func", None), "__qualname__", repr(disp))
        log.warning("compiling %s%s at run time: a warm-up path is missing", name,
                    tuple(ev.data.get("args", ())))

    def on_end(self, ev: event.Event) -> None:
        pass


def watch_late_compiles() -> None:
    """From now on, log every numba compilation (there should be none after warm-up)."""
    event.register("numba:compile", _LateCompileLogger())


def main(argv: list[str]) -> int:
    """Worker entry point: ``python -m skynav.warmup PART [PART ...]``."""
    unknown = [a for a in argv if a not in PARTS]
    if unknown:
        print(f"unknown warm-up part(s) {unknown}; known: {sorted(PARTS)}", file=sys.stderr)
        return 2
    for name in argv or PARTS:
        took = exercise((name,))
        print(f"{PROGRESS_TAG} {name} {took:.3f}", flush=True)  # read by _Progress
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
