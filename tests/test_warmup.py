"""Compiling the core ahead of time: the parallel warm-up, its marker, its errors, and the watch for
kernels that still compile after it (each of which would stall the thread it runs on)."""

from __future__ import annotations

import logging
import os
import subprocess
import sys
from pathlib import Path

import pytest
from numba import njit
from skynav import warmup


def test_a_warm_cache_spawns_no_worker(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))
    (tmp_path / warmup.MARKER).write_text(f"sources {warmup.sources_stamp()}\ncompiled\n")

    def no_spawn(*a, **k):
        raise AssertionError("a worker was started for a warm cache")

    monkeypatch.setattr(subprocess, "Popen", no_spawn)
    assert warmup.ensure_compiled() == 0.0


def test_a_marker_of_other_source_files_is_not_a_warm_cache(tmp_path: Path, monkeypatch) -> None:
    """numba keys its cache by the source files' location and mtime: a marker left by another
    checkout or install of the same sources (same tag) must not skip the parallel compile."""
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))
    (tmp_path / warmup.MARKER).write_text("compiled in 17.5 s\n")  # the previous marker format
    assert not warmup.is_compiled()
    (tmp_path / warmup.MARKER).write_text("sources 0123456789abcdef\ncompiled\n")
    assert not warmup.is_compiled()
    (tmp_path / warmup.MARKER).write_text(f"sources {warmup.sources_stamp()}\ncompiled\n")
    assert warmup.is_compiled()


def test_a_failing_worker_is_one_error_and_leaves_no_marker(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(warmup, "_WORKER_PLAN", (("no_such_part",), ("neither",)))
    with pytest.raises(RuntimeError, match="unknown warm-up part"):
        warmup.ensure_compiled(jobs=2)
    assert not (tmp_path / warmup.MARKER).exists()



def test_the_warm_up_logs_each_part_as_it_finishes(tmp_path: Path, monkeypatch, caplog) -> None:
    """One line per part, from both workers, as it finishes: which part, how long, how many of
    all (a cold compile shows progress). Starts from a copy of this machine's compiled core
    without its marker, so the workers run every part but load rather than compile."""
    import re
    import shutil

    from skynav.numba_cache import numba_cache_tag, user_cache_base

    warm = user_cache_base() / numba_cache_tag()
    cache = tmp_path / "cache"
    if warm.is_dir():
        shutil.copytree(warm, cache, ignore=shutil.ignore_patterns(warmup.MARKER))
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(cache))
    with caplog.at_level(logging.INFO, logger="skynav.warmup"):
        took = warmup.ensure_compiled(jobs=2)
    assert took > 0.0
    line = re.compile(r"compiled (\w+) in (\d+\.\d) s \((\d) of (\d)\)$")
    found = [m for r in caplog.records if (m := line.match(r.getMessage()))]
    assert sorted(m[1] for m in found) == sorted(warmup.PARTS)
    assert [int(m[3]) for m in found] == list(range(1, len(warmup.PARTS) + 1))
    assert {int(m[4]) for m in found} == {len(warmup.PARTS)}
    assert all(float(m[2]) <= took + 0.1 for m in found)
    # each worker's parts are logged in the order it runs them
    order = [m[1] for m in found]
    for plan in warmup._WORKER_PLAN:
        assert [p for p in order if p in plan] == list(plan)


def test_the_worker_plan_runs_every_part_once() -> None:
    # a part left out of the plan would be compiled in the daemon's own process after the
    # workers, serially, on every cold start; a part listed twice would compile twice
    planned = [part for plan in warmup._WORKER_PLAN for part in plan]
    assert sorted(planned) == sorted(warmup.PARTS)

def test_worker_entry_point_rejects_unknown_parts() -> None:
    res = subprocess.run([sys.executable, "-m", "skynav.warmup", "bogus"], capture_output=True,
                         text=True, timeout=60)
    assert res.returncode == 2 and "bogus" in res.stderr


def test_a_compile_after_warm_up_is_logged_with_the_kernel_name(caplog) -> None:
    from numba.core import event

    @njit
    def never_warmed(x):
        return x + 1

    before = list(event._registered.get("numba:compile", []))  # noqa: SLF001 - restore after
    try:
        warmup.watch_late_compiles()
        with caplog.at_level(logging.WARNING, logger="skynav.warmup"):
            never_warmed(1)
    finally:
        event._registered["numba:compile"] = before  # noqa: SLF001
    assert any("never_warmed" in r.getMessage() and "at run time" in r.getMessage()
               for r in caplog.records)


def test_the_daemon_parts_cover_every_kernel_the_simulated_run_uses(caplog) -> None:
    """After the warm-up parts, a whole simulated navigation step sequence compiles nothing new."""
    import math

    import numpy as np
    from numba.core import event
    from skynav.core.navigator import FrameInput, HeadingInput, Navigator
    from skynav.core.params import NavParams

    warmup.exercise()
    before = list(event._registered.get("numba:compile", []))  # noqa: SLF001
    try:
        warmup.watch_late_compiles()
        with caplog.at_level(logging.WARNING, logger="skynav.warmup"):
            nav = Navigator(NavParams(template_kind="patch2d", vt_threshold=0.3))
            rng = np.random.default_rng(5)
            for i in range(20):
                img = rng.integers(0, 255, (120, 160), dtype=np.uint8)
                nav.step(FrameInput(img, 0.1, HeadingInput(0.05 * i % math.tau, 3e-4, True),
                                    speed_mps=1.2, t_s=1.7e9 + i))
            warmup.exercise(["compass"])
    finally:
        event._registered["numba:compile"] = before  # noqa: SLF001
    late = [r.getMessage() for r in caplog.records if "at run time" in r.getMessage()]
    assert late == []


