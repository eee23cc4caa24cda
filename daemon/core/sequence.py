"""Online sequence matching by distance travelled (docs/model.md, "Sequence matching").

SeqSLAM (Milford & Wyeth 2012) recognises a place from the agreement of the last few frames with a
stretch of the map, not from one frame. It assumes a constant speed ratio between the two drives;
a rover knows how far it has travelled, so here the query sequence and the reference sequence are
both sampled by distance:

* Every frame, the current view is compared with the templates of the candidate nodes (a row
  ``d_i``, ``TemplateStore.distance_row``), and the row is contrast-normalised along the map's
  node order, SeqSLAM's local contrast enhancement (6.1):

      d^_i = (d_i - mean_W(i) d) / std_W(i) d,     W(i) = nodes i - R/2 .. i + R/2 (compared ones)

  so that a node is judged against its neighbours on the map, not against an absolute scale that
  changes with the season.
* The normalised rows are kept for frames at least ``step_m`` of travel apart (the query history;
  a stop adds nothing). The samples of a sequence of length L are the current frame and the
  history entries e_k of the last L s metres, at their true distance back
  delta_k = odo_now - odo(e_k), each with the rover's heading psi_k then. For candidate node j
  the reference sample is the node reached by walking delta_k / s metres back from j along the
  map's links (a graph: a junction has several), at each node taking the link that points most
  nearly behind the rover (psi_k + pi or psi_(k-1) + pi: the stretch between two samples was
  driven with a heading between theirs; within ``walk_gate_deg``): the walk follows the way the
  rover came, whichever way each stretch of the map was first driven (a reversed traversal
  walks the map's chain forward; a junction is left by the road the rover came in on). The
  sequence score is the mean over the K samples

      S_j = min_s 1/K sum_k d^_{e_k}[ref_s(j, delta_k)]                                      (6.2)

  where s runs over ``scales`` (the odometry scale error tolerated; 1 = trust the odometry). A
  sample without a value (the node was not compared then, or the walk ends, or the history has
  a gap of more than three steps: a tunnel) counts as ``gap_penalty``.
* ``place_posterior`` turns the scores into the decision (6.3): a posterior over "the rover is at
  node j" (prior: uniform over the candidates, or a Gaussian of the position uncertainty around
  the dead-reckoned pose) against "none of them" (the null hypothesis of a new place, prior pi0,
  given the score S0), with likelihood exp(-S / tau):

      P(j) = (1 - pi0) prior_j exp(-S_j / tau) / Z,   P(none) = pi0 exp(-S0 / tau) / Z

  and the confidence is the mass of the nodes within the place radius of the most probable one.

Pure computation on numpy arrays; kernels are numba-compiled and also run without the JIT.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from .errors import ParameterError

# --------------------------------------------------------------------------------------------------
# kernels
# --------------------------------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def _contrast_at(row: np.ndarray, i: int, half: int) -> float:
    """(6.1) of entry ``i`` of ``row``: (d_i - mean) / sd over the window i - half .. i + half in
    node order, NaN entries skipped; NaN for a NaN entry; fewer than two values, or a zero
    spread, give 0 (no evidence either way). Sample standard deviation (ddof 1)."""
    v = np.float64(row[i])  # float64 also without the JIT (float32 rows)
    if math.isnan(v):
        return np.nan
    a = max(0, i - half)
    b = min(row.shape[0], i + half + 1)
    s = 0.0
    m = 0
    for t in range(a, b):
        x = np.float64(row[t])
        if not math.isnan(x):
            s += x
            m += 1
    if m < 2:
        return 0.0
    mu = s / m
    q = 0.0
    for t in range(a, b):
        x = np.float64(row[t])
        if not math.isnan(x):
            q += (x - mu) * (x - mu)
    sd = math.sqrt(q / (m - 1))
    return 0.0 if sd <= 1e-12 else (v - mu) / sd


@njit(cache=True, nogil=True)
def _local_contrast(row: np.ndarray, cand: np.ndarray, half: int, out: np.ndarray) -> None:
    """(6.1) on the entries ``cand`` of ``row`` (NaN = not compared); out[i] for i in cand
    (:func:`_contrast_at`)."""
    for c in range(cand.shape[0]):
        out[cand[c]] = _contrast_at(row, cand[c], half)


@njit(cache=True, nogil=True)
def _contrast_into(
    raw: np.ndarray, ids: np.ndarray, n_ids: int, half: int, rows: np.ndarray,
    row_ids: np.ndarray, row_n: np.ndarray, p: int,
) -> None:
    """(6.1) of the entries ``ids[:n_ids]`` of the dense ``raw`` row (NaN = not compared),
    written into history row ``p`` of ``rows`` after clearing what that row held
    (``row_ids[p, :row_n[p]]``). Work: the entries, not the row length."""
    for t in range(row_n[p]):
        rows[p, row_ids[p, t]] = np.nan
    for c in range(n_ids):
        i = ids[c]
        row_ids[p, c] = i
        rows[p, i] = _contrast_at(raw, i, half)
    row_n[p] = n_ids


@njit(cache=True, nogil=True)
def _write_row(
    rows: np.ndarray, row_ids: np.ndarray, row_n: np.ndarray, p: int, ids: np.ndarray,
    values: np.ndarray,
) -> None:
    """History row ``p`` := ``values`` at ``ids`` (NaN elsewhere), clearing only what it held."""
    for t in range(row_n[p]):
        rows[p, row_ids[p, t]] = np.nan
    for c in range(ids.shape[0]):
        rows[p, ids[c]] = values[c]
        row_ids[p, c] = ids[c]
    row_n[p] = ids.shape[0]


#: Links within this angle (degrees) of the most nearly behind one are the same road (6.2's walk).
ALONG_DEG = 20.0
#: The longest walk of (6.2) recorded for one candidate (nodes).
_PATH_CAP = 4096


@njit(cache=True, nogil=True)
def _sequence_scores(
    rows: np.ndarray,
    entries: np.ndarray,
    ref_m: np.ndarray,
    hdg: np.ndarray,
    walk_scale: int,
    cand: np.ndarray,
    nbr: np.ndarray,
    nbr_len: np.ndarray,
    nbr_cos: np.ndarray,
    nbr_sin: np.ndarray,
    deg: np.ndarray,
    cos_gate: float,
    tol_m: float,
    gap_penalty: float,
    out: np.ndarray,
) -> None:
    """(6.2) for every candidate: out[c] = min over scales of the mean sample value.

    rows (R, N): normalised rows of the history (NaN: no value); entries (S, K): the row of sample
    k under scale s (-2: padding, not counted; a gap in the history is a row of NaN, so it counts
    as the penalty like any sample without a value); ref_m (S, K): distance to walk back along the
    map (m), non-decreasing in k; hdg (S, K): the rover's heading at sample k (rad clockwise from
    north); walk_scale: the scale whose samples orient the walk (the unit scale); cand (C,) node
    ids.

    The map is a graph: node i has deg[i] neighbours nbr[i, :deg[i]], at link length nbr_len
    (m) and in the direction (nbr_cos, nbr_sin) of the bearing from i to the neighbour. From the
    candidate, a greedy walk goes sample after sample of ``walk_scale``: at each node it takes
    the link lying most nearly behind the rover (the bearing closest to the heading + pi of the
    sample sought or of the one before it, between which the rover drove that stretch; within
    the gate: cos >= cos_gate), or another within ``ALONG_DEG`` of it (the same road): of those,
    one to a node the sample's row has a value at, and of those the shortest;
    it advances while that brings the walked length at least as near the sample's distance, and
    then on (with the last sample's headings) to the farthest distance of any scale. The
    reference of a sample, under every scale, is the node of that path nearest its distance
    (ties: the farther one); under ``walk_scale`` that is the greedy walk's own stop. So the
    walk follows the way the rover came through a junction, whichever way each stretch of the
    map was first driven, and is made once per candidate, not once per scale. A sample counts
    when its reference lies within tol_m of the target and has a value, else it counts
    ``gap_penalty``. (The value is picked with a select, not a branch: a row's NaN pattern is
    irregular and mispredicted branches were most of this kernel's time.)
    """
    n_s = entries.shape[0]
    pn = np.empty(_PATH_CAP, np.int64)
    pd = np.empty(_PATH_CAP)
    cos_along = math.cos(math.radians(ALONG_DEG))
    sin_along = math.sin(math.radians(ALONG_DEG))
    # the counted samples of every scale, padding removed (the same samples in the same order),
    # with the direction behind the rover at each
    n_valid = np.zeros(n_s, np.int64)
    ent = np.empty_like(entries)
    ref = np.empty_like(ref_m)
    back_c = np.empty_like(ref_m)
    back_s = np.empty_like(ref_m)
    for s in range(n_s):
        for k in range(entries.shape[1]):
            if entries[s, k] != -2:
                v = n_valid[s]
                ent[s, v] = entries[s, k]
                ref[s, v] = ref_m[s, k]
                back_c[s, v] = -math.cos(hdg[s, k])
                back_s[s, v] = -math.sin(hdg[s, k])
                n_valid[s] += 1
    w = walk_scale
    if n_valid[w] == 0:
        for s in range(n_s):
            if n_valid[s] > 0:
                w = s
                break
    cw = n_valid[w]
    far = 0.0
    for s in range(n_s):
        if n_valid[s] > 0:
            far = max(far, ref[s, n_valid[s] - 1])
    for c in range(cand.shape[0]):
        j = cand[c]
        if cw == 0:
            out[c] = np.inf
            continue
        # the path: the greedy walk of the walk scale's samples, then on to the farthest distance
        pn[0] = j
        pd[0] = 0.0
        n_p = 1
        i = j
        acc = 0.0
        k = 0
        while n_p < _PATH_CAP:
            kk = min(k, cw - 1)
            km = max(kk - 1, 0)
            wc, ws = back_c[w, kk], back_s[w, kk]
            vc, vs = back_c[w, km], back_s[w, km]
            # the link: the one within the gate most nearly behind the rover (at the sample
            # sought or at the one before) ... (written out, not called: a call per step with
            # the arrays as arguments cost every walk several times over)
            top = -2.0
            passing = 0
            nx = -1
            ln = 0.0
            for t in range(deg[i]):
                d = max(nbr_cos[i, t] * wc + nbr_sin[i, t] * ws,
                        nbr_cos[i, t] * vc + nbr_sin[i, t] * vs)
                if d >= cos_gate:
                    passing += 1
                    nx = nbr[i, t]
                    ln = nbr_len[i, t]
                    top = max(top, d)
            if passing > 1:
                # ... or, of several, those within ALONG_DEG of it are the same road: the
                # shortest (a link that skipped a node is a shortcut: the finer step lands
                # nearer), preferring a node the sample's row has a value at (one made after that
                # frame, such as the rover's own beside a stored one, has none)
                lo = max(top * cos_along - math.sqrt(max(0.0, 1.0 - top * top)) * sin_along,
                         cos_gate)
                row = ent[w, kk]
                nx = -1
                valued = False
                for t in range(deg[i]):
                    d = max(nbr_cos[i, t] * wc + nbr_sin[i, t] * ws,
                            nbr_cos[i, t] * vc + nbr_sin[i, t] * vs)
                    if d < lo:
                        continue
                    has = not math.isnan(rows[row, nbr[i, t]])
                    if nx < 0 or (has and not valued) or (has == valued and nbr_len[i, t] < ln):
                        nx = nbr[i, t]
                        ln = nbr_len[i, t]
                        valued = has
            if k < cw:
                target = ref[w, k]
                if nx < 0 or ln <= 0.0 or abs(acc + ln - target) > abs(acc - target):
                    k += 1  # this sample stops here; the next one goes on from this node
                    continue
            elif nx < 0 or ln <= 0.0 or acc >= far:
                break
            acc += ln
            i = nx
            pn[n_p] = i
            pd[n_p] = acc
            n_p += 1
        # every scale's samples at the path's nodes nearest their distances
        best = np.inf
        for s in range(n_s):
            counted = n_valid[s]
            if counted == 0:
                continue
            q = 0
            total = 0.0
            for k2 in range(counted):
                target = ref[s, k2]
                while q + 1 < n_p and abs(pd[q + 1] - target) <= abs(pd[q] - target):
                    q += 1
                x = np.float64(rows[ent[s, k2], pn[q]])
                ok = abs(pd[q] - target) <= tol_m and not math.isnan(x)
                total += x if ok else gap_penalty
            mean = total / counted
            if mean < best:
                best = mean
        out[c] = best


@njit(cache=True, nogil=True)
def _gate_candidates(
    ids: np.ndarray,
    pos: np.ndarray,
    psi: float,
    gate: float,
    session: np.ndarray,
    node_odo: np.ndarray,
    this_session: int,
    odo: float,
    recent_m: float,
    out_cand: np.ndarray,
    out_rev: np.ndarray,
    pred: np.ndarray,
    sigma0_m: float,
    sigma_per_m: float,
    n_sigmas: float,
) -> int:
    """The sequence candidates among ``ids`` (in order) into out_cand / out_rev; returns the count.

    Heading gate (psi finite): |wrap(psi - psi_i)| < gate (forward) or pi minus it < gate
    (reversed; forward wins when both hold); psi NaN: no gate. Excluded: the rover's own nodes of
    this session made less than ``recent_m`` of travel ago (they always look alike), and those
    its own odometry rules out (the loop-closure geometry check): node i of this session was
    made odo - node_odo[i] metres of travel ago, in the same dead-reckoned frame as the pose
    ``pred`` (NED m), so the rover can be back at it only if |pos_i - pred| is within n_sigmas
    times the drift of that much travel, sigma0_m + sigma_per_m * (odo - node_odo[i]). A drive
    that never comes back to a place closes no loop, however alike two stretches look."""
    gated = not math.isnan(psi)
    two_pi = 2.0 * math.pi
    inv_two_pi = 1.0 / two_pi
    m = 0
    for c in range(ids.shape[0]):
        i = ids[c]
        rev = False
        if gated:
            # |wrap(psi - psi_i)| by rounding (a floating modulo costs several times more; this
            # runs for every node of the map while the rover is lost)
            d = psi - pos[i, 3]
            off = abs(d - two_pi * math.floor(d * inv_two_pi + 0.5))
            fwd = off < gate
            rev = (math.pi - off) < gate
            if not (fwd or rev):
                continue
            rev = rev and not fwd
        if session[i] == this_session:
            travelled = odo - node_odo[i]
            if travelled < recent_m:
                continue
            dx = pos[i, 0] - pred[0]
            dy = pos[i, 1] - pred[1]
            dz = pos[i, 2] - pred[2]
            r = n_sigmas * (sigma0_m + sigma_per_m * travelled)
            if dx * dx + dy * dy + dz * dz > r * r:
                continue
        out_cand[m] = i
        out_rev[m] = rev
        m += 1
    return m


@njit(cache=True, nogil=True)
def _posterior(
    scores: np.ndarray,
    cand: np.ndarray,
    pos: np.ndarray,
    pred: np.ndarray,
    sigma: float,
    tau: float,
    log_null: float,
    radius: float,
) -> tuple[int, float]:
    """(6.3): (best candidate index into cand, posterior mass within ``radius`` of it).

    log_null = log(pi0 / (1 - pi0)) - S0 / tau: the null hypothesis' prior odds times its
    likelihood exp(-S0 / tau). sigma = inf: no position prior (uniform over the candidates).
    """
    n = cand.shape[0]
    if n == 0:
        return -1, 0.0
    logw = np.empty(n)
    tracked = math.isfinite(sigma)
    inv2s2 = 0.5 / (sigma * sigma) if tracked else 0.0
    lp_max = -np.inf
    for c in range(n):
        lp = 0.0
        if tracked:
            i = cand[c]
            dx = pos[i, 0] - pred[0]
            dy = pos[i, 1] - pred[1]
            dz = pos[i, 2] - pred[2]
            lp = -(dx * dx + dy * dy + dz * dz) * inv2s2
        logw[c] = lp
        lp_max = max(lp_max, lp)
    # normalise the prior over the candidates: log Z (uniform: every term is exp(0) = 1)
    z = 0.0
    if tracked:
        for c in range(n):
            z += math.exp(logw[c] - lp_max)
    else:
        z = float(n)
    log_z = lp_max + math.log(z)
    best = -1
    m = log_null
    for c in range(n):
        logw[c] = logw[c] - log_z - scores[c] / tau
        if best < 0 or logw[c] > logw[best]:
            best = c
    m = max(m, logw[best])
    total = math.exp(log_null - m)
    for c in range(n):
        logw[c] = math.exp(logw[c] - m)  # from here on: the weight itself
        total += logw[c]
    bi = cand[best]
    r2 = radius * radius
    win = 0.0
    for c in range(n):
        i = cand[c]
        dx = pos[i, 0] - pos[bi, 0]
        dy = pos[i, 1] - pos[bi, 1]
        dz = pos[i, 2] - pos[bi, 2]
        if dx * dx + dy * dy + dz * dz <= r2:
            win += logw[c]
    return best, win / total


@njit(cache=True, nogil=True)
def _plan_kernel(
    odo_hist: np.ndarray,
    psi_hist: np.ndarray,
    ring: np.ndarray,
    count: int,
    m: int,
    odo_m: float,
    psi: float,
    scales: np.ndarray,
    length_m: float,
    step: float,
    current: int,
    gap_row: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """The samples of (6.2) for every scale: (entries (S, W), reference distances (S, W), the
    rover's heading at each sample (S, W), width used; 0: the history does not span a sequence
    under any scale). ``psi_hist`` holds each entry's heading, ``psi`` the current frame's; a
    sample of a gap has the heading of the sample before it.

    The history is a ring of m entries (``count`` ever kept; entry k at odometer odo_hist[k], held
    in row ring[k]). Under scale s the samples are the current frame (row ``current``, distance 0)
    and the entries of the last L s metres themselves (at least ``step`` apart, and a stop adds
    none), at their true distance back divided by s; a stretch of more than three steps without an
    entry (a tunnel: no view) adds one sample per missing step, pointing at ``gap_row`` (no value:
    the penalty), also where the stretch reaches past the span (then up to the span). A scale whose
    span the history does not reach has no samples; -2 pads."""
    n = min(count, m)
    n_s = scales.shape[0]
    width_max = 1
    if n > 0:
        width_max = 2 + n + int(math.ceil((length_m * np.max(scales) + 0.5 * step) / step))
    entries = np.full((n_s, width_max), -2, np.int64)
    refs = np.zeros((n_s, width_max))
    hdgs = np.zeros((n_s, width_max))
    if n == 0:
        return entries, refs, hdgs, 0
    idx = np.empty(n, np.int64)
    back = np.empty(n)
    for t in range(n):  # newest first: back is non-decreasing
        idx[t] = (count - 1 - t) % m
        back[t] = odo_m - odo_hist[idx[t]]
    width = 0
    for si in range(n_s):
        s = scales[si]
        span = length_m * s
        if back[n - 1] < span - 0.5 * step:
            continue
        w = 0
        entries[si, w] = current
        refs[si, w] = 0.0
        hdgs[si, w] = psi
        w += 1
        last = 0.0
        for t in range(n):
            b = back[t]
            if b > span + 0.5 * step:
                if b - last > 3.0 * step:
                    # a tunnel longer than what is left of the span: its missing steps up to the
                    # span are samples without a value (else a sequence just after a long tunnel
                    # would be the current frame alone)
                    g = 1
                    while last + g * step <= span + 1e-9:
                        entries[si, w] = gap_row
                        refs[si, w] = (last + g * step) / s
                        hdgs[si, w] = hdgs[si, w - 1]
                        w += 1
                        g += 1
                break
            if b <= 0.0 and t == 0:
                last = b
                continue  # the current frame is this entry
            if b - last > 3.0 * step:
                missing = int(math.floor((b - last) / step + 1e-9)) - 1
                for g in range(1, missing + 1):
                    entries[si, w] = gap_row
                    refs[si, w] = (last + g * step) / s
                    hdgs[si, w] = hdgs[si, w - 1]
                    w += 1
            entries[si, w] = ring[idx[t]]
            refs[si, w] = b / s
            hdgs[si, w] = psi_hist[idx[t]]
            w += 1
            last = b
        width = max(width, w)
    return entries, refs, hdgs, width


# --------------------------------------------------------------------------------------------------
# Python API
# --------------------------------------------------------------------------------------------------


def local_contrast(
    row: np.ndarray, window: int, candidates: np.ndarray | None = None
) -> np.ndarray:
    """(6.1): each compared entry of ``row`` (NaN = not compared) as a z-score against the
    entries within ``window // 2`` places of it in node order. Returns a float32 copy (NaN
    kept); only ``candidates`` (node ids, default all) are normalised."""
    r = np.ascontiguousarray(row, dtype=np.float32)
    if int(window) != window or window < 2:
        raise ParameterError("window", window, "an integer >= 2")
    cand = (np.arange(r.shape[0], dtype=np.int64) if candidates is None
            else np.ascontiguousarray(candidates, dtype=np.int64))
    out = np.full(r.shape[0], np.nan, np.float32)
    _local_contrast(r, cand, int(window) // 2, out)
    return out


def place_posterior(
    scores: np.ndarray,
    candidates: np.ndarray,
    positions: np.ndarray,
    predicted: np.ndarray,
    sigma_m: float,
    temperature: float,
    null_prior: float,
    radius_m: float,
    null_score: float = 0.0,
) -> tuple[int, float]:
    """(6.3): the most probable candidate node and the posterior probability that the rover is
    within ``radius_m`` of it.

    scores (C,): S_j (6.2) of ``candidates`` (C,) node ids; positions (N, >= 3) node positions
    (NED m); predicted (3,) the dead-reckoned pose; sigma_m its 1-sigma uncertainty (inf: lost,
    uniform prior); temperature tau (score units); null_prior pi0 in (0, 1), the prior of "none
    of these places", and null_score S0 the sequence score that "none of these" is given (the
    level a sequence must clearly beat; 0 is the mean of chance). Returns (node id, confidence
    in [0, 1]); (-1, 0) without candidates.
    """
    cand = np.ascontiguousarray(candidates, dtype=np.int64)
    b, conf = place_posterior_index(scores, cand, positions, predicted, sigma_m, temperature,
                                    null_prior, radius_m, null_score)
    return (int(cand[b]) if b >= 0 else -1), conf


def place_posterior_index(
    scores: np.ndarray,
    candidates: np.ndarray,
    positions: np.ndarray,
    predicted: np.ndarray,
    sigma_m: float,
    temperature: float,
    null_prior: float,
    radius_m: float,
    null_score: float = 0.0,
) -> tuple[int, float]:
    """``place_posterior`` returning the index of the most probable node in ``candidates`` (-1:
    no candidates) instead of its id."""
    if not 0.0 < null_prior < 1.0:
        raise ParameterError("null_prior", null_prior, "in (0, 1)")
    if not temperature > 0.0:
        raise ParameterError("temperature", temperature, "> 0")
    cand = np.ascontiguousarray(candidates, dtype=np.int64)
    s = np.ascontiguousarray(scores, dtype=np.float64)
    b, conf = _posterior(
        s, cand, np.ascontiguousarray(positions, dtype=np.float64),
        np.ascontiguousarray(predicted, dtype=np.float64), float(sigma_m), float(temperature),
        math.log(null_prior / (1.0 - null_prior)) - float(null_score) / float(temperature),
        float(radius_m),
    )
    return int(b), float(conf)


@dataclass(frozen=True)
class SequenceParams:
    """length_m: L (metres of travel); step_m: sample spacing (m); scales: odometry scale
    factors tried (dimensionless, > 0); contrast_window: R of (6.1), nodes; gap_penalty: value of
    a missing sample (normalised units); tolerance_m: how far a reference node or history entry
    may be from its sample's distance (m); walk_gate_deg: how far from straight behind the rover
    a link of the map may point for the walk of (6.2) to follow it (degrees)."""

    length_m: float
    step_m: float
    scales: tuple[float, ...] = (1.0,)
    contrast_window: int = 10
    gap_penalty: float = 1.0
    tolerance_m: float | None = None
    walk_gate_deg: float = 60.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.step_m) and self.step_m > 0.0):
            raise ParameterError("seq_step_m", self.step_m, "a finite number > 0")
        if not (math.isfinite(self.length_m) and self.length_m >= 0.0):
            raise ParameterError("seq_length_m", self.length_m, "a finite number >= 0")
        if not self.scales or not all(math.isfinite(s) and 0.1 <= s <= 10.0 for s in self.scales):
            raise ParameterError("seq_scales", self.scales, "one or more factors in [0.1, 10]")
        if int(self.contrast_window) != self.contrast_window or self.contrast_window < 2:
            raise ParameterError("seq_contrast_window", self.contrast_window, "an integer >= 2")
        if not math.isfinite(self.gap_penalty):
            raise ParameterError("seq_gap_penalty", self.gap_penalty, "a finite number")
        if not (math.isfinite(self.walk_gate_deg) and 0.0 < self.walk_gate_deg < 90.0):
            raise ParameterError("walk_gate_deg", self.walk_gate_deg, "degrees in (0, 90)")

    @property
    def samples(self) -> int:
        """K: samples per sequence."""
        return int(math.floor(self.length_m / self.step_m + 1e-9)) + 1

    @property
    def tol_m(self) -> float:
        return self.tolerance_m if self.tolerance_m is not None else 0.75 * self.step_m


class SequenceMatcher:
    """The query history and the map graph of (6.2), for one navigator.

    ``link(a, b, length_m, bearing_rad)`` records a link of the map (called when a node is made
    from the previous one, when the rover moves to a stored node from another, and for a loaded
    map from its edges); ``set_current`` normalises the current frame's distances (6.1) into the
    current frame's row; ``scores_current`` evaluates candidates (and keeps the row as a history
    entry, with the rover's heading, when the rover moved at least ``step_m`` since the last
    one). ``scores`` does both for an already-normalised dense row.

    Rows are indexed by node id and stored dense (M + 2 rows of float32 per node: O(1) look-ups
    for the walk of (6.2)), but a frame's work is proportional to the nodes it compared, not to
    the map: each row remembers which ids it holds and only those are cleared when it is reused,
    and a history entry is kept by swapping rows, not by copying one. Capacity grows with the map.
    The graph keeps up to ``MAX_DEGREE`` neighbours per node (a junction of four roads has four);
    a link beyond that is not kept (``dropped_links`` counts them).
    """

    MAX_DEGREE = 6

    def __init__(self, params: SequenceParams, capacity: int = 1024) -> None:
        self.p = params
        self._max_scale = max(params.scales)
        self._scales = np.asarray(params.scales, dtype=np.float64)
        # the scale whose samples orient the walk of (6.2): the one nearest 1 (trust the odometry)
        self._walk_scale = int(np.argmin(np.abs(self._scales - 1.0)))
        self._cos_gate = math.cos(math.radians(params.walk_gate_deg))
        # entries needed: the longest query span (L * max scale) plus one spare
        self._m = int(math.ceil(params.length_m * self._max_scale / params.step_m)) + 3
        self._cap = max(16, int(capacity))
        # the history entries, the current frame, and a row that is never written (the samples of
        # a gap in the history point there: they have no value)
        n_rows = self._m + 2
        self._gap_row = self._m + 1
        self._rows = np.full((n_rows, self._cap), np.nan, np.float32)
        self._row_ids = np.zeros((n_rows, 64), np.int64)  # the ids each row holds a value at
        self._row_n = np.zeros(n_rows, np.int64)
        self._ring = np.arange(self._m, dtype=np.int64)  # history entry -> row of _rows
        self._cur = self._m  # the row of the current frame
        self._odo = np.full(self._m, np.nan)
        self._psi = np.zeros(self._m)  # the rover's heading at each entry (rad)
        self._count = 0  # entries ever pushed (ring position = count % m)
        d = self.MAX_DEGREE
        self.nbr = np.full((self._cap, d), -1, np.int32)
        self.nbr_len = np.zeros((self._cap, d), np.float32)
        self.nbr_cos = np.zeros((self._cap, d), np.float32)
        self.nbr_sin = np.zeros((self._cap, d), np.float32)
        self.deg = np.zeros(self._cap, np.int32)
        self.dropped_links = 0

    # -- map graph -----------------------------------------------------------------------------
    @property
    def capacity(self) -> int:
        return self._cap

    @property
    def nbytes(self) -> int:
        return int(self._rows.nbytes + self._row_ids.nbytes + self.nbr.nbytes
                   + self.nbr_len.nbytes + self.nbr_cos.nbytes + self.nbr_sin.nbytes
                   + self.deg.nbytes)

    def ensure_capacity(self, n_nodes: int) -> None:
        if n_nodes <= self._cap:
            return
        cap = self._cap
        while cap < n_nodes:
            cap *= 2
        rows = np.full((self._rows.shape[0], cap), np.nan, np.float32)
        rows[:, : self._cap] = self._rows
        self._rows = rows
        for name, fill in (("nbr", -1), ("nbr_len", 0.0), ("nbr_cos", 0.0), ("nbr_sin", 0.0),
                           ("deg", 0)):
            old = getattr(self, name)
            new = np.full((cap,) + old.shape[1:], fill, old.dtype)
            new[: self._cap] = old
            setattr(self, name, new)
        self._cap = cap

    def _ensure_ids(self, n: int) -> None:
        """Room for n ids per row."""
        width = self._row_ids.shape[1]
        if n <= width:
            return
        while width < n:
            width *= 2
        ids = np.zeros((self._row_ids.shape[0], width), np.int64)
        ids[:, : self._row_ids.shape[1]] = self._row_ids
        self._row_ids = ids

    def _add_neighbour(self, i: int, j: int, length_m: float, bearing_rad: float) -> None:
        k = int(self.deg[i])
        if np.any(self.nbr[i, :k] == j):
            return
        if k == self.MAX_DEGREE:
            self.dropped_links += 1
            return
        self.nbr[i, k] = j
        self.nbr_len[i, k] = length_m
        self.nbr_cos[i, k] = math.cos(bearing_rad)
        self.nbr_sin[i, k] = math.sin(bearing_rad)
        self.deg[i] = k + 1

    def link(self, a: int, b: int, length_m: float, bearing_rad: float) -> None:
        """Record a link of the map between nodes ``a`` and ``b``, ``length_m`` metres of travel
        long, ``b`` lying at ``bearing_rad`` (rad clockwise from north) from ``a``. Links are
        undirected (each end gets the other at the opposite bearing); a link already known is
        kept as it was."""
        if a == b or not (math.isfinite(length_m) and math.isfinite(bearing_rad)):
            return
        self.ensure_capacity(max(a, b) + 1)
        self._add_neighbour(a, b, float(length_m), float(bearing_rad))
        self._add_neighbour(b, a, float(length_m), float(bearing_rad) + math.pi)

    def clear_graph(self) -> None:
        self.nbr[:] = -1
        self.nbr_len[:] = 0.0
        self.nbr_cos[:] = 0.0
        self.nbr_sin[:] = 0.0
        self.deg[:] = 0
        self.dropped_links = 0

    # -- history -------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the query history (a new session, or the rover was moved)."""
        empty = np.zeros(0, np.int64)
        for r in range(self._rows.shape[0]):
            _write_row(self._rows, self._row_ids, self._row_n, r, empty, np.zeros(0, np.float32))
        self._odo[:] = np.nan
        self._count = 0

    def _last_odo(self) -> float:
        return float(self._odo[(self._count - 1) % self._m]) if self._count else -math.inf

    def set_current(self, distances: np.ndarray, ids: np.ndarray, n_ids: int) -> None:
        """The current frame's row: (6.1) of the single-view distances ``distances`` (dense,
        node-indexed, NaN where not compared) at the ids ``ids[:n_ids]`` that were compared."""
        self.ensure_capacity(distances.shape[0])
        self._ensure_ids(n_ids)
        _contrast_into(distances, ids, int(n_ids), int(self.p.contrast_window) // 2, self._rows,
                       self._row_ids, self._row_n, self._cur)

    def _set_current_dense(self, row: np.ndarray) -> None:
        r = np.ascontiguousarray(row, dtype=np.float32)
        self.ensure_capacity(r.shape[0])
        ids = np.flatnonzero(~np.isnan(r)).astype(np.int64)
        self._ensure_ids(ids.shape[0])
        _write_row(self._rows, self._row_ids, self._row_n, self._cur, ids, r[ids])

    def _keep_current(self, odo_m: float, heading_rad: float) -> bool:
        """Make the current frame's row a history entry at odometer ``odo_m`` (m), heading
        ``heading_rad``, if the rover moved at least ``step_m`` since the last entry (a swap of
        rows: the evicted entry's row becomes the next current row). True if kept."""
        if self._count and odo_m - self._last_odo() < self.p.step_m:
            return False
        k = self._count % self._m
        self._ring[k], self._cur = self._cur, self._ring[k]
        self._odo[k] = odo_m
        self._psi[k] = heading_rad
        self._count += 1
        return True

    def push(self, row: np.ndarray, odo_m: float, heading_rad: float) -> bool:
        """Keep ``row`` (normalised, node-indexed, NaN = not compared) as a history entry at
        odometer ``odo_m`` (m) and heading ``heading_rad`` if the rover moved at least ``step_m``
        since the last entry. True if kept. (It becomes the current frame's row too.)"""
        self._set_current_dense(row)
        return self._keep_current(odo_m, _heading(heading_rad))

    def _sample_plan(self, odo_m: float, heading_rad: float, current: int
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """(entries (S, K), reference distances (S, K), headings (S, K)) for the current
        odometer, entries as rows of ``_rows`` (``current``: the current frame's); None when the
        history does not span the sequence under any scale (``_plan_kernel``)."""
        entries, refs, hdgs, width = _plan_kernel(
            self._odo, self._psi, self._ring, self._count, self._m, float(odo_m),
            float(heading_rad), self._scales, float(self.p.length_m), float(self.p.step_m),
            int(current), int(self._gap_row),
        )
        if width == 0:
            return None
        # contiguous copies: a kernel gets one array layout whatever the width (one signature)
        return (np.ascontiguousarray(entries[:, :width]), np.ascontiguousarray(refs[:, :width]),
                np.ascontiguousarray(hdgs[:, :width]))

    def ready(self, odo_m: float) -> bool:
        """True when the history spans a whole sequence (under at least one scale)."""
        return self._sample_plan(odo_m, 0.0, self._cur) is not None

    def scores_current(
        self, odo_m: float, candidates: np.ndarray, heading_rad: float
    ) -> np.ndarray | None:
        """S_j (6.2) of ``candidates`` (node ids) for the current frame's row (``set_current``),
        which is sample k = 0 and joins the history if the rover moved ``step_m`` since the last
        entry; ``heading_rad`` is the rover's heading now (rad clockwise from north: the walk
        goes the way the rover came). None: the history does not span a sequence yet (no
        decision possible)."""
        psi = _heading(heading_rad)
        current = self._cur
        self._keep_current(odo_m, psi)
        plan = self._sample_plan(odo_m, psi, current)
        if plan is None:
            return None
        entries, ref, hdg = plan
        out = np.full(candidates.shape[0], np.inf)
        _sequence_scores(
            self._rows, entries, ref, hdg, self._walk_scale,
            np.ascontiguousarray(candidates, np.int64), self.nbr,
            self.nbr_len, self.nbr_cos, self.nbr_sin, self.deg, float(self._cos_gate),
            float(self.p.tol_m), float(self.p.gap_penalty), out,
        )
        return out

    def scores(
        self, current: np.ndarray, odo_m: float, candidates: np.ndarray, heading_rad: float
    ) -> np.ndarray | None:
        """``scores_current`` for an already-normalised dense row ``current`` (node-indexed, NaN
        = not compared) as the current frame."""
        self._set_current_dense(current)
        return self.scores_current(odo_m, candidates, heading_rad)


def _heading(heading_rad: float) -> float:
    if not math.isfinite(heading_rad):
        raise ParameterError("heading_rad", heading_rad, "a finite heading (rad)")
    return float(heading_rad)
