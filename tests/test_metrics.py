"""Each metric on a small hand-made case with a known answer."""

import math

import numpy as np
import pytest
from skynav.replay import metrics as m


def test_circular_median_across_the_wrap() -> None:
    a = np.radians([355.0, 358.0, 2.0, 5.0, 180.0])  # one outlier at 180
    # sorted around 0: -5, -2, 2, 5 (+ outlier): the L1 minimiser lies between -2 and 2; on
    # samples: 358 or 2
    med = math.degrees(m.circular_median(a))
    assert min(abs(med - 358.0), abs(med - 2.0)) < 1e-9


def test_precision_recall_hand_case() -> None:
    matched = np.array([1, 1, 1, 0, 0], bool)
    correct = np.array([1, 0, 1, 1, 0], bool)  # the 4th "correct" is not matched: ignored
    pr = m.precision_recall(matched, correct)
    assert pr.precision == pytest.approx(2 / 3)
    assert pr.recall == pytest.approx(2 / 5)
    assert pr.f1 == pytest.approx(2 * (2 / 3) * (2 / 5) / (2 / 3 + 2 / 5))
    none = m.precision_recall(np.zeros(3, bool), np.zeros(3, bool))
    assert math.isnan(none.precision) and none.recall == 0.0


def test_pr_curve_hand_case() -> None:
    d = np.array([0.1, 0.2, 0.3, np.inf])
    ok = np.array([True, False, True, False])
    t, p, r = m.pr_curve(d, ok, thresholds=np.array([0.05, 0.15, 0.25, 0.35]))
    np.testing.assert_allclose(p[1:], [1.0, 0.5, 2 / 3])
    assert math.isnan(p[0])
    np.testing.assert_allclose(r, [0.0, 0.25, 0.25, 0.5])


def test_rigid_alignment_recovers_a_known_transform() -> None:
    rng = np.random.default_rng(0)
    ref = rng.uniform(-100, 100, (50, 2))
    ang = math.radians(33.0)
    rot = np.array([[math.cos(ang), -math.sin(ang)], [math.sin(ang), math.cos(ang)]])
    est = (ref - [5.0, -7.0]) @ rot  # inverse transform of ref
    aligned, _, _ = m.rigid_align_2d(est, ref)
    np.testing.assert_allclose(aligned, ref, atol=1e-9)
    assert m.ate(est, ref, align=True)[0] == pytest.approx(0.0, abs=1e-9)
    assert m.ate(est, ref)[0] > 1.0


def test_ate_hand_case() -> None:
    est = np.array([[0.0, 0.0], [3.0, 4.0], [1.0, 0.0]])
    ref = np.zeros((3, 2))
    rms, med = m.ate(est, ref)
    assert rms == pytest.approx(math.sqrt((0 + 25 + 1) / 3))
    assert med == pytest.approx(1.0)


def test_false_loops_and_heading_errors() -> None:
    assert m.false_loop_fraction(np.array([0.0, 1000.0]), np.array([100.0, 3000.0])) == 0.5
    assert math.isnan(m.false_loop_fraction(np.array([]), np.array([])))
    np.testing.assert_allclose(
        m.heading_errors_deg(np.radians([359.0, 10.0]), np.radians([1.0, 350.0])), [2.0, 20.0]
    )
