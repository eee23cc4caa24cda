"""Sequence matching (6.1)-(6.3): kernels against plain-numpy references, hand-made cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
from skynav.core.errors import ParameterError
from skynav.core.sequence import (
    ALONG_DEG,
    SequenceMatcher,
    SequenceParams,
    _sequence_scores,
    local_contrast,
    place_posterior,
)


def _ref_contrast(row: np.ndarray, window: int) -> np.ndarray:
    half = window // 2
    out = np.full(row.shape, np.nan)
    for i, v in enumerate(row):
        if np.isnan(v):
            continue
        w = row[max(0, i - half): i + half + 1]
        w = w[~np.isnan(w)]
        sd = w.std(ddof=1) if w.size > 1 else 0.0
        out[i] = 0.0 if w.size < 2 or sd <= 1e-12 else (v - w.mean()) / sd
    return out


def test_local_contrast_matches_numpy() -> None:
    rng = np.random.default_rng(0)
    row = rng.normal(1.0, 0.3, 200).astype(np.float32)
    row[rng.choice(200, 40, replace=False)] = np.nan
    np.testing.assert_allclose(local_contrast(row, 10), _ref_contrast(row, 10), atol=1e-5)


Adjacency = dict[int, list[tuple[int, float, float]]]  # node -> [(neighbour, length, bearing)]


def _graph(links: list[tuple[int, int, float, float]]) -> Adjacency:
    """The map's links as an adjacency dict: (a, b, length, bearing a -> b), undirected, a link
    already known kept as it was. Lengths rounded to float32 as the matcher stores them."""
    adj: Adjacency = {}
    for a, b, length, bearing in links:
        if any(nb == b for nb, _, _ in adj.get(a, [])):
            continue
        ln = float(np.float32(length))
        adj.setdefault(a, []).append((b, ln, bearing))
        adj.setdefault(b, []).append((a, ln, bearing + math.pi))
    return adj


def _cos_behind(bearing: float, psi: float) -> float:
    """cos(bearing - (psi + pi)), with the bearing's cosine and sine rounded to float32 as the
    matcher stores them (so that a comparison at the gate falls the same way)."""
    c, s = float(np.float32(math.cos(bearing))), float(np.float32(math.sin(bearing)))
    return c * -math.cos(psi) + s * -math.sin(psi)


def _step(i: int, psi: float, before: float, row: np.ndarray | None, adj: Adjacency,
          gate_deg: float = 60.0) -> tuple[int, float] | None:
    """The link the walk of (6.2) takes from node i, as the docstring specifies it: the one
    pointing most nearly behind the rover (the heading + pi of the sample sought or of the one
    before, within the gate), or another within ALONG_DEG of it, preferring one to a node the
    sample's row (None: a gap) has a value at, then the shortest (angles by acos here, by
    cosines in the kernel). None: no link points behind."""
    options = [(math.degrees(math.acos(min(1.0, max(_cos_behind(bearing, psi),
                                                    _cos_behind(bearing, before))))), nb, ln)
               for nb, ln, bearing in adj.get(i, [])]
    options = [o for o in options if o[0] <= gate_deg]
    if not options:
        return None
    best_angle = min(o[0] for o in options)
    same_road = [o for o in options if o[0] <= min(best_angle + ALONG_DEG, gate_deg)]

    def has_value(o: tuple[float, int, float]) -> bool:
        return row is not None and not np.isnan(row[o[1]])

    _, nb, ln = min(same_road, key=lambda o: (not has_value(o), o[2]))
    return nb, ln


def _walk(j: int, targets: list[float], headings: list[float], adj: Adjacency,
          valued: list[np.ndarray | None], far: float) -> tuple[list[int], list[float]]:
    """The path of the walk of (6.2) from candidate j: sample after sample of the walk scale
    (``targets``, ``headings``, ``valued``: their distances, headings and rows), take the link
    of ``_step`` while it brings the walked length no farther from the sample's distance; the
    next sample goes on from there; after the last, go on with its headings until the walked
    length reaches ``far``. Returns the path's nodes and their walked lengths."""
    i, acc = j, 0.0
    nodes, dist = [j], [0.0]
    for k, target in enumerate(targets):
        while True:
            step = _step(i, headings[k], headings[max(k - 1, 0)], valued[k], adj)
            if step is None or step[1] <= 0 or abs(acc + step[1] - target) > abs(acc - target):
                break
            acc, i = acc + step[1], step[0]
            nodes.append(i)
            dist.append(acc)
    k = len(targets) - 1
    while acc < far:
        step = _step(i, headings[k], headings[max(k - 1, 0)], valued[k], adj)
        if step is None or step[1] <= 0:
            break
        acc, i = acc + step[1], step[0]
        nodes.append(i)
        dist.append(acc)
    return nodes, dist


