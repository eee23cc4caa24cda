"""Replay an image dataset through the navigation core, session after session (E2, E3).

    python -m skynav.replay.image_replay DATASET --out DIR [--mode absolute|baseline]
        [--template-kind KIND] [--profile nordland|default] [--seed N] [--limit N]
        [--vary-speed SEED] [--no-seqslam] [--skip-bad] [--set NAME=VALUE ...]

DATASET is a Nordland folder (``summer/`` and ``winter/``, see the data's README) or a generic
dataset folder (:mod:`skynav.replay.generic_dataset`, sessions by its ``session`` column).

Protocol (docs/replay.md): the first session builds the map from its known start pose. Every later
session is a *kidnapped* rover: a fresh navigator loads the map the sessions before it built (as
the daemon does after a restart) and is not told where it starts: it is lost until it recognises a
stored place (``Navigator.load_map``). In baseline mode, which has no compass, it is given its
initial heading, as NeuroSLAM is. ``--vary-speed SEED`` replaces the second session by its
speed-varied variant (0.6-1.6x, :mod:`skynav.replay.speed_variants`).

Evaluated frames: the non-dark frames of every session after the first (of all frames for a
single-session dataset). A recognised place is correct when the frame that created its node is
within ``radius_m`` (500 m) along the track (Euclidean ground-truth distance without
``along_track_m``). Recognitions of nodes made by the first session are the cross-session figures
(``vt_cross_*``); recognitions of places the later session made itself count only in the
within-session figures (``vt_within_*``).

DIR gets ``trajectory.tum`` and ``groundtruth.tum`` (x north, y east, z down, yaw-only
quaternion), ``frames.csv`` (the per-frame log), ``map.sqlite`` (the final map, through
:class:`~skynav.map_store.MapStore`; meta ``descriptor_kind`` names the descriptor) and
``metrics.json`` (:func:`compute_metrics`, the SeqSLAM reference under ``seqslam``, the mode, all
parameters, the seed).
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

from ..core.descriptors import DESCRIPTOR_KINDS
from ..core.navigator import FrameInput, HeadingInput, Navigator, StepOutput
from ..core.params import NavParams
from ..map_store import MapStore, MapStoreError
from ..map_sync import DESCRIPTOR_META_KEY, MapSync
from . import metrics as M
from .cases import add_case_arguments, build_case
from .dataset_errors import DatasetError, SkipCounter
from .generic_dataset import ReplayFrame, is_generic_dataset, iter_generic
from .nordland import iter_nordland
from .sensor_models import CompassModel, OdometerModel, SensorModels, apply_models
from .seqslam import run_reference
from .speed_variants import vary_speed

MODES = ("absolute", "baseline")
#: E2's correctness radius (m): the recognised node was created within this distance.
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


def nordland_params(mode: str = "absolute", template_kind: str = "hog") -> NavParams:
    """The Nordland profile: NavParams for 64 x 32 frames about 240 m apart at up to 40 m/s.

    Choices (reasons, and which part of the route they were set on, in docs/replay.md):

    * ``camera_fov_deg`` 75: estimated from the data (``NORDLAND_FOV_DEG``);
      ``offset_window_px`` 5: the FOV estimate is good to about +-10 % (3 px at the image edge),
      and two sessions' compasses disagree by their biases (E1: session biases 2.3 deg rms, so
      3.2 deg rms between two sessions, 2.7 px at 0.85 px per degree): the view comparison must
      find the offset the heading predicts within both;
    * ``template_kind`` "hog" by default (gradient-orientation histograms; the best of the
      descriptors on the tuning part of the route);
    * nodes every 200 m (``node_spacing_m``; the frames are 0-300 m apart); no novelty rule
      (``vt_threshold`` 100: across seasons every view is "new");
    * sequences of ``seq_length_m`` 2000 m sampled every 200 m (11 samples, less than 10 frames'
      worth of travel), odometry scale 0.9-1.1; the same place within ``place_radius_m`` 500 m;
    * position uncertainty 200 m after a recognised place plus 2 % of the distance since,
      candidates within 4 sigma, the whole map beyond a 20 km gate;
    * grid cells of 1000 m (36 cells: a 36 km torus) and no view-cell injection: with the speed
      from GPS and an absolute heading the dead-reckoned packet is a better position memory;
      ``v_max`` 50 m/s and ``hd_height_cell_m`` 10 m (height is not estimated).
    """
    return NavParams(
        mode=mode, template_kind=template_kind, template_width=64, template_height=32,
        patch_size=5, camera_fov_deg=NORDLAND_FOV_DEG, offset_window_px=5,
        baseline_shift_px=16, vt_threshold=100.0, v_max=50.0, gc_cell_size_m=1000.0,
        gc_match_scale_cells=1.0, view_cell_energy=0.0, hd_height_cell_m=10.0,
        node_spacing_m=200.0, seq_length_m=2000.0, seq_step_m=200.0, place_radius_m=500.0,
        pos_sigma0_m=200.0, pos_sigma_per_m=0.02, pos_gate_sigmas=4.0, pos_gate_max_m=20000.0,
        pos_gate_min_m=2500.0,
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
    """Per-frame log columns (one list per column; written to frames.csv). Node and place columns
    hold node ids; ``*_frame`` the dataset index of the frame that created that node."""

    session: list[str]
    index: list[int]
    t_s: list[float]
    dark: list[bool]
    evaluated: list[bool]
    gt_north_m: list[float]
    gt_east_m: list[float]
    gt_heading_deg: list[float]
    along_track_m: list[float]
    speed_mps: list[float]
    est_north_m: list[float]
    est_east_m: list[float]
    est_down_m: list[float]
    heading_deg: list[float]
    heading_valid: list[bool]
    localized: list[bool]
    position_sigma_m: list[float]
    node_id: list[int]
    node_event: list[str]
    node_frame: list[int]
    node_from_first_session: list[bool]
    template_new: list[bool]
    place_node: list[int]
    place_frame: list[int]
    place_score: list[float]
    place_sequence_score: list[float]
    place_cross: list[bool]
    place_correct: list[bool]
    recognised: list[bool]
    match_distance: list[float]
    comparisons: list[int]
    candidates: list[int]
    match_ms: list[float]
    step_ms: list[float]

    @classmethod
    def empty(cls) -> FrameLog:
        return cls(**{k: [] for k in cls.__dataclass_fields__})

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(v) for k, v in asdict(self).items()}


def _start_pose(frames: list[ReplayFrame]) -> tuple[float, float, float]:
    """(north m, east m, heading rad) of a session's start: position of its first frame with a
    known position, heading of the first frame that moves (else the first known one)."""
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


def _distance(a: ReplayFrame, b: ReplayFrame) -> float:
    """Ground-truth distance between two frames: along the track if known, else Euclidean."""
    if math.isfinite(a.along_track_m) and math.isfinite(b.along_track_m):
        return abs(a.along_track_m - b.along_track_m)
    return math.hypot(a.gt_north_m - b.gt_north_m, a.gt_east_m - b.gt_east_m)


def map_arrays(nav: Navigator) -> dict[str, Any]:
    """The navigator's map and templates as ``MapStore.load`` returns them (what a restarted
    daemon loads)."""
    arr: dict[str, Any] = dict(nav.map.to_arrays())
    data = np.asarray(nav.templates.templates, dtype=np.float32)
    arr.update(kind=nav.templates.kind, data=data.copy(),
               headings=np.asarray(nav.templates.headings).copy(),
               tags=np.asarray(nav.templates.tags).copy())
    return arr


def _sessions(frames: list[ReplayFrame]) -> list[list[ReplayFrame]]:
    out: list[list[ReplayFrame]] = []
    for f in frames:
        if not out or out[-1][0].session != f.session:
            out.append([])
        out[-1].append(f)
    return out


class _Run:
    """The replay's bookkeeping across sessions: every frame run (``frames``), the frame that
    created each node (``node_frame``, by node id) and the loop-closure links."""

    def __init__(self, radius_m: float) -> None:
        self.radius_m = radius_m
        self.frames: list[ReplayFrame] = []
        self.node_frame: list[int] = []
        self.template_count = 0
        self.loops: list[tuple[int, int, int]] = []  # (from node, to node, frame)
        self.relocalizations: list[tuple[int, int, int]] = []  # (from node, to node, frame)
        self.log = FrameLog.empty()
        self.first_session = ""

    def node_ok(self, node: int) -> bool:
        return 0 <= node < len(self.node_frame)

    def step(self, nav: Navigator, f: ReplayFrame, evaluated: bool) -> StepOutput:
        k = len(self.frames)
        self.frames.append(f)
        prev_node = nav.map.current
        inp = FrameInput(
            # a dark frame (tunnel, black lead-in) carries no view
            image=None if f.dark else f.image, dt_s=max(f.dt_s, 0.0),
            heading=HeadingInput(f.heading_rad, f.heading_sigma_rad ** 2, f.heading_valid),
            speed_mps=f.speed_mps, climb_mps=f.climb_mps, t_s=f.t_s, tag=f.index)
        t0 = time.perf_counter()
        o = nav.step(inp, timer=time.perf_counter)
        step_s = time.perf_counter() - t0
        if o.node_event == "created":
            self.node_frame.append(k)
        elif o.node_event == "relocalized":
            self.relocalizations.append((prev_node, o.node_id, k))
        elif o.node_event == "closed_loop" and prev_node != o.node_id:
            self.loops.append((prev_node, o.node_id, k))
        self.template_count += int(o.template_new)
        self._log(f, k, o, evaluated, step_s)
        return o

    def _creator(self, node: int) -> ReplayFrame | None:
        return self.frames[self.node_frame[node]] if self.node_ok(node) else None

    def _log(self, f: ReplayFrame, k: int, o: StepOutput, evaluated: bool, step_s: float) -> None:
        lg = self.log
        node_src = self._creator(o.node_id)
        place_src = self._creator(o.place_node)
        cross = place_src is not None and place_src.session == self.first_session
        lg.session.append(f.session)
        lg.index.append(f.index)
        lg.t_s.append(f.t_s)
        lg.dark.append(f.dark)
        lg.evaluated.append(evaluated)
        lg.gt_north_m.append(f.gt_north_m)
        lg.gt_east_m.append(f.gt_east_m)
        lg.gt_heading_deg.append(math.degrees(f.gt_heading_rad))
        lg.along_track_m.append(f.along_track_m)
        lg.speed_mps.append(math.nan if f.speed_mps is None else f.speed_mps)
        lg.est_north_m.append(o.x_m)
        lg.est_east_m.append(o.y_m)
        lg.est_down_m.append(o.z_m)
        lg.heading_deg.append(math.degrees(o.heading_rad))
        lg.heading_valid.append(o.heading_valid)
        lg.localized.append(o.localized)
        lg.position_sigma_m.append(o.position_sigma_m)
        lg.node_id.append(o.node_id)
        lg.node_event.append(o.node_event)
        lg.node_frame.append(node_src.index if node_src is not None else -1)
        lg.node_from_first_session.append(
            node_src is not None and node_src.session == self.first_session)
        lg.template_new.append(o.template_new)
        lg.place_node.append(o.place_node)
        lg.place_frame.append(place_src.index if place_src is not None else -1)
        lg.place_score.append(o.place_score)
        lg.place_sequence_score.append(o.place_sequence_score)
        lg.place_cross.append(cross)
        lg.place_correct.append(place_src is not None
                                and _distance(f, place_src) <= self.radius_m)
        lg.recognised.append(o.recognised)
        lg.match_distance.append(o.match_distance)
        lg.comparisons.append(o.match_comparisons)
        lg.candidates.append(o.n_candidates)
        lg.match_ms.append(1e3 * (o.stage_s.get("templates", math.nan)
                                  + o.stage_s.get("sequence", math.nan)))
        lg.step_ms.append(1e3 * step_s)


def run_image_replay(dataset: str | Path, out_dir: str | Path, mode: str = "absolute",
                     params: NavParams | None = None, seed: int = 0, skip_bad: bool = False,
                     limit: int | None = None, progress: bool = True,
                     radius_m: float = DEFAULT_RADIUS_M, vary_speed_seed: int | None = None,
                     seqslam: bool = True, case: str = "standard",
                     sensors: SensorModels | None = None) -> dict[str, Any]:
    """Run the core over ``dataset`` session by session and write the outputs into ``out_dir``;
    return the metrics.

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
    radius_m : correctness radius of a recognised place (m).
    vary_speed_seed : replace the second session by its 0.6-1.6x speed variant (this seed).
    seqslam : also run the reference SeqSLAM on the same frames (two-session datasets).
    case : the evaluation case (:mod:`skynav.replay.cases`: standard, unmapped, reversed, ...).
    sensors : the odometer and compass models (:mod:`skynav.replay.sensor_models`); default
        rover-like for a Nordland folder (its inputs are emulated from GPS), the recorded
        sensors of a generic dataset as they are. ``SensorModels.ideal()``: the truth's speed
        and a 1 deg Gaussian compass.
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    root, out = Path(dataset), Path(out_dir)
    skip = SkipCounter(skip_bad)
    kind, stream = iter_dataset(root, seed, skip, limit, heading_sigma_deg=0.0)
    if params is None:
        params = nordland_params(mode) if kind == "nordland" else NavParams(mode=mode)
    params = params.with_changes(mode=mode)
    if sensors is None and kind == "nordland":
        sensors = SensorModels()
    # Frames are read up front (a few MB for Nordland) so that sessions and the progress total
    # are known; the core still sees them one at a time.
    sessions = _sessions(list(stream))
    if not sessions:
        raise DatasetError(root, "no usable frames")
    factors = None
    if vary_speed_seed is not None and len(sessions) > 1:
        sessions[1], factors = vary_speed(sessions[1], vary_speed_seed)
    try:
        sessions = build_case(case, sessions, seed=1 if vary_speed_seed is None
                              else vary_speed_seed + 1)
    except ValueError as e:
        raise DatasetError(root, str(e)) from None
    if sensors is not None:
        # one draw per session (its own compass bias and odometer noise), seeded by the run's seed
        sessions = [apply_models(s, sensors, seed * 1000 + i) for i, s in enumerate(sessions)]
    out.mkdir(parents=True, exist_ok=True)

    run = _Run(radius_m)
    run.first_session = sessions[0][0].session
    multi = len(sessions) > 1
    bar = tqdm(total=sum(len(s) for s in sessions), desc=f"replay {mode}", unit="frame",
               file=sys.stderr, disable=not progress, mininterval=0.5)
    nav = Navigator(params)
    start = _start_pose(sessions[0])
    nav.reset(start[0], start[1], 0.0, start[2])
    session_ranges: list[tuple[int, int]] = []
    for si, frames in enumerate(sessions):
        if si > 0:
            # a restarted rover: the stored map, no idea where it is
            arrays = map_arrays(nav)
            nav = Navigator(params)
            nav.load_map(arrays, arrays["kind"])
            if params.mode == "baseline":
                nav.set_heading(_start_pose(frames)[2])
        begin = len(run.frames)
        for f in frames:
            run.step(nav, f, (si > 0 or not multi) and not f.dark and f.image is not None)
            bar.update(1)
        session_ranges.append((begin, len(run.frames)))
    bar.close()

    result = compute_metrics(run, nav, session_ranges)
    if seqslam and multi:
        result["seqslam"] = _seqslam_reference(run, session_ranges, radius_m)
    result.update({
        "dataset": root.name, "dataset_kind": kind, "mode": mode, "seed": seed,
        "template_kind": params.template_kind, "params": asdict(params),
        "skipped_rows": skip.count, "skipped_examples": skip.examples, "radius_m": radius_m,
        "limit": limit, "vary_speed_seed": vary_speed_seed, "case": case,
        "sensors": sensors.describe() if sensors is not None else "recorded",
        "speed_factor_range": ([float(factors.min()), float(factors.max())]
                               if factors is not None and factors.size else None),
    })
    log = run.log
    _write_frames_csv(out / "frames.csv", log)
    _write_tum(out / "trajectory.tum", log.t_s, log.est_north_m, log.est_east_m, log.est_down_m,
               log.heading_deg)
    gt = [i for i, (n, e) in enumerate(zip(log.gt_north_m, log.gt_east_m, strict=True))
          if math.isfinite(n) and math.isfinite(e)]
    _write_tum(out / "groundtruth.tum", [log.t_s[i] for i in gt], [log.gt_north_m[i] for i in gt],
               [log.gt_east_m[i] for i in gt], [0.0] * len(gt),
               [log.gt_heading_deg[i] for i in gt])
    _write_map(out / "map.sqlite", nav)
    with (out / "metrics.json").open("w", encoding="utf-8") as fh:
        json.dump(_jsonable(result), fh, indent=1, allow_nan=True)
    return result


