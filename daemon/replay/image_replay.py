"""Replay an image dataset through the navigation core (EVALUATION.md E2, E3).

    python -m skynav.replay.image_replay DATASET --out DIR [--mode absolute|baseline]
        [--template-kind scanline|patch2d] [--profile nordland|default] [--seed N]
        [--limit N] [--skip-bad] [--set NAME=VALUE ...]

DATASET is a Nordland folder (``summer/`` and ``winter/``, see the data's README) or a generic
dataset folder (:mod:`skynav.replay.generic_dataset`). The core runs as fast as it can; DIR gets

* ``trajectory.tum``: the core's pose after every frame, TUM format ``t x y z qx qy qz qw`` with
  x north, y east, z down (NED metres) and the yaw-only quaternion of the heading (rotation about
  the down axis by the heading, clockwise from true north);
* ``groundtruth.tum``: the same for the ground truth, where known;
* ``frames.csv``: the per-frame log (inputs, ground truth, template decision, node, timings);
* ``map.sqlite``: the final map (templates, nodes, edges) as a :class:`~skynav.map_store.MapStore`;
  template tags are the dataset index of the frame that created each template;
* ``metrics.json``: the E2/E3 metrics (see :func:`compute_metrics`), the mode, parameters, seed.

Protocol (Nordland, E2): summer frames, then winter frames as a second session that leaves the
SAME depot: at the first winter frame ``Navigator.reset`` puts the networks back at the summer
start pose; the summer map is kept. The start heading is the GPS course at the first frame that
moves (the course of a train standing still is meaningless). Evaluated frames are the non-dark
frames of every session after the first (of all frames, for a single-session dataset); a
recognised template is correct when the frame that created it lies within ``radius_m`` along the
track (Euclidean ground-truth distance when the dataset has no along-track distance).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from ..core.navigator import FrameInput, HeadingInput, Navigator, StepOutput
from ..core.params import NavParams
from ..core.templates import TemplateStore, downsample, patch_normalize
from ..map_store import MapStore
from . import metrics as M
from .dataset_errors import DatasetError, SkipCounter
from .generic_dataset import ReplayFrame, is_generic_dataset, iter_generic
from .nordland import iter_nordland

MODES = ("absolute", "baseline")
#: E2's correctness radius (m): the matched template was created within this distance.
DEFAULT_RADIUS_M = 500.0
#: Nordland's GPS speed below which the course is not trusted for the start heading (m/s).
_MOVING_MPS = 1.0

# --------------------------------------------------------------------------------------------------
# Dataset profiles
# --------------------------------------------------------------------------------------------------

#: Nordland's horizontal field of view of the 64 x 32 frames, degrees, estimated from the data
#: (docs/replay.md): the column offset of consecutive summer frames against the GPS course change
#: on curves gives 0.8-0.9 px per degree over 6-26 degrees of turn, i.e. 64 px / 0.85 = 75 degrees.
NORDLAND_FOV_DEG = 75.0


#: Match thresholds of the Nordland profile, set on the first half of the route (frames <= 8940)
#: as about the largest threshold whose precision is >= 0.95 (docs/replay.md).
NORDLAND_VT_THRESHOLD = {"scanline": 0.06, "patch2d": 0.43}


def nordland_params(mode: str = "absolute", template_kind: str = "scanline") -> NavParams:
    """The Nordland profile: NavParams for 64 x 32 frames about 240 m apart at up to 40 m/s.

    Choices (reasons and the runs behind them in docs/replay.md):

    * ``camera_fov_deg`` 75: estimated from the data (``NORDLAND_FOV_DEG``);
    * ``vt_threshold``: ``NORDLAND_VT_THRESHOLD``, tuned on the first half of the route;
    * ``offset_window_px`` 3: the FOV estimate is good to about +-10 %, i.e. +-2 px at 20 deg;
    * grid cells of 1000 m (36 cells: a 36 km torus). One 240 m step moves the packet 0.24 cells
      (NeuroSLAM's 1 m cells would wrap the 36 m torus nearly seven times per frame and make the
      packet a hash of the position); ``gc_match_scale_cells`` 1, so a node matches only when the
      packets agree within about 2 km, the dead-reckoning drift over half the route; no
      view-cell injection (``view_cell_energy`` 0): with the speed from GPS and an absolute
      heading, the dead-reckoned packet is a better position memory than a cross-season
      template, whose best match is right for 5-25 % of frames at most;
    * ``v_max`` 50 m/s (the train's speed; only used by visual speed) and ``hd_height_cell_m``
      10 m (height is not estimated: ``climb_mps`` is 0 on the railway).
    """
    thr = NORDLAND_VT_THRESHOLD[template_kind]
    return NavParams(
        mode=mode, template_kind=template_kind, template_width=64, template_height=32,
        patch_size=5, camera_fov_deg=NORDLAND_FOV_DEG, offset_window_px=3,
        baseline_shift_px=16, vt_threshold=thr, v_max=50.0, gc_cell_size_m=1000.0,
        gc_match_scale_cells=1.0, view_cell_energy=0.0, hd_height_cell_m=10.0,
    )


PROFILES = {"nordland": nordland_params}


# --------------------------------------------------------------------------------------------------
# Datasets as ReplayFrame streams
# --------------------------------------------------------------------------------------------------


def is_nordland_dataset(folder: Path) -> bool:
    return (folder / "summer" / "frames.csv").is_file() and (
        folder / "winter" / "frames.csv").is_file()


def iter_dataset(dataset: Path, seed: int, skip: SkipCounter, limit: int | None,
                 heading_sigma_deg: float = 1.0) -> tuple[str, Iterator[ReplayFrame]]:
    """(kind, frames) for a Nordland or generic folder; DatasetError if it is neither."""
    if is_nordland_dataset(dataset):
        return "nordland", _nordland_frames(dataset, seed, skip, limit, heading_sigma_deg)
    if is_generic_dataset(dataset):
        return "generic", iter_generic(dataset, skip.skip_bad, limit, skip)
    raise DatasetError(dataset, "neither a Nordland folder (summer/, winter/) nor a generic "
                       "dataset (frames.csv with t_s, image)")


def _nordland_frames(dataset: Path, seed: int, skip: SkipCounter, limit: int | None,
                     sigma_deg: float) -> Iterator[ReplayFrame]:
    t_session = {"summer": 0.0, "winter": 0.0}
    for f in iter_nordland(dataset, seed=seed, heading_noise_deg=sigma_deg, skip_bad=skip.skip_bad,
                           limit=limit, skip=skip):
        t_session[f.season] += f.dt_s
        yield ReplayFrame(
            session=f.season, index=f.frame,
            # one replay clock: winter starts a day after summer (keeps the TUM time monotonic)
            t_s=t_session[f.season] + (86400.0 if f.season == "winter" else 0.0),
            dt_s=f.dt_s, image=f.image, heading_rad=f.heading_rad,
            heading_sigma_rad=math.radians(sigma_deg), heading_valid=f.heading_valid,
            speed_mps=f.speed_mps, climb_mps=0.0,  # the railway is flat at the map's scale
            # dataset x east / y north -> NED x north, y east
            gt_north_m=f.y_north_m, gt_east_m=f.x_east_m, gt_heading_rad=f.course_rad,
            along_track_m=f.along_track_m, dark=f.dark,
        )


# --------------------------------------------------------------------------------------------------
# The run
# --------------------------------------------------------------------------------------------------


@dataclass
class FrameLog:
    """Per-frame log columns (one list per column; written to frames.csv)."""

    session: list[str]
    index: list[int]
    t_s: list[float]
    dark: list[bool]
    evaluated: list[bool]
    gt_north_m: list[float]
    gt_east_m: list[float]
    gt_heading_deg: list[float]
    along_track_m: list[float]
    est_north_m: list[float]
    est_east_m: list[float]
    est_down_m: list[float]
    heading_deg: list[float]
    heading_valid: list[bool]
    template_id: list[int]
    template_new: list[bool]
    template_frame: list[int]
    match_candidate: list[int]
    candidate_frame: list[int]
    match_distance: list[float]
    correct: list[bool]
    candidate_correct: list[bool]
    cross_session: list[bool]
    comparisons: list[int]
    match_ms: list[float]
    step_ms: list[float]
    node_id: list[int]
    node_event: list[str]
    node_from_first_session: list[bool]
    first_session_candidate: list[int]
    first_session_distance: list[float]
    first_session_correct: list[bool]

    @classmethod
    def empty(cls) -> FrameLog:
        return cls(**{k: [] for k in cls.__dataclass_fields__})

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(v) for k, v in asdict(self).items()}


def _start_pose(frames: list[ReplayFrame]) -> tuple[float, float, float]:
    """(north m, east m, heading rad) of the first session's start: position of its first frame
    with a known position, heading of the first frame that moves (else the first known one)."""
    frames = [f for f in frames if f.session == frames[0].session]
    north = east = 0.0
    for f in frames:
        if math.isfinite(f.gt_north_m) and math.isfinite(f.gt_east_m):
            north, east = f.gt_north_m, f.gt_east_m
            break
    heading = math.nan
    for f in frames:
        moving = f.speed_mps is None or f.speed_mps > _MOVING_MPS
        h = f.gt_heading_rad if math.isfinite(f.gt_heading_rad) else f.heading_rad
        if moving and math.isfinite(h):
            heading = h
            break
    if not math.isfinite(heading):
        heading = next((f.heading_rad for f in frames if f.heading_valid), 0.0)
    return north, east, heading


def _distance(frames: list[ReplayFrame], i: int, j: int) -> float:
    """Ground-truth distance between frames i and j: along the track if known, else Euclidean."""
    a, b = frames[i], frames[j]
    if math.isfinite(a.along_track_m) and math.isfinite(b.along_track_m):
        return abs(a.along_track_m - b.along_track_m)
    return math.hypot(a.gt_north_m - b.gt_north_m, a.gt_east_m - b.gt_east_m)


def run_image_replay(dataset: str | Path, out_dir: str | Path, mode: str = "absolute",
                     params: NavParams | None = None, seed: int = 0, skip_bad: bool = False,
                     limit: int | None = None, progress: bool = True,
                     radius_m: float = DEFAULT_RADIUS_M) -> dict[str, Any]:
    """Run the core over ``dataset`` and write the outputs into ``out_dir``; return the metrics.

    Parameters
    ----------
    dataset : Nordland folder (summer/, winter/) or generic dataset folder.
    out_dir : created if needed; existing output files are overwritten.
    mode : "absolute" | "baseline"; overrides ``params.mode``.
    params : model parameters; default: the Nordland profile for a Nordland folder,
        ``NavParams()`` otherwise.
    seed : seed of the emulated compass noise (Nordland); the run is deterministic for a seed.
    skip_bad : skip and count bad rows / images instead of raising DatasetError.
    limit : use only the first N frames of each session.
    progress : tqdm progress bar on stderr.
    radius_m : correctness radius of a recognised template (m).
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    root, out = Path(dataset), Path(out_dir)
    skip = SkipCounter(skip_bad)
    kind, stream = iter_dataset(root, seed, skip, limit)
    if params is None:
        params = nordland_params(mode) if kind == "nordland" else NavParams(mode=mode)
    params = params.with_changes(mode=mode)
    # Frames are read up front (a few MB for Nordland) so the start pose and the progress total
    # are known; the core still sees them one at a time.
    frames = list(stream)
    if not frames:
        raise DatasetError(root, "no usable frames")
    out.mkdir(parents=True, exist_ok=True)

    nav = Navigator(params)
    start = _start_pose(frames)
    first_session = frames[0].session
    multi_session = any(f.session != first_session for f in frames)
    log = FrameLog.empty()
    template_frame: list[int] = []  # template id -> position in `frames` of its creating frame
    node_frame: list[int] = []  # node id -> position in `frames` of its creating frame
    loops: list[tuple[int, int]] = []  # (src node, dst node) of each loop-closure edge
    session = None
    probe: _FirstSessionProbe | None = None
    bar = tqdm(total=len(frames), desc=f"replay {mode}", unit="frame", file=sys.stderr,
               disable=not progress, mininterval=0.5)
    for k, f in enumerate(frames):
        if f.session != session:
            if session is not None and probe is None:
                probe = _FirstSessionProbe(nav, params)
            # every session (the first included) leaves the same depot with the same heading
            nav.reset(start[0], start[1], 0.0, start[2])
            session = f.session
        prev_node = nav.map.current
        inp = FrameInput(
            # A dark frame (tunnel, black lead-in) patch-normalises to all zeros: as a template
            # it would match every other dark frame along the route, so it is not shown.
            image=None if f.dark else f.image, dt_s=max(f.dt_s, 0.0),
            heading=HeadingInput(f.heading_rad, f.heading_sigma_rad ** 2, f.heading_valid),
            speed_mps=f.speed_mps, climb_mps=f.climb_mps, t_s=f.t_s)
        t0 = time.perf_counter()
        o = nav.step(inp, timer=time.perf_counter)
        step_s = time.perf_counter() - t0
        if o.template_new:
            template_frame.append(k)
        if o.node_event == "created":
            node_frame.append(k)
        elif o.node_event == "closed_loop":
            loops.append((prev_node, o.node_id))
        _log_frame(log, f, k, o, frames, template_frame, node_frame, first_session,
                   multi_session, radius_m, step_s)
        cand, dist = probe.best(f) if probe is not None and log.evaluated[-1] else (-1, math.inf)
        log.first_session_candidate.append(frames[template_frame[cand]].index if cand >= 0 else -1)
        log.first_session_distance.append(dist)
        log.first_session_correct.append(
            cand >= 0 and _distance(frames, k, template_frame[cand]) <= radius_m)
        bar.update(1)
    bar.close()

    result = compute_metrics(log.arrays(), nav, frames, node_frame, loops, radius_m)
    result.update({
        "dataset": root.name, "dataset_kind": kind, "mode": mode, "seed": seed,
        "template_kind": params.template_kind, "params": asdict(params),
        "skipped_rows": skip.count, "skipped_examples": skip.examples, "radius_m": radius_m,
        "limit": limit,
    })
    _write_frames_csv(out / "frames.csv", log)
    _write_tum(out / "trajectory.tum", log.t_s, log.est_north_m, log.est_east_m, log.est_down_m,
               log.heading_deg)
    gt = [i for i, (n, e) in enumerate(zip(log.gt_north_m, log.gt_east_m, strict=True))
          if math.isfinite(n) and math.isfinite(e)]
    _write_tum(out / "groundtruth.tum", [log.t_s[i] for i in gt], [log.gt_north_m[i] for i in gt],
               [log.gt_east_m[i] for i in gt], [0.0] * len(gt),
               [log.gt_heading_deg[i] for i in gt])
    _write_map(out / "map.sqlite", nav, frames, template_frame)
    with (out / "metrics.json").open("w", encoding="utf-8") as fh:
        json.dump(_jsonable(result), fh, indent=1, allow_nan=True)
    return result


def _log_frame(log: FrameLog, f: ReplayFrame, k: int, o: StepOutput, frames: list[ReplayFrame],
               template_frame: list[int], node_frame: list[int], first_session: str,
               multi_session: bool, radius_m: float, step_s: float) -> None:
    def creator(tid: int) -> int:
        return template_frame[tid] if 0 <= tid < len(template_frame) else -1

    matched = o.template_id >= 0 and not o.template_new
    tf = creator(o.template_id) if matched else -1
    cf = creator(o.match_candidate)
    log.session.append(f.session)
    log.index.append(f.index)
    log.t_s.append(f.t_s)
    log.dark.append(f.dark)
    log.evaluated.append((f.session != first_session or not multi_session) and not f.dark
                         and f.image is not None)
    log.gt_north_m.append(f.gt_north_m)
    log.gt_east_m.append(f.gt_east_m)
    log.gt_heading_deg.append(math.degrees(f.gt_heading_rad))
    log.along_track_m.append(f.along_track_m)
    log.est_north_m.append(o.x_m)
    log.est_east_m.append(o.y_m)
    log.est_down_m.append(o.z_m)
    log.heading_deg.append(math.degrees(o.heading_rad))
    log.heading_valid.append(o.heading_valid)
    log.template_id.append(o.template_id)
    log.template_new.append(o.template_new)
    log.template_frame.append(frames[tf].index if tf >= 0 else -1)
    log.match_candidate.append(o.match_candidate)
    log.candidate_frame.append(frames[cf].index if cf >= 0 else -1)
    log.match_distance.append(o.match_distance)
    log.correct.append(matched and tf >= 0 and _distance(frames, k, tf) <= radius_m)
    log.candidate_correct.append(cf >= 0 and _distance(frames, k, cf) <= radius_m)
    log.cross_session.append(matched and tf >= 0 and frames[tf].session != f.session)
    log.comparisons.append(o.match_comparisons)
    log.match_ms.append(1e3 * o.stage_s.get("templates", math.nan))
    log.step_ms.append(1e3 * step_s)
    log.node_id.append(o.node_id)
    log.node_event.append(o.node_event)
    nf = node_frame[o.node_id] if 0 <= o.node_id < len(node_frame) else -1
    log.node_from_first_session.append(nf >= 0 and frames[nf].session == first_session)


class _FirstSessionProbe:
    """The first session's templates, frozen when the second session starts, searched the way
    the navigator searches (same kind, mode, window, gate) but outside the timed step.

    It answers what the logged best candidate cannot: the best match among the EARLIER session's
    templates only (the navigator's best candidate is often the current session's previous
    frame), i.e. how often cross-season recognition is possible at all, at any threshold.
    """

    def __init__(self, nav: Navigator, p: NavParams) -> None:
        src = nav.templates
        self.p = p
        self.store = TemplateStore(p.template_kind, p.template_width, p.template_height,
                                   capacity=max(1, len(src)))
        for i in range(len(src)):
            self.store.add(src.templates[i], float(src.headings[i]), i)
        # the navigator's heading gate (Navigator.__init__): half the field of view plus the
        # search window
        self.gate = 0.5 * p.camera_fov_rad + (p.offset_window_px + 1) / p.k_px_per_rad

    def best(self, f: ReplayFrame) -> tuple[int, float]:
        """(template id, distance) of the best first-session template for frame f."""
        if f.image is None or len(self.store) == 0:
            return -1, math.inf
        p = self.p
        small = downsample(f.image, p.template_height, p.template_width)
        q = self.store.make_template(patch_normalize(small, p.patch_size))
        if p.mode == "absolute" and f.heading_valid:
            r = self.store.match_absolute(q, f.heading_rad, p.k_px_per_rad, p.offset_window_px,
                                          self.gate, fallback_rho=p.baseline_shift_px)
        else:
            r = self.store.match_baseline(q, p.baseline_shift_px)
        return r.id, r.distance


# --------------------------------------------------------------------------------------------------
# Metrics
# --------------------------------------------------------------------------------------------------


def _percentile(x: np.ndarray, q: float) -> float:
    x = np.asarray(x, dtype=np.float64)
    x = x[np.isfinite(x)]
    return float(np.percentile(x, q)) if x.size else math.nan


def cross_session_pr(log: dict[str, np.ndarray]) -> M.PrecisionRecall:
    """Precision/recall counting only recognitions of templates from an EARLIER session.

    E2's criterion accepts a winter frame recognising the template of the previous winter frame
    (240 m back, inside the 500 m radius); this variant counts as matched only templates created
    in another session, which is the cross-season place recognition itself.
    """
    ev = log["evaluated"].astype(bool)
    cross = log["cross_session"].astype(bool)[ev]
    return M.precision_recall(cross, log["correct"].astype(bool)[ev] & cross)


def compute_metrics(log: dict[str, np.ndarray], nav: Navigator, frames: list[ReplayFrame],
                    node_frame: list[int], loops: list[tuple[int, int]],
                    radius_m: float = DEFAULT_RADIUS_M) -> dict[str, Any]:
    """E2/E3 metrics of one run from the per-frame log and the final map.

    vt_*: template recognition over the evaluated frames (E2); ``vt_cross_*`` the same counting
    only templates of an earlier session. ate_*: the final node positions against the ground
    truth of the frames that created them (E3; ``_aligned``: after the best 2D rigid alignment);
    traj_ate_*: the per-frame pose. false_loop_fraction: loop-closure edges whose end nodes were
    created more than ``radius_m`` apart. merged_fraction: evaluated frames whose current node
    belongs to the first session. Times in ms; distances in m.
    """
    ev = log["evaluated"].astype(bool)
    matched = (log["template_id"] >= 0) & ~log["template_new"].astype(bool)
    pr = M.precision_recall(matched[ev], log["correct"].astype(bool)[ev])
    cross = cross_session_pr(log)
    thr, prec, rec = M.pr_curve(log["match_distance"][ev], log["candidate_correct"][ev])
    thr_c, prec_c, rec_c = _thin_curve(thr, prec, rec)
    match_ms = log["match_ms"][ev]
    step_ms = log["step_ms"]

    pos = nav.map.positions()
    gt_nodes = np.array([[frames[k].gt_north_m, frames[k].gt_east_m] for k in node_frame]
                        ).reshape(-1, 2)
    ok = np.all(np.isfinite(gt_nodes), axis=1) & np.all(np.isfinite(pos[:, :2]), axis=1)
    ate_rms, ate_med = M.ate(pos[ok, :2], gt_nodes[ok])
    ate_rms_a, ate_med_a = M.ate(pos[ok, :2], gt_nodes[ok], align=True) if ok.sum() >= 2 else (
        math.nan, math.nan)
    est = np.column_stack([log["est_north_m"], log["est_east_m"]])
    gt = np.column_stack([log["gt_north_m"], log["gt_east_m"]])
    okt = np.all(np.isfinite(gt), axis=1)
    t_rms, t_med = M.ate(est[okt], gt[okt])
    t_rms_a, t_med_a = M.ate(est[okt], gt[okt], align=True) if okt.sum() >= 2 else (
        math.nan, math.nan)

    def along(node: int) -> float:
        f = frames[node_frame[node]]
        return f.along_track_m if math.isfinite(f.along_track_m) else math.nan

    if loops and all(math.isfinite(along(a)) for ab in loops for a in ab):
        src = np.array([along(a) for a, _ in loops])
        dst = np.array([along(b) for _, b in loops])
        false_loops = M.false_loop_fraction(src, dst, radius_m)
    elif loops:
        fa = [frames[node_frame[a]] for a, _ in loops]
        fb = [frames[node_frame[b]] for _, b in loops]
        d = np.array([math.hypot(x.gt_north_m - y.gt_north_m, x.gt_east_m - y.gt_east_m)
                      for x, y in zip(fa, fb, strict=True)])
        false_loops = float(np.mean(d > radius_m))
    else:
        false_loops = math.nan
    merged = float(np.mean(log["node_from_first_session"][ev])) if ev.any() else math.nan
    fs_d, fs_ok = log["first_session_distance"][ev], log["first_session_correct"][ev]
    fthr, fprec, frec = _thin_curve(*M.pr_curve(fs_d, fs_ok))
    halves = _half_metrics(matched[ev], log["correct"].astype(bool)[ev], fs_ok)
    return {
        **halves,
        "vt_first_session_best_correct_fraction": _mean(fs_ok),
        "vt_first_session_max_precision_at_recall_0.01": _max_precision(fprec, frec, 0.01),
        "pr_first_session_thresholds": fthr, "pr_first_session_precision": fprec,
        "pr_first_session_recall": frec,
        "frames": int(len(frames)), "evaluated_frames": int(ev.sum()),
        "vt_precision": pr.precision, "vt_recall": pr.recall, "vt_f1": pr.f1,
        "vt_matched": pr.matched, "vt_correct": pr.correct,
        "vt_cross_precision": cross.precision, "vt_cross_recall": cross.recall,
        "vt_cross_f1": cross.f1, "vt_cross_matched": cross.matched,
        "vt_best_correct_fraction": _mean(log["candidate_correct"][ev]),
        "vt_match_ms_median": _percentile(match_ms, 50),
        "vt_match_ms_p99": _percentile(match_ms, 99),
        "vt_comparisons_per_frame": _mean(log["comparisons"][ev]),
        "templates": len(nav.templates), "nodes": int(pos.shape[0]),
        "edges": int(nav.map.edges().src.shape[0]), "loop_closures": len(loops),
        "ate_rms_m": ate_rms, "ate_median_m": ate_med,
        "ate_aligned_rms_m": ate_rms_a, "ate_aligned_median_m": ate_med_a,
        "traj_ate_rms_m": t_rms, "traj_ate_median_m": t_med,
        "traj_ate_aligned_rms_m": t_rms_a, "traj_ate_aligned_median_m": t_med_a,
        "false_loop_fraction": false_loops, "merged_fraction": merged,
        "step_ms_median": _percentile(step_ms, 50), "step_ms_p99": _percentile(step_ms, 99),
        "pr_thresholds": thr_c, "pr_precision": prec_c, "pr_recall": rec_c,
    }


def _mean(x: np.ndarray) -> float:
    return float(np.mean(x)) if np.asarray(x).size else math.nan


def _max_precision(prec: list[float], rec: list[float], min_recall: float) -> float:
    """Highest precision on a PR curve among points with recall >= min_recall (NaN: none)."""
    p, r = np.asarray(prec, dtype=float), np.asarray(rec, dtype=float)
    ok = (r >= min_recall) & np.isfinite(p)
    return float(p[ok].max()) if ok.any() else math.nan


def _half_metrics(matched: np.ndarray, correct: np.ndarray, fs_ok: np.ndarray
                  ) -> dict[str, float]:
    """Precision / recall / first-session best-correct of the first and second half of the
    evaluated frames (in dataset order): thresholds are tuned on part 1, part 2 is held out."""
    out: dict[str, float] = {}
    h = matched.size // 2
    for name, sl in (("part1", slice(0, h)), ("part2", slice(h, None))):
        pr = M.precision_recall(matched[sl], correct[sl])
        out[f"vt_precision_{name}"] = pr.precision
        out[f"vt_recall_{name}"] = pr.recall
        out[f"vt_first_session_best_correct_{name}"] = (
            float(np.mean(fs_ok[sl])) if fs_ok[sl].size else math.nan)
    return out


def _thin_curve(thr: np.ndarray, prec: np.ndarray, rec: np.ndarray, n: int = 400
                ) -> tuple[list[float], list[float], list[float]]:
    """At most ``n`` evenly spaced points of a PR curve (metrics.json stays small)."""
    if thr.size > n:
        keep = np.unique(np.linspace(0, thr.size - 1, n).round().astype(int))
        thr, prec, rec = thr[keep], prec[keep], rec[keep]
    return thr.tolist(), prec.tolist(), rec.tolist()


def _jsonable(x: Any) -> Any:
    """numpy scalars -> Python; non-finite floats -> None (strict JSON has no NaN/inf)."""
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


# --------------------------------------------------------------------------------------------------
# Writers
# --------------------------------------------------------------------------------------------------


def yaw_quaternion(heading_rad: float) -> tuple[float, float, float, float]:
    """(qx, qy, qz, qw) of a rotation by ``heading_rad`` about the NED down axis (z)."""
    h = 0.5 * heading_rad
    return 0.0, 0.0, math.sin(h), math.cos(h)


def _write_tum(path: Path, t: Sequence[float], x: Sequence[float], y: Sequence[float],
               z: Sequence[float], heading_deg: Sequence[float]) -> None:
    with path.open("w", encoding="utf-8") as fh:
        fh.write("# t x_north_m y_east_m z_down_m qx qy qz qw (yaw about down = heading)\n")
        for ti, xi, yi, zi, hi in zip(t, x, y, z, heading_deg, strict=True):
            q = yaw_quaternion(math.radians(hi) if math.isfinite(hi) else 0.0)
            fh.write(f"{ti:.6f} {xi:.4f} {yi:.4f} {zi:.4f} "
                     f"{q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}\n")


def _write_frames_csv(path: Path, log: FrameLog) -> None:
    cols = asdict(log)
    names = list(cols)
    with path.open("w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(names)
        for row in zip(*(cols[n] for n in names), strict=True):
            w.writerow([_csv_cell(v) for v in row])


def _csv_cell(v: Any) -> str:
    if isinstance(v, bool | np.bool_):
        return "1" if v else "0"
    if isinstance(v, float):
        return "" if math.isnan(v) else ("inf" if math.isinf(v) else f"{v:.6g}")
    return str(v)


def _write_map(path: Path, nav: Navigator, frames: list[ReplayFrame],
               template_frame: list[int]) -> None:
    """Write the final map: templates (tag = creating frame's dataset index), nodes, edges."""
    for side in (path, Path(f"{path}-wal"), Path(f"{path}-shm")):
        side.unlink(missing_ok=True)
    arr = nav.map.to_arrays()
    data = nav.templates.templates
    headings = nav.templates.headings
    with MapStore.open(path, vehicle="replay") as store, store.batch():
        for i in range(len(nav.templates)):
            tag = frames[template_frame[i]].index if i < len(template_frame) else -1
            store.add_template(i, data[i], float(headings[i]), int(tag))
        for i in range(arr["pos"].shape[0]):
            store.add_node(i, arr["pos"][i], int(arr["template_id"][i]), arr["gc_centre"][i],
                           arr["hd_centre"][i], float(arr["created_t"][i]))
        for i in range(arr["edge_src"].shape[0]):
            store.add_edge(i, int(arr["edge_src"][i]), int(arr["edge_dst"][i]),
                           arr["edge_delta"][i], float(arr["edge_bearing"][i]))


# --------------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------------


def _parse_value(text: str) -> Any:
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return text


def build_params(dataset: Path, mode: str, profile: str | None, template_kind: str | None,
                 overrides: Sequence[str]) -> NavParams:
    """NavParams from a profile name ("nordland", "default", None = by dataset kind), a template
    kind and NAME=VALUE overrides."""
    if profile is None:
        profile = "nordland" if is_nordland_dataset(dataset) else "default"
    kind = template_kind or "scanline"
    if profile == "default":
        p = NavParams(mode=mode, template_kind=kind)
    elif profile in PROFILES:
        p = PROFILES[profile](mode, kind)
    else:
        raise ValueError(f"unknown profile {profile!r}: nordland | default")
    changes = {}
    for item in overrides:
        name, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"--set expects NAME=VALUE, got {item!r}")
        changes[name.strip()] = _parse_value(value.strip())
    return p.with_changes(**changes) if changes else p


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m skynav.replay.image_replay",
                                 description="Replay an image dataset through the core.")
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--mode", choices=MODES, default="absolute")
    ap.add_argument("--template-kind", choices=("scanline", "patch2d"), default=None)
    ap.add_argument("--profile", choices=("nordland", "default"), default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--skip-bad", action="store_true")
    ap.add_argument("--radius", type=float, default=DEFAULT_RADIUS_M)
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                    help="override one NavParams field (repeatable)")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    a = ap.parse_args(argv)
    try:
        params = build_params(a.dataset, a.mode, a.profile, a.template_kind, a.set)
        m = run_image_replay(a.dataset, a.out, a.mode, params, a.seed, a.skip_bad, a.limit,
                             not a.quiet, a.radius)
    except DatasetError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    keys = ("frames", "vt_precision", "vt_recall", "vt_f1", "vt_cross_precision",
            "vt_cross_recall", "vt_match_ms_median", "vt_comparisons_per_frame", "ate_rms_m",
            "false_loop_fraction", "merged_fraction", "step_ms_median", "skipped_rows")
    for k in keys:
        print(f"{k}: {m.get(k)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