def _nearest(nodes: list[int], dist: list[float], targets: list[float]
             ) -> list[tuple[int, float]]:
    """Each target's node of the path: the nearest by walked length (ties: the farther one),
    searched forward from the previous target's (targets non-decreasing)."""
    out, q = [], 0
    for t in targets:
        while q + 1 < len(nodes) and abs(dist[q + 1] - t) <= abs(dist[q] - t):
            q += 1
        out.append((nodes[q], abs(dist[q] - t)))
    return out


def _kernel_graph(sm_like: Adjacency, n: int, degree: int = 6):
    """The kernel's arrays of an adjacency dict (a SequenceMatcher builds the same)."""
    nbr = np.full((n, degree), -1, np.int32)
    nlen = np.zeros((n, degree), np.float32)
    ncos = np.zeros((n, degree), np.float32)
    nsin = np.zeros((n, degree), np.float32)
    deg = np.zeros(n, np.int32)
    for i, lst in sm_like.items():
        for t, (nb, ln, bearing) in enumerate(lst[:degree]):
            nbr[i, t], nlen[i, t] = nb, ln
            ncos[i, t], nsin[i, t] = math.cos(bearing), math.sin(bearing)
        deg[i] = min(len(lst), degree)
    return nbr, nlen, ncos, nsin, deg