def _seqslam_reference(run: _Run, ranges: list[tuple[int, int]],
                       radius_m: float) -> dict[str, dict[str, float]]:
    """The reference SeqSLAM on session 1 (database) and session 2 (queries), same frames."""
    (a0, a1), (b0, b1) = ranges[0], ranges[1]
    db = run.frames[a0:a1]
    q = run.frames[b0:b1]
    ev = np.asarray(run.log.evaluated[b0:b1], dtype=bool)

    def heading(fs: list[ReplayFrame]) -> np.ndarray:
        return np.array([f.heading_rad if f.heading_valid else math.nan for f in fs])

    return run_reference(
        [f.image for f in db], [f.image for f in q], heading(db), heading(q),
        lambda t, j: _distance(q[t], db[j]) <= radius_m, ev,
    )


# --------------------------------------------------------------------------------------------------
# Metrics
# --------------------------------------------------------------------------------------------------


def _percentile(x: np.ndarray, q: float) -> float:
    x = np.asarray(x, dtype=np.float64)
    x = x[np.isfinite(x)]
    return float(np.percentile(x, q)) if x.size else math.nan


def _mean(x: np.ndarray) -> float:
    return float(np.mean(x)) if np.asarray(x).size else math.nan


def _km(frames: list[ReplayFrame]) -> float:
    """Ground-truth distance driven (km): along-track steps where known, else Euclidean."""
    total = 0.0
    for a, b in zip(frames[:-1], frames[1:], strict=True):
        d = _distance(a, b)
        total += d if math.isfinite(d) else 0.0
    return total / 1000.0