def test_after_the_warm_up_a_mapping_run_and_a_relocalization_compile_nothing(caplog) -> None:
    """The simulated world (rendered views, not the warm-up's own), driven twice round and then
    restarted on the stored map: recognition, loop closures and the relocalization run, and not
    one kernel is compiled after the warm-up (each would stall the core thread and grow memory
    by LLVM's footprint)."""
    import itertools

    from numba.core import event
    from skynav.core.navigator import FrameInput, HeadingInput, Navigator
    from skynav.core.params import NavParams
    from skynav.hil.rover_sim import RoverSim, SimConfig

    # the simulator's own sky and rendering first: their kernels are not the daemon's
    route = list(itertools.islice(
        RoverSim(SimConfig(seed=2, laps=3, side_m=8.0, speed_mps=2.0)).steps(), 330))
    warmup.exercise()
    loaded = _overloads()
    events: list[str] = []

    def drive(nav: Navigator, steps: list) -> None:
        for st in steps:
            out = nav.step(FrameInput(st.image, 0.1, HeadingInput(st.heading_rad, 1e-4, True),
                                      speed_mps=st.speed_mps, t_s=st.unix_time_s))
            events.append(out.node_event)

    before = list(event._registered.get("numba:compile", []))  # noqa: SLF001
    try:
        warmup.watch_late_compiles()
        with caplog.at_level(logging.WARNING, logger="skynav.warmup"):
            nav = Navigator(NavParams())
            drive(nav, route)  # 2 laps of 32 m at 0.2 m per frame
            stored = {**nav.map.to_arrays(), "data": nav.templates.templates,
                      "headings": nav.templates.headings, "tags": nav.templates.tags}
            again = Navigator(NavParams())
            again.load_map(stored, nav.templates.kind, descriptor_kind=nav.templates.kind)
            drive(again, route[40:160])
    finally:
        event._registered["numba:compile"] = before  # noqa: SLF001
    assert "closed_loop" in events and "relocalized" in events, sorted(set(events))
    late = [r.getMessage() for r in caplog.records if "at run time" in r.getMessage()]
    assert late == []
    # stricter than the compile events: no kernel signature was even loaded from the disk cache
    # after the warm-up (a cache hit does not count as a compile, a missing warm-up path would)
    new = {k: v for k, v in _overloads().items() if v != loaded.get(k, set())}
    assert new == {}


def _overloads() -> dict[str, set]:
    """Every compiled signature of every kernel of the core, by kernel."""
    import importlib
    import pkgutil

    from numba.core.registry import CPUDispatcher
    from skynav import core

    out: dict[str, set] = {}
    for info in pkgutil.iter_modules(core.__path__):
        mod = importlib.import_module(f"skynav.core.{info.name}")
        for name, obj in vars(mod).items():
            if isinstance(obj, CPUDispatcher) and obj.__module__ == mod.__name__:
                out[f"{info.name}.{name}"] = set(obj.overloads)
    return out


def test_the_command_line_chooses_the_cache_before_numba_reads_its_configuration(
        tmp_path: Path) -> None:
    """numba reads NUMBA_CACHE_DIR once, when it is imported: if the CLI module imported it, the
    daemon would compile into the base folder while the warm-up workers fill the tagged one, and
    every cold start would compile twice (seen: 17 s in the workers, then 25 s in the daemon)."""
    code = (
        "import os, sys\n"
        "from pathlib import Path\n"
        "os.environ.pop('NUMBA_CACHE_DIR', None); os.environ.pop('NUMBA_CACHE_DIR_BASE', None)\n"
        "from skynav import cli\n"
        "assert 'numba' not in sys.modules, 'skynav.cli imports numba'\n"
        "chosen = cli.choose_numba_cache(Path(sys.argv[1]))\n"
        "import numba.core.config as c\n"
        "print(chosen); print(c.CACHE_DIR)\n"
    )
    env = {k: v for k, v in os.environ.items()
           if k not in ("NUMBA_CACHE_DIR", "NUMBA_CACHE_DIR_BASE")}
    env["XDG_CACHE_HOME"] = str(tmp_path / "xdg")
    res = subprocess.run([sys.executable, "-c", code, str(tmp_path / "base")], capture_output=True,
                         text=True, timeout=120, env=env)
    assert res.returncode == 0, res.stderr
    chosen, used = res.stdout.split()
    assert Path(chosen).parent == tmp_path / "base" and used == chosen


def test_the_descriptor_kinds_the_model_accepts_are_the_ones_the_core_has() -> None:
    from skynav.core.descriptors import DESCRIPTOR_KINDS
    from skynav.core.params import TEMPLATE_KINDS

    assert TEMPLATE_KINDS == DESCRIPTOR_KINDS