def _random_graph(rng: np.random.Generator, n: int) -> list[tuple[int, int, float, float]]:
    """A chain going north with random spacings and bends, plus a few cross links (junctions)."""
    links = [(i - 1, i, float(rng.uniform(0.5, 1.5)), float(rng.normal(0.0, 0.3)))
             for i in range(1, n)]
    for _ in range(n // 6):
        a, b = (int(x) for x in rng.choice(n, 2, replace=False))
        if abs(a - b) > 2:
            links.append((a, b, float(rng.uniform(0.5, 1.5)), float(rng.uniform(0, 2 * math.pi))))
    return links


def test_sequence_kernel_matches_a_plain_reference_on_a_graph() -> None:
    rng = np.random.default_rng(4)
    n, m, k_n = 60, 12, 6
    rows = rng.normal(0, 1, (m, n)).astype(np.float32)
    rows[rng.random((m, n)) < 0.1] = np.nan
    adj = _graph(_random_graph(rng, n))
    entries = rng.integers(-2, m, (2, k_n)).astype(np.int64)  # -2 padding, -1 a gap
    ref = np.sort(rng.uniform(0, 6, (2, k_n)), axis=1)
    # headings: mostly up or down the chain, some across it
    hdg = rng.choice([0.0, math.pi, 0.5 * math.pi], (2, k_n)) + rng.normal(0, 0.2, (2, k_n))
    cand = rng.choice(n, 20, replace=False).astype(np.int64)
    tol, pen = 0.4, 1.0
    out = np.zeros(20)
    # the kernel's form of a gap: a row without values
    with_gap = np.vstack([rows, np.full((1, n), np.nan, np.float32)])
    _sequence_scores(with_gap, np.where(entries == -1, m, entries), ref, hdg, 0, cand,
                     *_kernel_graph(adj, n), math.cos(math.radians(60.0)), tol, pen, out)
    kept = [[k for k in range(k_n) if entries[s, k] != -2] for s in range(2)]
    far = max(ref[s, ks[-1]] for s, ks in enumerate(kept) if ks)
    for c, j in enumerate(cand):
        best = math.inf
        w = 0 if kept[0] else 1  # the walk scale (its own samples orient the walk)
        nodes, dist = _walk(int(j), [ref[w, k] for k in kept[w]], [hdg[w, k] for k in kept[w]],
                            adj, [rows[entries[w, k]] if entries[w, k] >= 0 else None
                                  for k in kept[w]], far)
        for s in range(2):
            ks = kept[s]
            walked = _nearest(nodes, dist, [ref[s, k] for k in ks])
            vals = []
            for k, (i, dist_k) in zip(ks, walked, strict=True):
                e = entries[s, k]
                v = pen if e < 0 or dist_k > tol or np.isnan(rows[e, i]) else rows[e, i]
                vals.append(v)
            if vals:
                best = min(best, float(np.mean(vals)))
        assert out[c] == pytest.approx(best, abs=1e-6), c


def test_posterior_matches_a_numpy_reference() -> None:
    rng = np.random.default_rng(9)
    pos = np.column_stack([np.arange(30.0), np.zeros(30), np.zeros(30)])
    cand = np.arange(5, 25, dtype=np.int64)
    s = rng.normal(0, 0.5, cand.size)
    s[7] = -2.0
    tau, pi0, s0, radius = 0.2, 0.5, -0.5, 1.5
    for sigma in (math.inf, 3.0):
        node, conf = place_posterior(s, cand, pos, np.array([14.0, 0, 0]), sigma, tau, pi0,
                                     radius, s0)
        prior = np.ones(cand.size) if math.isinf(sigma) else np.exp(
            -0.5 * ((pos[cand, 0] - 14.0) / sigma) ** 2)
        prior = (1 - pi0) * prior / prior.sum()
        w = prior * np.exp(-s / tau)
        b = int(np.argmax(w))
        total = w.sum() + pi0 * math.exp(-s0 / tau)
        win = np.abs(pos[cand, 0] - pos[cand[b], 0]) <= radius
        assert node == cand[b]
        assert conf == pytest.approx(w[win].sum() / total, rel=1e-9)


def _matcher(step: float = 1.0, length: float = 6.0, scales=(1.0,)) -> SequenceMatcher:
    return SequenceMatcher(SequenceParams(length_m=length, step_m=step, scales=scales,
                                          contrast_window=10, gap_penalty=1.0))


def _chain(sm: SequenceMatcher, n: int, spacing: float) -> None:
    """Nodes 0, 1, ... n - 1 made in that order driving north."""
    for i in range(1, n):
        sm.link(i - 1, i, spacing, 0.0)


def _place_row(n: int, place: float, spacing: float, rng: np.random.Generator) -> np.ndarray:
    """A row whose only strong match is the node at ``place`` metres (chance elsewhere)."""
    row = rng.normal(0.0, 1.0, n).astype(np.float32)
    row[int(round(place / spacing))] = -3.0
    return row


@pytest.mark.parametrize("speed", [0.5, 1.0, 1.7])
def test_a_route_driven_again_at_another_speed_with_a_stop_finds_the_place(speed: float) -> None:
    rng = np.random.default_rng(1)
    n, spacing = 80, 1.0
    sm = _matcher()
    _chain(sm, n, spacing)
    start = 20.0  # the query starts at 20 m of the stored route, unknown to the matcher
    odo, found = 0.0, []
    for t in range(60):
        moving = not 15 <= t < 25  # a stop of 10 frames
        odo += speed * 0.5 if moving else 0.0
        place = start + odo
        if place >= n - 1:
            break
        s = sm.scores(_place_row(n, place, spacing, rng), odo, np.arange(n, dtype=np.int64),
                      0.0)
        if s is not None:
            found.append((int(np.argmin(s)), int(round(place))))
    assert len(found) > 10
    assert all(abs(b - truth) <= 1 for b, truth in found)


def test_a_route_driven_in_reverse_is_found_by_walking_the_chain_forward() -> None:
    """The rover drives south down a route mapped driving north: behind it is the way the map
    was driven, so the walk goes forward along the creation order."""
    rng = np.random.default_rng(2)
    n = 60
    sm = _matcher()
    _chain(sm, n, 1.0)
    odo, hits = 0.0, []
    for _ in range(30):
        odo += 1.0
        place = 50.0 - odo  # driving back down the stored route
        cand = np.arange(n, dtype=np.int64)
        s_rev = sm.scores(_place_row(n, place, 1.0, rng), odo, cand, math.pi)
        if s_rev is None:
            continue
        hits.append(int(np.argmin(s_rev)) == int(round(place)))
    assert len(hits) > 10 and all(hits)


def test_not_ready_until_the_history_spans_a_sequence() -> None:
    sm = _matcher(step=1.0, length=5.0)
    _chain(sm, 10, 1.0)
    row = np.zeros(10, np.float32)
    cand = np.arange(10, dtype=np.int64)
    ready = [sm.scores(row, 0.5 * t, cand, 0.0) is not None for t in range(14)]
    assert ready.index(True) == 9  # 4.5 m travelled: within half a step of the 5 m needed
    # a stop adds nothing to the history
    sm.reset()
    assert all(sm.scores(row, 0.0, cand, 0.0) is None for _ in range(50))


def test_bad_sequence_parameters_name_the_field() -> None:
    with pytest.raises(ParameterError) as e:
        SequenceParams(length_m=5.0, step_m=0.0)
    assert e.value.name == "seq_step_m"
    with pytest.raises(ParameterError):
        place_posterior(np.zeros(1), np.zeros(1), np.zeros((1, 3)), np.zeros(3), 1.0, 0.1, 1.5,
                        1.0)


# ------------------------------------------------------------------------------------------------
# the history over a long drive, against a plain dense reference
# ------------------------------------------------------------------------------------------------


class _DenseHistory:
    """(6.2) as the docstrings specify it, in plain Python: a list of (odometer, dense row)
    entries, the samples built from them per scale, every reference found by ``_walk``."""

    def __init__(self, p: SequenceParams) -> None:
        self.p = p
        self.keep = int(math.ceil(p.length_m * max(p.scales) / p.step_m)) + 3
        self.entries: list[tuple[float, np.ndarray, float]] = []

    def scores(self, row, odo, cand, psi, adj) -> np.ndarray | None:
        p, step = self.p, self.p.step_m
        if not self.entries or odo - self.entries[-1][0] >= step:
            self.entries = (self.entries + [(odo, row.copy(), psi)])[-self.keep:]
        newest_first = self.entries[::-1]
        per_scale: dict[float, list[tuple[np.ndarray | None, float, float]]] = {}
        for s in p.scales:
            span = p.length_m * s
            if odo - newest_first[-1][0] < span - 0.5 * step:
                continue
            samples: list[tuple[np.ndarray | None, float, float]] = [(row, 0.0, psi)]
            last = 0.0
            for t, (o, r, h) in enumerate(newest_first):
                b = odo - o
                if b > span + 0.5 * step:
                    if b - last > 3.0 * step:  # a tunnel reaching past the span: up to the span
                        before = samples[-1][2]
                        g = 1
                        while last + g * step <= span + 1e-9:
                            samples.append((None, (last + g * step) / s, before))
                            g += 1
                    break
                if b <= 0.0 and t == 0:
                    last = b
                    continue
                if b - last > 3.0 * step:  # a tunnel: one penalty per missing step
                    missing = int(math.floor((b - last) / step + 1e-9)) - 1
                    before = samples[-1][2]  # a gap's samples: the heading of the one before
                    samples += [(None, (last + g * step) / s, before)
                                for g in range(1, missing + 1)]
                samples.append((r, b / s, h))
                last = b
            per_scale[s] = samples
        if not per_scale:
            return None
        # the walk is oriented by the samples of the scale nearest 1, or, where the history does
        # not span that one, of the first scale that it spans
        walk = min(p.scales, key=lambda s: abs(s - 1.0))
        if walk not in per_scale:
            walk = next(s for s in p.scales if s in per_scale)
        ws = per_scale[walk]
        far = max(x[-1][1] for x in per_scale.values())
        best = np.full(len(cand), np.inf)
        for c, j in enumerate(cand):
            nodes, dist = _walk(int(j), [x[1] for x in ws], [x[2] for x in ws], adj,
                                [x[0] for x in ws], far)
            for samples in per_scale.values():
                walked = _nearest(nodes, dist, [x[1] for x in samples])
                vals = []
                for (r, _, _), (i, d) in zip(samples, walked, strict=True):
                    ok = r is not None and d <= p.tol_m and not np.isnan(r[i])
                    vals.append(float(r[i]) if ok else p.gap_penalty)
                best[c] = min(best[c], float(np.mean(vals)))
        return best


def test_history_over_a_long_drive_matches_a_dense_reference() -> None:
    """Frames compare random subsets of the map (as the heading and position gates make them),
    the rover stops, creeps (moves less than a step), and goes through tunnels (no history for
    several steps); the matcher reuses and clears its rows all along. Every frame's scores equal
    the plain dense reference, half the frames through the sparse path (``set_current`` from the
    raw distances, normalised by (6.1)) and half through the dense one (``scores``)."""
    rng = np.random.default_rng(31)
    n = 80
    p = SequenceParams(length_m=6.0, step_m=1.0, scales=(0.9, 1.0, 1.1), contrast_window=6,
                       gap_penalty=0.7)
    sm = SequenceMatcher(p, capacity=16)  # grows on the way
    links = _random_graph(rng, n)
    for a, b, length, bearing in links:
        sm.link(a, b, length, bearing)
    adj = _graph(links)
    ref = _DenseHistory(p)
    odo, decided = 0.0, 0
    raw = np.full(n, np.nan, np.float32)
    ids = np.zeros(n, np.int64)
    for t in range(140):
        r = rng.random()
        odo += 0.0 if r < 0.15 else (0.3 if r < 0.3 else (6.0 if r < 0.33 else 1.0))
        compared = np.sort(rng.choice(n, int(rng.integers(0, 40)), replace=False))
        raw[:] = np.nan
        raw[compared] = rng.uniform(0.2, 1.0, compared.size)
        cand = np.sort(rng.choice(n, 25, replace=False)).astype(np.int64)
        psi = float(rng.choice([0.0, math.pi]) + rng.normal(0, 0.3))  # up or down the route
        norm = _ref_contrast(raw.astype(np.float64), p.contrast_window).astype(np.float32)
        want = ref.scores(norm, odo, cand, psi, adj)
        if t % 2:
            ids[: compared.size] = compared
            sm.set_current(raw, ids, compared.size)
            got = sm.scores_current(odo, cand, psi)
        else:
            got = sm.scores(norm, odo, cand, psi)
        assert (got is None) == (want is None), t
        if want is not None:
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-5, err_msg=str(t))
            decided += 1
    assert decided > 80