def cross_keys(log: dict[str, np.ndarray], sel: np.ndarray, suffix: str = "") -> dict[str, float]:
    """The E2 cross-session keys over the frames ``sel`` (boolean, evaluated frames only).

    vt_cross_r1: the most probable place is a first-session node within the radius (no
    threshold); vt_cross_recall_at_p100/_p99/_p95: a sweep of the navigator's decision score
    (frames whose most probable place is a later-session node take no part); vt_cross_precision
    / _recall: the recognitions the navigator made into first-session nodes.
    """
    n = int(sel.sum())
    cross = log["place_cross"].astype(bool)[sel]
    correct = log["place_correct"].astype(bool)[sel] & cross
    score = np.where(cross, log["place_score"].astype(float)[sel], np.nan)
    merged = log["recognised"].astype(bool)[sel] & log["node_from_first_session"].astype(bool)[sel]
    # a recognition is correct when the node it moved to is within the radius: node_frame vs
    # frame; place_correct refers to the most probable node, which is the node merged into
    merged_ok = merged & correct
    out = {
        "vt_cross_r1": float(correct.mean()) if n else math.nan,
        "vt_cross_recall_at_p100": M.recall_at_precision(score, correct, n, 1.0),
        "vt_cross_recall_at_p99": M.recall_at_precision(score, correct, n, 0.99),
        "vt_cross_recall_at_p95": M.recall_at_precision(score, correct, n, 0.95),
        "vt_cross_precision": float(merged_ok.sum() / merged.sum()) if merged.any() else math.nan,
        "vt_cross_recall": float(merged_ok.sum() / n) if n else math.nan,
        "vt_cross_matched": int(merged.sum()),
    }
    return {k + suffix: v for k, v in out.items()}


