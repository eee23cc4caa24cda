"""A plain reference SeqSLAM (Milford & Wyeth, ICRA 2012), online, for comparison with the core.

This is the published method as OpenSeqSLAM implements it (its default parameters), made causal:

* images downsampled to 64 x 32 and patch-normalised in non-overlapping 8 x 8 blocks
  (``descriptors.block_patch_normalize``); the difference matrix D[i, t] is the mean absolute
  difference between database image i (the first session) and query image t (the second);
* local contrast enhancement along the database axis, window R = 10:
  D^[i, t] = (D[i, t] - mean(D[i-5 .. i+5, t])) / std(D[i-5 .. i+5, t]);
* the sequence ending at query t (the last ``ds`` query frames: causal) is scored along straight
  lines of the difference matrix, database index j - v k for query t - k, for every end j and
  every velocity v in 0.8, 0.9 .. 1.2 (the constant-speed assumption); the best end is the match;
* the match's score is its margin over the best end outside R_window = 10 frames of it (lower is
  more certain): SeqSLAM's uniqueness test, as a difference so that it does not depend on the
  sign of contrast-enhanced values;
* optional heading gate: database frames whose heading differs from the query's by more than
  ``gate_deg`` do not match (their D^ is set to the matrix maximum).

Pure numpy; it is the evaluation's anchor, not part of the navigator.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from ..core.descriptors import block_patch_normalize, downsample
from .metrics import recall_at_precision, score_pr_curve

VELOCITIES = (0.8, 0.9, 1.0, 1.1, 1.2)
#: At most this many points of each variant's precision-recall curve go into metrics.json.
PR_CURVE_POINTS = 400


def descriptors(images: Sequence[np.ndarray | None], width: int = 64, height: int = 32,
                patch: int = 8) -> np.ndarray:
    """(N, height * width) float32 SeqSLAM descriptors; a missing image gives zeros."""
    out = np.zeros((len(images), height * width), np.float32)
    for i, img in enumerate(images):
        if img is not None:
            out[i] = block_patch_normalize(downsample(img, height, width), patch).ravel()
    return out


def difference_matrix(db: np.ndarray, query: np.ndarray) -> np.ndarray:
    """D (n_db, n_q): mean absolute difference of every database and query descriptor."""
    d = np.empty((db.shape[0], query.shape[0]), np.float32)
    for i in range(db.shape[0]):
        d[i] = np.abs(query - db[i]).mean(axis=1)
    return d


def contrast_enhance(d: np.ndarray, r: int = 10) -> np.ndarray:
    """Local contrast enhancement along the database axis (window r, sample std)."""
    n = d.shape[0]
    out = np.empty_like(d, dtype=np.float64)
    for i in range(n):
        a, b = max(0, i - r // 2), min(n, i + r // 2 + 1)
        v = d[a:b].astype(np.float64)
        sd = v.std(axis=0, ddof=1) if b - a > 1 else np.ones(d.shape[1])
        out[i] = (d[i] - v.mean(axis=0)) / np.maximum(sd, 1e-12)
    return out


def causal_matches(dd: np.ndarray, ds: int, velocities: Sequence[float] = VELOCITIES,
                   r_window: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """(best database index (n_q,), margin score (n_q,)) of the sequence ending at each query.

    Queries with fewer than ``ds`` frames behind them get index -1 and score +inf.
    """
    n_db, n_q = dd.shape
    best = np.full(n_q, -1, np.int64)
    score = np.full(n_q, np.inf)
    steps = np.arange(ds)
    ends = np.arange(n_db)
    for t in range(ds - 1, n_q):
        cols = t - steps
        tot = np.full(n_db, np.inf)
        for v in velocities:
            idx = np.rint(ends[:, None] - v * steps[None, :]).astype(np.int64)
            ok = idx[:, -1] >= 0
            s = dd[np.clip(idx, 0, n_db - 1), cols[None, :]].mean(axis=1)
            tot = np.minimum(tot, np.where(ok, s, np.inf))
        j = int(np.argmin(tot))
        if not math.isfinite(tot[j]):
            continue
        outside = np.abs(ends - j) > r_window
        m2 = float(np.min(tot[outside])) if outside.any() else math.inf
        best[t] = j
        score[t] = float(tot[j]) - m2
    return best, score


def heading_gate(dd: np.ndarray, db_heading: np.ndarray, q_heading: np.ndarray,
                 gate_deg: float) -> np.ndarray:
    """``dd`` with database/query pairs more than ``gate_deg`` apart set to the maximum
    (headings in rad; NaN = unknown, never gated)."""
    diff = np.abs((db_heading[:, None] - q_heading[None, :] + np.pi) % (2 * np.pi) - np.pi)
    bad = diff >= math.radians(gate_deg)
    bad &= np.isfinite(diff)
    return np.where(bad, np.nanmax(dd), dd)


def thin_curve(prec: np.ndarray, rec: np.ndarray, n: int = PR_CURVE_POINTS
               ) -> tuple[list[float], list[float]]:
    """At most ``n`` evenly spaced points of a PR curve, the first and last kept (the same
    thinning as the navigator's curve in image_replay, which imports this module)."""
    if prec.size > n:
        keep = np.unique(np.linspace(0, prec.size - 1, n).round().astype(int))
        prec, rec = prec[keep], rec[keep]
    return prec.tolist(), rec.tolist()


def run_reference(db_images: Sequence[np.ndarray | None], q_images: Sequence[np.ndarray | None],
                  db_heading: np.ndarray, q_heading: np.ndarray, correct_fn,
                  evaluated: np.ndarray, lengths: Sequence[int] = (10, 20),
                  gate_deg: float = 60.0) -> dict[str, dict[str, float]]:
    """SeqSLAM on the same frames as the navigator; ``correct_fn(q_index, db_index) -> bool``.

    Returns {"ds10": {...}, "ds10_gate60": {...}, ...} with r1 (top-1 correct over the evaluated
    queries) and recall_at_p100 / _p99 / _p95 (a sweep of the margin score; recall over all
    evaluated queries), and pr_precision / pr_recall: that sweep's curve, from the most certain
    match down, thinned to at most ``PR_CURVE_POINTS`` points (for the report's plot).
    """
    d = difference_matrix(descriptors(db_images), descriptors(q_images))
    dd = contrast_enhance(d)
    ddg = heading_gate(dd, np.asarray(db_heading, float), np.asarray(q_heading, float), gate_deg)
    ev = np.flatnonzero(np.asarray(evaluated, dtype=bool))
    out: dict[str, dict[str, float]] = {}
    for ds in lengths:
        for name, mat in ((f"ds{ds}", dd), (f"ds{ds}_gate{int(gate_deg)}", ddg)):
            best, score = causal_matches(mat, int(ds))
            corr = np.array([best[t] >= 0 and bool(correct_fn(t, int(best[t]))) for t in ev])
            sc = score[ev]
            out[name] = {
                "r1": float(corr.mean()) if corr.size else math.nan,
                "recall_at_p100": recall_at_precision(sc, corr, ev.size, 1.0, False),
                "recall_at_p99": recall_at_precision(sc, corr, ev.size, 0.99, False),
                "recall_at_p95": recall_at_precision(sc, corr, ev.size, 0.95, False),
            }
            _, prec, rec = score_pr_curve(sc, corr, ev.size, higher_is_better=False)
            out[name]["pr_precision"], out[name]["pr_recall"] = thin_curve(prec, rec)
    return out
