"""Kidnapped restarts: the rover wakes up anywhere along a mapped drive (E2, docs/replay.md).

    python -m skynav.replay.kidnap DATASET --out DIR [--restarts 20] [--seed 0]

The first session (Nordland: summer) builds the map once, with the rover-like sensors of
:mod:`skynav.replay.sensor_models` (a generic dataset's recorded sensors as they are). Then,
``restarts`` times, a fresh navigator loads that map (as the daemon does after a restart) and
the second session (winter) is driven from a seeded random
frame on, the rover not told where it is, until it has relocalized and driven ``after_km`` more
(or the drive ends). Reported per restart: the distance driven before the first relocalization
(km, along the track), whether it was true (the node within the correctness radius), and every
false loop or relocalization on the way (:func:`~skynav.replay.image_replay.loop_keys`). Starts
are drawn among the frames with at least ``min_left_km`` of the drive left.

Writes ``DIR/kidnap.json`` (the summary and every restart).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..core.params import NavParams
from .dataset_errors import DatasetError, SkipCounter
from .generic_dataset import ReplayFrame
from .sensor_models import SensorModels, apply_models

RESTARTS = 20
AFTER_KM = 5.0
MIN_LEFT_KM = 15.0


def _along_km(frames: list[ReplayFrame]) -> np.ndarray:
    """Cumulative ground-truth distance (km) along ``frames``."""
    from .image_replay import _distance

    d = [0.0]
    for a, b in zip(frames[:-1], frames[1:], strict=True):
        x = _distance(a, b)
        d.append(d[-1] + (x if math.isfinite(x) else 0.0))
    return np.asarray(d) / 1000.0


def run_kidnapped(dataset: str | Path, out_dir: str | Path | None = None,
                  restarts: int = RESTARTS, seed: int = 0,
                  sensors: SensorModels | None = None, after_km: float = AFTER_KM,
                  min_left_km: float = MIN_LEFT_KM, params: NavParams | None = None
                  ) -> dict[str, Any]:
    """Run the kidnapped restarts (module docstring); returns the summary (and writes it to
    ``out_dir/kidnap.json`` when given)."""
    from ..core.navigator import Navigator
    from .image_replay import (
        DEFAULT_RADIUS_M,
        _Run,
        _sessions,
        _start_pose,
        iter_dataset,
        loop_keys,
        map_arrays,
        nordland_params,
    )

    if restarts < 1:
        raise ValueError(f"restarts must be >= 1, got {restarts}")
    root = Path(dataset)
    sensors = sensors or SensorModels()  # (Nordland only: a generic dataset's are recorded)
    kind, stream = iter_dataset(root, seed, SkipCounter(True), None, heading_sigma_deg=0.0)
    sessions = _sessions(list(stream))
    if len(sessions) < 2:
        raise DatasetError(root, "kidnapped restarts need a map drive and a second drive")
    map_drive, query = sessions[0], sessions[1]
    if kind == "nordland":  # emulated from GPS: a rover's sensors; a recording's are its own
        map_drive = apply_models(map_drive, sensors, seed * 1000)
        query = apply_models(query, sensors, seed * 1000 + 1)
    if params is None:
        params = nordland_params("absolute") if kind == "nordland" else NavParams()

    base = _Run(DEFAULT_RADIUS_M)
    base.first_session = map_drive[0].session
    nav = Navigator(params)
    start = _start_pose(map_drive)
    nav.reset(start[0], start[1], 0.0, start[2])
    for f in map_drive:
        base.step(nav, f, False)
    arrays = map_arrays(nav)

    km = _along_km(query)
    eligible = np.flatnonzero(km[-1] - km >= min_left_km)
    if eligible.size == 0:
        raise DatasetError(root, f"the second drive is shorter than {min_left_km} km")
    rng = np.random.default_rng(seed + 7919)
    starts = np.sort(rng.choice(eligible, size=min(restarts, eligible.size), replace=False))

    results = []
    for s0 in starts:
        run = _Run(DEFAULT_RADIUS_M)
        run.first_session = base.first_session
        run.frames = list(base.frames)
        run.node_frame = list(base.node_frame)
        lost = Navigator(params)
        lost.load_map(arrays, arrays["kind"])
        begin = len(run.frames)
        reloc_at = -1
        for k in range(int(s0), len(query)):
            o = run.step(lost, query[k], True)
            if reloc_at < 0 and o.localized:
                reloc_at = k
            if reloc_at >= 0 and km[k] - km[reloc_at] >= after_km:
                break
        ranges = [(0, begin), (begin, len(run.frames))]
        keys = loop_keys(run, ranges)
        first = run.relocalizations[0] if run.relocalizations else None
        true_first = None
        if first is not None and run.node_ok(first[1]):
            from .image_replay import _distance

            true_first = _distance(run.frames[first[2]],
                                   run.frames[run.node_frame[first[1]]]) <= DEFAULT_RADIUS_M
        results.append({
            "start_frame": int(query[int(s0)].index),
            "start_km": round(float(km[int(s0)]), 3),
            "relocalized_after_km": (round(float(km[reloc_at] - km[int(s0)]), 3)
                                     if reloc_at >= 0 else None),
            "first_relocalization_true": true_first,
            "false_relocalizations": keys["false_relocalizations"],
            "false_loops": keys["false_loops_session2"],
        })
    dist = np.array([r["relocalized_after_km"] for r in results
                     if r["relocalized_after_km"] is not None], dtype=np.float64)
    summary: dict[str, Any] = {
        "restarts": len(results),
        "relocalized": int(dist.size),
        "relocalized_after_km_median": float(np.median(dist)) if dist.size else math.nan,
        "relocalized_after_km_p95": float(np.percentile(dist, 95)) if dist.size else math.nan,
        "relocalized_after_km_max": float(dist.max()) if dist.size else math.nan,
        "false_relocalizations": int(sum(r["false_relocalizations"] for r in results)),
        "false_loops": int(sum(r["false_loops"] for r in results)),
        "sensors": sensors.describe() if kind == "nordland" else "recorded",
        "seed": seed,
        "runs": results,
    }
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        (out / "kidnap.json").write_text(json.dumps(summary, indent=1, default=str),
                                         encoding="utf-8")
    return summary


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m skynav.replay.kidnap",
                                 description="Kidnapped restarts along the second drive.")
    ap.add_argument("dataset", type=Path, help="a Nordland folder (summer/, winter/)")
    ap.add_argument("--out", type=Path, required=True, help="writes OUT/kidnap.json")
    ap.add_argument("--restarts", type=int, default=RESTARTS, help="restarts (default 20)")
    ap.add_argument("--seed", type=int, default=0, help="start points and sensor models seed")
    a = ap.parse_args(argv)
    try:
        s = run_kidnapped(a.dataset, a.out, a.restarts, a.seed)
    except (DatasetError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"restarts {s['restarts']}, relocalized {s['relocalized']}, median "
          f"{s['relocalized_after_km_median']:.2f} km, p95 {s['relocalized_after_km_p95']:.2f} "
          f"km, false relocalizations {s['false_relocalizations']}, false loops "
          f"{s['false_loops']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