def compute_metrics(run: _Run, nav: Navigator, ranges: list[tuple[int, int]]) -> dict[str, Any]:
    """E2/E3 metrics of one run from the per-frame log and the final map (docs/replay.md)."""
    log = run.log.arrays()
    frames = run.frames
    ev = log["evaluated"].astype(bool)
    n_ev = int(ev.sum())
    out: dict[str, Any] = {"frames": len(frames), "evaluated_frames": n_ev}
    out.update(cross_keys(log, ev))
    idx = np.flatnonzero(ev)
    h = idx.size // 2
    for name, part in (("_part1", idx[:h]), ("_part2", idx[h:])):
        sel = np.zeros_like(ev)
        sel[part] = True
        out.update(cross_keys(log, sel, name))
    score = np.where(log["place_cross"].astype(bool), log["place_score"].astype(float), np.nan)
    pc = log["place_correct"].astype(bool) & log["place_cross"].astype(bool)
    thr, prec, rec = M.score_pr_curve(score[ev], pc[ev], n_ev)
    out["pr_cross_score"], out["pr_cross_precision"], out["pr_cross_recall"] = _thin_curve(
        thr, prec, rec)

    # within-session recognitions: places the later session made itself
    later = ~log["node_from_first_session"].astype(bool)
    within = log["recognised"].astype(bool) & later & (log["node_id"] >= 0)
    own_event = np.isin(log["node_event"], ("closed_loop", "revisited"))
    within &= own_event
    wok = within & log["place_correct"].astype(bool)
    out["vt_within_matched"] = int(within[ev].sum())
    out["vt_within_precision"] = (float(wok[ev].sum() / within[ev].sum()) if within[ev].any()
                                  else math.nan)
    out["vt_within_recall"] = float(wok[ev].sum() / n_ev) if n_ev else math.nan

    # speed, size
    match_ms = log["match_ms"][ev] if n_ev else log["match_ms"]
    out["vt_match_ms_median"] = _percentile(match_ms, 50)
    out["vt_match_ms_p99"] = _percentile(match_ms, 99)
    out["vt_comparisons_per_frame"] = _mean(log["comparisons"][ev]) if n_ev else math.nan
    out["vt_candidates_per_frame"] = _mean(log["candidates"][ev]) if n_ev else math.nan
    out["step_ms_median"] = _percentile(log["step_ms"], 50)
    out["step_ms_p99"] = _percentile(log["step_ms"], 99)
    km = [_km(frames[a:b]) for a, b in ranges]
    created = [int(np.sum(log["node_event"][a:b] == "created")) for a, b in ranges]
    tmpl = [int(np.sum(log["template_new"][a:b].astype(bool))) for a, b in ranges]
    out["km_driven"] = float(sum(km))
    out["nodes"] = int(nav.map.n_nodes)
    out["templates"] = len(nav.templates)
    out["edges"] = int(nav.map.n_edges)
    out["nodes_per_km"] = float(sum(created) / sum(km)) if sum(km) > 0 else math.nan
    out["templates_per_km"] = float(sum(tmpl) / sum(km)) if sum(km) > 0 else math.nan
    for i, (c, k) in enumerate(zip(created, km, strict=True)):
        out[f"nodes_per_km_session{i + 1}"] = c / k if k > 0 else math.nan

    # relocalization: distance driven in each later session before the first recognised place
    for i, (a, b) in enumerate(ranges[1:], start=2):
        loc = np.flatnonzero(log["localized"][a:b].astype(bool))
        out[f"relocalized_after_m_session{i}"] = (
            1000.0 * _km(frames[a:a + int(loc[0]) + 1]) if loc.size else math.nan)
        out[f"localized_fraction_session{i}"] = float(log["localized"][a:b].astype(bool).mean())

    # E3: node positions of the final map against the frames that created them
    pos = nav.map.positions()
    node_k = np.asarray(run.node_frame[: pos.shape[0]], dtype=np.int64)
    gt = np.array([[frames[k].gt_north_m, frames[k].gt_east_m] for k in node_k]).reshape(-1, 2)
    ok = np.all(np.isfinite(gt), axis=1) & np.all(np.isfinite(pos[:, :2]), axis=1)
    out["ate_rms_m"], out["ate_median_m"] = M.ate(pos[ok, :2], gt[ok])
    out["ate_aligned_rms_m"], out["ate_aligned_median_m"] = (
        M.ate(pos[ok, :2], gt[ok], align=True) if ok.sum() >= 2 else (math.nan, math.nan))
    if len(ranges) > 1:
        later_nodes = ok & (node_k >= ranges[1][0])
        out["ate_later_sessions_rms_m"], out["ate_later_sessions_median_m"] = M.ate(
            pos[later_nodes, :2], gt[later_nodes])
        out["nodes_later_sessions"] = int((node_k >= ranges[1][0]).sum())
    est = np.column_stack([log["est_north_m"], log["est_east_m"]])
    gtf = np.column_stack([log["gt_north_m"], log["gt_east_m"]])
    okt = np.all(np.isfinite(gtf), axis=1) & ev & log["localized"].astype(bool)
    out["traj_ate_rms_m"], out["traj_ate_median_m"] = M.ate(est[okt], gtf[okt])

    out.update(loop_keys(run, ranges))
    out["merged_fraction"] = (float(np.mean(log["node_from_first_session"][ev].astype(bool)))
                              if n_ev else math.nan)
    return out


