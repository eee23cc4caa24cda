"""All parameters of the navigation model in one validated dataclass (docs/model.md).

Units: angles in radians unless the name ends in ``_deg``; lengths in metres; speeds in m/s.
A wrong value raises :class:`~skynav.core.errors.ParameterError` naming the parameter and what it
accepts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Any

from .errors import ParameterError
from .validation import Choice, Int, Real, Spec, check_fits_ring

MODES = ("absolute", "baseline")
TEMPLATE_KINDS = ("scanline", "patch2d", "seqslam", "hog")  # descriptors.DESCRIPTOR_KINDS

# Ranges the model's parts check themselves too (the networks, the map), written once here.
GLOBAL_INHIBITION = Real(0.0, 1.0, hi_open=True)  # >= 1 would erase every packet
RELAX_ALPHA = Real(0.0, 1.0, lo_open=True)  # 0 would never move a node
PATCH_SIZE = Int(3, 31, odd=True)  # patch normalisation needs a centre pixel and neighbours


@dataclass(frozen=True)
class NavParams:
    """Parameters of :class:`~skynav.core.navigator.Navigator`.

    mode: "absolute" (the paper: heading-derived template offset and heading gate, absolute heading
        injected into the head-direction network) or "baseline" (NeuroSLAM: relative heading from
        the
        image offset search, full-shift template matching).
    """

    mode: str = "absolute"
    # --- visual templates (4.1)-(4.6), docs/model.md ---
    template_kind: str = "hog"  # descriptors.DESCRIPTOR_KINDS; "scanline" is the paper's
    template_width: int = 64  # px after downsampling
    template_height: int = 32
    patch_size: int = 5  # patch normalisation neighbourhood (odd, px)
    camera_fov_deg: float = 90.0  # horizontal field of view of the (cropped) image
    offset_window_px: int = 2  # e in (4.6)
    baseline_shift_px: int = 16  # rho of the full shift search
    # match distance below which a template is recognised (scene- and camera-dependent: calibrate
    # from the precision-recall curve of `skynav eval`; 0.1 suits the simulated world)
    vt_threshold: float = 0.1
    # --- visual odometry (4.7, 4.8) ---
    k_v: float = 1.0  # speed per unit of profile difference (m/s); unused with an external speed
    v_max: float = 5.0
    k_z: float = 0.0  # vertical speed gain; 0 disables visual vertical speed (flat ground)
    vz_max: float = 1.0
    # --- head-direction network (3.1) ---
    hd_n_heading: int = 36
    hd_n_height: int = 36
    hd_height_cell_m: float = 1.0
    hd_exc_half: int = 4
    hd_exc_sigma: float = 1.9
    hd_inh_half: int = 2
    hd_inh_sigma: float = 3.0
    hd_global_inhibition: float = 0.0002
    heading_injection_energy: float = 0.5  # energy injected at a valid absolute heading (ours)
    # --- grid cells (3.2) ---
    gc_n: int = 36
    gc_cell_size_m: float = 1.0
    gc_exc_half: int = 3
    gc_exc_sigma: float = 1.5
    gc_inh_half: int = 2
    gc_inh_sigma: float = 2.0
    gc_global_inhibition: float = 0.0002
    view_cell_energy: float = 0.1  # (3.3)
    # --- topological map (5) ---
    mu_v: float = 1.0  # weights of the matching degree (5.3)
    mu_g: float = 0.5
    mu_h: float = 0.5
    mu_psi: float = 1.0
    s_max: float = 1.0  # a node matches when S < s_max
    gc_match_scale_cells: float = 7.0  # grid-cell packet distance that counts as 1 in (5.3)
    hd_match_scale_cells: float = 8.0  # head-direction packet distance that counts as 1
    relax_iterations: int = 20
    relax_alpha: float = 0.5
    # --- heading validity ---
    max_heading_sigma_deg: float = 10.0  # a heading sample with a larger sigma is not fused
    # --- descriptors (docs/model.md "Descriptors") ---
    seqslam_patch_px: int = 8  # SeqSLAM block normalisation side (px)
    hog_cell_px: int = 8  # gradient-orientation histogram cell side (px)
    hog_bins: int = 9  # orientation bins over [0, pi)
    # --- nodes by distance (docs/model.md "Nodes by distance") ---
    node_spacing_m: float = 1.0  # a new node after this much travel without a recognised place
    # --- sequence matching (6.1)-(6.3) ---
    seq_length_m: float = 8.0  # L: travel covered by one sequence (m)
    seq_step_m: float = 1.0  # spacing of the sequence samples (m)
    seq_scale_tolerance: float = 0.1  # odometry scale error tolerated: scales 1 +- this ...
    seq_scale_steps: int = 1  # ... in this many steps each side (0: trust the odometry)
    seq_contrast_window: int = 10  # R of the local contrast normalisation (nodes)
    seq_gap_penalty: float = 1.0  # value of a sample without a comparison (normalised units)
    seq_temperature: float = 0.1  # tau of the likelihood exp(-S / tau) (normalised units)
    seq_null_prior: float = 0.5  # prior probability of "none of the stored places"
    seq_null_score: float = -0.8  # S0: the sequence score "none of them" is given (6.3)
    seq_threshold: float = 0.9  # posterior confidence above which a place is recognised
    seq_heading_gate_deg: float = 60.0  # D_psi window (5.3): forward and reversed traversal
    place_radius_m: float = 2.0  # nodes this close count as the same place (confidence window)
    # --- position uncertainty (gates the candidates while it is small) ---
    pos_sigma0_m: float = 1.0  # 1-sigma right after a recognised place (m)
    pos_sigma_per_m: float = 0.02  # growth per metre travelled (1 deg of heading error: 1.7 %)
    pos_gate_sigmas: float = 4.0  # candidates within this many sigmas of the pose
    pos_gate_max_m: float = 50.0  # a wider gate than this searches the whole map (lost)
    pos_gate_min_m: float = 8.0  # the gate is never narrower (competitors beyond the place)
    pos_prior: str = "gaussian"  # inside the gate: "gaussian" (the sigma above) or "uniform"
    # --- relocalization by a track (Navigator._track_confirms) ---
    reloc_track_conf: float = 0.3  # a lost rover's winner counts from this posterior ...
    reloc_track_frames: int = 3  # ... and this many in a row, moving with it, relocalize (0: off)

    def __post_init__(self) -> None:
        for name, spec in FIELD_SPECS.items():
            value = spec.check(name, getattr(self, name))
            object.__setattr__(self, name, value)  # 1 -> 1.0 where a float is meant
        _check_cross_field(self)

    @property
    def camera_fov_rad(self) -> float:
        return math.radians(self.camera_fov_deg)

    @property
    def k_px_per_rad(self) -> float:
        """K of (4.5): template columns per radian of yaw (pinhole, near the centre)."""
        return self.template_width / self.camera_fov_rad

    @property
    def seq_scales(self) -> tuple[float, ...]:
        """The odometry scale factors of (6.2): 1 +- i * tolerance / steps, i = 0 .. steps."""
        n, tol = self.seq_scale_steps, self.seq_scale_tolerance
        if n == 0 or tol == 0.0:
            return (1.0,)
        return tuple(1.0 + tol * i / n for i in range(-n, n + 1))

    def with_changes(self, **changes: Any) -> NavParams:
        """A copy with some fields changed (validated again)."""
        known = {f.name for f in fields(self)}
        for k in changes:
            if k not in known:
                raise ParameterError(k, changes[k], "one of " + ", ".join(sorted(known)))
        return replace(self, **changes)


_NON_NEGATIVE = Real(0.0)
_POSITIVE = Real(0.0, lo_open=True)
_LENGTH = Real(1e-9, 1e9)  # metres: > 0 and below what a float32 position resolves
_CELL_SIZE = Real(1e-3, 1e6)  # metres per cell: positions divided by it stay finite
_CELLS = Int(4, 256)  # cells per axis: the grid's activity is gc_n**3 floats, twice
_HALF = Int(0, 16)
_SIGMA = Real(1e-3, 100.0)

# field -> what it accepts; __post_init__ checks every field against its entry, then the rules
# that join fields (_check_cross_field).
FIELD_SPECS: dict[str, Spec] = {
    "mode": Choice(MODES),
    "template_kind": Choice(TEMPLATE_KINDS),
    "template_width": Int(8, 1024),
    "template_height": Int(8, 1024),
    "patch_size": PATCH_SIZE,
    "camera_fov_deg": Real(1.0, 360.0),
    "offset_window_px": Int(0, 512),  # and <= template_width / 2
    "baseline_shift_px": Int(0, 1023),  # and < template_width
    "vt_threshold": _POSITIVE,
    "k_v": _NON_NEGATIVE,
    "v_max": _NON_NEGATIVE,
    "k_z": _NON_NEGATIVE,
    "vz_max": _NON_NEGATIVE,
    "hd_n_heading": _CELLS,
    "hd_n_height": _CELLS,
    "hd_height_cell_m": _CELL_SIZE,
    "hd_exc_half": _HALF,
    "hd_exc_sigma": _SIGMA,
    "hd_inh_half": _HALF,
    "hd_inh_sigma": _SIGMA,
    "hd_global_inhibition": GLOBAL_INHIBITION,
    "heading_injection_energy": _NON_NEGATIVE,
    "gc_n": _CELLS,
    "gc_cell_size_m": _CELL_SIZE,
    "gc_exc_half": _HALF,
    "gc_exc_sigma": _SIGMA,
    "gc_inh_half": _HALF,
    "gc_inh_sigma": _SIGMA,
    "gc_global_inhibition": GLOBAL_INHIBITION,
    "view_cell_energy": _NON_NEGATIVE,
    "mu_v": _NON_NEGATIVE,
    "mu_g": _NON_NEGATIVE,
    "mu_h": _NON_NEGATIVE,
    "mu_psi": _NON_NEGATIVE,
    "s_max": _POSITIVE,
    "gc_match_scale_cells": _POSITIVE,
    "hd_match_scale_cells": _POSITIVE,
    "relax_iterations": Int(0, 1000),
    "relax_alpha": RELAX_ALPHA,
    "max_heading_sigma_deg": Real(0.0, 180.0),
    "seqslam_patch_px": Int(2, 64),
    "hog_cell_px": Int(2, 64),
    "hog_bins": Int(2, 36),
    "node_spacing_m": _LENGTH,
    "seq_length_m": Real(0.0, 1e9),
    "seq_step_m": _LENGTH,
    "seq_scale_tolerance": Real(0.0, 0.5),
    "seq_scale_steps": Int(0, 10),
    "seq_contrast_window": Int(2, 1000),
    "seq_gap_penalty": Real(-10.0, 10.0),
    "seq_temperature": _LENGTH,
    "seq_null_prior": Real(0.0, 1.0, lo_open=True, hi_open=True),
    "seq_null_score": Real(-10.0, 10.0),
    "seq_threshold": Real(0.0, 1.0),
    "seq_heading_gate_deg": Real(1.0, 90.0),
    "place_radius_m": _LENGTH,
    "pos_sigma0_m": _LENGTH,
    "pos_sigma_per_m": Real(0.0, 10.0),
    "pos_gate_sigmas": _LENGTH,
    "pos_gate_max_m": _LENGTH,
    "pos_gate_min_m": _LENGTH,
    "pos_prior": Choice(("uniform", "gaussian")),
    "reloc_track_conf": Real(0.0, 1.0, lo_open=True),
    "reloc_track_frames": Int(0, 100),
}


def _check_cross_field(p: NavParams) -> None:
    """The rules that join fields: sizes that must fit in others."""
    Int(0, p.template_width // 2).check("offset_window_px", p.offset_window_px)
    Int(0, p.template_width - 1).check("baseline_shift_px", p.baseline_shift_px)
    hd_rings = [("hd_n_heading", p.hd_n_heading), ("hd_n_height", p.hd_n_height)]
    check_fits_ring("hd_exc_half", p.hd_exc_half, hd_rings)
    check_fits_ring("hd_inh_half", p.hd_inh_half, hd_rings)
    check_fits_ring("gc_exc_half", p.gc_exc_half, [("gc_n", p.gc_n)])
    check_fits_ring("gc_inh_half", p.gc_inh_half, [("gc_n", p.gc_n)])
    if p.template_kind == "hog" and (
        p.template_width // p.hog_cell_px < 3 or p.template_height // p.hog_cell_px < 2
    ):
        raise ParameterError(
            "hog_cell_px", p.hog_cell_px,
            f"at most template_width / 3 and template_height / 2 ({p.template_width} x "
            f"{p.template_height} px)",
        )
    if p.seq_length_m / p.seq_step_m > 200:
        raise ParameterError("seq_length_m", p.seq_length_m, "at most 200 samples of seq_step_m")
    if p.pos_gate_min_m > p.pos_gate_max_m:
        raise ParameterError("pos_gate_min_m", p.pos_gate_min_m,
                             f"a length <= pos_gate_max_m ({p.pos_gate_max_m} m)")
