"""One navigation step per camera frame: the whole model of MODEL.md section 6.

    heading sample -> template match or create (4) -> speeds (4.7-4.8) -> head-direction CAN (3.1)
    -> grid-cell CAN (3.2) -> node match / create / close loop (5.4) -> relax (5.5)

The navigator owns the four parts (templates, head-direction cells, grid cells, topological map)
and is
the only place that knows how they meet; each part stays usable and testable on its own (the split
of
OpenRatSLAM). ``mode = "absolute"`` is the paper's model: the skylight heading selects template
candidates and their offset, is injected into the head-direction network, and drives odometry.
``mode = "baseline"`` is NeuroSLAM's: relative heading from the image offset search, full-shift
template
matching, no absolute heading at all (the initial heading is given once at reset).

Pure computation: no I/O, no clocks. Stage timings are measured only when the caller passes a
``timer``
(a callable returning seconds, e.g. ``time.perf_counter``), so the core itself never reads a clock.
Frames: positions NED metres from the map origin, heading clockwise from true north in [0, 2*pi).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from .angles import wrap_2pi, wrap_pi
from .grid_cells import GridCellNetwork
from .head_direction import HeadDirectionNetwork
from .params import NavParams
from .templates import TemplateStore, downsample, patch_normalize, scanline_profile
from .topomap import TopoMap, TopoMapParams
from .visual_odometry import rotation_from_profiles, vertical_speed, visual_speed

HEADING_SOURCES = ("skylight", "network", "none")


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
    """

    image: np.ndarray | None
    dt_s: float
    heading: HeadingInput = field(default_factory=HeadingInput)
    speed_mps: float | None = None
    climb_mps: float | None = None
    t_s: float = 0.0
    tag: int = -1  # stored with a new template (e.g. the frame index); -1: the template's id


