"""Tests of the heading propagator against analytic cases (constant and linearly varying yaw rate,
linear variance growth, the scalar Kalman posterior), a batch Gaussian-conditioning reference for
a random walk observed with noise, and a rotation-matrix integration for the Euler yaw rate."""

from __future__ import annotations

import math

import numpy as np
import pytest
from skynav.core.errors import ParameterError
from skynav.drivers.samples import AttitudeSample
from skynav.heading_filter import FixOutcome, HeadingFilter, euler_yaw_rate

TAU = 2.0 * math.pi
Q_GYRO = 0.01**2  # the density used below, squared (rad^2/s)


def ang_err(a: float, b: float) -> float:
    return abs(math.remainder(a - b, TAU))


def feed_rates(hf: HeadingFilter, rate, t0: float, t1: float, hz: float) -> None:
    """Rate samples rate(t) at hz on [t0, t1]."""
    for t in np.arange(t0, t1 + 1e-12, 1.0 / hz):
        assert hf.propagate_rate(float(t), rate(float(t)))


def test_never_valid_before_first_fix_even_with_rates():
    hf = HeadingFilter()
    feed_rates(hf, lambda t: 0.3, 0.0, 1.0, 100.0)
    heading, var, valid, reset = hf.estimate(1.0)
    assert not valid and math.isnan(heading) and var == math.inf and reset == 0


def test_constant_rate_between_fixes_is_integrated_exactly():
    omega, psi0 = 0.37, 5.9  # rad/s, rad (crosses 2*pi during the run)
    truth = lambda t: (psi0 + omega * t) % TAU  # noqa: E731
    hf = HeadingFilter(gyro_noise_rps=0.01)
    feed_rates(hf, lambda t: omega, 0.0, 3.0, 100.0)
    for t_fix in (0.0, 0.8, 1.6):  # fixes exactly on the truth; between them only the gyro
        assert hf.correct(t_fix, truth(t_fix), 1e-4) in (FixOutcome.INITIALISED,
                                                        FixOutcome.ACCEPTED)
    for t in np.linspace(0.0, 3.0, 37):  # between knots, between fixes, and extrapolated a bit
        heading, _, _, _ = hf.estimate(float(t))
        assert 0.0 <= heading < TAU
        assert ang_err(heading, truth(float(t))) < 1e-9


def test_linear_rate_is_integrated_exactly_between_samples():
    # omega(t) = a t  ->  psi(t) = psi0 + a t^2 / 2; the trapezoid rule is exact for a linear rate
    a, psi0 = 0.4, 1.0
    hf = HeadingFilter()
    feed_rates(hf, lambda t: a * t, 0.0, 2.0, 20.0)
    hf.correct(0.0, psi0, 1e-6)
    for t in np.linspace(0.0, 2.0, 23):
        heading, _, _, _ = hf.estimate(float(t))
        assert ang_err(heading, psi0 + 0.5 * a * float(t) ** 2) < 1e-9


def test_late_fix_is_applied_at_its_own_time():
    # The vehicle turns; a fix timestamped 0.3 s ago arrives after newer rate samples. Measured
    # against the truth at its own time it carries no error, so the estimate stays exact.
    omega = -0.5
    truth = lambda t: (2.0 + omega * t) % TAU  # noqa: E731
    hf = HeadingFilter()
    feed_rates(hf, lambda t: omega, 0.0, 1.0, 50.0)
    hf.correct(0.2, truth(0.2) + 0.05, 1e-3)  # first fix, 0.05 rad off
    feed_rates(hf, lambda t: omega, 1.02, 2.0, 50.0)
    h_before, _, _, _ = hf.estimate(2.0)
    hf.correct(1.7, truth(1.7), 1e-6)
    h_after, _, _, _ = hf.estimate(2.0)
    assert ang_err(h_before, truth(2.0)) == pytest.approx(0.05, abs=1e-9)
    assert ang_err(h_after, truth(2.0)) < 1e-4


