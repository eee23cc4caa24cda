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
# The one-state model (no bias estimate): the analytic references below are for it.
ONE_STATE = {"bias_noise_rps": 0.0, "bias_init_sigma_rps": 0.0}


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
    hf = HeadingFilter(**ONE_STATE)
    feed_rates(hf, lambda t: omega, 0.0, 1.0, 50.0)
    hf.correct(0.2, truth(0.2) + 0.05, 1e-3)  # first fix, 0.05 rad off
    feed_rates(hf, lambda t: omega, 1.02, 2.0, 50.0)
    h_before, _, _, _ = hf.estimate(2.0)
    hf.correct(1.7, truth(1.7), 1e-6)
    h_after, _, _, _ = hf.estimate(2.0)
    assert ang_err(h_before, truth(2.0)) == pytest.approx(0.05, abs=1e-9)
    assert ang_err(h_after, truth(2.0)) < 1e-4


def test_variance_grows_linearly_with_time_at_the_gyro_density():
    hf = HeadingFilter(**ONE_STATE, max_propagation_s=10.0, gyro_noise_rps=0.01, history_s=10.0)
    feed_rates(hf, lambda t: 0.1, 0.0, 6.0, 100.0)
    r = 2e-4
    hf.correct(1.0, 0.5, r)
    for tau in (0.0, 0.5, 1.0, 2.5, 4.0):
        _, var, valid, _ = hf.estimate(1.0 + tau)
        assert valid
        assert var == pytest.approx(r + Q_GYRO * tau, rel=1e-9)


def test_variance_without_rate_grows_at_the_no_rate_density():
    # No gyro: the heading is held; max_rate_age_s after the last rate sample the density changes.
    hf = HeadingFilter(**ONE_STATE, no_rate_noise_rps=0.3, gyro_noise_rps=0.01, max_rate_age_s=0.5)
    hf.correct(0.0, 1.0, 1e-4)
    _, var, _, _ = hf.estimate(1.5)
    assert var == pytest.approx(1e-4 + 0.09 * 1.5, rel=1e-9)
    assert hf.propagate_rate(2.0, 0.0)  # rate known from t = 2.0 on
    _, var2, _, _ = hf.estimate(2.5)
    assert var2 == pytest.approx(1e-4 + 0.09 * 2.0 + Q_GYRO * 0.5, rel=1e-9)
    _, var3, _, _ = hf.estimate(3.5)  # held rate expired at 2.5
    assert var3 == pytest.approx(var2 + 0.09 * 1.0, rel=1e-9)


def test_second_fix_gives_the_scalar_kalman_posterior():
    hf = HeadingFilter(**ONE_STATE, gyro_noise_rps=0.01)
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
    hf = HeadingFilter(**ONE_STATE, gyro_noise_rps=0.01)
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
    hf = HeadingFilter(**ONE_STATE, gyro_noise_rps=0.01)
    for t, zi, ri in zip(times, z, r, strict=True):
        hf.correct(t, zi, ri)
    assert hf.counts["fixes_late"] == 1
    mean, var = _batch_posterior(times, z, r, Q_GYRO, 1.0)
    heading, v, _, _ = hf.estimate(1.0)
    assert v >= var * (1 - 1e-9)  # never over-confident
    assert ang_err(heading, mean) < math.sqrt(var)


def test_wrapped_innovation_across_north():
    hf = HeadingFilter(**ONE_STATE, gyro_noise_rps=0.01)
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
    assert not hf.propagate_rate(0.5, 0.2)  # older than the newest rate sample
    assert not hf.propagate_rate(1.0, 0.2)  # same time as the newest
    assert not hf.propagate_rate(math.nan, 0.0)
    hf.correct(0.5, 1.0, 1e-3)
    _, var1, _, _ = hf.estimate(0.5)
    assert hf.correct(0.5, 1.0, 1e-3) == FixOutcome.IGNORED  # exact duplicate
    assert hf.estimate(0.5)[1] == var1
    assert hf.correct(0.6, math.nan, 1e-3) == FixOutcome.IGNORED
    assert hf.correct(0.6, 1.0, 0.0) == FixOutcome.IGNORED
    heading, _, _, _ = hf.estimate(1.0)
    assert ang_err(heading, 1.0 + 0.1 * 0.5) < 1e-9  # the stale 0.2 rad/s never entered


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


