"""The reference SeqSLAM's precision-recall curve in metrics.json, on an analytic case."""

from __future__ import annotations

import numpy as np
from skynav.replay.seqslam import PR_CURVE_POINTS, run_reference, thin_curve


def test_a_query_drive_identical_to_the_map_gives_precision_one_up_to_the_sequence_limit() -> None:
    """Query images equal to the database images: every sequence with ``ds`` frames behind it
    matches its own frame, so precision is 1 all along the curve and the last recall is
    (n - ds + 1) / n (the first ds - 1 queries have no sequence yet and never match)."""
    rng = np.random.default_rng(3)
    n = 40
    images = [rng.random((32, 64)).astype(np.float32) for _ in range(n)]
    unknown = np.full(n, np.nan)  # no heading: the gated variants gate nothing
    out = run_reference(images, images, unknown, unknown, lambda t, j: t == j,
                        np.ones(n, dtype=bool))
    for ds in (10, 20):
        for name in (f"ds{ds}", f"ds{ds}_gate60"):
            figs = out[name]
            assert len(figs["pr_precision"]) == len(figs["pr_recall"]) >= 1
            assert figs["pr_precision"] == [1.0] * len(figs["pr_precision"]), name
            assert figs["pr_recall"][-1] == (n - ds + 1) / n, name
            assert np.all(np.diff(figs["pr_recall"]) > 0)  # from the most certain match down
            assert figs["recall_at_p100"] == figs["pr_recall"][-1]


def test_thinning_keeps_the_ends_and_at_most_the_limit() -> None:
    prec, rec = np.linspace(1.0, 0.5, 1001), np.linspace(0.0, 1.0, 1001)
    p, r = thin_curve(prec, rec)
    assert len(p) == len(r) == PR_CURVE_POINTS
    assert (p[0], r[0], p[-1], r[-1]) == (1.0, 0.0, 0.5, 1.0)
    p, r = thin_curve(prec[:5], rec[:5])  # short curves stay whole
    assert r == rec[:5].tolist()
