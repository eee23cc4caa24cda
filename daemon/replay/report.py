"""``skynav eval``: turn replay outputs into a markdown report with PNG plots.

    python -m skynav.replay.report RUN_DIR [RUN_DIR ...] --out DIR

Each RUN_DIR holds what a replay wrote: ``metrics.json`` (always), and for image runs
``frames.csv`` (the per-frame log) and ``map.sqlite``. ``evaluate`` writes into DIR:

* ``report.md``: a table of the image-run metrics (one column per run, so two runs sit side by
  side), a separate table for skylight runs (``metrics.json`` with ``heading_*`` keys), and the
  plots;
* ``pr_curves.png``: precision against recall of every image run (from ``pr_*`` in metrics.json);
* ``map_<run>.png``: the map's nodes and loop-closure links over the ground-truth track;
* ``heading_<run>.png``: heading error against time, when the log has a ground-truth heading.

Plots use matplotlib's Agg backend (no display needed).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (the backend must be chosen first)
import numpy as np  # noqa: E402

from ..map_store import MapStore, MapStoreError  # noqa: E402
from .metrics import wrap_pi_array  # noqa: E402

#: Image-run rows of the table: (metrics.json key, label, format).
IMAGE_ROWS: tuple[tuple[str, str, str], ...] = (
    ("mode", "mode", "s"),
    ("template_kind", "descriptor", "s"),
    ("vary_speed_seed", "speed-varied second session (seed)", "s"),
    ("frames", "frames", "d"),
    ("evaluated_frames", "evaluated frames", "d"),
    ("vt_cross_r1", "cross-session top-1 correct", ".3f"),
    ("vt_cross_recall_at_p100", "cross-session recall at precision 1.00", ".3f"),
    ("vt_cross_recall_at_p99", "cross-session recall at precision 0.99", ".3f"),
    ("vt_cross_recall_at_p95", "cross-session recall at precision 0.95", ".3f"),
    ("vt_cross_precision", "cross-session precision (default)", ".3f"),
    ("vt_cross_recall", "cross-session recall (default)", ".3f"),
    ("vt_cross_r1_part1", "top-1, part 1 (tuning)", ".3f"),
    ("vt_cross_r1_part2", "top-1, part 2 (held out)", ".3f"),
    ("vt_cross_recall_at_p99_part1", "recall at p 0.99, part 1", ".3f"),
    ("vt_cross_recall_at_p99_part2", "recall at p 0.99, part 2", ".3f"),
    ("vt_cross_precision_part2", "precision (default), part 2", ".3f"),
    ("vt_cross_recall_part2", "recall (default), part 2", ".3f"),
    ("vt_within_matched", "within-session recognitions", "d"),
    ("relocalized_after_m_session2", "second session relocalized after (m)", ".0f"),
    ("nodes_per_km", "nodes per km", ".2f"),
    ("templates_per_km", "templates per km", ".2f"),
    ("vt_match_ms_median", "template + sequence ms (median)", ".3f"),
    ("vt_match_ms_p99", "template + sequence ms (p99)", ".3f"),
    ("vt_comparisons_per_frame", "comparisons / frame", ".0f"),
    ("nodes", "nodes", "d"),
    ("loop_closures", "loop closures", "d"),
    ("false_loops", "false loop closures", "d"),
    ("relocalizations", "relocalizations", "d"),
    ("false_relocalizations", "false relocalizations", "d"),
    ("false_loops_per_1000km", "false loops and relocalizations per 1000 km", ".2f"),
    ("ate_rms_m", "node ATE RMS (m)", ".0f"),
    ("ate_median_m", "node ATE median (m)", ".0f"),
    ("ate_aligned_rms_m", "node ATE RMS, aligned (m)", ".0f"),
    ("ate_later_sessions_rms_m", "node ATE RMS, second-session nodes (m)", ".0f"),
    ("traj_ate_rms_m", "pose ATE RMS while localized (m)", ".0f"),
    ("merged_fraction", "merged fraction", ".3f"),
    ("step_ms_median", "step ms (median)", ".2f"),
    ("step_ms_p99", "step ms (p99)", ".2f"),
)
#: Skylight-run rows (keys written by the skylight evaluation).
SKYLIGHT_ROWS: tuple[tuple[str, str, str], ...] = (
    ("frames", "samples", "d"),
    ("heading_median_deg", "heading error median (deg)", ".2f"),
    ("heading_p95_deg", "heading error p95 (deg)", ".2f"),
    ("valid_fraction", "valid fraction", ".3f"),
    ("false_valid_fraction", "false-valid fraction", ".4f"),
    ("failed_sessions", "failed sessions", "s"),
    ("sigma_coverage_1", "within 1 sigma (per-recording reference; honest: 0.68)", ".3f"),
    ("sigma_coverage_2", "within 2 sigma (0.95)", ".3f"),
    ("sigma_coverage_3", "within 3 sigma (0.997)", ".3f"),
    ("sigma_coverage_session_1", "within 1 sigma, session reference (a lower bound)", ".3f"),
    ("sigma_coverage_session_2", "within 2 sigma, session reference", ".3f"),
    ("sigma_coverage_session_3", "within 3 sigma, session reference", ".3f"),
    ("step_ms_median", "step ms (median)", ".3f"),
    ("step_ms_p99", "step ms (p99)", ".3f"),
)


def sky_band_sections(sky: list[tuple[str, dict[str, Any]]]) -> list[str]:
    """Per run: the open-sky figures by sun-altitude band, overall and per half of the sessions
    (tuned on one half, reported on both: docs/e1-skylight.md)."""
    from .skylight_eval import format_band_table

    parts: list[str] = []
    for name, m in sky:
        if not m.get("by_sun_band"):
            continue
        parts += [f"### `{name}`: open sky by sun altitude", "",
                  format_band_table(m["by_sun_band"]), ""]
        for half, part in (m.get("halves") or {}).items():
            if part.get("by_sun_band"):
                sessions = ", ".join(part.get("sessions", []))
                parts += [f"Half {half} ({sessions}):", "",
                          format_band_table(part["by_sun_band"]), ""]
    return parts


def load_run(run_dir: Path) -> dict[str, Any]:
    """metrics.json of a run; FileNotFoundError / ValueError name the file."""
    path = Path(run_dir) / "metrics.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing (not a replay output folder)")
    try:
        with path.open(encoding="utf-8") as fh:
            data = json.load(fh)
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON object")
    return data


def is_skylight_run(metrics: dict[str, Any]) -> bool:
    """A skylight run reports heading errors and no template recognition."""
    image_keys = ("vt_cross_r1", "vt_precision")
    return any(k.startswith("heading_") for k in metrics) and not any(
        k in metrics for k in image_keys)


def format_value(value: Any, fmt: str) -> str:
    """Table cell: '—' for missing / null / NaN, lists joined, numbers formatted."""
    if value is None:
        return "—"
    if isinstance(value, list | tuple):
        return ", ".join(str(v) for v in value) if value else "none"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int | float):
        if isinstance(value, float) and not math.isfinite(value):
            return "—"
        if fmt == "d":
            return str(int(value))
        if fmt == "s":
            return str(value)
        return format(value, fmt)
    return str(value)


def metrics_table(runs: Sequence[tuple[str, dict[str, Any]]],
                  rows: Sequence[tuple[str, str, str]]) -> str:
    """A markdown table: one row per metric, one column per run."""
    head = "| metric | " + " | ".join(name for name, _ in runs) + " |"
    sep = "| --- |" + " ---: |" * len(runs)
    lines = [head, sep]
    for key, label, fmt in rows:
        if all(key not in m for _, m in runs):
            continue
        cells = [format_value(m.get(key), fmt) for _, m in runs]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def seqslam_table(runs: Sequence[tuple[str, dict[str, Any]]]) -> str:
    """The reference SeqSLAM figures (metrics.json ``seqslam``) of the runs that have them."""
    rows = []
    for name, m in runs:
        for variant, figs in (m.get("seqslam") or {}).items():
            cells = [format_value(figs.get(k), ".3f")
                     for k in ("r1", "recall_at_p100", "recall_at_p99", "recall_at_p95")]
            rows.append(f"| {name} | {variant} | " + " | ".join(cells) + " |")
    if not rows:
        return ""
    head = ("| run | SeqSLAM | top-1 | recall at p 1.00 | recall at p 0.99 | recall at p 0.95 |\n"
            "| --- | --- | ---: | ---: | ---: | ---: |")
    return head + "\n" + "\n".join(rows)


def read_frames_log(run_dir: Path) -> dict[str, np.ndarray] | None:
    """The numeric columns of a run's frames.csv (None when absent). Empty cells are NaN."""
    path = Path(run_dir) / "frames.csv"
    if not path.is_file():
        return None
    with path.open(newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        return {}
    out: dict[str, np.ndarray] = {}
    for col in rows[0]:
        vals = []
        for r in rows:
            try:
                vals.append(float(r[col]) if r[col] != "" else math.nan)
            except ValueError:
                vals = []
                break
        if vals:
            out[col] = np.asarray(vals)
        else:
            out[col] = np.asarray([r[col] for r in rows])
    return out


def plot_pr(runs: Sequence[tuple[str, dict[str, Any]]], path: Path) -> bool:
    """Precision-recall curves of the runs that have one; False if none had."""
    fig, ax = plt.subplots(figsize=(6, 4.5))
    any_curve = False
    for name, m in runs:
        p, r = m.get("pr_cross_precision"), m.get("pr_cross_recall")
        if not p or not r:
            continue
        pa = np.array([np.nan if v is None else v for v in p], dtype=float)
        ra = np.array([np.nan if v is None else v for v in r], dtype=float)
        ax.plot(ra, pa, label=name)
        colour = ax.lines[-1].get_color()
        if m.get("vt_cross_recall") is not None and m.get("vt_cross_precision") is not None:
            ax.plot([m["vt_cross_recall"]], [m["vt_cross_precision"]], "o", color=colour)
        any_curve = True
    if not any_curve:
        plt.close(fig)
        return False
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.set_title("cross-session place recognition, sweep of the decision score\n"
                 "(dot: the merges made at the run's threshold)", fontsize=10)
    ax.legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def plot_map(run_dir: Path, name: str, path: Path, log: dict[str, np.ndarray] | None) -> bool:
    """Node positions and edges (map.sqlite) over the ground-truth track (frames.csv).

    Axes: east (m) to the right, north (m) up. Edges between nodes created far apart in time are
    the loop-closure links; every edge is drawn, consecutive ones thin and grey.
    """
    db = Path(run_dir) / "map.sqlite"
    if not db.is_file():
        return False
    try:
        with MapStore.open(db, vehicle="replay", create=False) as store:
            arr = store.load()
    except MapStoreError:
        return False
    fig, ax = plt.subplots(figsize=(6.5, 6.5))
    if log and "gt_north_m" in log:
        sessions = log["session"] if "session" in log else np.zeros(log["gt_north_m"].size)
        for i, sname in enumerate(dict.fromkeys(sessions.tolist())):  # one line per session
            sel = sessions == sname
            ax.plot(log["gt_east_m"][sel], log["gt_north_m"][sel], "-", color="0.6", lw=2.5,
                    alpha=0.6, label="ground truth" if i == 0 else None)
    pos = arr["pos"]
    src, dst = arr["edge_src"], arr["edge_dst"]
    gap = np.abs(dst.astype(np.int64) - src.astype(np.int64)) > 1  # not consecutive nodes
    for s, d, g in zip(src, dst, gap, strict=True):
        ax.plot([pos[s, 1], pos[d, 1]], [pos[s, 0], pos[d, 0]], "-",
                color="tab:red" if g else "0.3", lw=0.8 if g else 0.4, alpha=0.7,
                zorder=3 if g else 1)
    ax.plot(pos[:, 1], pos[:, 0], ".", ms=2, color="tab:blue", label=f"{len(pos)} nodes",
            zorder=2)
    ax.plot([], [], "-", color="tab:red", label=f"{int(gap.sum())} non-consecutive links")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")
    ax.set_title(f"map: {name}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def plot_heading(log: dict[str, np.ndarray] | None, name: str, path: Path) -> bool:
    """Wrapped heading error (deg) against time, when both headings are logged."""
    if not log or "heading_deg" not in log or "gt_heading_deg" not in log:
        return False
    est, ref = log["heading_deg"], log["gt_heading_deg"]
    if est.dtype.kind != "f" or ref.dtype.kind != "f" or not np.isfinite(ref).any():
        return False
    err = np.degrees(wrap_pi_array(np.radians(est - ref)))
    t = log["t_s"] if "t_s" in log else np.arange(err.size, dtype=float)
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(t - t[0], err, ".", ms=1.5)
    ax.set_xlabel("time since start (s)")
    ax.set_ylabel("heading error (deg)")
    ax.grid(alpha=0.3)
    ax.set_title(f"heading error: {name}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def _run_names(run_dirs: Sequence[Path]) -> list[str]:
    """Short unique labels: the folder names, made unique with their parent when needed."""
    names = [Path(d).name or str(d) for d in run_dirs]
    if len(set(names)) < len(names):
        names = [f"{Path(d).parent.name}/{Path(d).name}" for d in run_dirs]
    return names


def evaluate(run_dirs: list[Path], out_dir: Path) -> Path:
    """Write ``report.md`` and the PNGs for the runs into ``out_dir``; return the report path."""
    if not run_dirs:
        raise ValueError("no run folders given")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    names = _run_names(run_dirs)
    loaded = [(n, Path(d), load_run(Path(d))) for n, d in zip(names, run_dirs, strict=True)]
    image = [(n, m) for n, _, m in loaded if not is_skylight_run(m)]
    sky = [(n, m) for n, _, m in loaded if is_skylight_run(m)]

    parts = ["# skynav evaluation", ""]
    parts += [f"Runs: {', '.join(f'`{n}`' for n in names)}.", ""]
    if image:
        parts += ["## Place recognition and map (E2, E3)", "", metrics_table(image, IMAGE_ROWS), ""]
        seq = seqslam_table(image)
        if seq:
            parts += ["### Reference SeqSLAM on the same frames", "", seq, ""]
    if sky:
        parts += ["## Absolute heading from the sky (E1)", "", metrics_table(sky, SKYLIGHT_ROWS),
                  ""]
        parts += sky_band_sections(sky)
    figures: list[tuple[str, str]] = []
    if image and plot_pr(image, out / "pr_curves.png"):
        figures.append(("precision-recall curves", "pr_curves.png"))
    for n, d, m in loaded:
        if is_skylight_run(m):
            continue
        log = read_frames_log(d)
        safe = n.replace("/", "_")
        if plot_map(d, n, out / f"map_{safe}.png", log):
            figures.append((f"map, {n}", f"map_{safe}.png"))
        if plot_heading(log, n, out / f"heading_{safe}.png"):
            figures.append((f"heading error, {n}", f"heading_{safe}.png"))
    if figures:
        parts += ["## Plots", ""]
        parts += [f"![{title}]({fname})" + "\n" for title, fname in figures]
    report = out / "report.md"
    report.write_text("\n".join(parts), encoding="utf-8")
    return report


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m skynav.replay.report",
                                 description="Markdown report and plots from replay outputs.")
    ap.add_argument("runs", type=Path, nargs="+")
    ap.add_argument("--out", type=Path, default=None, help="default: the first run folder")
    a = ap.parse_args(argv)
    path = evaluate(list(a.runs), a.out or a.runs[0])
    print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