# ----------------------------------------------------------------------------- two-state model


def _batch_two_state(times, y, r, q_g, p_b0, q_b, t_query):
    """Posterior mean and variance of the offset c(t_query) = psi - G for the model
    c(t) = a - integral(beta) + W(t): W a Wiener process (q_g), beta = beta0 + B(t) with
    beta0 ~ N(0, p_b0) and B a Wiener process (q_b), observed as y_i = c(t_i) + v_i (var r_i).
    The first observation is the prior on a (a flat prior updated with it). Plain Gaussian
    conditioning over the joint covariance, built from the processes' own covariances:
    Cov(W(s), W(t)) = q_g min(s, t); Cov(int_0^s B, int_0^t B) = q_b (m^2 M / 2 - m^3 / 6)."""
    ts = np.asarray(times, float) - times[0]
    pts = np.append(ts[1:], t_query - times[0])
    n = pts.size
    cov = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            m, big = min(pts[i], pts[j]), max(pts[i], pts[j])
            cov[i, j] = (r[0] + p_b0 * pts[i] * pts[j] + q_g * m
                         + q_b * (m * m * big / 2.0 - m**3 / 6.0))
    k = n - 1
    czz = cov[:k, :k] + np.diag(np.asarray(r[1:], float))
    cbz = cov[k, :k]
    gain = np.linalg.solve(czz, cbz)
    mean = y[0] + gain @ (np.asarray(y[1:], float) - y[0])
    return mean, cov[k, k] - gain @ cbz


def test_two_state_posterior_matches_batch_gaussian_conditioning():
    # A gyro with a 0.04 rad/s bias on a vehicle turning at 0.3 rad/s; fixes of the truth with
    # noise. The filter is a Kalman filter of a linear Gaussian model, so its heading and
    # variance must equal plain conditioning of that model's joint Gaussian.
    rng = np.random.default_rng(3)
    omega, bias, psi0 = 0.3, 0.04, 1.0
    q_g, sb0, sbn = 0.01**2, 0.05, 0.03
    hf = HeadingFilter(gyro_noise_rps=0.01, bias_init_sigma_rps=sb0, bias_noise_rps=sbn,
                       max_propagation_s=3.0)
    feed_rates(hf, lambda t: omega + bias, 0.0, 4.0, 100.0)
    times = np.sort(rng.uniform(0.0, 3.5, 12))
    r = rng.uniform(2e-5, 2e-4, 12)
    z = [psi0 + omega * t + rng.normal(0.0, math.sqrt(ri)) for t, ri in zip(times, r, strict=True)]
    for t, zi, ri in zip(times, z, r, strict=True):
        hf.correct(float(t), float(zi), float(ri))
    assert hf.gyro_trusted
    y = [zi - (omega + bias) * t for zi, t in zip(z, times, strict=True)]  # z - G
    t_q = 3.8
    mean, var = _batch_two_state(times, y, r, q_g, sb0**2, sbn**2, t_q)
    heading, v, valid, _ = hf.estimate(t_q)
    assert valid
    assert ang_err(heading, (omega + bias) * t_q + mean) < 1e-9
    assert v == pytest.approx(var, rel=1e-6)


def test_bias_is_learnt_and_taken_off_the_reported_rate():
    rng = np.random.default_rng(5)
    omega, bias = -0.2, 0.06
    hf = HeadingFilter()
    truth = lambda t: 2.0 + omega * t  # noqa: E731
    t = 0.0
    for k in range(3000):  # 30 s: rates at 100 Hz, fixes at 10 Hz with 0.5 deg noise
        t = k * 0.01
        hf.propagate_rate(t, omega + bias)
        if k % 10 == 0:
            hf.correct(t, truth(t) + rng.normal(0.0, math.radians(0.5)), math.radians(0.5) ** 2)
    st = hf.state()
    assert st.gyro_trusted and st.distrust_reason == ""
    assert abs(st.bias_rps - bias) < 3.0 * st.bias_sigma_rps
    assert st.bias_sigma_rps < 0.03  # the steady state of bias_noise_rps = 0.03 at 10 Hz
    assert hf.yaw_rate(t) == pytest.approx(omega, abs=3.0 * st.bias_sigma_rps)
    heading, var, valid, _ = hf.estimate(t + 0.05)
    assert valid and ang_err(heading, truth(t + 0.05)) < 3.0 * math.sqrt(var)