@dataclass(frozen=True)
class StepOutput:
    """Result of one step. Positions NED metres; heading radians [0, 2*pi); variances rad^2 / m^2.

    heading_valid is True only when this frame's heading is backed by a valid skylight measurement
    (absolute mode); in baseline mode the heading is relative-integrated and never "valid" as
    absolute.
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
    match_distance: float  # best distance found (inf: no candidate)
    match_candidate: int  # template with the best distance, recognised or not (-1: none)
    match_comparisons: int
    match_mode: str
    node_id: int
    node_event: str  # "created" | "closed_loop" | "stayed"
    node_reversed: bool
    stage_s: dict[str, float]


class Navigator:
    """The navigation model. Create with :class:`NavParams`, call :meth:`reset` with the start pose,
    then :meth:`step` once per camera frame."""

    def __init__(self, params: NavParams | None = None) -> None:
        p = params or NavParams()
        self.params = p
        self.templates = TemplateStore(p.template_kind, p.template_width, p.template_height)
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
        # Heading gate of the template search: two views overlap by at least half the image (the
        # store's minimum overlap) only when their headings differ by less than half the field of
        # view; the search window widens that by its own half-width.
        self.heading_gate_rad = 0.5 * p.camera_fov_rad + (p.offset_window_px + 1) / p.k_px_per_rad
        # network cells stored with each template, for view-cell injection (3.3); row = template id
        self._tmpl_cells = _Rows(5)
        self._prev_profile: np.ndarray | None = None
        self._prev_image: np.ndarray | None = None
        self._prev_heading = math.nan  # last valid absolute heading (absolute mode)
        self._heading = 0.0  # current heading estimate used for odometry
        self._z = 0.0
        self.reset(0.0, 0.0, 0.0, 0.0)

    # ------------------------------------------------------------------ state
    def reset(self, x_m: float, y_m: float, z_m: float, heading_rad: float) -> None:
        """Place the networks' packets at a start pose (NED m, heading rad); keeps the map."""
        self.hd.reset(heading_rad, -z_m)
        self.gc.reset(x_m, y_m, -z_m)
        self._heading = wrap_2pi(heading_rad)
        self._start = (x_m, y_m, z_m)
        self._prev_profile = None
        self._prev_image = None
        self._prev_heading = math.nan
        self.map.begin_session(x_m, y_m, z_m)

    def load_map(self, arrays: dict[str, np.ndarray], kind: str) -> None:
        """Replace the map and templates by a stored map (``MapStore.load`` arrays) and detach the
        rover from it (:meth:`TopoMap.begin_session`): the next recognised place relocalizes.

        The network cells stored with each template (for view-cell injection) are those of the
        first node made with it, which is where they were recorded.
        """
        p = self.params
        if kind != p.template_kind and len(arrays["data"]):
            raise ValueError(
                f"the map holds {kind!r} templates but the model is configured for "
                f"{p.template_kind!r} (model.template_kind)"
            )
        store = TemplateStore(
            p.template_kind,
            p.template_width,
            p.template_height,
            capacity=max(1024, len(arrays["data"])),
        )
        for row, heading, tag in zip(
            arrays["data"], arrays["headings"], arrays["tags"], strict=True
        ):
            store.add(row, float(heading), int(tag))
        cells = _Rows(5, capacity=max(1024, len(store)))
        first_node = {}
        for i, t in enumerate(arrays["template_id"]):
            first_node.setdefault(int(t), i)
        for t in range(len(store)):
            i = first_node.get(t)
            row = (
                np.concatenate([arrays["gc_centre"][i], arrays["hd_centre"][i]])
                if i is not None
                else np.zeros(5, np.float32)
            )
            cells.append(row)
        full = {
            k: arrays[k]
            for k in (
                "pos",
                "template_id",
                "gc_centre",
                "hd_centre",
                "created_t",
                "edge_src",
                "edge_dst",
                "edge_delta",
                "edge_bearing",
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
        self._tmpl_cells = cells

    def position(self) -> tuple[float, float, float]:
        """Position estimate: the current node plus the odometry accumulated since (NED m)."""
        x, y, z = self.map.pose()
        return float(x), float(y), float(z)

    # ------------------------------------------------------------------ step
    def step(self, inp: FrameInput, timer: Callable[[], float] | None = None) -> StepOutput:
        p = self.params
        if not (inp.dt_s >= 0.0 and math.isfinite(inp.dt_s)):
            raise ValueError(f"dt_s must be finite and >= 0, got {inp.dt_s!r}")
        stage: dict[str, float] = {}
        clock = timer or _no_clock
        t0 = clock()

        sky_ok = (
            p.mode == "absolute"
            and inp.heading.valid
            and math.isfinite(inp.heading.heading_rad)
            and inp.heading.variance_rad2 <= math.radians(p.max_heading_sigma_deg) ** 2
        )
        psi_meas = wrap_2pi(inp.heading.heading_rad) if sky_ok else math.nan

        # --- visual template (4) ---
        profile = None
        small = None
        tmpl_id, tmpl_new = -1, False
        best_d, best_c, n_cmp, m_mode = math.inf, -1, 0, "none"
        if inp.image is not None:
            small = downsample(inp.image, p.template_height, p.template_width)
            norm = patch_normalize(small, p.patch_size)
            profile = scanline_profile(norm)
            query = self.templates.make_template(norm)
        if profile is not None and not np.any(np.abs(query) > 1e-6):
            # a featureless view (a dark tunnel, a lens cap) normalises to zeros and would match
            # every other featureless view: no visual input this frame
            profile = None
            small = None
        if profile is not None:
            if p.mode == "absolute" and sky_ok:
                res = self.templates.match_absolute(
                    query,
                    psi_meas,
                    p.k_px_per_rad,
                    p.offset_window_px,
                    self.heading_gate_rad,
                    fallback_rho=p.baseline_shift_px,
                )
            else:
                res = self.templates.match_baseline(query, p.baseline_shift_px)
            best_d, best_c, n_cmp, m_mode = res.distance, res.id, res.n_comparisons, res.mode
            if res.id >= 0 and res.distance < p.vt_threshold:
                tmpl_id = res.id
            else:
                tag = inp.tag if inp.tag >= 0 else len(self.templates)
                store_heading = psi_meas if sky_ok else self._heading
                tmpl_id = self.templates.add(query, store_heading, tag)
                tmpl_new = True
        t1 = clock()
        stage["templates"] = t1 - t0

        # --- rotation and speeds (4.7, 4.8) ---
        if sky_ok and math.isfinite(self._prev_heading):
            dpsi = wrap_pi(psi_meas - self._prev_heading)
        elif profile is not None and self._prev_profile is not None:
            dpsi, _ = rotation_from_profiles(
                self._prev_profile, profile, p.baseline_shift_px, p.k_px_per_rad
            )
        else:
            dpsi = 0.0
        s_t = int(round(p.k_px_per_rad * dpsi))
        if inp.speed_mps is not None and math.isfinite(inp.speed_mps):
            speed, speed_src = float(inp.speed_mps), "external"
        elif profile is not None and self._prev_profile is not None:
            speed = visual_speed(self._prev_profile, profile, s_t, p.k_v, p.v_max)
            speed_src = "visual"
        else:
            speed, speed_src = 0.0, "none"
        if inp.climb_mps is not None and math.isfinite(inp.climb_mps):
            climb = float(inp.climb_mps)
        elif p.k_z > 0.0 and small is not None and self._prev_image is not None:
            climb = vertical_speed(self._prev_image, small, s_t, p.k_z, p.vz_max)
        else:
            climb = 0.0
        t2 = clock()
        stage["odometry"] = t2 - t1

        # --- head-direction network (3.1) ---
        if not tmpl_new and 0 <= tmpl_id < len(self._tmpl_cells):
            c = self._tmpl_cells[tmpl_id]
            self.hd.inject_cells(float(c[3]), float(c[4]), p.view_cell_energy)
        if sky_ok:
            # ours: the absolute heading enters the network as injected activity, weighted by its
            # confidence, so the packet cannot drift (MODEL 3.1, last paragraph)
            sigma2 = max(inp.heading.variance_rad2, 1e-12)
            conf = math.radians(1.0) ** 2 / (math.radians(1.0) ** 2 + sigma2)
            self.hd.inject(psi_meas, -self._z, p.heading_injection_energy * conf)
        self.hd.step(dpsi, climb * inp.dt_s)
        if sky_ok:
            heading, h_src = psi_meas, "skylight"
            h_var = inp.heading.variance_rad2
        else:
            heading, h_src = self.hd.heading_rad(), "network"
            h_var = math.inf if p.mode == "absolute" else math.nan
        t3 = clock()
        stage["head_direction"] = t3 - t2

        # --- grid cells (3.2) and dead reckoning ---
        if not tmpl_new and 0 <= tmpl_id < len(self._tmpl_cells):
            c = self._tmpl_cells[tmpl_id]
            self.gc.inject_cells(float(c[0]), float(c[1]), float(c[2]), p.view_cell_energy)
        self.gc.step(speed, climb, heading, inp.dt_s)
        dist = speed * inp.dt_s
        self.map.integrate(dist * math.cos(heading), dist * math.sin(heading), -climb * inp.dt_s)
        self._z -= climb * inp.dt_s
        t4 = clock()
        stage["grid_cells"] = t4 - t3

        gc_c = np.asarray(self.gc.centre_cells(), np.float32)
        hd_c = np.asarray(self.hd.centre_cells(), np.float32)
        if tmpl_new:
            self._tmpl_cells.append(np.concatenate([gc_c, hd_c]))

        # --- topological map (5.4, 5.5) ---
        if tmpl_id >= 0:
            ev = self.map.update(tmpl_id, gc_c, hd_c, heading, inp.t_s, self._map_params)
            node_id, node_event, rev = ev.node, ev.kind, ev.reversed
        else:
            node_id, node_event, rev = self.map.current, "stayed", False
        t5 = clock()
        stage["topomap"] = t5 - t4
        stage["total"] = t5 - t0

        if profile is not None:
            self._prev_profile = profile
            self._prev_image = small
        if sky_ok:
            self._prev_heading = psi_meas
        self._heading = heading
        x, y, z = self.position()
        return StepOutput(
            x_m=x,
            y_m=y,
            z_m=z,
            heading_rad=heading,
            heading_var_rad2=h_var,
            heading_valid=bool(sky_ok),
            heading_source=h_src,
            speed_mps=speed,
            speed_source=speed_src,
            template_id=tmpl_id,
            template_new=tmpl_new,
            match_distance=best_d,
            match_candidate=best_c,
            match_comparisons=n_cmp,
            match_mode=m_mode,
            node_id=node_id,
            node_event=node_event,
            node_reversed=rev,
            stage_s=stage if timer is not None else {},
        )


def _no_clock() -> float:
    return 0.0


class _Rows:
    """A growing float32 table (amortised doubling), one row per template."""

    def __init__(self, width: int, capacity: int = 1024) -> None:
        self._a = np.zeros((capacity, width), np.float32)
        self._n = 0

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, i: int) -> np.ndarray:
        return self._a[i]

    def append(self, row: np.ndarray) -> None:
        if self._n == self._a.shape[0]:
            self._a = np.concatenate([self._a, np.zeros_like(self._a)])
        self._a[self._n] = row
        self._n += 1

    def array(self) -> np.ndarray:
        return self._a[: self._n]