def loop_keys(run: _Run, ranges: list[tuple[int, int]]) -> dict[str, Any]:
    """The map's honesty: loop closures (the rover, tracked, moved to a stored node it was not
    linked to) and relocalizations (a lost rover tied to the map), each false when the node was
    created more than the radius from where the rover really was. Counted in every session,
    the map drive included (a drive that never revisits a place must close nothing)."""
    frames, radius_m = run.frames, run.radius_m

    def errors(links: list[tuple[int, int, int]]) -> np.ndarray:
        return np.array([_distance(frames[k], frames[run.node_frame[b]])
                         for _, b, k in links if run.node_ok(b)], dtype=np.float64)

    def session_of(k: int) -> int:
        return next(i for i, (a, b) in enumerate(ranges) if a <= k < b)

    out: dict[str, Any] = {}
    d_loop, d_reloc = errors(run.loops), errors(run.relocalizations)
    out["loop_closures"] = int(d_loop.size)
    out["false_loops"] = int(np.sum(d_loop > radius_m))
    out["false_loop_fraction"] = float(np.mean(d_loop > radius_m)) if d_loop.size else math.nan
    out["false_loop_errors_km"] = sorted(round(float(x) / 1000.0, 1)
                                         for x in d_loop[d_loop > radius_m])
    out["relocalizations"] = int(d_reloc.size)
    out["false_relocalizations"] = int(np.sum(d_reloc > radius_m))
    out["false_relocalization_errors_km"] = sorted(round(float(x) / 1000.0, 1)
                                                   for x in d_reloc[d_reloc > radius_m])
    km = sum(_km(frames[a:b]) for a, b in ranges)
    wrong = out["false_loops"] + out["false_relocalizations"]
    out["false_loops_per_1000km"] = 1000.0 * wrong / km if km > 0 else math.nan
    for i in range(len(ranges)):
        mine = [x for x in run.loops if session_of(x[2]) == i]
        out[f"false_loops_session{i + 1}"] = int(np.sum(errors(mine) > radius_m))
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