def _sky_and_gyro(hf: HeadingFilter, t0: float, t1: float, rate, truth, fix_noise_deg=0.5,
                  seed=0, on_estimate=None) -> None:
    """Rates rate(t) at 50 Hz, fixes of truth(t) at 10 Hz, and estimates at 50 Hz (offset by
    4 ms) passed to on_estimate(t, heading, var, valid)."""
    rng = np.random.default_rng(seed)
    for k in range(round(t0 * 50), round(t1 * 50)):
        t = k / 50.0
        hf.propagate_rate(t, rate(t))
        if k % 5 == 0:
            hf.correct(t, truth(t) + rng.normal(0.0, math.radians(fix_noise_deg)),
                       math.radians(fix_noise_deg) ** 2)
        if on_estimate is not None:
            on_estimate(t + 0.004, *hf.estimate(t + 0.004)[:3])


def test_spoofed_rate_is_distrusted_and_the_output_stays_honest():
    omega = 0.25
    truth = lambda t: 1.0 + omega * t  # noqa: E731
    hf = HeadingFilter()
    _sky_and_gyro(hf, 0.0, 10.0, lambda t: omega, truth)
    assert hf.gyro_trusted
    errors = []

    def check(t, h, var, valid):
        if valid:
            errors.append(ang_err(h, truth(t)) / math.sqrt(var))

    # from t = 10 s the attitude source reports 2 rad/s more than the vehicle turns
    _sky_and_gyro(hf, 10.0, 30.0, lambda t: omega + 2.0, truth, on_estimate=check)
    st = hf.state()
    assert not st.gyro_trusted and st.distrust_reason in ("disagrees_with_sky",
                                                          "implausible_rate")
    assert 10.0 <= st.distrusted_since <= 10.2  # the first fix after the onset, or the step
    assert math.isnan(hf.yaw_rate(30.0))
    assert len(errors) > 900
    assert np.mean(np.array(errors) <= 3.0) >= 0.99
    # the gyro never agrees again: it is not trusted again
    assert st.distrust_events == 1


def test_rate_faster_than_any_vehicle_is_dropped_and_distrusts():
    hf = HeadingFilter(max_rate_rps=5.0)
    assert hf.propagate_rate(0.0, 0.1)
    hf.correct(0.0, 1.0, 1e-4)
    assert not hf.propagate_rate(0.02, 30.0)
    assert hf.counts["rates_implausible"] == 1
    st = hf.state()
    assert not st.gyro_trusted and st.distrust_reason == "implausible_rate"
    heading, _, valid, _ = hf.estimate(0.05)
    assert valid and ang_err(heading, 1.0) < 1e-12  # the sky's heading, held


def test_rate_step_no_vehicle_makes_distrusts_but_a_smooth_turn_does_not():
    hf = HeadingFilter(max_yaw_accel_rps2=50.0)
    for k in range(50):  # 0 -> 0.9 rad/s in 1 s: 0.9 rad/s^2, a fast but plausible turn-in
        assert hf.propagate_rate(k * 0.02, 0.9 * k / 49)
    assert hf.gyro_trusted and hf.counts["rates_implausible"] == 0
    hf.propagate_rate(1.0, 0.9 + 1.5)  # +1.5 rad/s within 20 ms: 75 rad/s^2, more than 50
    assert not hf.gyro_trusted and hf.state().distrust_reason == "implausible_rate"