def test_variance_grows_linearly_with_time_at_the_gyro_density():
    hf = HeadingFilter(max_propagation_s=10.0, gyro_noise_rps=0.01, history_s=10.0)
    feed_rates(hf, lambda t: 0.1, 0.0, 6.0, 100.0)
    r = 2e-4
    hf.correct(1.0, 0.5, r)
    for tau in (0.0, 0.5, 1.0, 2.5, 4.0):
        _, var, valid, _ = hf.estimate(1.0 + tau)
        assert valid
        assert var == pytest.approx(r + Q_GYRO * tau, rel=1e-9)


def test_variance_without_rate_grows_at_the_no_rate_density():
    # No gyro: the heading is held; max_rate_age_s after the last rate sample the density changes.
    hf = HeadingFilter(no_rate_noise_rps=0.3, gyro_noise_rps=0.01, max_rate_age_s=0.5)
    hf.correct(0.0, 1.0, 1e-4)
    _, var, _, _ = hf.estimate(1.5)
    assert var == pytest.approx(1e-4 + 0.09 * 1.5, rel=1e-9)
    assert hf.propagate_rate(2.0, 0.0)  # rate known from t = 2.0 on
    _, var2, _, _ = hf.estimate(2.5)
    assert var2 == pytest.approx(1e-4 + 0.09 * 2.0 + Q_GYRO * 0.5, rel=1e-9)
    _, var3, _, _ = hf.estimate(3.5)  # held rate expired at 2.5
    assert var3 == pytest.approx(var2 + 0.09 * 1.0, rel=1e-9)


def test_second_fix_gives_the_scalar_kalman_posterior():
    hf = HeadingFilter(gyro_noise_rps=0.01)
    feed_rates(hf, lambda t: 0.0, 0.0, 2.0, 100.0)
    r1, r2, dt = 1e-3, 4e-4, 1.5
    hf.correct(0.0, 1.0, r1)
    hf.correct(dt, 1.1, r2)
    p = r1 + Q_GYRO * dt  # prior at the second fix
    k = p / (p + r2)
    heading, var, _, _ = hf.estimate(dt)
    assert heading == pytest.approx(1.0 + k * 0.1, abs=1e-12)
    assert var == pytest.approx((1 - k) * p, rel=1e-12)


def _batch_posterior(times, z, r, q, t_query):
    """Posterior mean and variance of b(t_query) for a Wiener process b (diffusion q, rad^2/s)
    observed as z_i = b(t_i) + v_i (var r_i), with no prior: plain Gaussian conditioning. The
    earliest measurement acts as the prior b(t_0) ~ N(z_0, r_0), which is exactly a flat prior
    updated with it; the others are conditioned on jointly."""
    order = np.argsort(times)
    ts, zs, rs = (np.asarray(a, float)[order] for a in (times, z, r))
    pts = np.append(ts[1:], t_query)
    n = pts.size
    cov = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            cov[i, j] = rs[0] + q * (min(pts[i], pts[j]) - ts[0])
    m = n - 1
    czz = cov[:m, :m] + np.diag(rs[1:])
    cbz = cov[m, :m]
    gain = np.linalg.solve(czz, cbz)
    mean = zs[0] + gain @ (zs[1:] - zs[0])
    var = cov[m, m] - gain @ cbz
    return mean, var


def test_in_order_fixes_match_batch_gaussian_conditioning():
    rng = np.random.default_rng(7)
    times = np.sort(rng.uniform(0.0, 1.9, 8))
    z = 2.0 + rng.normal(0.0, 0.01, 8)
    r = rng.uniform(1e-5, 1e-4, 8)
    hf = HeadingFilter(gyro_noise_rps=0.01)
    feed_rates(hf, lambda t: 0.0, 0.0, 2.0, 100.0)
    for t, zi, ri in zip(times, z, r, strict=True):
        hf.correct(float(t), float(zi), float(ri))
    mean, var = _batch_posterior(times, z, r, Q_GYRO, 1.95)
    heading, v, _, _ = hf.estimate(1.95)
    assert heading == pytest.approx(mean, abs=1e-9)
    assert v == pytest.approx(var, rel=1e-6)


