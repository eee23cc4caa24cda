"""One navigation step per camera frame: the whole model of docs/model.md, "The step".

    heading sample -> descriptor of the view (4) -> rotation and speeds (4.7-4.8)
    -> head-direction CAN (3.1) -> grid-cell CAN (3.2) and dead reckoning
    -> place recognition: heading- and position-gated sequence matching by distance (6.1-6.3)
    -> map: move to the recognised node (loop closure, revisit, relocalization) or create a node
       by distance (5.4) -> relax (5.5)

The navigator owns the parts (descriptor and template store, sequence matcher, head-direction
cells, grid cells, topological map) and is the only place that knows how they meet; each part
stays usable and testable on its own (the split of OpenRatSLAM). ``mode = "absolute"`` is the
paper's model: the skylight heading gates candidates and fixes their column offset, is injected
into the head-direction network and drives odometry. ``mode = "baseline"`` is NeuroSLAM's: relative
heading from the image offset search, full-shift matching, no absolute heading at all (the initial
heading is given once at reset).

Relocalization: after :meth:`Navigator.load_map` the rover is *lost* (``localized`` False): its
position is dead-reckoned from an arbitrary origin and every heading-gated node is a candidate.
The first recognised place relocalizes it (``node_event`` "relocalized"), or a place that wins
several frames in a row while moving with the rover's own dead reckoning (``_track_confirms``);
from then on the position uncertainty grows with the distance travelled since the last recognised
place and, while it is small, gates the candidates (and the work) to the nodes near the
dead-reckoned pose. The rover's own nodes are candidates only where its odometry allows it to be
back at them (the loop-closure geometry check, ``sequence._gate_candidates``).

Pure computation: no I/O, no clocks. Stage timings are measured only when the caller passes a
``timer`` (a callable returning seconds, e.g. ``time.perf_counter``), so the core itself never
reads a clock. Frames: positions NED metres from the map origin, heading clockwise from true north
in [0, 2*pi).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np

from .angles import wrap_2pi, wrap_pi
from .descriptors import (
    Descriptor,
    is_featureless,
    make_descriptor,
    patch_normalize,
    scanline_profile,
)
from .grid_cells import GridCellNetwork
from .head_direction import HeadDirectionNetwork
from .params import NavParams
from .sequence import SequenceMatcher, SequenceParams, _gate_candidates, place_posterior_index
from .templates import MODE_ABSOLUTE, MODE_BASELINE, MODE_FALLBACK, TemplateStore
from .topomap import MapEvent, TopoMap, TopoMapParams
from .visual_odometry import rotation_from_profiles, vertical_speed, visual_speed


@dataclass(frozen=True)
class HeadingInput:
    """An absolute heading measurement for this frame (radians clockwise from true north) with its
    variance (rad^2). ``valid`` False means no usable sky fix: the value must not be used."""

    heading_rad: float = math.nan
    variance_rad2: float = math.inf
    valid: bool = False


@dataclass(frozen=True)
class FrameInput:
    """Inputs of one step.

    image: grey camera image (H x W, any size: it is downsampled to the template size), or None.
    dt_s: time since the previous step (s, >= 0).
    heading: the skylight heading for this frame.
    speed_mps: external forward speed (wheel odometry, GNSS ground speed); None -> visual speed
        (4.7).
    climb_mps: external vertical speed (up positive); None -> visual vertical speed (4.8).
    t_s: a timestamp stored with new nodes (any monotonic time base).
    tag: stored with a new template (e.g. the frame index); -1: the template's id.
    """

    image: np.ndarray | None
    dt_s: float
    heading: HeadingInput = field(default_factory=HeadingInput)
    speed_mps: float | None = None
    climb_mps: float | None = None
    t_s: float = 0.0
    tag: int = -1


@dataclass(frozen=True)
class StepOutput:
    """Result of one step. Positions NED metres; heading radians [0, 2*pi); variances rad^2 / m^2.

    heading_valid is True only when this frame's heading is backed by a valid skylight measurement
    (absolute mode); in baseline mode the heading is relative-integrated and never "valid" as
    absolute.

    Place recognition: ``place_node`` is the most probable stored node (-1: none evaluated),
    ``place_score`` the posterior probability that the rover is within ``place_radius_m`` of it
    (6.3; NaN while the travelled history is shorter than one sequence), ``recognised`` whether it
    cleared ``seq_threshold`` and the rover moved there. ``node_event``: "created", "closed_loop"
    (moved to a stored node and linked it), "revisited" (moved to a node already linked),
    "relocalized" (the first recognised place after ``load_map``, or after the position
    uncertainty outgrew ``pos_gate_max_m``), "stayed". ``localized`` is False while the position
    is not tied to the map (after ``load_map`` until a place is recognised);
    ``position_sigma_m`` the 1-sigma position uncertainty used for gating (inf while lost).
    ``template_id`` is the template of the node the rover is at (-1: none yet),
    ``match_distance`` the single-view distance (4.6) to ``place_node``'s template (inf: not
    compared), ``match_candidate`` that template's id, ``match_comparisons`` the offsets evaluated.
    """

    x_m: float
    y_m: float
    z_m: float
    heading_rad: float
    heading_var_rad2: float
    heading_valid: bool
    heading_source: str
    speed_mps: float
    speed_source: str
    template_id: int
    template_new: bool
    match_distance: float
    match_candidate: int
    match_comparisons: int
    match_mode: str
    node_id: int
    node_event: str
    node_reversed: bool
    stage_s: dict[str, float]
    place_node: int = -1
    place_score: float = math.nan
    recognised: bool = False
    localized: bool = True
    position_sigma_m: float = math.inf
    n_candidates: int = 0
    place_sequence_score: float = math.nan


# --------------------------------------------------------------------------------------------------
# per-stage records
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Sky:
    ok: bool  # a valid, confident absolute heading this frame (absolute mode only)
    psi: float  # that heading, rad [0, 2 pi); NaN when not ok


class _View:
    """One frame's view: descriptor ((rows, cols) float32; None: no image or featureless), the
    image at the template size (vertical speed) and its scan-line profile (visual speed, baseline
    rotation). The profile is made on first use: with an external speed and a valid heading
    nothing needs it, and it costs as much as the descriptor."""

    __slots__ = ("descriptor", "small", "_patch", "_profile")

    def __init__(self, descriptor: np.ndarray | None, small: np.ndarray | None,
                 patch: int = 3) -> None:
        self.descriptor = descriptor
        self.small = small
        self._patch = patch
        self._profile: np.ndarray | None = None

    @property
    def profile(self) -> np.ndarray | None:
        if self._profile is None and self.small is not None:
            self._profile = scanline_profile(patch_normalize(self.small, self._patch))
        return self._profile


@dataclass(frozen=True)
class _Motion:
    dpsi: float  # heading change since the previous frame, rad
    speed: float  # m/s
    speed_source: str
    climb: float  # m/s, up positive


@dataclass(frozen=True)
class _Recognition:
    node: int = -1  # most probable stored node
    score: float = math.nan  # posterior confidence (6.3); NaN: no decision possible
    distance: float = math.inf  # single-view distance to node's template
    comparisons: int = 0
    candidates: int = 0
    mode: str = "none"
    reversed: bool = False
    current_distance: float = math.nan  # single-view distance to the current node's template
    seq_score: float = math.nan  # S (6.2) of node


def _no_clock() -> float:
    return 0.0


@dataclass(frozen=True)
class _Track:
    """A lost rover's running relocalization hypothesis (``Navigator._track_confirms``): the
    position of the place that won (NED m), the rover's dead-reckoned pose then, the odometer
    then (m) and how many winners in a row have fitted."""

    node_xyz: np.ndarray
    pose: np.ndarray
    odo: float
    count: int


class _NodeInfo:
    """Per-node bookkeeping of the navigator (not part of the map file): the session that made
    the node (-1: loaded) and the odometer reading at its creation (m; NaN: loaded)."""

    def __init__(self, capacity: int = 1024) -> None:
        self.session = np.full(capacity, -1, np.int64)
        self.odo = np.full(capacity, np.nan)

    def ensure(self, n: int) -> None:
        cap = self.session.shape[0]
        if n <= cap:
            return
        while cap < n:
            cap *= 2
        s = np.full(cap, -1, np.int64)
        s[: self.session.shape[0]] = self.session
        o = np.full(cap, np.nan)
        o[: self.odo.shape[0]] = self.odo
        self.session, self.odo = s, o


class _RecognitionScratch:
    """Per-frame work arrays of the recognition stage, kept between frames so that a frame costs
    what it compares: ``raw`` (the distance row, node-indexed) is NaN except where a frame wrote,
    and ``clear`` puts NaN back at exactly those ids (``written``). ``all_ids`` = 0, 1, 2, ...
    (the whole map as a candidate list, while lost); ``cand`` / ``reverse`` the candidates."""

    def __init__(self, capacity: int = 1024) -> None:
        self._alloc(capacity)

    def _alloc(self, cap: int) -> None:
        self.raw = np.full(cap, np.nan, np.float32)
        self.written = np.zeros(cap, np.int64)
        self.all_ids = np.arange(cap, dtype=np.int64)
        self.cand = np.zeros(cap, np.int64)
        self.reverse = np.zeros(cap, np.bool_)

    def ensure(self, n: int) -> None:
        cap = self.raw.shape[0]
        if n <= cap:
            return
        while cap < n:
            cap *= 2
        self._alloc(cap)  # raw is all NaN between frames: nothing to carry over

    def clear(self, n_written: int) -> None:
        self.raw[self.written[:n_written]] = np.nan


class Navigator:
    """The navigation model. Create with :class:`NavParams`, call :meth:`reset` with the start pose
    (or :meth:`load_map` to continue a stored map from an unknown place), then :meth:`step` once
    per camera frame."""

    def __init__(self, params: NavParams | None = None) -> None:
        p = params or NavParams()
        self.params = p
        self.descriptor: Descriptor = make_descriptor(
            p.template_kind, p.template_width, p.template_height, p.patch_size,
            p.seqslam_patch_px, p.hog_cell_px, p.hog_bins,
        )
        self.templates = self._new_store(1024)
        self.hd = HeadDirectionNetwork(
            n_heading=p.hd_n_heading,
            n_height=p.hd_n_height,
            height_cell_m=p.hd_height_cell_m,
            exc_half=p.hd_exc_half,
            exc_sigma=p.hd_exc_sigma,
            inh_half=p.hd_inh_half,
            inh_sigma=p.hd_inh_sigma,
            global_inhibition=p.hd_global_inhibition,
        )
        self.gc = GridCellNetwork(
            n_x=p.gc_n,
            n_y=p.gc_n,
            n_z=p.gc_n,
            cell_size_m=(p.gc_cell_size_m, p.gc_cell_size_m, p.gc_cell_size_m),
            exc_half=p.gc_exc_half,
            exc_sigma=p.gc_exc_sigma,
            inh_half=p.gc_inh_half,
            inh_sigma=p.gc_inh_sigma,
            global_inhibition=p.gc_global_inhibition,
        )
        self.map = TopoMap(hd_dims=(p.hd_n_heading, p.hd_n_height), gc_dims=(p.gc_n,) * 3)
        self._map_params = TopoMapParams(
            mu_v=p.mu_v,
            mu_g=p.mu_g,
            mu_h=p.mu_h,
            mu_psi=p.mu_psi,
            s_max=p.s_max,
            gc_scale=p.gc_match_scale_cells,
            hd_scale=p.hd_match_scale_cells,
            alpha=p.relax_alpha,
            relax_iterations=p.relax_iterations,
        )
        # Heading gate of the view comparison: two views overlap by at least half the image (the
        # store's minimum overlap) only when their headings differ by less than half the field of
        # view; the search window widens that by its own half-width.
        self.heading_gate_rad = 0.5 * p.camera_fov_rad + (p.offset_window_px + 1) / p.k_px_per_rad
        ppc = self.descriptor.px_per_col
        self._k_cols = p.k_px_per_rad / ppc  # descriptor columns per radian of yaw
        self._window_cols = int(round(p.offset_window_px / ppc))
        self._rho_cols = int(round(p.baseline_shift_px / ppc))
        self.seq = SequenceMatcher(
            SequenceParams(
                length_m=p.seq_length_m, step_m=p.seq_step_m, scales=p.seq_scales,
                contrast_window=p.seq_contrast_window, gap_penalty=p.seq_gap_penalty,
                tolerance_m=0.75 * max(p.seq_step_m, p.node_spacing_m),
            )
        )
        self._nodes = _NodeInfo()
        self._scratch = _RecognitionScratch()
        self._session = 0
        self._odo = 0.0  # odometer: metres travelled since the navigator was made
        self._odo_at_node = 0.0  # odometer when the rover reached its current node
        self._odo_at_fix = 0.0  # odometer at the last recognised place (or the reset pose)
        # nodes made since the last recognised place (or the session start) are dead-reckoned from
        # there: a relocalization moves them rigidly with the rover (see _arrive)
        self._nodes_at_fix = 0
        self._localized = True
        self._track: _Track | None = None  # relocalization hypothesis while lost
        self._prev_view: _View | None = None  # the last frame with a usable view
        self._prev_heading = math.nan  # last valid absolute heading (absolute mode)
        self._heading = 0.0  # current heading estimate used for odometry
        self._z = 0.0
        self.reset(0.0, 0.0, 0.0, 0.0)

    def _new_store(self, capacity: int) -> TemplateStore:
        p = self.params
        return TemplateStore(p.template_kind, p.template_width, p.template_height,
                             capacity=capacity, shape=self.descriptor.shape)

    # ------------------------------------------------------------------ state
    def reset(self, x_m: float, y_m: float, z_m: float, heading_rad: float) -> None:
        """Place the rover at a known start pose (NED m, heading rad) in the map frame and start a
        new session there; keeps the map. The position is known (``localized``)."""
        self.hd.reset(heading_rad, -z_m)
        self.gc.reset(x_m, y_m, -z_m)
        self._heading = wrap_2pi(heading_rad)
        self._z = z_m
        self._start_session()
        self.map.begin_session(x_m, y_m, z_m)
        self._localized = True

    def _start_session(self) -> None:
        self._session += 1
        self._track = None
        self._prev_view = None
        self._prev_heading = math.nan
        self.seq.reset()
        self._odo_at_node = self._odo
        self._odo_at_fix = self._odo
        self._nodes_at_fix = self.map.n_nodes

    def load_map(
        self, arrays: Mapping[str, np.ndarray], kind: str, descriptor_kind: str | None = None
    ) -> None:
        """Replace the map and templates by a stored map (``MapStore.load`` arrays: ``data``,
        ``headings``, ``tags`` and the ``TopoMap`` node and edge arrays) and detach the rover from
        it: it is lost (``localized`` False) until the first recognised place relocalizes it.

        ``kind`` is the stored template kind. The map store labels rows by their rank only
        ("scanline" 1D, "patch2d" 2D); ``descriptor_kind`` (e.g. from the map's meta) names the
        descriptor exactly. Without it, a rank label is accepted for the configured descriptor
        when the row shape can only be that descriptor's (a "patch2d"-labelled (108, 7) row is a
        hog row); anything else must be the configured kind with its row shape (ValueError
        naming both otherwise).
        """
        p = self.params
        data = np.asarray(arrays["data"], dtype=np.float32)
        shape = self.descriptor.shape
        rows_shape = tuple(data.shape[1:]) if data.ndim == 3 else (1, data.shape[1])
        if len(data):
            stored = descriptor_kind or kind
            legacy = {"scanline": (1, p.template_width),
                      "patch2d": (p.template_height, p.template_width)}
            by_rank = (descriptor_kind is None and kind in legacy and rows_shape == shape
                       and legacy[kind] != shape)
            if stored != p.template_kind and not by_rank:
                raise ValueError(
                    f"the map holds {stored!r} templates but the model is configured for "
                    f"{p.template_kind!r} (model.template_kind)"
                )
            if rows_shape != shape:
                raise ValueError(
                    f"the map's {stored!r} templates have shape {rows_shape}, the model's are "
                    f"{shape} (model.template_width / template_height and the descriptor options)"
                )
        store = self._new_store(max(1024, len(data)))
        for row, heading, tag in zip(data, arrays["headings"], arrays["tags"], strict=True):
            store.add(np.reshape(row, shape), float(heading), int(tag))
        full = {
            k: arrays[k]
            for k in (
                "pos", "template_id", "gc_centre", "hd_centre", "created_t", "edge_src",
                "edge_dst", "edge_delta", "edge_bearing",
            )
        }
        full.update(
            current=np.array([-1]),
            displacement=np.zeros(3),
            gc_dims=np.array([p.gc_n] * 3),
            hd_dims=np.array([p.hd_n_heading, p.hd_n_height]),
        )
        self.map = TopoMap.from_arrays(full)
        self.templates = store
        n = self.map.n_nodes
        self._nodes = _NodeInfo(max(1024, n))
        self.seq.ensure_capacity(n)
        self.seq.clear_graph()
        edges = self.map.edges()
        for a, b, d, bearing in zip(edges.src, edges.dst, edges.delta, edges.bearing,
                                    strict=True):
            self.seq.link(int(a), int(b), math.hypot(float(d[0]), float(d[1])), float(bearing))
        self._start_session()
        self._localized = False

    def set_heading(self, heading_rad: float) -> None:
        """Tell the head-direction network the current heading (rad, clockwise from true north)
        without touching the position or the map: baseline mode's only heading input after
        ``load_map`` (NeuroSLAM is given its initial heading; absolute mode measures it)."""
        self.hd.reset(heading_rad, -self._z)
        self._heading = wrap_2pi(heading_rad)

    @property
    def localized(self) -> bool:
        """False while the rover's position is not tied to the map (lost)."""
        return self._localized

    def position(self) -> tuple[float, float, float]:
        """Position estimate: the current node plus the odometry accumulated since (NED m)."""
        x, y, z = self.map.pose()
        return float(x), float(y), float(z)

    def position_sigma_m(self) -> float:
        """1-sigma position uncertainty for gating (m): pos_sigma0_m plus pos_sigma_per_m per
        metre travelled since the last recognised place; inf while lost or once the gate it
        implies is wider than pos_gate_max_m (then the whole map is searched)."""
        p = self.params
        if not self._localized:
            return math.inf
        s = p.pos_sigma0_m + p.pos_sigma_per_m * (self._odo - self._odo_at_fix)
        return math.inf if p.pos_gate_sigmas * s > p.pos_gate_max_m else s

    # ------------------------------------------------------------------ step
    def step(self, inp: FrameInput, timer: Callable[[], float] | None = None) -> StepOutput:
        """One frame through every stage (the module docstring), in order."""
        if not (inp.dt_s >= 0.0 and math.isfinite(inp.dt_s)):
            raise ValueError(f"dt_s must be finite and >= 0, got {inp.dt_s!r}")
        clock = timer or _no_clock
        stage: dict[str, float] = {}
        t0 = clock()
        sky = self._heading_stage(inp)
        view = self._view_stage(inp)
        t1 = clock()
        motion = self._odometry_stage(inp, sky, view)
        t2 = clock()
        heading, h_src, h_var = self._head_direction_stage(inp, sky, motion)
        t3 = clock()
        self._grid_cell_stage(inp, motion, heading)
        t4 = clock()
        rec, t_row = self._recognition_stage(view, sky, heading, clock)
        t5 = clock()
        event, tmpl_new = self._map_stage(inp, view, sky, heading, rec)
        t6 = clock()
        stage["templates"] = (t1 - t0) + (t_row - t4)
        stage["odometry"] = t2 - t1
        stage["head_direction"] = t3 - t2
        stage["grid_cells"] = t4 - t3
        stage["sequence"] = t5 - t_row
        stage["topomap"] = t6 - t5
        stage["total"] = t6 - t0

        if view.small is not None:
            self._prev_view = view
        if sky.ok:
            self._prev_heading = sky.psi
        self._heading = heading
        x, y, z = self.position()
        node = self.map.current
        tid = int(self.map.template_ids[node]) if node >= 0 else -1
        cand_tid = int(self.map.template_ids[rec.node]) if rec.node >= 0 else -1
        return StepOutput(
            x_m=x,
            y_m=y,
            z_m=z,
            heading_rad=heading,
            heading_var_rad2=h_var,
            heading_valid=sky.ok,
            heading_source=h_src,
            speed_mps=motion.speed,
            speed_source=motion.speed_source,
            template_id=tid,
            template_new=tmpl_new,
            match_distance=rec.distance,
            match_candidate=cand_tid,
            match_comparisons=rec.comparisons,
            match_mode=rec.mode,
            node_id=event.node if event is not None else node,
            node_event=event.kind if event is not None else "stayed",
            node_reversed=bool(event.reversed) if event is not None else False,
            stage_s=stage if timer is not None else {},
            place_node=rec.node,
            place_score=rec.score,
            recognised=event is not None and event.kind != "created",
            localized=self._localized,
            position_sigma_m=self.position_sigma_m(),
            n_candidates=rec.candidates,
            place_sequence_score=rec.seq_score,
        )

    # ------------------------------------------------------------------ stages
    def _heading_stage(self, inp: FrameInput) -> _Sky:
        """A heading is used only in absolute mode, valid, finite and within the sigma gate."""
        p = self.params
        ok = (
            p.mode == "absolute"
            and inp.heading.valid
            and math.isfinite(inp.heading.heading_rad)
            and inp.heading.variance_rad2 <= math.radians(p.max_heading_sigma_deg) ** 2
        )
        return _Sky(bool(ok), wrap_2pi(inp.heading.heading_rad) if ok else math.nan)

    def _view_stage(self, inp: FrameInput) -> _View:
        """The view's descriptor, template-size image and scan-line profile. A featureless view
        (a dark tunnel, a lens cap) would match every other featureless view: no visual input."""
        if inp.image is None:
            return _View(None, None)
        small = self.descriptor.small_image(inp.image)
        desc = self.descriptor.from_small(small)
        if is_featureless(desc):
            return _View(None, None)
        return _View(desc, small, max(3, self.params.patch_size))

    def _odometry_stage(self, inp: FrameInput, sky: _Sky, view: _View) -> _Motion:
        """Rotation since the previous frame and the speeds (4.7, 4.8)."""
        p = self.params
        prev = self._prev_view
        both = view.small is not None and prev is not None
        if sky.ok and math.isfinite(self._prev_heading):
            dpsi = wrap_pi(sky.psi - self._prev_heading)
        elif both:
            dpsi, _ = rotation_from_profiles(
                prev.profile, view.profile, p.baseline_shift_px, p.k_px_per_rad
            )
        else:
            dpsi = 0.0
        s_t = int(round(p.k_px_per_rad * dpsi))
        if inp.speed_mps is not None and math.isfinite(inp.speed_mps):
            speed, src = float(inp.speed_mps), "external"
        elif both:
            speed = visual_speed(prev.profile, view.profile, s_t, p.k_v, p.v_max)
            speed, src = (speed if math.isfinite(speed) else 0.0), "visual"
        else:
            speed, src = 0.0, "none"
        if inp.climb_mps is not None and math.isfinite(inp.climb_mps):
            climb = float(inp.climb_mps)
        elif p.k_z > 0.0 and both:
            climb = vertical_speed(prev.small, view.small, s_t, p.k_z, p.vz_max)
            climb = climb if math.isfinite(climb) else 0.0
        else:
            climb = 0.0
        return _Motion(dpsi, speed, src, climb)

    def _head_direction_stage(
        self, inp: FrameInput, sky: _Sky, motion: _Motion
    ) -> tuple[float, str, float]:
        """(3.1): inject the absolute heading, path-integrate; returns (heading, source, var)."""
        p = self.params
        if sky.ok:
            # ours: the absolute heading enters the network as injected activity, weighted by its
            # confidence, so the packet cannot drift (docs/model.md, departure 7)
            sigma2 = max(inp.heading.variance_rad2, 1e-12)
            conf = math.radians(1.0) ** 2 / (math.radians(1.0) ** 2 + sigma2)
            self.hd.inject(sky.psi, -self._z, p.heading_injection_energy * conf)
        self.hd.step(motion.dpsi, motion.climb * inp.dt_s)
        if sky.ok:
            return sky.psi, "skylight", inp.heading.variance_rad2
        return self.hd.heading_rad(), "network", (math.inf if p.mode == "absolute" else math.nan)

    def _grid_cell_stage(self, inp: FrameInput, motion: _Motion, heading: float) -> None:
        """(3.2) and dead reckoning: the map's displacement and the odometer."""
        self.gc.step(motion.speed, motion.climb, heading, inp.dt_s)
        dist = motion.speed * inp.dt_s
        self.map.integrate(dist * math.cos(heading), dist * math.sin(heading),
                           -motion.climb * inp.dt_s)
        self._z -= motion.climb * inp.dt_s
        self._odo += abs(dist)

    def _recognition_stage(
        self, view: _View, sky: _Sky, heading: float, clock: Callable[[], float]
    ) -> tuple[_Recognition, float]:
        """(6.1)-(6.3): compare the view with the gated nodes, score sequences, decide.

        Every step here costs in proportion to the nodes gated (the position gate through the
        map's spatial index; while lost, the heading gate over the whole map), not to the map's
        size: the distance row, its normalisation and the history rows are written and cleared
        at the compared ids only (``_RecognitionScratch``).

        Returns the recognition and the clock reading after the distance row (the rest is the
        sequence stage)."""
        p = self.params
        n = self.map.n_nodes
        if view.descriptor is None or n == 0:
            return _Recognition(), clock()
        self.seq.ensure_capacity(n)
        work = self._scratch
        work.ensure(n)
        pos = self.map.pos_view
        pred = self.map.pose()
        sigma = self.position_sigma_m()
        if math.isfinite(sigma):
            gate_r = max(p.pos_gate_sigmas * sigma, p.pos_gate_min_m)
            near = self.map.nodes_within(pred, gate_r)
            everything = False
        else:
            near = work.all_ids[:n]
            everything = True
        if p.mode == "absolute":
            psi = sky.psi
            mode = MODE_ABSOLUTE if sky.ok else MODE_FALLBACK
        else:
            psi, mode = math.nan, MODE_BASELINE
        # the current node is always compared (novelty of the view, below)
        cur = self.map.current
        row_nodes = near
        if cur >= 0 and not everything and not np.any(near == cur):
            row_nodes = np.append(near, np.int64(cur))
        raw = work.raw
        n_cmp, n_row = self.templates.compare_nodes(
            view.descriptor, self.map.template_ids, row_nodes, psi, self._k_cols,
            self._window_cols, self.heading_gate_rad, self._rho_cols, raw, written=work.written,
        )
        t_row = clock()
        self.seq.set_current(raw, work.written, n_row)
        cur_d = float(raw[cur]) if cur >= 0 else math.nan

        # sequence candidates: heading gate (5.3's D_psi: forward or reversed), not the rover's
        # own last few metres (they always look alike), and none of its own nodes that its
        # odometry says it cannot be back at (the loop-closure geometry check)
        self._nodes.ensure(n)
        n_cand = _gate_candidates(
            near, pos, psi, math.radians(p.seq_heading_gate_deg), self._nodes.session,
            self._nodes.odo, self._session, self._odo, p.seq_length_m + p.place_radius_m,
            work.cand, work.reverse, pred, p.pos_sigma0_m, p.pos_sigma_per_m, p.pos_gate_sigmas,
        )
        cand, reverse = work.cand[:n_cand], work.reverse[:n_cand]
        scores = self.seq.scores_current(self._odo, cand, heading)
        if scores is None or n_cand == 0:
            work.clear(n_row)
            return _Recognition(comparisons=n_cmp, candidates=n_cand, mode=mode,
                                current_distance=cur_d), t_row
        prior_sigma = sigma if p.pos_prior == "gaussian" else math.inf
        k, conf = place_posterior_index(
            scores, cand, pos, pred, prior_sigma, p.seq_temperature, p.seq_null_prior,
            p.place_radius_m, p.seq_null_score,
        )
        best = int(cand[k])
        d = float(raw[best])
        work.clear(n_row)
        return _Recognition(
            node=best, score=conf, distance=d if math.isfinite(d) else math.inf,
            comparisons=n_cmp, candidates=n_cand, mode=mode,
            reversed=bool(reverse[k]), current_distance=cur_d, seq_score=float(scores[k]),
        ), t_row

    def _map_stage(
        self, inp: FrameInput, view: _View, sky: _Sky, heading: float, rec: _Recognition
    ) -> tuple[MapEvent | None, bool]:
        """Move to the recognised node, or create one by distance or novelty (5.4); relax (5.5).

        Returns (the map event or None when nothing changed, a template was created)."""
        p = self.params
        gc_c = np.asarray(self.gc.centre_cells(), np.float32)
        hd_c = np.asarray(self.hd.centre_cells(), np.float32)
        if rec.node >= 0 and (rec.score >= p.seq_threshold or self._track_confirms(rec)):
            return self._arrive(rec), False
        if view.descriptor is None:
            return None, False
        cur = self.map.current
        travelled = self._odo - self._odo_at_node
        own = cur >= 0 and self._nodes.session[cur] == self._session
        # a view unlike the current node's template is a new place; stored nodes of another
        # session (another season) look unlike the current view anyway, so only distance counts
        novel = own and not (rec.current_distance < p.vt_threshold)
        if cur >= 0 and travelled < p.node_spacing_m and not novel:
            return None, False
        tag = inp.tag if inp.tag >= 0 else len(self.templates)
        tid = self.templates.add(view.descriptor, sky.psi if sky.ok else self._heading, tag)
        bearing = self._travel_bearing(heading)
        event = self.map.create(tid, gc_c, hd_c, heading, inp.t_s, self._map_params, rec.score)
        self._nodes.ensure(event.node + 1)
        self._nodes.session[event.node] = self._session
        self._nodes.odo[event.node] = self._odo
        self.seq.ensure_capacity(event.node + 1)
        if cur >= 0:
            self.seq.link(cur, event.node, travelled, bearing)
        self._odo_at_node = self._odo
        return event, True

    def _travel_bearing(self, heading: float) -> float:
        """Bearing (rad clockwise from north) of the rover's displacement since its current node,
        the direction of the link a move from there makes; the heading when it has not moved."""
        cur = self.map.current
        if cur < 0:
            return heading
        d = self.map.pose() - self.map.pos_view[cur, :3]
        if math.hypot(float(d[0]), float(d[1])) < 1e-9:
            return heading
        return math.atan2(float(d[1]), float(d[0]))

    def _track_confirms(self, rec: _Recognition) -> bool:
        """While lost: has the most probable place moved with the rover? A place that keeps
        winning frame after frame (posterior >= ``reloc_track_conf``), each time where the
        previous winner plus the rover's own dead-reckoned displacement since puts it (within
        ``place_radius_m`` plus the drift of that travel, ``pos_gate_sigmas`` sigmas), is the
        geometry of a sequence agreeing with the odometry: ``reloc_track_frames`` such winners
        in a row relocalize the rover, although none alone cleared ``seq_threshold``. A winner
        that does not fit starts a new track; a weak frame neither counts nor breaks it."""
        p = self.params
        lost = not self._localized or not math.isfinite(self.position_sigma_m())
        if not lost or p.reloc_track_frames == 0:
            self._track = None
            return False
        if not rec.score >= p.reloc_track_conf:
            return False
        node_xyz = self.map.pos_view[rec.node, :3].copy()
        pose = np.asarray(self.map.pose(), np.float64)
        t = self._track
        if t is not None:
            travelled = self._odo - t.odo
            reach = p.place_radius_m + p.pos_gate_sigmas * (
                p.pos_sigma0_m + p.pos_sigma_per_m * travelled)
            moved_map = node_xyz - t.node_xyz
            moved_rover = pose - t.pose
            if float(np.linalg.norm(moved_map - moved_rover)) <= reach and travelled > 0.0:
                self._track = _Track(node_xyz, pose, self._odo, t.count + 1)
                if self._track.count >= p.reloc_track_frames:
                    self._track = None
                    return True
                return False
            if travelled <= 0.0:
                return False
        self._track = _Track(node_xyz, pose, self._odo, 1)
        return False

    def _arrive(self, rec: _Recognition) -> MapEvent:
        """The rover is at stored node ``rec.node``: move there, reset or inject the networks."""
        p = self.params
        relocalize = not self._localized or not math.isfinite(self.position_sigma_m())
        bearing = self._travel_bearing(self._heading)
        travelled = self._odo - self._odo_at_node
        if relocalize:
            # The rover was lost: its pose, and the nodes it made since the last recognised place,
            # are dead-reckoned in a frame offset from the map's by an unknown translation (the
            # heading is absolute). The recognised node gives the translation: move those nodes
            # with the rover, so the edge from the last of them to the node is consistent and
            # relaxation does not drag the stored map towards where the rover wrongly thought.
            target = self.map.node(rec.node)
            offset = np.array([target.x, target.y, target.z]) - self.map.pose()
            adrift = np.arange(self._nodes_at_fix, self.map.n_nodes)
            adrift = adrift[self._nodes.session[adrift] == self._session]
            self.map.translate(adrift, offset)
        event = self.map.arrive(rec.node, self._map_params, rec.score, rec.reversed)
        if event.edge >= 0:  # a new link of the map: the walk of (6.2) may follow it
            self.seq.link(event.previous, event.node, travelled, bearing)
        gc_c, hd_c = self.map.cells(rec.node)
        if relocalize:
            # the dead-reckoned packets were at an arbitrary place: put them at the node (and, in
            # baseline mode, whose heading is relative, the heading too)
            node = self.map.node(rec.node)
            self.gc.reset(node.x, node.y, -node.z)
            if p.mode == "baseline":
                self.set_heading(node.psi + (math.pi if rec.reversed else 0.0))
            event = MapEvent("relocalized", event.node, event.previous, event.s, event.reversed,
                             event.edge)
        elif p.view_cell_energy > 0.0:
            # (3.3): view-cell injection at the cells stored with the recognised place
            self.hd.inject_cells(float(hd_c[0]), float(hd_c[1]), p.view_cell_energy)
            self.gc.inject_cells(float(gc_c[0]), float(gc_c[1]), float(gc_c[2]),
                                 p.view_cell_energy)
        self._localized = True
        self._odo_at_fix = self._odo
        self._nodes_at_fix = self.map.n_nodes
        if event.kind != "stayed":
            self._odo_at_node = self._odo
        return event
