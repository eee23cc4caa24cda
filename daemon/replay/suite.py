"""The dev evaluation of the map's honesty and recognition (E2, E3): every case in one command.

    python -m skynav.replay.suite DATASET --out DIR [--jobs 2] [--kidnap 20] [--only NAME ...]

Runs :func:`skynav.replay.image_replay.run_image_replay` on each run of ``RUNS`` (the standard
drive with rover-like and ideal sensors, the speed-varied drive, the negative cases of
:mod:`skynav.replay.cases`, three sessions on one map) into ``DIR/<name>/``, the kidnapped
restarts of :mod:`skynav.replay.kidnap` into ``DIR/kidnap/``, and writes ``DIR/summary.md``: one
table with every figure of docs/results-e2-e3.md. The runs are independent: ``--jobs`` runs that
many at once (one process each).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .dataset_errors import DatasetError


@dataclass(frozen=True)
class Run:
    name: str
    case: str = "standard"
    odometer: str = "rover"
    compass: str = "e1"
    vary_speed: int | None = None
    seqslam: bool = False
    what: str = ""


RUNS = (
    Run("standard", what="summer map, winter drive; rover-like sensors (default)", seqslam=True),
    Run("standard-ideal", odometer="ideal", compass="gaussian",
        what="the same, true speed and a 1 deg Gaussian compass"),
    Run("vary", vary_speed=1, what="winter speed 0.6-1.6x, rover-like sensors"),
    Run("vary-ideal", vary_speed=1, odometer="ideal", compass="gaussian",
        what="winter speed 0.6-1.6x, ideal sensors"),
    Run("unmapped", case="unmapped", what="winter part 2 in the summer map of part 1"),
    Run("unmapped-b", case="unmapped-b", what="winter part 1 in the summer map of part 2"),
    Run("reversed", case="reversed", what="the winter drive backwards (course + 180 deg)"),
    Run("sessions3", case="sessions3",
        what="summer, winter, winter again at 0.6-1.6x: three sessions, one map"),
)

COLUMNS = (
    ("vt_cross_r1", "top-1", ".3f"),
    ("vt_cross_recall_at_p99", "recall at p 0.99", ".3f"),
    ("vt_cross_precision", "merges: precision", ".3f"),
    ("vt_cross_recall", "merges: recall", ".3f"),
    ("loop_closures", "loops", "d"),
    ("false_loops", "false loops", "d"),
    ("relocalizations", "relocs", "d"),
    ("false_relocalizations", "false relocs", "d"),
    ("false_loops_per_1000km", "false / 1000 km", ".2f"),
    ("relocalized_after_m_session2", "relocalized after (m)", ".0f"),
    ("nodes_per_km_session1", "nodes/km s1", ".2f"),
    ("nodes_per_km_session2", "nodes/km s2", ".2f"),
    ("nodes_per_km_session3", "nodes/km s3", ".2f"),
    ("ate_rms_m", "node ATE RMS (m)", ".0f"),
    ("vt_match_ms_median", "tmpl+seq ms", ".2f"),
)


def _one(dataset: Path, out: Path, run: Run, seed: int) -> dict[str, Any]:
    from .image_replay import build_params, run_image_replay, sensors_from_names

    params = build_params(dataset, "absolute", None, None, [])
    return run_image_replay(dataset, out / run.name, "absolute", params, seed, skip_bad=True,
                            progress=False, vary_speed_seed=run.vary_speed, seqslam=run.seqslam,
                            case=run.case, sensors=sensors_from_names(run.odometer, run.compass))


def _cell(value: Any, fmt: str) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "–"
    return format(value, fmt)


def format_summary(results: dict[str, dict[str, Any]], kidnap: dict[str, Any] | None) -> str:
    lines = ["| run | what | " + " | ".join(c[1] for c in COLUMNS) + " |",
             "|---|---|" + "---:|" * len(COLUMNS)]
    whats = {r.name: r.what for r in RUNS}
    for name, m in results.items():
        lines.append(f"| {name} | {whats.get(name, '')} | "
                     + " | ".join(_cell(m.get(k), f) for k, _, f in COLUMNS) + " |")
    if kidnap:
        lines += ["", "Kidnapped restarts along the winter drive (rover-like sensors):", "",
                  f"restarts {kidnap['restarts']}, relocalized {kidnap['relocalized']}, "
                  f"median {_cell(kidnap['relocalized_after_km_median'], '.2f')} km, "
                  f"p95 {_cell(kidnap['relocalized_after_km_p95'], '.2f')} km, "
                  f"max {_cell(kidnap['relocalized_after_km_max'], '.2f')} km, "
                  f"false relocalizations {kidnap['false_relocalizations']}, "
                  f"false loops {kidnap['false_loops']}"]
    seq = (results.get("standard") or {}).get("seqslam")
    if seq:
        lines += ["", "SeqSLAM on the standard run's frames: " + "; ".join(
            f"{k}: top-1 {v['r1']:.3f}, recall at p 0.99 {v['recall_at_p99']:.3f}"
            for k, v in seq.items() if "r1" in v and "recall_at_p99" in v)]
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m skynav.replay.suite",
                                 description="Every E2/E3 case of the dev evaluation in one run.")
    ap.add_argument("dataset", type=Path, help="a Nordland folder (summer/, winter/)")
    ap.add_argument("--out", type=Path, required=True, help="output folder (one subfolder a run)")
    ap.add_argument("--jobs", type=int, default=2, help="runs at once (default 2)")
    ap.add_argument("--seed", type=int, default=0, help="sensor-model seed (default 0)")
    ap.add_argument("--kidnap", type=int, default=20,
                    help="kidnapped restarts along the winter drive (0: none; default 20)")
    ap.add_argument("--only", nargs="*", default=None, metavar="NAME",
                    help="run only these (" + ", ".join(r.name for r in RUNS) + ", kidnap)")
    a = ap.parse_args(argv)
    runs = [r for r in RUNS if a.only is None or r.name in a.only]
    do_kidnap = a.kidnap > 0 and (a.only is None or "kidnap" in a.only)
    a.out.mkdir(parents=True, exist_ok=True)
    results: dict[str, dict[str, Any]] = {}
    kidnap: dict[str, Any] | None = None
    try:
        with ProcessPoolExecutor(max_workers=max(1, a.jobs)) as pool:
            futures = {r.name: pool.submit(_one, a.dataset, a.out, r, a.seed) for r in runs}
            if do_kidnap:
                from .kidnap import run_kidnapped

                kfut = pool.submit(run_kidnapped, a.dataset, a.out / "kidnap", a.kidnap, a.seed)
            for name, fut in futures.items():
                results[name] = fut.result()
                print(f"suite: {name} done", file=sys.stderr)
            if do_kidnap:
                kidnap = kfut.result()
    except DatasetError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    text = format_summary(results, kidnap)
    (a.out / "summary.md").write_text(text, encoding="utf-8")
    (a.out / "summary.json").write_text(json.dumps(
        {"runs": {k: {c[0]: v.get(c[0]) for c in COLUMNS} for k, v in results.items()},
         "kidnap": kidnap}, indent=1, default=str), encoding="utf-8")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
