"""Visual templates: scan-line intensity profiles and patch-normalised images (MODEL.md section 4).

Pipeline (4.1)-(4.2): ``downsample`` (area averaging) -> ``patch_normalize`` -> ``scanline_profile``
for the paper's 1D template, or the patch-normalised image itself for the 2D option.

Column-offset sign convention (used by every function here and in ``visual_odometry``)
------------------------------------------------------------------------------------
``a`` is the reference (a stored template or the previous frame, heading psi_a) and ``b`` the
current view (heading psi_b). An offset ``s`` (integer pixels) pairs column ``n`` of ``b`` with
column ``n + s`` of ``a``::

    b[n] ~ a[n + s]

When the camera yaws clockwise (heading increases, FRD/NED: turning right) by
dpsi = wrap(psi_b - psi_a) > 0, the scene slides to the left in the image, so column n of the new
view shows what column n + K dpsi of the old view showed: the matching offset is **s* = +K dpsi**
(``heading_offset_px``). This is (4.4) with I^j = a and I^k = b:

    f(s) = 1 / (H (w - |s|)) * sum_rows sum_n | a[n + max(s, 0)] - b[n - min(s, 0)] |

(H = 1 for profiles), a mean absolute difference in units of the template values (for
patch-normalised inputs: local standard deviations).

Minimum overlap: (4.4) normalises by the overlap w - |s|, so at large |s| it averages few columns
and two unrelated templates can score low by chance. Searches therefore skip offsets whose overlap
is below ``min_overlap_px`` (our choice; default half the width). Skipped offsets are not counted as
comparisons.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numba import njit

from .angles import wrap_2pi, wrap_pi
from .errors import ParameterError

TemplateKind = Literal["scanline", "patch2d"]

MODE_ABSOLUTE = "absolute"  # heading gate + heading-derived offset window (4.5)-(4.6)
MODE_BASELINE = "baseline"  # NeuroSLAM: every template, every offset in [-rho, rho]
MODE_FALLBACK = "fallback"  # absolute requested but the query heading was invalid: baseline search

# Early-exit granularity: checking the running sum against the bound every column costs a branch per
# element; every 16 columns keeps the inner loop tight and still aborts bad offsets early.
_CHUNK = 16


# --------------------------------------------------------------------------------------------------
# Image preprocessing (4.1)-(4.2)
# --------------------------------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def _downsample_kernel(img: np.ndarray, out_h: int, out_w: int) -> np.ndarray:
    h, w = img.shape
    sx = w / out_w  # source pixels per output pixel, along columns
    sy = h / out_h
    # Pass 1: along columns, into (h, out_w). Output column j covers source [j sx, (j+1) sx).
    tmp = np.zeros((h, out_w), np.float64)
    for j in range(out_w):
        x0 = j * w / out_w
        x1 = (j + 1) * w / out_w
        c0 = int(math.floor(x0))
        c1 = min(int(math.ceil(x1)), w)
        for c in range(c0, c1):
            wgt = min(c + 1.0, x1) - max(float(c), x0)
            if wgt <= 0.0:
                continue
            for r in range(h):
                tmp[r, j] += wgt * img[r, c]
    # Pass 2: along rows.
    out = np.zeros((out_h, out_w), np.float64)
    for i in range(out_h):
        y0 = i * h / out_h
        y1 = (i + 1) * h / out_h
        r0 = int(math.floor(y0))
        r1 = min(int(math.ceil(y1)), h)
        for r in range(r0, r1):
            wgt = min(r + 1.0, y1) - max(float(r), y0)
            if wgt <= 0.0:
                continue
            for j in range(out_w):
                out[i, j] += wgt * tmp[r, j]
    return (out / (sx * sy)).astype(np.float32)


def downsample(img: np.ndarray, out_h: int, out_w: int) -> np.ndarray:
    """Shrink a grey image by area averaging (output pixel = mean of the source area it covers).

    Parameters
    ----------
    img : (H, W) uint8 or float array, grey levels (any unit; the output keeps it).
    out_h, out_w : output size in pixels, 1 <= out_h <= H, 1 <= out_w <= W.

    Returns
    -------
    (out_h, out_w) float32. Non-integer ratios weight partially covered source pixels by the covered
    fraction (the same rule as OpenCV's INTER_AREA when shrinking).
    """
    a = np.asarray(img)
    if a.ndim != 2:
        raise ParameterError("img", a.shape, "a 2D (H, W) grey image")
    h, w = a.shape
    if not (1 <= int(out_h) <= h):
        raise ParameterError("out_h", out_h, f"1 <= out_h <= {h} (area averaging only shrinks)")
    if not (1 <= int(out_w) <= w):
        raise ParameterError("out_w", out_w, f"1 <= out_w <= {w} (area averaging only shrinks)")
    if a.dtype != np.uint8:
        a = a.astype(np.float64, copy=False)
    return _downsample_kernel(np.ascontiguousarray(a), int(out_h), int(out_w))


@njit(cache=True, nogil=True)
def _patch_normalize_kernel(img: np.ndarray, patch: int, std_floor: float) -> np.ndarray:
    h, w = img.shape
    half = patch // 2
    out = np.empty((h, w), np.float32)
    for r in range(h):
        r0 = max(0, r - half)
        r1 = min(h, r + half + 1)
        for c in range(w):
            c0 = max(0, c - half)
            c1 = min(w, c + half + 1)
            n = (r1 - r0) * (c1 - c0)
            s = 0.0
            for rr in range(r0, r1):
                for cc in range(c0, c1):
                    s += img[rr, cc]
            mu = s / n
            # Two-pass variance: an exactly flat patch gives exactly 0 (no cancellation residue).
            v = 0.0
            for rr in range(r0, r1):
                for cc in range(c0, c1):
                    d = img[rr, cc] - mu
                    v += d * d
            sd = math.sqrt(v / n)
            out[r, c] = 0.0 if sd <= std_floor else (img[r, c] - mu) / sd
    return out


def patch_normalize(img: np.ndarray, patch: int = 5, std_floor: float = 1e-3) -> np.ndarray:
    """Patch-normalise every pixel (4.1): I' = (I - mu_n) / sigma_n over the n x n patch around it.

    Parameters
    ----------
    img : (H, W) grey image (uint8 or float; any intensity unit).
    patch : odd patch size n >= 3, pixels.
    std_floor : patches whose (population) standard deviation is <= this, in the input's intensity
        units, give 0 instead of amplified noise (flat sky, tunnel walls).

    Returns
    -------
    (H, W) float32, dimensionless (local standard deviations).

    Edges: the patch is clipped to the image, i.e. mu and sigma are taken over the in-image pixels
    of the window only (no padding values are invented).
    """
    a = np.asarray(img)
    if a.ndim != 2:
        raise ParameterError("img", a.shape, "a 2D (H, W) grey image")
    if int(patch) != patch or patch < 3 or patch % 2 == 0:
        raise ParameterError("patch", patch, "an odd integer >= 3")
    if not (std_floor >= 0.0):
        raise ParameterError("std_floor", std_floor, ">= 0")
    return _patch_normalize_kernel(
        np.ascontiguousarray(a, dtype=np.float64), int(patch), float(std_floor)
    )


def scanline_profile(img_norm: np.ndarray) -> np.ndarray:
    """Scan-line intensity profile (4.2): the column sums of I' divided by the number of rows.

    Dividing by H (column means rather than sums) keeps the profile's scale, and therefore match
    thresholds and k_v, independent of the template height.

    Parameters
    ----------
    img_norm : (H, W) patch-normalised image.

    Returns
    -------
    (W,) float32, in the units of img_norm.
    """
    a = np.asarray(img_norm)
    if a.ndim != 2:
        raise ParameterError("img_norm", a.shape, "a 2D (H, W) image")
    return a.astype(np.float64).mean(axis=0).astype(np.float32)


# --------------------------------------------------------------------------------------------------
# Offset comparison (4.4)-(4.6)
# --------------------------------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def _sad_bounded(a: np.ndarray, b: np.ndarray, s: int, bound: float) -> float:
    """f(s) of (4.4) for (H, W) arrays; returns inf as soon as f is certain to exceed ``bound``."""
    h, w = a.shape
    overlap = w - abs(s)
    if overlap <= 0:
        return np.inf
    ia = max(s, 0)
    ib = -min(s, 0)
    limit = bound * (h * overlap)
    acc = 0.0
    for r in range(h):
        n = 0
        while n < overlap:
            stop = min(n + _CHUNK, overlap)
            for m in range(n, stop):
                acc += abs(float(a[r, ia + m]) - float(b[r, ib + m]))
            if acc > limit:
                return np.inf
            n = stop
    return acc / (h * overlap)


@njit(cache=True, nogil=True)
def _nth_offset(center: int, t: int) -> int:
    """t-th offset of the sequence center, center+1, center-1, center+2, ... (most likely first)."""
    k = (t + 1) // 2
    return center + k if t % 2 == 1 else center - k


@njit(cache=True, nogil=True)
def _best_offset(
    a: np.ndarray, b: np.ndarray, center: int, half: int, min_overlap: int, best_d: float
) -> tuple[float, int, int]:
    """min f over [center - half, center + half] (overlap >= min_overlap), with an incoming bound.

    Returns (d, s, n_evaluated); d = inf, s = center if nothing beat ``best_d``. Offsets are visited
    from the centre outwards, so ties go to the offset nearest the centre.
    """
    w = a.shape[1]
    smax = w - min_overlap
    best_s = center
    found = np.inf
    n_eval = 0
    for t in range(2 * half + 1):
        s = _nth_offset(center, t)
        if s > smax or s < -smax:
            continue
        n_eval += 1
        d = _sad_bounded(a, b, s, best_d)
        if d < best_d:
            best_d = d
            found = d
            best_s = s
    return found, best_s, n_eval


def _as_rows(x: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(x)
    if a.ndim == 1:
        a = a.reshape(1, -1)
    if a.ndim != 2:
        raise ParameterError(name, a.shape, "a (W,) profile or an (H, W) image")
    return np.ascontiguousarray(a, dtype=np.float32)


def _pair(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a2 = _as_rows(a, "a")
    b2 = _as_rows(b, "b")
    if a2.shape != b2.shape:
        raise ParameterError("b", b2.shape, f"the shape of a, {a2.shape}")
    return a2, b2


def _min_overlap(w: int, min_overlap_px: int | None) -> int:
    if min_overlap_px is None:
        return max(1, w // 2)
    if not (1 <= int(min_overlap_px) <= w):
        raise ParameterError("min_overlap_px", min_overlap_px, f"1 <= min_overlap_px <= {w}")
    return int(min_overlap_px)


def profile_difference(a: np.ndarray, b: np.ndarray, s: int) -> float:
    """f(s) of (4.4): mean |a[n + s] - b[n]| over the overlapping columns (see module docstring).

    Parameters
    ----------
    a, b : (W,) profiles; a is the reference, b the current one.
    s : column offset in pixels; s = +K dpsi when b was seen dpsi clockwise of a.

    Returns
    -------
    Mean absolute difference in the profiles' units; inf when |s| >= W (no overlap).
    """
    a2, b2 = _pair(a, b)
    if a2.shape[0] != 1:
        raise ParameterError("a", np.shape(a), "a 1D (W,) profile (use image_difference)")
    return float(_sad_bounded(a2, b2, int(s), np.inf))


def image_difference(a: np.ndarray, b: np.ndarray, s: int) -> float:
    """2D form of (4.4): mean |A[:, n + s] - B[:, n]| over all rows and the overlapping columns.

    Parameters
    ----------
    a, b : (H, W) patch-normalised images, a the reference, b the current one.
    s : column offset in pixels, same convention as ``profile_difference``.

    Returns
    -------
    Mean absolute difference in the images' units; inf when |s| >= W.
    """
    a2, b2 = _pair(a, b)
    return float(_sad_bounded(a2, b2, int(s), np.inf))


def best_offset_window(
    a: np.ndarray, b: np.ndarray, s_center: float, e: int, min_overlap_px: int | None = None
) -> tuple[float, int]:
    """(4.6): d = min f(s) over s in [round(s_center) - e, round(s_center) + e].

    Parameters
    ----------
    a, b : (W,) profiles or (H, W) images (reference, current).
    s_center : expected offset s* = K dpsi, pixels (rounded half up).
    e : window half-width, pixels (>= 0).
    min_overlap_px : offsets with fewer overlapping columns are skipped (default W // 2).

    Returns
    -------
    (d, s): the minimum distance and its offset (ties: nearest the centre). (inf, round(s_center))
    when no offset in the window has enough overlap.
    """
    a2, b2 = _pair(a, b)
    if int(e) != e or e < 0:
        raise ParameterError("e", e, "an integer >= 0")
    if not math.isfinite(s_center):
        raise ParameterError("s_center", s_center, "a finite offset in pixels")
    mo = _min_overlap(a2.shape[1], min_overlap_px)
    center = int(math.floor(s_center + 0.5))
    d, s, _ = _best_offset(a2, b2, center, int(e), mo, np.inf)
    return float(d), int(s)


def best_offset_full(
    a: np.ndarray, b: np.ndarray, rho: int, min_overlap_px: int | None = None
) -> tuple[float, int]:
    """The baseline's full search: d = min f(s) over s in [-rho, rho] (NeuroSLAM).

    Parameters and returns as ``best_offset_window`` with s_center = 0, e = rho.
    """
    a2, b2 = _pair(a, b)
    if int(rho) != rho or rho < 0:
        raise ParameterError("rho", rho, "an integer >= 0")
    mo = _min_overlap(a2.shape[1], min_overlap_px)
    d, s, _ = _best_offset(a2, b2, 0, int(rho), mo, np.inf)
    return float(d), int(s)


def heading_offset_px(dpsi_rad: float, k_px_per_rad: float) -> float:
    """(4.5): s* = K wrap(dpsi) in pixels; dpsi = psi_current - psi_reference (clockwise > 0)."""
    return float(k_px_per_rad * wrap_pi(float(dpsi_rad)))


def pinhole_k(width_px: int, fov_h_rad: float) -> float:
    """Camera constant K (pixels per radian of yaw) for a pinhole image ``width_px`` wide.

    A pinhole maps bearing beta to column x = f tan(beta), f = (w / 2) / tan(FOV_h / 2), so a small
    yaw shifts column x by f (1 + x^2 / f^2) dpsi: f at the centre, more towards the edges. One
    uniform offset has to serve all columns, so K is the mean of that slope over the width:
    K = f + w^2 / (12 f). It is close to w / FOV_h (within 1 % at 60 deg) and exact in the mean for
    small rotations; larger rotations add the tan() nonlinearity, which the window e absorbs.
    """
    if not (width_px >= 1):
        raise ParameterError("width_px", width_px, ">= 1")
    if not (0.0 < fov_h_rad < math.pi):
        raise ParameterError("fov_h_rad", fov_h_rad, "0 < fov_h_rad < pi (pinhole)")
    f = 0.5 * width_px / math.tan(0.5 * fov_h_rad)
    return float(f + width_px * width_px / (12.0 * f))


# --------------------------------------------------------------------------------------------------
# Template store
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MatchResult:
    """Outcome of one template search.

    id : best template id, or -1 when no template was compared (empty store, all gated out).
    distance : its distance d (4.6), template units; inf when id == -1.
    offset : its column offset s, pixels (module sign convention; 0 when id == -1).
    n_comparisons : offsets evaluated in total (profile / image comparisons started).
    n_candidates : templates that passed the heading gate (all templates in baseline mode).
    mode : MODE_ABSOLUTE, MODE_BASELINE, or MODE_FALLBACK (query heading invalid: baseline search).
    """

    id: int
    distance: float
    offset: int
    n_comparisons: int
    n_candidates: int
    mode: str


def recognise(result: MatchResult, threshold: float) -> bool:
    """True when the match is a recognition: a template was found and d < threshold."""
    return result.id >= 0 and result.distance < threshold


@njit(cache=True, nogil=True)
def _match_store(
    data: np.ndarray,
    headings: np.ndarray,
    n: int,
    query: np.ndarray,
    psi_q: float,
    k: float,
    e: int,
    fov: float,
    rho: int,
    gated: bool,
    min_overlap: int,
) -> tuple[int, float, int, int, int]:
    """Search templates data[:n] ((N, H, W)); gated: heading gate + window, else full [-rho, rho].

    In gated mode, templates stored without a heading (NaN) cannot be gated and get the full search.
    The running best distance bounds every later comparison (early exit in ``_sad_bounded``).
    """
    best_d = np.inf
    best_id = -1
    best_s = 0
    n_cmp = 0
    n_cand = 0
    for j in range(n):
        center = 0
        half = rho
        if gated:
            hj = headings[j]
            if not math.isnan(hj):
                dpsi = wrap_pi(psi_q - hj)
                if abs(dpsi) >= fov:
                    continue
                center = int(math.floor(k * dpsi + 0.5))
                half = e
        n_cand += 1
        d, s, n_eval = _best_offset(data[j], query, center, half, min_overlap, best_d)
        n_cmp += n_eval
        if d < best_d:
            best_d = d
            best_id = j
            best_s = s
    return best_id, best_d, best_s, n_cmp, n_cand


class TemplateStore:
    """Visual templates (4.3) with their absolute headings, in contiguous float32 arrays.

    Parameters
    ----------
    kind : "scanline" (the paper's (W,) column profiles) or "patch2d" ((H, W) patch-normalised
        images, compared with the same column offsets).
    width, height : template size in pixels; ``height`` is used by "patch2d" only.
    capacity : initial number of slots; storage doubles when full.

    Ids are consecutive from 0 in creation order (templates are never removed), so the id is also
    the creation order. ``tag`` is a free per-template integer (e.g. the frame id that created it).
    """

    def __init__(self, kind: TemplateKind, width: int, height: int, capacity: int = 1024) -> None:
        if kind not in ("scanline", "patch2d"):
            raise ParameterError("kind", kind, '"scanline" or "patch2d"')
        if int(width) != width or width < 2:
            raise ParameterError("width", width, "an integer >= 2")
        if int(height) != height or height < 1:
            raise ParameterError("height", height, "an integer >= 1")
        if int(capacity) != capacity or capacity < 1:
            raise ParameterError("capacity", capacity, "an integer >= 1")
        self.kind: TemplateKind = kind
        self.width = int(width)
        self.height = int(height) if kind == "patch2d" else 1
        self._n = 0
        # Profiles are stored as (N, 1, W) so that one kernel serves both kinds.
        self._data = np.zeros((int(capacity), self.height, self.width), np.float32)
        self._headings = np.full(int(capacity), np.nan, np.float64)
        self._tags = np.full(int(capacity), -1, np.int64)

    # -- storage ------------------------------------------------------------------------------
    def __len__(self) -> int:
        return self._n

    @property
    def capacity(self) -> int:
        """Allocated slots."""
        return self._data.shape[0]

    @property
    def templates(self) -> np.ndarray:
        """Read-only view: (N, W) profiles or (N, H, W) images."""
        v = self._data[: self._n]
        v = v[:, 0, :] if self.kind == "scanline" else v
        v = v.view()
        v.flags.writeable = False
        return v

    @property
    def headings(self) -> np.ndarray:
        """Read-only view of the (N,) template headings, rad in [0, 2 pi), NaN = unknown."""
        v = self._headings[: self._n].view()
        v.flags.writeable = False
        return v

    @property
    def tags(self) -> np.ndarray:
        """Read-only view of the (N,) per-template user integers."""
        v = self._tags[: self._n].view()
        v.flags.writeable = False
        return v

    def make_template(self, img_norm: np.ndarray) -> np.ndarray:
        """The template of this store's kind from an (H, W) patch-normalised image."""
        a = np.asarray(img_norm)
        if a.ndim != 2 or a.shape[1] != self.width:
            raise ParameterError("img_norm", a.shape, f"an (H, {self.width}) image")
        if self.kind == "scanline":
            return scanline_profile(a)
        return np.ascontiguousarray(a, dtype=np.float32)

    def _check_template(self, template: np.ndarray, name: str) -> np.ndarray:
        a = np.asarray(template, dtype=np.float32)
        want = (self.width,) if self.kind == "scanline" else (self.height, self.width)
        if a.shape != want:
            raise ParameterError(name, a.shape, f"shape {want} for a {self.kind} store")
        if not np.all(np.isfinite(a)):
            raise ParameterError(name, "non-finite values", "finite values")
        return np.ascontiguousarray(a.reshape(self.height, self.width))

    def add(self, template: np.ndarray, heading_rad: float, tag: int = -1) -> int:
        """Store a template seen at absolute heading ``heading_rad`` (rad, clockwise from true
        north; NaN when the heading was invalid). Returns its id."""
        t = self._check_template(template, "template")
        if math.isinf(heading_rad):
            raise ParameterError("heading_rad", heading_rad, "a finite heading or NaN (unknown)")
        if self._n == self.capacity:
            self._grow()
        i = self._n
        self._data[i] = t
        self._headings[i] = np.nan if math.isnan(heading_rad) else wrap_2pi(float(heading_rad))
        self._tags[i] = int(tag)
        self._n += 1
        return i

    def _grow(self) -> None:
        cap = 2 * self.capacity
        data = np.zeros((cap, self.height, self.width), np.float32)
        data[: self._n] = self._data[: self._n]
        headings = np.full(cap, np.nan, np.float64)
        headings[: self._n] = self._headings[: self._n]
        tags = np.full(cap, -1, np.int64)
        tags[: self._n] = self._tags[: self._n]
        self._data, self._headings, self._tags = data, headings, tags

    # -- matching -----------------------------------------------------------------------------
    def match_absolute(
        self,
        query: np.ndarray,
        heading_rad: float,
        k_px_per_rad: float,
        window_px: int,
        fov_rad: float,
        fallback_rho: int | None = None,
        min_overlap_px: int | None = None,
    ) -> MatchResult:
        """Absolute-heading match (the paper's method).

        Candidates: templates with |wrap(heading_rad - psi_j)| < fov_rad (others cannot overlap the
        query and are never compared). Each is searched over the window (4.6) around
        s* = K wrap(heading_rad - psi_j) with half-width ``window_px``.

        Parameters
        ----------
        query : template of this store's kind.
        heading_rad : absolute heading of the query (rad); NaN -> baseline search over
            [-fallback_rho, fallback_rho], reported as MODE_FALLBACK.
        k_px_per_rad : camera constant K, pixels per radian.
        window_px : e, pixels.
        fov_rad : heading gate half-width, rad (normally the horizontal field of view).
        fallback_rho : full-search half-width used for the fallback and for stored templates
            without a heading; default width // 4 (our choice).
        min_overlap_px : see the module docstring; default width // 2.
        """
        q = self._check_template(query, "query")
        if int(window_px) != window_px or window_px < 0:
            raise ParameterError("window_px", window_px, "an integer >= 0")
        if not (fov_rad > 0.0):
            raise ParameterError("fov_rad", fov_rad, "> 0")
        if not (math.isfinite(k_px_per_rad) and k_px_per_rad > 0.0):
            raise ParameterError("k_px_per_rad", k_px_per_rad, "finite and > 0")
        rho = self._rho(fallback_rho, "fallback_rho")
        mo = _min_overlap(self.width, min_overlap_px)
        if math.isnan(heading_rad):
            return self._run(q, 0.0, 1.0, 0, 1.0, rho, False, mo, MODE_FALLBACK)
        if math.isinf(heading_rad):
            raise ParameterError("heading_rad", heading_rad, "a finite heading or NaN (unknown)")
        return self._run(
            q, float(heading_rad), float(k_px_per_rad), int(window_px), float(fov_rad), rho, True,
            mo, MODE_ABSOLUTE,
        )

    def match_baseline(
        self, query: np.ndarray, rho: int, min_overlap_px: int | None = None
    ) -> MatchResult:
        """NeuroSLAM baseline: every template at every offset in [-rho, rho] (pixels)."""
        q = self._check_template(query, "query")
        if int(rho) != rho or rho < 0:
            raise ParameterError("rho", rho, "an integer >= 0")
        mo = _min_overlap(self.width, min_overlap_px)
        return self._run(q, 0.0, 1.0, 0, 1.0, int(rho), False, mo, MODE_BASELINE)

    def _rho(self, rho: int | None, name: str) -> int:
        if rho is None:
            return max(1, self.width // 4)
        if int(rho) != rho or rho < 0:
            raise ParameterError(name, rho, "an integer >= 0")
        return int(rho)

    def _run(
        self, q: np.ndarray, psi: float, k: float, e: int, fov: float, rho: int, gated: bool,
        mo: int, mode: str,
    ) -> MatchResult:
        j, d, s, n_cmp, n_cand = _match_store(
            self._data, self._headings, self._n, q, psi, k, e, fov, rho, gated, mo
        )
        if j < 0:
            return MatchResult(-1, math.inf, 0, int(n_cmp), int(n_cand), mode)
        return MatchResult(int(j), float(d), int(s), int(n_cmp), int(n_cand), mode)