def _write_map(path: Path, nav: Navigator) -> None:
    """Write the final map (templates tagged with the creating frame's dataset index, nodes,
    edges) to a new map file, through the daemon's own translation (``MapSync``), so that a
    daemon whose ``[map] path`` names it loads it as a map it made itself. Raises
    ``MapStoreError``."""
    for side in (path, Path(f"{path}-wal"), Path(f"{path}-shm")):
        side.unlink(missing_ok=True)
    with MapStore.open(path, vehicle="replay") as store:
        store.set_meta(DESCRIPTOR_META_KEY, nav.templates.kind)
        result = MapSync(store).write_all(nav)
        if not result.ok:
            raise MapStoreError(f"cannot write the map {path}: {result.error}")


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
    kind (None: the profile's) and NAME=VALUE overrides."""
    if profile is None:
        profile = "nordland" if is_nordland_dataset(dataset) else "default"
    if profile == "default":
        p = NavParams(mode=mode, template_kind=template_kind or NavParams().template_kind)
    elif profile in PROFILES:
        p = PROFILES[profile](mode, template_kind) if template_kind else PROFILES[profile](mode)
    else:
        raise ValueError(f"unknown profile {profile!r}: nordland | default")
    changes = {}
    for item in overrides:
        name, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"--set expects NAME=VALUE, got {item!r}")
        changes[name.strip()] = _parse_value(value.strip())
    return p.with_changes(**changes) if changes else p


