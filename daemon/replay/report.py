"""``skynav eval``: turn replay outputs into a markdown report with PNG plots.

    python -m skynav.replay.report RUN_DIR [RUN_DIR ...] --out DIR [--dataset DATASET_DIR]

Each RUN_DIR holds what a replay wrote: ``metrics.json`` (always), and for image runs
``frames.csv`` (the per-frame log) and ``map.sqlite``. ``evaluate`` writes into DIR:

* ``report.md``: a table of the image-run metrics (one column per run, so two runs sit side by
  side), a separate table for skylight runs (``metrics.json`` with ``heading_*`` keys), and the
  plots;
* ``pr_curves.png``: precision against recall of every image run (from ``pr_*`` in metrics.json);
* ``map_<run>.png``: the map's nodes and loop-closure links over the ground-truth track;
* ``heading_<run>.png``: heading error against time, when the log has a ground-truth heading;
* ``trajectory_<run>.png``: the pose estimate, one colour a session, over the ground truth;
* ``error_distance_<run>.png``: position error against the distance driven in each session;
* ``relocalizations_<run>.png``: localized spans, relocalizations and loop closures over time;
* ``pairs_<run>.png`` (with ``--dataset DIR``): examples of recognised image pairs.

The PR plot draws the reference SeqSLAM's curves (metrics.json ``seqslam.<variant>.pr_*``) dashed.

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


def _floats(values: Sequence[float | None]) -> np.ndarray:
    """A metrics.json list as floats, null as NaN."""
    return np.array([np.nan if v is None else v for v in values], dtype=float)


def plot_pr(runs: Sequence[tuple[str, dict[str, Any]]], path: Path) -> bool:
    """Precision-recall curves of the runs that have one; False if none had."""
    fig, ax = plt.subplots(figsize=(6, 4.5))
    any_curve = False
    for name, m in runs:
        p, r = m.get("pr_cross_precision"), m.get("pr_cross_recall")
        if not p or not r:
            continue
        ax.plot(_floats(r), _floats(p), label=name)
        colour = ax.lines[-1].get_color()
        if m.get("vt_cross_recall") is not None and m.get("vt_cross_precision") is not None:
            ax.plot([m["vt_cross_recall"]], [m["vt_cross_precision"]], "o", color=colour)
        any_curve = True
        for variant, figs in (m.get("seqslam") or {}).items():  # the reference, dashed
            sp, sr = figs.get("pr_precision"), figs.get("pr_recall")
            if not sp or not sr:
                continue
            ax.plot(_floats(sr), _floats(sp), "--", lw=1.0,
                    label=f"{name}: SeqSLAM {variant}" if len(runs) > 1 else f"SeqSLAM {variant}")
    if not any_curve:
        plt.close(fig)
        return False
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.set_xlim(0, 1)
    # zoom on the curves (they may all stay near precision 1), never below 0
    lows = [np.nanmin(ln.get_ydata()) for ln in ax.lines if np.isfinite(ln.get_ydata()).any()]
    ax.set_ylim(max(0.0, min(lows) - 0.05) if lows else 0.0, 1.01)
    ax.grid(alpha=0.3)
    ax.set_title("cross-session place recognition, sweep of the decision score\n"
                 "(dot: the merges made at the run's threshold; dashed: reference SeqSLAM)",
                 fontsize=10)
    ax.legend(fontsize=8, loc="lower left")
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


def _sessions(log: dict[str, np.ndarray]) -> list[tuple[str, np.ndarray]]:
    """(session name, boolean row mask) of each session in the order the log ran them."""
    n = next(iter(log.values())).size
    names = log["session"] if "session" in log else np.full(n, "run")
    return [(str(s), names == s) for s in dict.fromkeys(names.tolist())]


def _has(log: dict[str, np.ndarray] | None, *cols: str) -> bool:
    """The log has rows and every column, numeric."""
    return bool(log) and all(c in log and log[c].dtype.kind in "fiub" for c in cols) and (
        next(iter(log.values())).size > 0)


def _session_km(log: dict[str, np.ndarray], sel: np.ndarray) -> np.ndarray:
    """Ground-truth distance driven since the session's first row (km), from the truth's steps
    (a step with no truth adds nothing)."""
    north, east = log["gt_north_m"][sel], log["gt_east_m"][sel]
    step = np.hypot(np.diff(north), np.diff(east))
    return np.r_[0.0, np.cumsum(np.where(np.isfinite(step), step, 0.0))] / 1000.0


def _save(fig: Any, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_trajectory(log: dict[str, np.ndarray] | None, name: str, path: Path) -> bool:
    """The navigator's pose estimate over the ground truth, one panel and one colour a session
    (the sessions of a dataset drive the same track, so one panel would hide all but the last).
    Axes: east (m) to the right, north (m) up; frames not localized are drawn faint. False when
    the log has no positions."""
    if not _has(log, "gt_north_m", "gt_east_m", "est_north_m", "est_east_m"):
        return False
    assert log is not None
    sessions = _sessions(log)
    loc = log["localized"].astype(bool) if "localized" in log else np.ones_like(
        log["est_north_m"], dtype=bool)
    fig, axes = plt.subplots(1, len(sessions), figsize=(3.6 * len(sessions) + 0.6, 4.6),
                             sharex=True, sharey=True, squeeze=False)
    for i, ((sname, sel), ax) in enumerate(zip(sessions, axes[0], strict=True)):
        colour = f"C{i % 10}"
        ax.plot(log["gt_east_m"][sel], log["gt_north_m"][sel], "-", color="0.7", lw=3,
                label="ground truth", zorder=1)
        e, n, ls = log["est_east_m"][sel], log["est_north_m"][sel], loc[sel]
        ax.plot(e, n, "-", color=colour, lw=0.6, alpha=0.35, zorder=2)
        ax.plot(e[ls], n[ls], ".", ms=1.5, color=colour, zorder=3, label="estimate, localized")
        ax.set_title(sname, fontsize=9)
        ax.set_xlabel("east (m)")
        ax.set_aspect("equal", adjustable="box")  # shared axes: the box adjusts
        ax.grid(alpha=0.3)
        ax.ticklabel_format(style="sci", scilimits=(-3, 4))
        ax.legend(fontsize=7, loc="upper left", markerscale=5)
    axes[0][0].set_ylabel("north (m)")
    fig.suptitle(f"trajectory: {name} (faint line: not localized)", fontsize=10)
    _save(fig, path)
    return True


def plot_error_vs_distance(log: dict[str, np.ndarray] | None, name: str, path: Path) -> bool:
    """Horizontal position error |estimate - truth| (m) against the distance driven in each
    session (km), one colour a session; frames not localized are faint crosses."""
    if not _has(log, "gt_north_m", "gt_east_m", "est_north_m", "est_east_m"):
        return False
    assert log is not None
    err = np.hypot(log["est_north_m"] - log["gt_north_m"], log["est_east_m"] - log["gt_east_m"])
    if not np.isfinite(err).any():
        return False
    loc = log["localized"].astype(bool) if "localized" in log else np.ones(err.size, bool)
    fig, ax = plt.subplots(figsize=(7, 4))
    for i, (sname, sel) in enumerate(_sessions(log)):
        km, e, lsel = _session_km(log, sel), err[sel], loc[sel]
        ax.plot(km[lsel], e[lsel], ".", ms=1.5, color=f"C{i % 10}", label=sname)
        if (~lsel).any():
            ax.plot(km[~lsel], e[~lsel], "x", ms=2, alpha=0.3, color=f"C{i % 10}")
    ax.set_xlabel("distance driven in the session (km)")
    ax.set_ylabel("position error (m)")
    ax.set_yscale("symlog", linthresh=100.0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left", markerscale=5)
    ax.set_title(f"position error against distance: {name} (x: not localized)", fontsize=10)
    _save(fig, path)
    return True


def plot_relocalizations(log: dict[str, np.ndarray] | None, name: str, path: Path) -> bool:
    """One lane a session against the time since its start (min): the spans where the
    navigator was localized (bars), its relocalizations (red triangles) and loop closures (a
    move to a stored node other than the current one, black ticks)."""
    if not _has(log, "t_s", "localized", "node_id") or "node_event" not in log:
        return False
    assert log is not None
    sessions = _sessions(log)
    fig, ax = plt.subplots(figsize=(7.5, 0.7 * len(sessions) + 1.6))
    n_reloc = n_loop = 0
    for lane, (_, sel) in enumerate(sessions):
        t = (log["t_s"][sel] - log["t_s"][sel][0]) / 60.0
        loc = log["localized"][sel].astype(bool)
        ev, node = log["node_event"][sel], log["node_id"][sel]
        edges = np.flatnonzero(np.diff(np.r_[0, loc.astype(int), 0]))  # span starts and ends
        spans = [(t[a], t[min(b, t.size - 1)] - t[a]) for a, b in zip(edges[::2], edges[1::2],
                                                                        strict=True)]
        ax.broken_barh(spans, (lane - 0.3, 0.6), color=f"C{lane % 10}", alpha=0.35)
        reloc = ev == "relocalized"
        loop = (ev == "closed_loop") & (np.r_[True, node[1:] != node[:-1]])
        ax.plot(t[loop], np.full(int(loop.sum()), lane), "|", ms=12, color="black")
        ax.plot(t[reloc], np.full(int(reloc.sum()), lane), "v", ms=9, color="tab:red")
        n_reloc += int(reloc.sum())
        n_loop += int(loop.sum())
    ax.plot([], [], "s", color="0.6", alpha=0.5, label="localized")
    ax.plot([], [], "v", color="tab:red", label=f"relocalizations: {n_reloc}")
    ax.plot([], [], "|", ms=10, color="black", label=f"loop closures: {n_loop}")
    ax.set_yticks(range(len(sessions)), [s for s, _ in sessions])
    ax.set_ylim(len(sessions) - 0.5, -0.5)
    ax.set_xlabel("time since the session's start (min)")
    ax.grid(alpha=0.3, axis="x")
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.35 / len(sessions) - 0.25),
              ncol=3, frameon=False)
    ax.set_title(f"localization over time: {name}", fontsize=10)
    _save(fig, path)
    return True


def _dataset_images(dataset: Path, session: str) -> dict[int, Path]:
    """Frame number -> image file of one session of a dataset folder (``SESSION/frames.csv``
    columns ``frame`` and ``image``); empty when the session has no such file."""
    table = Path(dataset) / session / "frames.csv"
    if not table.is_file():
        return {}
    with table.open(newline="", encoding="utf-8") as fh:
        return {int(float(r["frame"])): table.parent / r["image"] for r in csv.DictReader(fh)
                if r.get("frame") and r.get("image")}


def example_recognitions(log: dict[str, np.ndarray], n: int) -> list[int]:
    """Row numbers of at most ``n`` later-session frames that recognised a first-session place,
    spread evenly over them; the first wrong one (``place_correct`` false) replaces the last
    pick when none of the picks is wrong, so that a wrong recognition is never hidden."""
    first = _sessions(log)[0][0]
    cand = np.flatnonzero(log["recognised"].astype(bool) & log["place_cross"].astype(bool)
                          & (log["place_frame"] >= 0) & (log["session"] != first))
    if cand.size == 0 or n < 1:
        return []
    picks = cand[np.unique(np.linspace(0, cand.size - 1, n).round().astype(int))].tolist()
    wrong = cand[~log["place_correct"][cand].astype(bool)]
    if wrong.size and not set(picks) & set(wrong.tolist()):
        picks = sorted(picks[: n - 1] + [int(wrong[0])])
    return picks


def plot_matched_pairs(log: dict[str, np.ndarray] | None, dataset: Path, name: str, path: Path,
                       n_pairs: int = 4) -> bool:
    """Examples of cross-session recognitions: each row the later session's image beside the
    first-session image whose node the navigator recognised, with the ground-truth distance
    between the two. The examples are spread evenly over the recognitions, and the first wrong
    one (beyond the radius) is shown when there is one. False when there is nothing to show or
    the images are not found."""
    if not _has(log, "index", "place_frame", "recognised", "place_cross", "place_correct",
                "gt_north_m", "gt_east_m") or n_pairs < 1:
        return False
    assert log is not None
    sessions = _sessions(log)
    first = sessions[0][0]
    picks = example_recognitions(log, n_pairs)
    if not picks:
        return False
    first_rows = {int(log["index"][k]): k for k in np.flatnonzero(log["session"] == first)}
    images = {s: _dataset_images(dataset, s) for s, _ in sessions}
    pairs = []
    for k in picks:
        q_sess, q_idx, db_idx = str(log["session"][k]), int(log["index"][k]), int(
            log["place_frame"][k])
        q_img, db_img = images[q_sess].get(q_idx), images[first].get(db_idx)
        if q_img is None or db_img is None or not q_img.is_file() or not db_img.is_file():
            continue
        j = first_rows.get(db_idx)
        dist = (math.hypot(log["gt_north_m"][k] - log["gt_north_m"][j],
                           log["gt_east_m"][k] - log["gt_east_m"][j]) if j is not None
                else math.nan)
        pairs.append((q_sess, q_idx, q_img, db_idx, db_img, dist, bool(log["place_correct"][k])))
    if not pairs:
        return False
    fig, axes = plt.subplots(len(pairs), 2, figsize=(7, 1.9 * len(pairs) + 0.4), squeeze=False)
    for row, (q_sess, q_idx, q_img, db_idx, db_img, dist, ok) in zip(axes, pairs, strict=True):
        verdict = "correct" if ok else "WRONG"
        for ax, img, label in ((row[0], q_img, f"{q_sess} frame {q_idx}"),
                               (row[1], db_img, f"{first} frame {db_idx}: {verdict}, "
                                                f"{dist:.0f} m apart (truth)")):
            ax.imshow(plt.imread(img), cmap="gray", vmin=0.0, vmax=1.0)
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(label, fontsize=8, color="black" if ok else "tab:red")
    fig.suptitle(f"recognised places: {name}\n(left: this drive; right: the map's image)",
                 fontsize=10)
    _save(fig, path)
    return True


def _run_names(run_dirs: Sequence[Path]) -> list[str]:
    """Short unique labels: the folder names, made unique with their parent when needed."""
    names = [Path(d).name or str(d) for d in run_dirs]
    if len(set(names)) < len(names):
        names = [f"{Path(d).parent.name}/{Path(d).name}" for d in run_dirs]
    return names


def evaluate(run_dirs: list[Path], out_dir: Path, dataset: Path | None = None) -> Path:
    """Write ``report.md`` and the PNGs for the runs into ``out_dir``; return the report path.

    ``dataset``: the replayed dataset's folder (``SESSION/frames.csv`` and images), for the
    examples of recognised image pairs; without it they are left out."""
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
        for title, stem, plot in (("trajectory", "trajectory", plot_trajectory),
                                  ("position error against distance", "error_distance",
                                   plot_error_vs_distance),
                                  ("localization over time", "relocalizations",
                                   plot_relocalizations)):
            if plot(log, n, out / f"{stem}_{safe}.png"):
                figures.append((f"{title}, {n}", f"{stem}_{safe}.png"))
        if dataset is not None and plot_matched_pairs(log, dataset, n,
                                                      out / f"pairs_{safe}.png"):
            figures.append((f"recognised places, {n}", f"pairs_{safe}.png"))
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
    ap.add_argument("--dataset", type=Path, default=None,
                    help="the replayed dataset's folder, for examples of recognised image pairs")
    a = ap.parse_args(argv)
    path = evaluate(list(a.runs), a.out or a.runs[0], a.dataset)
    print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
