"""All parameters of the navigation model in one validated dataclass, with MODEL.md's defaults.

Units: angles in radians unless the name ends in ``_deg``; lengths in metres; speeds in m/s.
A wrong value raises :class:`~skynav.core.errors.ParameterError` naming the parameter and what it
accepts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Any

from .errors import ParameterError

MODES = ("absolute", "baseline")
TEMPLATE_KINDS = ("scanline", "patch2d")


@dataclass(frozen=True)
class NavParams:
    """Parameters of :class:`~skynav.core.navigator.Navigator`.

    mode: "absolute" (the paper: heading-derived template offset and heading gate, absolute heading
        injected into the head-direction network) or "baseline" (NeuroSLAM: relative heading from
        the
        image offset search, full-shift template matching).
    """

    mode: str = "absolute"
    # --- visual templates (MODEL 4) ---
    template_kind: str = "scanline"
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

    def __post_init__(self) -> None:
        _check_choice("mode", self.mode, MODES)
        _check_choice("template_kind", self.template_kind, TEMPLATE_KINDS)
        for name in ("template_width", "template_height"):
            _check_int(name, getattr(self, name), 8, 1024)
        _check_int("patch_size", self.patch_size, 1, 31)
        if self.patch_size % 2 == 0:
            raise ParameterError("patch_size", self.patch_size, "an odd integer in [1, 31]")
        _check_range("camera_fov_deg", self.camera_fov_deg, 1.0, 360.0)
        _check_int("offset_window_px", self.offset_window_px, 0, self.template_width // 2)
        _check_int("baseline_shift_px", self.baseline_shift_px, 0, self.template_width - 1)
        for name in (
            "vt_threshold",
            "k_v",
            "v_max",
            "k_z",
            "vz_max",
            "hd_height_cell_m",
            "gc_cell_size_m",
            "heading_injection_energy",
            "view_cell_energy",
            "mu_v",
            "mu_g",
            "mu_h",
            "mu_psi",
            "s_max",
            "gc_match_scale_cells",
            "hd_match_scale_cells",
        ):
            _check_range(name, getattr(self, name), 0.0, math.inf)
        for name in (
            "hd_height_cell_m",
            "gc_cell_size_m",
            "vt_threshold",
            "s_max",
            "gc_match_scale_cells",
            "hd_match_scale_cells",
        ):
            if getattr(self, name) <= 0.0:
                raise ParameterError(name, getattr(self, name), "a number > 0")
        for name in ("hd_n_heading", "hd_n_height", "gc_n"):
            _check_int(name, getattr(self, name), 4, 256)
        for name in ("hd_exc_half", "hd_inh_half", "gc_exc_half", "gc_inh_half"):
            _check_int(name, getattr(self, name), 0, 16)
        for name in ("hd_exc_sigma", "hd_inh_sigma", "gc_exc_sigma", "gc_inh_sigma"):
            _check_range(name, getattr(self, name), 1e-3, 100.0)
        for name in ("hd_global_inhibition", "gc_global_inhibition"):
            _check_range(name, getattr(self, name), 0.0, 1.0)
        _check_int("relax_iterations", self.relax_iterations, 0, 1000)
        _check_range("relax_alpha", self.relax_alpha, 0.0, 1.0)
        _check_range("max_heading_sigma_deg", self.max_heading_sigma_deg, 0.0, 180.0)

    @property
    def camera_fov_rad(self) -> float:
        return math.radians(self.camera_fov_deg)

    @property
    def k_px_per_rad(self) -> float:
        """K of (4.5): template columns per radian of yaw (pinhole, near the centre)."""
        return self.template_width / self.camera_fov_rad

    def with_changes(self, **changes: Any) -> NavParams:
        """A copy with some fields changed (validated again)."""
        known = {f.name for f in fields(self)}
        for k in changes:
            if k not in known:
                raise ParameterError(k, changes[k], "one of " + ", ".join(sorted(known)))
        return replace(self, **changes)


def _check_choice(name: str, value: object, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ParameterError(name, value, " | ".join(choices))


def _check_int(name: str, value: object, lo: int, hi: int) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or not lo <= value <= hi:
        raise ParameterError(name, value, f"an integer in [{lo}, {hi}]")


def _check_range(name: str, value: object, lo: float, hi: float) -> None:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    if not ok or not math.isfinite(float(value)) or not lo <= float(value) <= hi:  # type: ignore[arg-type]
        raise ParameterError(name, value, f"a finite number in [{lo}, {hi}]")