def test_out_of_order_fix_variance_is_conservative_and_mean_close():
    z = [2.0, 2.004, 1.998]
    times = [0.0, 1.0, 0.6]  # the last one arrives late
    r = [1e-4, 1e-4, 1e-4]
    hf = HeadingFilter(gyro_noise_rps=0.01)
    for t, zi, ri in zip(times, z, r, strict=True):
        hf.correct(t, zi, ri)
    assert hf.counts["fixes_late"] == 1
    mean, var = _batch_posterior(times, z, r, Q_GYRO, 1.0)
    heading, v, _, _ = hf.estimate(1.0)
    assert v >= var * (1 - 1e-9)  # never over-confident
    assert ang_err(heading, mean) < math.sqrt(var)


def test_wrapped_innovation_across_north():
    hf = HeadingFilter(gyro_noise_rps=0.01)
    feed_rates(hf, lambda t: 0.0, 0.0, 0.2, 100.0)
    hf.correct(0.0, TAU - 0.01, 1e-4)
    hf.correct(0.1, 0.01, 1e-4)  # 0.02 rad away across north, not 2*pi - 0.02
    heading, _, _, _ = hf.estimate(0.1)
    p = 1e-4 + Q_GYRO * 0.1
    expected = -0.01 + p / (p + 1e-4) * 0.02  # scalar Kalman update on the unwrapped line
    assert ang_err(heading, expected) < 1e-12
    assert hf.counts["fixes_rejected"] == 0


def test_ambiguity_flip_is_rejected_then_accepted_when_persistent():
    omega = 0.2
    truth = lambda t: (1.0 + omega * t) % TAU  # noqa: E731
    hf = HeadingFilter(confirm_count=5, confirm_s=0.5)
    feed_rates(hf, lambda t: omega, 0.0, 4.0, 100.0)
    t = 0.0
    while t < 1.0:  # good fixes at 10 Hz
        assert hf.correct(t, truth(t), 1e-4) != FixOutcome.REJECTED
        t = round(t + 0.1, 10)
    outcomes = []
    while t < 2.0:  # from now on the sensor reports the other root
        outcomes.append((t, hf.correct(t, truth(t) + math.pi, 1e-4)))
        heading, _, _, reset = hf.estimate(t)
        if outcomes[-1][1] == FixOutcome.REJECTED:
            assert ang_err(heading, truth(t)) < 0.01 and reset == 0
        t = round(t + 0.1, 10)
    kinds = [o for _, o in outcomes]
    first = kinds.index(FixOutcome.DISCONTINUITY)
    # rule: >= 5 consistent rejected fixes spanning >= 0.5 s -> the 6th flipped fix (t = 1.5)
    assert kinds[:first] == [FixOutcome.REJECTED] * 5
    assert outcomes[first][0] == pytest.approx(1.5)
    assert all(k == FixOutcome.ACCEPTED for k in kinds[first + 1:])
    heading, _, valid, reset = hf.estimate(1.95)
    assert valid and reset == 1
    assert ang_err(heading, truth(1.95) + math.pi) < 0.01


def test_alternating_roots_never_flip():
    hf = HeadingFilter(confirm_count=3, confirm_s=0.0)
    for i in range(40):
        z = 1.0 + (math.pi if i % 2 else 0.0)
        hf.correct(0.05 * i, z, 1e-4)
    heading, _, _, reset = hf.estimate(2.0)
    assert reset == 0 and ang_err(heading, 1.0) < 1e-3
    assert hf.counts["fixes_rejected"] == 20


def test_validity_times_out_after_max_propagation():
    hf = HeadingFilter(max_propagation_s=2.0)
    feed_rates(hf, lambda t: 0.1, 0.0, 5.0, 50.0)
    hf.correct(1.0, 0.3, 1e-4)
    assert hf.estimate(2.999)[2]
    assert hf.estimate(3.0)[2]
    assert not hf.estimate(3.001)[2]
    assert hf.estimate(3.001)[1] > hf.estimate(1.0)[1]  # still reported, with grown variance
    hf.correct(4.0, 0.6, 1e-4)
    assert hf.estimate(4.5)[2]
    assert hf.reset_counter == 0  # resuming after a timeout is not a discontinuity