def test_gyro_is_trusted_again_after_agreeing_and_later_faults_need_longer():
    omega = 0.1
    truth = lambda t: 3.0 + omega * t  # noqa: E731
    hf = HeadingFilter(retrust_s=5.0, retrust_memory_s=60.0)
    _sky_and_gyro(hf, 0.0, 5.0, lambda t: omega, truth)
    _sky_and_gyro(hf, 5.0, 6.0, lambda t: omega + 0.6, truth)  # a fault for 1 s
    assert not hf.gyro_trusted
    t_back = []

    def watch(t, *_):
        if hf.gyro_trusted and not t_back:
            t_back.append(t)

    _sky_and_gyro(hf, 6.0, 20.0, lambda t: omega, truth, on_estimate=watch)
    assert hf.gyro_trusted and hf.counts["gyro_retrusted"] == 1
    assert 11.0 <= t_back[0] <= 14.0  # >= 5 s of agreement once the bias is re-learnt
    # a second fault soon after: the agreement needed doubles to 10 s
    _sky_and_gyro(hf, 20.0, 21.0, lambda t: omega - 0.6, truth)
    assert not hf.gyro_trusted
    _sky_and_gyro(hf, 21.0, 29.0, lambda t: omega, truth)
    assert not hf.gyro_trusted
    _sky_and_gyro(hf, 29.0, 40.0, lambda t: omega, truth)
    assert hf.gyro_trusted and hf.state().distrust_events == 2


def test_a_sky_outlier_makes_the_output_cover_both_then_the_next_fixes_restore_it():
    omega = 0.0
    hf = HeadingFilter()
    _sky_and_gyro(hf, 0.0, 5.0, lambda t: omega, lambda t: 2.0, fix_noise_deg=0.3)
    h_gyro, _, _, _ = hf.estimate(5.0)
    glint = 2.0 + math.radians(20.0)
    hf.correct(5.0, glint, math.radians(0.3) ** 2)  # a confident, wrong fix
    heading, var, valid, _ = hf.estimate(5.0)
    assert valid and not hf.gyro_trusted
    assert ang_err(heading, glint) < math.radians(1.0)  # the sky wins ...
    assert ang_err(heading, h_gyro) <= 2.0 * math.sqrt(var) + 1e-12  # ... but not confidently
    _sky_and_gyro(hf, 5.1, 6.0, lambda t: omega, lambda t: 2.0, fix_noise_deg=0.3)
    heading, var, valid, _ = hf.estimate(6.0)
    assert valid and ang_err(heading, 2.0) < 3.0 * math.sqrt(var)
    assert math.sqrt(var) < math.radians(10.0)


def test_a_bias_beyond_the_plausible_keeps_the_gyro_distrusted():
    omega = 0.2
    truth = lambda t: 1.0 + omega * t  # noqa: E731
    hf = HeadingFilter(max_bias_rps=0.15)
    _sky_and_gyro(hf, 0.0, 60.0, lambda t: omega + 0.4, truth)
    st = hf.state()
    assert not st.gyro_trusted
    assert st.bias_rps == pytest.approx(0.4, abs=0.05)  # learnt, and judged implausible
    assert hf.counts["gyro_retrusted"] == 0


def test_restart_keeps_the_gyro_bias_and_trust():
    hf = HeadingFilter()
    _sky_and_gyro(hf, 0.0, 20.0, lambda t: 0.05, lambda t: 1.0)
    before = hf.state()
    hf.restart()
    after = hf.state()
    assert not after.has_fix and after.reset_counter == before.reset_counter + 1
    assert after.bias_rps == before.bias_rps and after.gyro_trusted


def test_an_attitude_outage_while_turning_does_not_distrust_the_gyro():
    """The attitude stream stops for 8 s while the rover turns (an autopilot link loss): the
    held heading lags the sky, but a gyro that said nothing is not a gyro that disagrees. When the
    rates resume the gyro is still trusted and the output follows the sky throughout."""
    omega = 0.3
    truth = lambda t: 0.5 + omega * t  # noqa: E731
    hf = HeadingFilter()
    _sky_and_gyro(hf, 0.0, 10.0, lambda t: omega, truth)
    assert hf.gyro_trusted
    errors = []

    def check(t, h, var, valid):
        if valid:
            errors.append(ang_err(h, truth(t)) / math.sqrt(var))

    rng = np.random.default_rng(3)
    for k in range(500, 900):  # 10 s .. 18 s: sky fixes only, no rate samples
        t = k / 50.0
        if k % 5 == 0:
            hf.correct(t, truth(t) + rng.normal(0.0, math.radians(0.5)), math.radians(0.5) ** 2)
        check(t + 0.004, *hf.estimate(t + 0.004)[:3])
        assert hf.gyro_trusted, f"distrusted at {t:.2f} s ({hf.state().distrust_reason})"
    _sky_and_gyro(hf, 18.0, 25.0, lambda t: omega, truth, on_estimate=check)
    assert hf.gyro_trusted and hf.state().distrust_events == 0
    assert np.mean(np.array(errors) <= 3.0) >= 0.99