def test_the_candidate_gate_matches_numpy() -> None:
    """Heading gate forward / reversed, the exclusion of the rover's recent own nodes and of the
    own nodes its odometry rules out (geometry), against the numpy expressions of the model
    (docs/model.md, (6.2) candidates)."""
    from skynav.core.sequence import _gate_candidates

    rng = np.random.default_rng(8)
    n = 500
    pos = np.column_stack([rng.normal(0, 10, (n, 3)), rng.uniform(0, 2 * math.pi, n)])
    session = rng.integers(-1, 3, n)
    node_odo = np.where(session == -1, np.nan, rng.uniform(0, 100, n))
    ids = np.sort(rng.choice(n, 300, replace=False)).astype(np.int64)
    for psi in (0.3, 6.1, math.nan):
        out_c, out_r = np.zeros(n, np.int64), np.zeros(n, np.bool_)
        pred = np.array([3.0, -2.0, 0.5])
        m = _gate_candidates(ids, pos, psi, math.radians(60), session, node_odo, 2, 90.0, 10.0,
                             out_c, out_r, pred, 1.0, 0.1, 2.0)
        keep = np.ones(ids.size, bool)
        rev = np.zeros(ids.size, bool)
        if not math.isnan(psi):
            off = np.abs((psi - pos[ids, 3] + math.pi) % (2 * math.pi) - math.pi)
            fwd, back = off < math.radians(60), (math.pi - off) < math.radians(60)
            keep, rev = fwd | back, back & ~fwd
        with np.errstate(invalid="ignore"):
            recent = (session[ids] == 2) & (90.0 - node_odo[ids] < 10.0)
        keep &= ~recent
        with np.errstate(invalid="ignore"):
            reach = 2.0 * (1.0 + 0.1 * (90.0 - node_odo[ids]))
        far = (session[ids] == 2) & (np.linalg.norm(pos[ids, :3] - pred, axis=1) > reach)
        assert far.sum() > 10 and ((session[ids] == 2) & ~far & ~recent).sum() > 10
        keep &= ~far
        np.testing.assert_array_equal(out_c[:m], ids[keep])
        np.testing.assert_array_equal(out_r[:m], rev[keep])
        assert 0 < m < ids.size


def test_a_tunnel_longer_than_a_sequence_leaves_penalties_not_a_one_frame_sequence() -> None:
    """Just after a tunnel longer than L, the history holds only the current frame within L:
    the missing steps count the gap penalty, so one look-alike frame cannot make a confident
    sequence on its own."""
    p = SequenceParams(length_m=5.0, step_m=1.0, gap_penalty=1.0)
    sm = SequenceMatcher(p)
    _chain(sm, 40, 1.0)
    row = np.zeros(40, np.float32)
    row[30] = -3.0
    cand = np.arange(40, dtype=np.int64)
    for odo in range(8):  # history before the tunnel
        sm.scores(np.zeros(40, np.float32), float(odo), cand, 0.0)
    s = sm.scores(row, 7.0 + 20.0, cand, 0.0)  # 20 m of tunnel: no entry
    assert s is not None
    # six samples (0..5 m): the current frame's -3 and five penalties of 1.0
    assert s[30] == pytest.approx((-3.0 + 5 * 1.0) / 6)