def sensors_from_names(odometer: str, compass: str) -> SensorModels:
    """The sensor models named on the command line: odometer "rover" | "ideal", compass "e1" |
    "gaussian"."""
    odo = {"rover": OdometerModel(), "ideal": OdometerModel.ideal()}[odometer]
    cmp = {"e1": CompassModel(), "gaussian": CompassModel.gaussian(1.0)}[compass]
    return SensorModels(odo, cmp)


SUMMARY_KEYS = ("frames", "evaluated_frames", "vt_cross_r1", "vt_cross_recall_at_p100",
                "vt_cross_recall_at_p99", "vt_cross_recall_at_p95", "vt_cross_precision",
                "vt_cross_recall", "nodes_per_km", "vt_match_ms_median", "vt_match_ms_p99",
                "ate_rms_m", "loop_closures", "false_loops", "relocalizations",
                "false_relocalizations", "false_loops_per_1000km", "skipped_rows")


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m skynav.replay.image_replay",
                                 description="Replay an image dataset through the core.")
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--mode", choices=MODES, default="absolute")
    ap.add_argument("--template-kind", choices=DESCRIPTOR_KINDS, default=None)
    ap.add_argument("--profile", choices=("nordland", "default"), default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--vary-speed", type=int, default=None, metavar="SEED",
                    help="replace the second session by its 0.6-1.6x speed variant")
    add_case_arguments(ap)
    ap.add_argument("--no-seqslam", action="store_true", help="skip the SeqSLAM reference")
    ap.add_argument("--skip-bad", action="store_true")
    ap.add_argument("--radius", type=float, default=DEFAULT_RADIUS_M)
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                    help="override one NavParams field (repeatable)")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    a = ap.parse_args(argv)
    try:
        params = build_params(a.dataset, a.mode, a.profile, a.template_kind, a.set)
        sensors = sensors_from_names(a.odometer, a.compass) if is_nordland_dataset(
            a.dataset) else None
        m = run_image_replay(a.dataset, a.out, a.mode, params, a.seed, a.skip_bad, a.limit,
                             not a.quiet, a.radius, a.vary_speed, not a.no_seqslam, a.case,
                             sensors)
    except DatasetError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for k in SUMMARY_KEYS:
        print(f"{k}: {m.get(k)}")
    for name, figs in (m.get("seqslam") or {}).items():
        print(f"seqslam {name}: " + ", ".join(f"{k} {v:.3f}" for k, v in figs.items()
                                              if not isinstance(v, list)))  # not the PR curve
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