def test_duplicates_and_out_of_order_rates_are_ignored():
    hf = HeadingFilter()
    feed_rates(hf, lambda t: 0.1, 0.0, 1.0, 10.0)
    assert not hf.propagate_rate(0.5, 9.0)  # older than the newest rate sample
    assert not hf.propagate_rate(1.0, 9.0)  # same time as the newest
    assert not hf.propagate_rate(math.nan, 0.0)
    hf.correct(0.5, 1.0, 1e-3)
    _, var1, _, _ = hf.estimate(0.5)
    assert hf.correct(0.5, 1.0, 1e-3) == FixOutcome.IGNORED  # exact duplicate
    assert hf.estimate(0.5)[1] == var1
    assert hf.correct(0.6, math.nan, 1e-3) == FixOutcome.IGNORED
    assert hf.correct(0.6, 1.0, 0.0) == FixOutcome.IGNORED
    heading, _, _, _ = hf.estimate(1.0)
    assert ang_err(heading, 1.0 + 0.1 * 0.5) < 1e-9  # the bogus 9 rad/s never entered


def test_backward_clock_jump_restarts_and_steps_reset_counter():
    hf = HeadingFilter(clock_jump_s=10.0)
    feed_rates(hf, lambda t: 0.0, 100.0, 101.0, 10.0)
    hf.correct(101.0, 2.0, 1e-4)
    assert hf.estimate(101.0)[2]
    assert hf.propagate_rate(50.0, 0.0)  # the clock went back 51 s
    assert hf.counts["clock_jumps"] == 1
    heading, _, valid, reset = hf.estimate(50.0)
    assert not valid and math.isnan(heading) and reset == 1
    assert hf.correct(50.1, 2.5, 1e-4) == FixOutcome.INITIALISED
    assert hf.estimate(50.1)[2]


def test_euler_yaw_rate_matches_rotation_matrix_integration():
    # Integrate C_b^n under constant body rates with the exact exponential map, extract the Z-Y-X
    # yaw, and finite-difference it.
    def rot(axis: int, a: float) -> np.ndarray:
        c, s = math.cos(a), math.sin(a)
        m = np.eye(3)
        i, j = [(1, 2), (0, 2), (0, 1)][axis]
        m[i, i] = m[j, j] = c
        m[i, j], m[j, i] = (-s, s) if axis != 1 else (s, -s)
        return m

    def expm_so3(w: np.ndarray) -> np.ndarray:
        th = np.linalg.norm(w)
        k = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]) / th
        return np.eye(3) + math.sin(th) * k + (1 - math.cos(th)) * k @ k

    roll, pitch, yaw = 0.3, -0.25, 1.2
    c0 = rot(2, yaw) @ rot(1, pitch) @ rot(0, roll)
    p, q, r = 0.05, -0.4, 0.7
    h = 1e-6
    c1 = c0 @ expm_so3(np.array([p, q, r]) * h)
    cm = c0 @ expm_so3(-np.array([p, q, r]) * h)
    yaw1, yawm = math.atan2(c1[1, 0], c1[0, 0]), math.atan2(cm[1, 0], cm[0, 0])
    numeric = (yaw1 - yawm) / (2 * h)
    assert euler_yaw_rate(roll, pitch, q, r) == pytest.approx(numeric, rel=1e-6)
    assert math.isnan(euler_yaw_rate(0.0, math.pi / 2, 0.1, 0.1))


def test_propagate_attitude_uses_the_euler_rate():
    hf = HeadingFilter()
    roll, pitch, q, r = 0.2, 0.1, 0.3, 0.5
    for i in range(11):
        hf.propagate_attitude(AttitudeSample(0.1 * i, roll, pitch, math.nan, 0.0, q, r))
    hf.correct(0.0, 1.0, 1e-6)
    expected = 1.0 + (q * math.sin(roll) + r * math.cos(roll)) / math.cos(pitch) * 1.0
    assert ang_err(hf.estimate(1.0)[0], expected) < 1e-9


@pytest.mark.parametrize("kwargs", [
    {"max_propagation_s": 0.0}, {"gyro_noise_rps": -1.0}, {"reject_sigma": math.nan},
    {"confirm_count": 0}, {"history_s": 1.0},
])
def test_bad_parameters_are_rejected(kwargs):
    with pytest.raises(ParameterError):
        HeadingFilter(**kwargs)