# --------------------------------------------------------------------------- a second source


def _genuine_and_forged(hf: HeadingFilter, t0: float, t1: float, omega: float, forged: float,
                        truth, on_estimate) -> None:
    """The genuine rate omega at 20 Hz, a forger's ``forged`` at 100 Hz interleaved with it (the
    same stream, as ATTITUDE from the autopilot's address arrives), fixes of truth(t) at 10 Hz
    with an honest 0.3 deg noise, estimates at 50 Hz."""
    rng = np.random.default_rng(5)
    events = [(k / 20.0, "genuine") for k in range(round(t0 * 20), round(t1 * 20))]
    events += [(k / 100.0 + 0.0037, "forged") for k in range(round(t0 * 100), round(t1 * 100))]
    events += [(k / 10.0 + 0.002, "fix") for k in range(round(t0 * 10), round(t1 * 10))]
    events += [(k / 50.0 + 0.004, "estimate") for k in range(round(t0 * 50), round(t1 * 50))]
    for t, kind in sorted(events):
        if kind == "genuine":
            hf.propagate_rate(t, omega)
        elif kind == "forged":
            hf.propagate_rate(t, forged)
        elif kind == "fix":
            hf.correct(t, truth(t) + rng.normal(0.0, math.radians(0.3)), math.radians(0.3) ** 2)
        else:
            on_estimate(t, *hf.estimate(t)[:3])


@pytest.mark.parametrize("forged", [0.0, 0.6, 0.8])
def test_a_second_rate_source_interleaved_is_distrusted_at_once_and_never_confidently_wrong(
        forged):
    """A forger's rate within the per-sample step check of the truth (|forged - true| < 1 rad/s)
    interleaved with the genuine samples: the gyro is distrusted within 0.15 s of the onset as
    "inconsistent_rate", and no valid estimate lies outside 3 sigma (before: the first 0.3 s of
    the forgery gave estimates 5 to 7 sigma off, with sigma 0.4 deg)."""
    omega = 0.3
    truth = lambda t: 0.5 + omega * t  # noqa: E731
    hf = HeadingFilter()
    _sky_and_gyro(hf, 0.0, 10.0, lambda t: omega, truth, fix_noise_deg=0.3)
    assert hf.gyro_trusted
    z = []

    def check(t, h, var, valid):
        if valid:
            z.append(ang_err(h, truth(t)) / math.sqrt(var))

    _genuine_and_forged(hf, 10.0, 20.0, omega, forged, truth, check)
    st = hf.state()
    assert not st.gyro_trusted and st.distrust_reason == "inconsistent_rate"
    assert 10.0 <= st.distrusted_since <= 10.15
    assert len(z) > 450 and max(z) <= 3.0, max(z)


def test_a_smooth_turn_and_a_single_kerb_strike_are_not_a_second_source():
    """Rate steps one way (a turn starting at 10 rad/s^2 sampled at 20 Hz) and a single spike and
    back (a kerb strike) neither distrust the gyro nor widen its variance for long."""
    hf = HeadingFilter()
    t, rate = 0.0, 0.0
    hf.correct(0.0, 1.0, 1e-4)
    for k in range(200):
        t = k / 20.0
        if 40 <= k < 44:
            rate += 0.5  # 10 rad/s^2 for 0.2 s, to 2 rad/s
        hf.propagate_rate(t, rate + (1.0 if k == 120 else 0.0))  # one spike of 1 rad/s
    assert hf.gyro_trusted
    assert hf.counts["rate_steps"] == 2  # the spike up and back
    assert hf._step_variance(t) == 0.0  # the widening is over once the window has passed
