"""Heading propagator: gyro-integrated between skylight fixes, corrected at every valid fix, and
never trusting a gyro that disagrees with the sky.

The skylight fix is an absolute measurement of the heading; the gyro is only a propagator between
fixes. Two estimates of the heading run side by side:

* the **gyro track**, a Kalman filter on the state x = [c, beta] (rad, rad/s): the heading is
  psi(t) = G(t) - beta * (T(t) - T_ref) + c (mod 2*pi), where G is the integral of the measured
  Euler yaw rate (the "gyro angle", unwrapped), T the time during which a rate was integrated, and
  beta the gyro's rate bias (measured rate = true rate + beta). Between fixes c is a random walk
  (the rate's white noise, ``gyro_noise_rps``) and beta a slower random walk
  (``bias_noise_rps``); every fix is a Kalman update with the wrapped innovation;
* the **sky track**, the same filter without the gyro: the heading is held between fixes and its
  variance grows by ``no_rate_noise_rps**2 * dt``, an honest bound for a vehicle turning unseen.

While the gyro is *trusted*, the output is the gyro track, and the sky track is kept equal to it
at every fix. The gyro becomes *distrusted* (:attr:`HeadingFilter.gyro_trusted` False, reason in
:attr:`HeadingFilterState.distrust_reason`; the daemon raises ``Degraded.GYRO_DISTRUSTED``) when

* a fix falls outside the gyro track's gate (``nu**2 > reject_sigma**2 * S``) by less than
  ``flip_rad`` ("disagrees_with_sky"): the sky wins. The fix is applied to the sky track, whose
  variance is raised to at least ``(nu / 2)**2``, so the gyro's heading stays within two sigma of
  the output: whichever of the two was wrong, the output is not confidently wrong;
* the normalised innovations x of the accepted fixes drift one way (a two-sided CUSUM,
  S+ = max(0, S+ + x - ``cusum_k``), S- likewise, beyond ``cusum_h``: a bias that builds up
  faster than the bias model follows) or those of the last ``window_fixes`` are jointly too large
  (mean x**2 above ``window_chi2``: a noisy rate) ("disagrees_with_sky");
* a rate sample differs from the previous one by more than ``max_yaw_accel_rps2`` times their
  interval ("implausible_rate": a step no vehicle makes; the onset of a spoof);
* a rate sample is faster than ``max_rate_rps`` ("implausible_rate": no vehicle turns that fast;
  the sample is dropped);
* the rate stream *chatters*: ``chatter_reversals`` steps within ``chatter_window_s``, each larger
  than a plausible change (``rate_jitter_rps`` plus ``chatter_accel_rps2`` times the interval) and
  each in the opposite direction to the one before ("inconsistent_rate"). No vehicle's yaw rate
  jumps back and forth like that; two sources interleaved on one stream do (a forger sending
  ATTITUDE from the autopilot's address between the genuine samples, with a rate within the
  per-sample step check of the truth). Before the count is reached, and for any single such step,
  the heading's variance grows faster (below), so that the first tenths of a second of a forgery
  are not confidently wrong;
* the estimated bias exceeds ``max_bias_rps`` ("bias_too_large").

While distrusted, the output is the sky track (valid within ``max_propagation_s`` of a fix, with a
variance that grows between fixes) and the yaw rate is not reported. The gyro track keeps running
on the same fixes, re-anchored to the sky whenever it disagrees, with its bias variance inflated
to what the disagreement implies, so that it re-learns the bias. The gyro is trusted again when the
gyro track has agreed with every fix for ``retrust_s`` seconds (doubled for every distrust that
follows a re-trust by less than ``retrust_memory_s``, up to 16x) and its bias is known
(sigma <= ``bias_trust_sigma_rps``) and plausible (|beta| <= ``max_bias_rps``).

The offset form (state relative to G rather than to psi) lets a fix be applied at its own
measurement time however the fix and the rate samples interleave: G(t) and T(t) are functions of
time that any fix can read, in the past as well as the present.

Model and noise parameters (units; defaults and why)
-----------------------------------------------------
* ``gyro_noise_rps`` (rad/s/sqrt(Hz), default 0.01): white noise of the Euler yaw rate, an angle
  random walk; c's variance grows by its square times dt (rad^2). It over-bounds a MEMS gyro's
  white noise (~0.001) on purpose, to cover the error of integrating a rate sampled at 20-50 Hz on
  a turning vehicle and the autopilot's own filtering.
* ``bias_noise_rps`` (rad/s/sqrt(s), default 0.03): random walk of the bias; beta's variance
  grows by its square times dt (rad^2/s^2). Far more than a gyro's thermal drift (~1e-4) on
  purpose: a bias that steps (a recalibration, a fault, a spoof) must be followed within a few
  fixes, and the heading's variance must cover the lag meanwhile. Measured with
  ``benchmarks/gyro_faults.py``: 0.002 left a 0.05 rad/s step outside 3 sigma for most of the
  fault; 0.03 keeps >= 99 % of valid estimates within 3 sigma for steps up to 0.1 rad/s, for a
  median sigma of 1.5 deg instead of 0.9 deg with the skylight compass's own variances.
* ``bias_init_sigma_rps`` (rad/s, default 0.05): the bias is unknown at the first fix; 3 sigma
  covers 0.15 rad/s (8.6 deg/s), far beyond a calibrated autopilot gyro.
* ``max_bias_rps`` (rad/s, default 0.15): a larger estimated bias is not a gyro error but a fault.

The exact discrete process noise of this model over an interval of integrated gyro time D (wall
time dt) is Q = [[q_g D + q_b D^3/3, -q_b D^2/2], [-q_b D^2/2, q_b dt]].

Reversing rate steps widen the variance: once the last ``chatter_window_s`` hold a step beyond
the plausible one (as above) and one back, the largest of them, halved, is a rate error u (rad/s)
the stream itself admits (of two values that alternate, either may be the truth); while it
lasts the gyro track's variance grows by
u**2 * 1 s per second on top of ``gyro_noise_rps**2`` (an angle random walk that reaches u * tau
after tau = 1 s, and over-bounds it for the shorter intervals between fixes). Any single step
beyond the plausible also widens the *output* (not the track, whose gate must keep judging the
gyro) by (u * tau)**2 for ``chatter_window_s``, tau the time since the step: the first forged
sample looks like any step, and until the next fixes judge it the heading must admit it.

Rate integration
----------------
Rate samples are instantaneous values; G is integrated with the trapezoidal rule between consecutive
samples (exact for a rate that is linear in time) and extrapolated with the last rate held for at
most ``max_rate_age_s`` after the newest sample. Where no rate is known (before the first sample,
more than ``max_rate_age_s`` after the last one, or in a gap between two samples that is longer than
that) the heading is held, T does not advance, and the variance grows by
``no_rate_noise_rps**2 * dt`` instead.

Which rate: ``propagate_rate`` takes the Euler yaw rate psi_dot (rad/s). Both of skynav's attitude
sources give *body* rates (FRD p, q, r: the local IMU's gyro, and MAVLink ATTITUDE's rollspeed,
pitchspeed, yawspeed, which PX4 and ArduPilot fill with body angular rates), and the body r equals
psi_dot only when level. :meth:`HeadingFilter.propagate_attitude` converts an
:class:`~skynav.drivers.samples.AttitudeSample` with :func:`euler_yaw_rate`:
psi_dot = (q sin(roll) + r cos(roll)) / cos(pitch).

Rejection and discontinuities (the rule behind ``reset_counter``)
-----------------------------------------------------------------
A fix that is more than ``flip_rad`` from the heading (an ambiguity flip: pi away) is rejected by
the track that is the output, and collected as a *candidate* offset (fused by the same update in
offset space, so a turning vehicle does not break the agreement). The sky track rejects, the same
way, any fix outside its own gate. A candidate is accepted as a discontinuity when it is
persistent: at least ``confirm_count`` consecutive rejected fixes, all mutually consistent within
``reject_sigma``, spanning at least ``confirm_s`` seconds. Then the track jumps to the candidate's
offset and variance and ``reset_counter`` steps by one. Any accepted fix discards the candidate (so
fixes that alternate between the two roots never flip the heading); a rejected fix that disagrees
with the candidate replaces it (on the gyro track, that distrusts the gyro: fixes that agree with
neither the gyro nor each other in offset space are what a fast spoofed rate looks like); a
candidate older than ``max_propagation_s`` is dropped. ``reset_counter`` also steps when the filter
restarts after the clock jumped backwards (see below). It never steps on the first fix, nor when
fixes resume after a timeout (the heading is absolute: a fix after an outage is not a frame change),
nor when the gyro becomes distrusted or trusted again (the output's variance covers the change).

Validity, time and robustness
-----------------------------
``estimate(t)`` is valid only after a fix was applied and while |t - t_fix| <= ``max_propagation_s``
(t_fix: the newest fix the output track applied). Timestamps are host monotonic seconds. Rate
samples must arrive in time order; an older or duplicate one is dropped and counted. Fixes may
arrive late: a fix older than the newest applied one (but within ``max_propagation_s`` of it) is
applied as a measurement of the current state with its noise inflated by the process variance over
the gap, which over-states the posterior variance a little and never under-states it. A fix older
than that, or older than the gyro history (``history_s``), is ignored. An exact duplicate fix (same
time, value and variance) is ignored, so it cannot shrink the variance twice. A timestamp more than
``clock_jump_s`` older than the newest one seen means the clock jumped backwards: the filter
restarts (no fix, invalid until the next one) and ``reset_counter`` steps.
"""

from __future__ import annotations

import bisect
import enum
import math
from collections import deque
from dataclasses import dataclass

from skynav.core.errors import ParameterError
from skynav.drivers.samples import AttitudeSample
from skynav.rotations import wrap_2pi, wrap_pi  # plain Python: cheaper here than a numba call

TAU = 2.0 * math.pi
# |cos(pitch)| below this makes the Euler yaw rate meaningless (gimbal lock); such samples are
# dropped. A rover never gets there; 1e-3 is pitch within 0.06 deg of +-90 deg.
_MIN_COS_PITCH = 1e-3
# Gyro angle above which the knots are rebased by a multiple of 2*pi, so that float precision of G
# never degrades on a vehicle that keeps turning the same way (1e4 rad ~ 1600 turns).
_REBASE_G_RAD = 1.0e4
# Shortest integrated-gyro interval (s) used to turn a disagreement into an implied bias.
_MIN_BIAS_INTERVAL_S = 0.05
# Shortest interval (s) over which a change of rate is judged (samples closer than this are
# compared as if this far apart, so that timestamp jitter cannot make a small change look fast).
_MIN_ACCEL_INTERVAL_S = 0.02
# Innovation-variance ratio: EWMA weight per accepted fix, floor, and the cap of one sample (a
# single large innovation must not desensitise the tests for long).
_RHO_ALPHA = 0.03
_RHO_MIN = 0.02
_RHO_CAP = 9.0
# Largest factor by which repeated distrust lengthens the agreement needed to trust again.
_MAX_RETRUST_FACTOR = 16.0
# Correlation time (s) with which an admitted rate error u becomes white noise: u**2 * this.
_STEP_ERROR_CORRELATION_S = 1.0


def euler_yaw_rate(roll: float, pitch: float, q_rps: float, r_rps: float) -> float:
    """Euler yaw rate psi_dot (rad/s) from FRD body rates q (pitch axis) and r (yaw axis), for the
    Z-Y-X attitude (roll, pitch in radians): psi_dot = (q sin(roll) + r cos(roll)) / cos(pitch).
    NaN when cos(pitch) is (nearly) zero."""
    cp = math.cos(pitch)
    if abs(cp) < _MIN_COS_PITCH:
        return math.nan
    return (q_rps * math.sin(roll) + r_rps * math.cos(roll)) / cp


class FixOutcome(enum.Enum):
    """What :meth:`HeadingFilter.correct` did with a fix (for the track that is the output)."""

    INITIALISED = "initialised"  # first fix (or first after a restart)
    ACCEPTED = "accepted"
    REJECTED = "rejected"  # outside the gate; kept as (part of) a candidate discontinuity
    DISCONTINUITY = "discontinuity"  # a persistent candidate was accepted; reset_counter stepped
    IGNORED = "ignored"  # invalid input, exact duplicate, or older than max_propagation_s


@dataclass(frozen=True, slots=True)
class HeadingFilterState:
    """What the health monitor reads from the filter (a snapshot; times are monotonic seconds).

    ``gyro_trusted``: the yaw rate propagates the output; False while the gyro disagrees with the
    sky (``Degraded.GYRO_DISTRUSTED``). ``distrust_reason``: "" when trusted, else
    "disagrees_with_sky", "implausible_rate", "inconsistent_rate" or "bias_too_large".
    ``bias_rps`` and ``bias_sigma_rps``: the gyro track's bias estimate and its standard deviation
    (rad/s).
    ``last_fix_t``: the newest fix applied to the output (-inf before the first).
    """

    has_fix: bool
    last_fix_t: float
    gyro_trusted: bool
    distrust_reason: str
    distrusted_since: float
    bias_rps: float
    bias_sigma_rps: float
    reset_counter: int
    distrust_events: int


class _Candidate:
    """Offset implied by consecutive rejected fixes (offset space at integrated time ``tt``)."""

    __slots__ = ("b", "p", "q_ref", "tt", "t_first", "t_last", "count")

    def __init__(self, b: float, p: float, q_ref: float, tt: float, t: float) -> None:
        self.b, self.p, self.q_ref, self.tt = b, p, q_ref, tt
        self.t_first = self.t_last = t
        self.count = 1


# A fix after an interval in which the gyro integrated less than this share of the time did not
# test the gyro (its rate stream was silent).
_SILENT_GYRO_SHARE = 0.1


class _Track:
    """Kalman filter on [c, beta] in offset space (see the module docstring). The propagator's
    values at a time t are passed in: g (gyro angle, rad), tt (integrated gyro time, s) and q
    (cumulative white-noise variance, rad^2); the sky track passes g = tt = 0."""

    __slots__ = (
        "c", "beta", "p00", "p01", "p11", "t_ref", "tt_ref", "q_ref", "have", "cand", "q_bias",
    )

    def __init__(self, q_bias: float) -> None:
        self.q_bias = q_bias  # rad^2/s^3: bias random-walk density squared
        self.have = False
        self.c = self.beta = 0.0
        self.p00 = self.p01 = self.p11 = 0.0
        self.t_ref = -math.inf
        self.tt_ref = self.q_ref = 0.0
        self.cand: _Candidate | None = None

    def init(self, t: float, tt: float, q: float, c: float, p_c: float, beta: float,
             p_beta: float) -> None:
        self.have = True
        self.c, self.p00, self.p01 = c, p_c, 0.0
        self.beta, self.p11 = beta, p_beta
        self.t_ref, self.tt_ref, self.q_ref = t, tt, q
        self.cand = None

    def predict(self, t: float, tt: float, q: float) -> tuple[float, float, float, float]:
        """(c, P00, P01, P11) at time t (either side of t_ref; variances grow with |dt|)."""
        d = tt - self.tt_ref
        ad = abs(d)
        c = self.c - self.beta * d
        qb = self.q_bias
        p00 = (self.p00 - 2.0 * d * self.p01 + d * d * self.p11 + abs(q - self.q_ref)
               + qb * ad**3 / 3.0)
        p01 = self.p01 - d * self.p11 - math.copysign(qb * d * d / 2.0, d)
        p11 = self.p11 + qb * abs(t - self.t_ref)
        return c, p00, p01, p11

    def innovation(self, t: float, g: float, tt: float, q: float, z: float,
                   r: float) -> tuple[float, float]:
        """(nu, S): wrapped innovation of a fix z (rad) with variance r (rad^2) at time t."""
        c, p00, _, _ = self.predict(t, tt, q)
        return wrap_pi(z - g - c), p00 + r

    def update(self, t: float, g: float, tt: float, q: float, z: float, r: float) -> None:
        """Kalman update with a fix at t >= t_ref, or a late one (t < t_ref: a measurement of the
        current state, its noise inflated by the process noise over the gap)."""
        if t >= self.t_ref:
            c, p00, p01, p11 = self.predict(t, tt, q)
            nu = wrap_pi(z - g - c)
            s = p00 + r
            k0, k1 = p00 / s, p01 / s
            self.c = wrap_pi(c + k0 * nu)
            self.beta += k1 * nu
            self.p00, self.p01, self.p11 = p00 - k0 * p00, p01 - k0 * p01, p11 - k1 * p01
            self.t_ref, self.tt_ref, self.q_ref = t, tt, q
        else:
            # z - g measures c(t) = c - beta * (tt - tt_ref): H = [1, -(tt - tt_ref)]
            h1 = -(tt - self.tt_ref)
            ad = abs(h1)
            r_eff = r + abs(self.q_ref - q) + self.q_bias * ad**3 / 3.0
            ph0 = self.p00 + h1 * self.p01
            ph1 = self.p01 + h1 * self.p11
            s = ph0 + h1 * ph1 + r_eff
            nu = wrap_pi(z - g - (self.c + h1 * self.beta))
            k0, k1 = ph0 / s, ph1 / s
            self.c = wrap_pi(self.c + k0 * nu)
            self.beta += k1 * nu
            self.p00 -= k0 * ph0
            self.p01 -= k0 * ph1
            self.p11 -= k1 * ph1
        self.cand = None

    def heading(self, t: float, g: float, tt: float, q: float) -> tuple[float, float]:
        """(heading rad [0, 2*pi), variance rad^2) at time t."""
        c, p00, _, _ = self.predict(t, tt, q)
        return wrap_2pi(g + c), p00

    def reject(self, t: float, g: float, tt: float, q: float, z: float, r: float,
               gate_sigma: float, confirm_count: int, confirm_s: float,
               max_age_s: float) -> tuple[bool, bool]:
        """Collect a rejected fix as a candidate. Returns (jumped, replaced): the candidate was
        accepted as a discontinuity (the track now follows it), or an existing candidate
        disagreed with this fix and was replaced by it."""
        y = wrap_pi(z - g)
        c = self.cand
        replaced = False
        if c is not None and t - c.t_last > max_age_s:
            c = None
        if c is not None:
            d = tt - c.tt
            dq = abs(q - c.q_ref)
            s = c.p + dq + r
            nu = wrap_pi(y - (c.b - self.beta * d))
            if nu * nu <= gate_sigma**2 * s:
                if t >= c.t_last:
                    p_prior, r_eff = c.p + dq, r
                else:
                    p_prior, r_eff = c.p, r + dq
                k = p_prior / (p_prior + r_eff)
                c.b = wrap_pi(c.b - self.beta * d + k * nu)
                c.tt = tt
                c.p = (1.0 - k) * p_prior
                if t >= c.t_last:
                    c.t_last, c.q_ref = t, q
                c.t_first = min(c.t_first, t)
                c.count += 1
            else:
                c = None
                replaced = True
        if c is None:
            c = _Candidate(y, r, q, tt, t)
        self.cand = c
        if c.count >= confirm_count and c.t_last - c.t_first >= confirm_s:
            self.c = c.b
            self.p00, self.p01 = c.p, 0.0
            self.t_ref, self.tt_ref, self.q_ref = c.t_last, c.tt, c.q_ref
            self.cand = None
            return True, replaced
        return False, replaced


class HeadingFilter:
    """Heading from skylight fixes and a yaw rate that is checked against them (see the module
    docstring for the model and the trust rules).

    Parameters
    ----------
    max_propagation_s : longest time (s) from the newest applied fix for which the estimate is
        valid.
    gyro_noise_rps : rate white-noise density (rad/s/sqrt(Hz)); the heading variance grows by its
        square times dt (rad^2) while a rate is known.
    reject_sigma : gate on the normalised innovation (standard deviations).
    no_rate_noise_rps : noise density (rad/s/sqrt(Hz)) used where no rate is known, and by the
        sky track (no gyro at all).
    max_rate_age_s : how long (s) the last rate is held beyond its sample; also the longest gap
        between two rate samples that is still integrated.
    confirm_count, confirm_s : persistence needed to accept a rejected heading as a discontinuity
        (number of consecutive consistent rejected fixes, and the time they must span, s).
    history_s : how far back (s) the gyro angle is kept for late fixes (>= max_propagation_s).
    clock_jump_s : a timestamp this much older (s) than the newest seen restarts the filter.
    bias_noise_rps : bias random-walk density (rad/s/sqrt(s)); 0 with ``bias_init_sigma_rps`` 0
        gives the one-state filter (no bias estimate).
    bias_init_sigma_rps : bias standard deviation (rad/s) at the first fix.
    max_bias_rps : largest plausible bias (rad/s); beyond it the gyro is distrusted.
    bias_trust_sigma_rps : the bias must be known to this (rad/s) before the gyro is trusted again.
    max_rate_rps : fastest plausible Euler yaw rate (rad/s); a faster sample distrusts the gyro.
    flip_rad : an innovation beyond this (rad) is an ambiguity flip of the fix, not a gyro error.
    retrust_s : agreement (s) needed before a distrusted gyro is trusted again.
    retrust_memory_s : a distrust this soon (s) after a re-trust doubles ``retrust_s``.
    max_yaw_accel_rps2 : largest plausible change of the yaw rate between two samples, per
        second (rad/s^2). A rover rarely exceeds 10 rad/s^2; the default, 50, leaves room for
        vibration and a kerb strike (1 rad/s between two samples at 50 Hz, 2.5 at 20 Hz).
    rate_jitter_rps, chatter_accel_rps2 : a step of the rate between two samples up to
        ``rate_jitter_rps`` plus ``chatter_accel_rps2`` times their interval is plausible (noise,
        vibration, a turn starting); a larger one widens the variance and may be a reversal.
    chatter_reversals, chatter_window_s : this many reversing steps within this window (s)
        distrust the gyro ("inconsistent_rate").
    cusum_k, cusum_h : the CUSUM on normalised innovations (allowance and threshold, sigmas).
    window_fixes, window_chi2 : the chi-square test over the last accepted fixes (count; mean
        normalised innovation squared).
    """

    def __init__(
        self,
        max_propagation_s: float = 2.0,
        gyro_noise_rps: float = 0.01,
        reject_sigma: float = 5.0,
        *,
        no_rate_noise_rps: float = 0.5,
        max_rate_age_s: float = 0.5,
        confirm_count: int = 5,
        confirm_s: float = 0.5,
        history_s: float = 5.0,
        clock_jump_s: float = 10.0,
        bias_noise_rps: float = 0.03,
        bias_init_sigma_rps: float = 0.05,
        max_bias_rps: float = 0.15,
        bias_trust_sigma_rps: float = 0.05,
        max_rate_rps: float = 5.0,
        flip_rad: float = 0.5 * math.pi,
        retrust_s: float = 5.0,
        retrust_memory_s: float = 60.0,
        max_yaw_accel_rps2: float = 50.0,
        rate_jitter_rps: float = 0.05,
        chatter_accel_rps2: float = 10.0,
        chatter_reversals: int = 3,
        chatter_window_s: float = 0.5,
        cusum_k: float = 0.5,
        cusum_h: float = 8.0,
        window_fixes: int = 10,
        window_chi2: float = 3.0,
    ) -> None:
        positive = {
            "max_propagation_s": max_propagation_s, "gyro_noise_rps": gyro_noise_rps,
            "reject_sigma": reject_sigma, "no_rate_noise_rps": no_rate_noise_rps,
            "max_rate_age_s": max_rate_age_s, "clock_jump_s": clock_jump_s,
            "max_bias_rps": max_bias_rps, "bias_trust_sigma_rps": bias_trust_sigma_rps,
            "max_rate_rps": max_rate_rps, "flip_rad": flip_rad, "window_chi2": window_chi2,
            "max_yaw_accel_rps2": max_yaw_accel_rps2, "cusum_h": cusum_h,
            "chatter_window_s": chatter_window_s,
        }
        non_negative = {
            "confirm_s": confirm_s, "bias_noise_rps": bias_noise_rps,
            "bias_init_sigma_rps": bias_init_sigma_rps, "retrust_s": retrust_s,
            "retrust_memory_s": retrust_memory_s, "cusum_k": cusum_k,
            "rate_jitter_rps": rate_jitter_rps, "chatter_accel_rps2": chatter_accel_rps2,
        }
        for name, value in positive.items():
            if not (_is_number(value) and math.isfinite(value) and value > 0):
                raise ParameterError(name, value, "a finite number > 0")
        for name, value in non_negative.items():
            if not (_is_number(value) and math.isfinite(value) and value >= 0):
                raise ParameterError(name, value, "a finite number >= 0")
        for name, value in (("confirm_count", confirm_count), ("window_fixes", window_fixes),
                            ("chatter_reversals", chatter_reversals)):
            if isinstance(value, bool) or not (isinstance(value, int) and value >= 1):
                raise ParameterError(name, value, "an integer >= 1")
        if not (_is_number(history_s) and math.isfinite(history_s)
                and history_s >= max_propagation_s):
            raise ParameterError(
                "history_s", history_s, f">= max_propagation_s ({max_propagation_s})"
            )
        if flip_rad > math.pi:
            raise ParameterError("flip_rad", flip_rad, "(0, pi]")
        self.max_propagation_s = float(max_propagation_s)
        self.q_gyro = float(gyro_noise_rps) ** 2  # rad^2/s
        self.q_none = float(no_rate_noise_rps) ** 2  # rad^2/s
        self.q_bias = float(bias_noise_rps) ** 2  # rad^2/s^3
        self.p_bias0 = float(bias_init_sigma_rps) ** 2  # rad^2/s^2
        self.reject_sigma = float(reject_sigma)
        self.max_rate_age_s = float(max_rate_age_s)
        self.confirm_count = confirm_count
        self.confirm_s = float(confirm_s)
        self.history_s = float(history_s)
        self.clock_jump_s = float(clock_jump_s)
        self.max_bias_rps = float(max_bias_rps)
        self.bias_trust_sigma_rps = float(bias_trust_sigma_rps)
        self.max_rate_rps = float(max_rate_rps)
        self.flip_rad = float(flip_rad)
        self.retrust_s = float(retrust_s)
        self.retrust_memory_s = float(retrust_memory_s)
        self.window_fixes = window_fixes
        self.window_chi2 = float(window_chi2)
        self.max_yaw_accel_rps2 = float(max_yaw_accel_rps2)
        self.cusum_k = float(cusum_k)
        self.cusum_h = float(cusum_h)
        self.rate_jitter_rps = float(rate_jitter_rps)
        self.chatter_accel_rps2 = float(chatter_accel_rps2)
        self.chatter_reversals = chatter_reversals
        self.chatter_window_s = float(chatter_window_s)
        self.reset_counter = 0
        self.counts: dict[str, int] = dict.fromkeys(
            ("fixes_accepted", "fixes_rejected", "discontinuities", "fixes_late", "fixes_stale",
             "fixes_duplicate", "fixes_invalid", "rates", "rates_stale", "rates_invalid",
             "rates_implausible", "rate_steps", "clock_jumps", "gyro_distrusted",
             "gyro_retrusted"),
            0,
        )
        self._restart()

    # ------------------------------------------------------------------ state

    def restart(self) -> None:
        """Forget the heading (invalid until the next fix); ``reset_counter`` steps if there was
        one. For an input known to have been wrong, e.g. after a step of the UTC time. The gyro's
        trust and bias estimate are kept: the gyro was not what went wrong."""
        had_fix = self._have_fix
        self._restart(keep_gyro=True)
        if had_fix:
            self.reset_counter += 1

    def _restart(self, keep_gyro: bool = False) -> None:
        # Knots of the gyro angle: time (s), G (rad, unwrapped), integrated gyro time T (s),
        # cumulative white-noise variance Q (rad^2, only differences matter), rate (rad/s).
        self._kt: list[float] = []
        self._kg: list[float] = []
        self._kT: list[float] = []
        self._kq: list[float] = []
        self._kr: list[float] = []
        # Steps of the rate beyond the plausible (time s, excess rad/s signed), newest last,
        # within chatter_window_s.
        self._steps: deque[tuple[float, float]] = deque()
        bias, p_bias = (self._gyro.beta, self._gyro.p11) if keep_gyro else (0.0, self.p_bias0)
        self._gyro = _Track(self.q_bias)
        self._gyro.beta, self._gyro.p11 = bias, p_bias
        self._sky = _Track(0.0)
        self._have_fix = False
        self._last_fix: tuple[float, float, float] | None = None
        self._t_newest = -math.inf  # newest timestamp seen on any input
        if not keep_gyro:
            self._trusted = True
            self._reason = ""
            self._distrusted_since = math.nan
            self._retrust_factor = 1.0
            self._t_retrusted = -math.inf
            self._distrust_events = 0
            # observed / claimed innovation variance while trusted (EWMA over accepted fixes)
            self._rho = 1.0
        self._streak_t0 = math.nan  # first fix of the current agreement run (distrusted)
        self._streak_n = 0
        self._window: deque[float] = deque(maxlen=self.window_fixes)
        self._cusum_pos = self._cusum_neg = 0.0

    def _check_clock(self, t: float) -> None:
        """Restart on a backward clock jump; track the newest timestamp."""
        if t < self._t_newest - self.clock_jump_s:
            had_fix = self._have_fix
            self._restart()
            self.counts["clock_jumps"] += 1
            if had_fix:
                self.reset_counter += 1
        self._t_newest = max(self._t_newest, t)

    @property
    def has_fix(self) -> bool:
        """True once a fix has been applied (since construction or the last restart)."""
        return self._have_fix

    @property
    def last_fix_t(self) -> float:
        """Monotonic time (s) of the newest fix applied to the output; -inf before the first."""
        return self._out().t_ref if self._have_fix else -math.inf

    @property
    def gyro_trusted(self) -> bool:
        """False while the yaw rate disagrees with the sky (it does not propagate the output)."""
        return self._trusted

    @property
    def gyro_distrusted(self) -> bool:
        return not self._trusted

    def state(self) -> HeadingFilterState:
        """A snapshot for the health monitor and the status topic."""
        return HeadingFilterState(
            has_fix=self._have_fix,
            last_fix_t=self.last_fix_t,
            gyro_trusted=self._trusted,
            distrust_reason=self._reason,
            distrusted_since=self._distrusted_since,
            bias_rps=self._gyro.beta,
            bias_sigma_rps=math.sqrt(max(self._gyro.p11, 0.0)),
            reset_counter=self.reset_counter,
            distrust_events=self._distrust_events,
        )

    def _out(self) -> _Track:
        return self._gyro if self._trusted else self._sky

    # ------------------------------------------------------------------ trust

    def _distrust(self, t: float, reason: str) -> None:
        self._streak_t0, self._streak_n = math.nan, 0
        self._window.clear()
        self._cusum_pos = self._cusum_neg = 0.0
        if not self._trusted:
            return
        self._trusted = False
        self._reason = reason
        self._distrusted_since = t
        self._distrust_events += 1
        self.counts["gyro_distrusted"] += 1
        if t - self._t_retrusted < self.retrust_memory_s:
            self._retrust_factor = min(2.0 * self._retrust_factor, _MAX_RETRUST_FACTOR)
        else:
            self._retrust_factor = 1.0

    def _maybe_retrust(self, t: float) -> None:
        g = self._gyro
        if (
            self._streak_n >= 2
            and t - self._streak_t0 >= self.retrust_s * self._retrust_factor
            and abs(g.beta) <= self.max_bias_rps
        ):
            self._trusted = True
            self._reason = ""
            self._distrusted_since = math.nan
            self._t_retrusted = t
            self._window.clear()
            self._cusum_pos = self._cusum_neg = 0.0
            self.counts["gyro_retrusted"] += 1

    def _rho_eff(self) -> float:
        return min(1.0, max(_RHO_MIN, self._rho))

    def _consistency_fails(self, nu: float, s: float) -> bool:
        """Add a normalised innovation of an accepted fix; True when the innovations drift one
        way (CUSUM) or the last ``window_fixes`` are jointly too large (a building bias or a noisy
        rate that the per-fix gate does not see yet)."""
        x = nu / math.sqrt(s)
        self._cusum_pos = max(0.0, self._cusum_pos + x - self.cusum_k)
        self._cusum_neg = max(0.0, self._cusum_neg - x - self.cusum_k)
        if max(self._cusum_pos, self._cusum_neg) > self.cusum_h:
            return True
        w = self._window
        w.append(x * x)
        return len(w) == self.window_fixes and sum(w) > self.window_chi2 * len(w)

    # ------------------------------------------------------------------ gyro angle

    def _gyro_angle(self, t: float) -> tuple[float, float, float]:
        """(G(t), T(t), Q(t)) at monotonic time t (s): interpolated between knots (trapezoidal
        rule, i.e. a linear rate), extrapolated with the held rate after the newest knot."""
        kt = self._kt
        if not kt:
            return 0.0, 0.0, self.q_none * t
        i = bisect.bisect_right(kt, t) - 1
        if i < 0:  # before the oldest knot kept: no rate information there
            return self._kg[0], self._kT[0], self._kq[0] - self.q_none * (kt[0] - t)
        tau = t - kt[i]
        g, tt, q, r = self._kg[i], self._kT[i], self._kq[i], self._kr[i]
        if i + 1 < len(kt):
            h = kt[i + 1] - kt[i]
            if h <= self.max_rate_age_s:
                slope = (self._kr[i + 1] - r) / h
                return g + r * tau + 0.5 * slope * tau * tau, tt + tau, q + self.q_gyro * tau
        # after the newest knot, or inside a gap: held rate for max_rate_age_s, then unknown
        held = min(tau, self.max_rate_age_s)
        return g + r * held, tt + held, q + self.q_gyro * held + self.q_none * (tau - held)

    def propagate_rate(self, t_mono: float, yaw_rate_rps: float) -> bool:
        """Add a rate sample: Euler yaw rate psi_dot (rad/s, clockwise seen from above) measured at
        monotonic time ``t_mono`` (s). Returns False (and counts it) when the sample is dropped:
        not finite, faster than ``max_rate_rps`` (this also distrusts the gyro), or not newer than
        the previous rate sample."""
        if not (math.isfinite(t_mono) and math.isfinite(yaw_rate_rps)):
            self.counts["rates_invalid"] += 1
            return False
        self._check_clock(t_mono)
        if abs(yaw_rate_rps) > self.max_rate_rps:
            self.counts["rates_implausible"] += 1
            self._distrust(t_mono, "implausible_rate")
            return False
        kt = self._kt
        if kt and t_mono <= kt[-1]:
            self.counts["rates_stale"] += 1
            return False
        if kt and abs(yaw_rate_rps - self._kr[-1]) > self.max_yaw_accel_rps2 * max(
                t_mono - kt[-1], _MIN_ACCEL_INTERVAL_S):
            # kept (the next sample is judged against it), but the gyro is not trusted
            self.counts["rates_implausible"] += 1
            self._distrust(t_mono, "implausible_rate")
        if kt and t_mono - kt[-1] <= self.max_rate_age_s:
            h = t_mono - kt[-1]
            u = self._rate_step(t_mono, yaw_rate_rps - self._kr[-1], h)
            g = self._kg[-1] + 0.5 * (self._kr[-1] + yaw_rate_rps) * h
            tt = self._kT[-1] + h
            q = self._kq[-1] + (self.q_gyro + u * u * _STEP_ERROR_CORRELATION_S) * h
        else:
            g, tt, q = self._gyro_angle(t_mono)
        kt.append(t_mono)
        self._kg.append(g)
        self._kT.append(tt)
        self._kq.append(q)
        self._kr.append(float(yaw_rate_rps))
        self.counts["rates"] += 1
        self._trim(t_mono)
        if abs(g) > _REBASE_G_RAD:
            # psi = G + c mod 2*pi: removing whole turns from every knot changes nothing else.
            shift = TAU * round(g / TAU)
            self._kg = [x - shift for x in self._kg]
        return True

    def _rate_step(self, t: float, step: float, h: float) -> float:
        """Judge the step ``step`` (rad/s) of the rate over ``h`` s: remember it when it exceeds
        the plausible, distrust the gyro on ``chatter_reversals`` reversing steps within
        ``chatter_window_s``. Returns the rate error u (rad/s) the recent steps admit."""
        steps = self._steps
        while steps and t - steps[0][0] > self.chatter_window_s:
            steps.popleft()
        excess = abs(step) - self.rate_jitter_rps - self.chatter_accel_rps2 * h
        if excess > 0.0:
            self.counts["rate_steps"] += 1
            steps.append((t, math.copysign(excess, step)))
            reversals = sum(1 for a, b in zip(steps, list(steps)[1:], strict=False)
                            if (a[1] > 0.0) != (b[1] > 0.0))
            if reversals >= self.chatter_reversals:
                self._distrust(t, "inconsistent_rate")
        if not any((a[1] > 0.0) != (b[1] > 0.0) for a, b in zip(steps, list(steps)[1:],
                                                                  strict=False)):
            return 0.0  # one step, or steps one way: a turn, a kerb; not two sources
        return 0.5 * max(abs(x) for _, x in steps)

    def _step_variance(self, t_now: float) -> float:
        """Output variance (rad^2) for the rate steps of the last ``chatter_window_s``: a step
        beyond the plausible may be the onset of a second source (its first sample looks like
        any single step), so until the sky has judged it the heading admits (u * tau)**2, u half
        the largest excess (rad/s), tau the time since the oldest such step (s)."""
        steps = self._steps
        if not steps or t_now - steps[-1][0] > self.chatter_window_s:
            return 0.0
        u = 0.5 * max(abs(x) for _, x in steps)
        tau = t_now - steps[0][0]
        return (u * tau) ** 2 if tau > 0.0 else 0.0

    def propagate_attitude(self, sample: AttitudeSample) -> bool:
        """Add the rate of an :class:`AttitudeSample` (FRD body rates, rad/s), converted to the
        Euler yaw rate with its roll and pitch (treated as level when they are unknown)."""
        roll = sample.roll if math.isfinite(sample.roll) else 0.0
        pitch = sample.pitch if math.isfinite(sample.pitch) else 0.0
        q = sample.pitch_rate if math.isfinite(sample.pitch_rate) else 0.0
        return self.propagate_rate(sample.t_mono, euler_yaw_rate(roll, pitch, q, sample.yaw_rate))

    def _trim(self, t_newest: float) -> None:
        """Forget knots older than history_s, keeping the one that still bounds the window. Done
        in batches so that the cost per sample stays O(1) amortised."""
        cut = bisect.bisect_left(self._kt, t_newest - self.history_s) - 1
        if cut > 64 and cut > len(self._kt) // 2:
            for lst in (self._kt, self._kg, self._kT, self._kq, self._kr):
                del lst[:cut]

    def yaw_rate(self, t_now: float) -> float:
        """The held Euler yaw rate (rad/s) at ``t_now`` (s), corrected by the estimated bias; NaN
        when no recent rate is known or the gyro is distrusted."""
        if (not self._trusted or not self._kt
                or not 0.0 <= t_now - self._kt[-1] <= self.max_rate_age_s):
            return math.nan
        return self._kr[-1] - self._gyro.beta

    # ------------------------------------------------------------------ fixes

    def correct(self, t_mono: float, heading_rad: float, variance_rad2: float) -> FixOutcome:
        """Apply a skylight fix: absolute heading (radians clockwise from true north, any range)
        with its variance (rad^2, > 0), measured at monotonic time ``t_mono`` (s)."""
        if not (
            math.isfinite(t_mono) and math.isfinite(heading_rad)
            and math.isfinite(variance_rad2) and variance_rad2 > 0.0
        ):
            self.counts["fixes_invalid"] += 1
            return FixOutcome.IGNORED
        self._check_clock(t_mono)
        t = t_mono
        z = wrap_2pi(heading_rad)
        r = float(variance_rad2)
        if self._last_fix == (t, z, r):
            self.counts["fixes_duplicate"] += 1
            return FixOutcome.IGNORED
        g, tt, q = self._gyro_angle(t)
        gyro, sky = self._gyro, self._sky
        if not self._have_fix:
            gyro.init(t, tt, q, wrap_pi(z - g), r, gyro.beta, gyro.p11)
            sky.init(t, 0.0, self.q_none * t, z, r, 0.0, 0.0)
            self._have_fix = True
            self._last_fix = (t, z, r)
            self.counts["fixes_accepted"] += 1
            return FixOutcome.INITIALISED
        t_fix = self._out().t_ref
        if t < t_fix - self.max_propagation_s or t < self._t_newest - self.history_s:
            self.counts["fixes_stale"] += 1
            return FixOutcome.IGNORED
        self._last_fix = (t, z, r)
        if t < t_fix:
            self.counts["fixes_late"] += 1
        nu_g, s_g = gyro.innovation(t, g, tt, q, z, r)
        # the consistency tests use the innovation variance the fixes have shown (never more
        # than they claim): a compass that over-states its variance must not hide a gyro fault
        s_g *= self._rho_eff()
        gyro_agrees = nu_g * nu_g <= self.reject_sigma**2 * s_g
        if self._trusted:
            outcome = self._correct_trusted(t, g, tt, q, z, r, nu_g, s_g, gyro_agrees)
        else:
            outcome = self._correct_distrusted(t, g, tt, q, z, r, gyro_agrees)
        if outcome in (FixOutcome.ACCEPTED, FixOutcome.DISCONTINUITY):
            self.counts["fixes_accepted" if outcome == FixOutcome.ACCEPTED
                        else "discontinuities"] += 1
        else:
            self.counts["fixes_rejected"] += 1
        if self._trusted and abs(self._gyro.beta) > self.max_bias_rps:
            self._distrust(t, "bias_too_large")
        return outcome

    def _sky_q(self, t: float) -> float:
        return self.q_none * t

    def _correct_trusted(self, t: float, g: float, tt: float, q: float, z: float, r: float,
                         nu_g: float, s_g: float, gyro_agrees: bool) -> FixOutcome:
        gyro = self._gyro
        if tt - gyro.tt_ref <= _SILENT_GYRO_SHARE * (t - gyro.t_ref) and abs(nu_g) <= self.flip_rad:
            # hardly any rate was integrated since the gyro track's last fix (the attitude stream
            # stopped): the gyro said nothing, so a disagreement is not its fault and the
            # consistency tests have nothing to judge. The track follows the sky.
            if gyro_agrees:
                gyro.update(t, g, tt, q, z, r)
                self._sync_sky()
                return FixOutcome.ACCEPTED
            outcome = self._sky_correct(t, z, r, math.nan)
            h, p = self._sky.heading(t, 0.0, 0.0, self._sky_q(t))
            gyro.init(t, tt, q, wrap_pi(h - g), p, gyro.beta, gyro.p11)  # the bias is untested
            return outcome
        if gyro_agrees:
            gyro.update(t, g, tt, q, z, r)
            self._sync_sky()
            self._rho += _RHO_ALPHA * (min(nu_g * nu_g / s_g * self._rho_eff(), _RHO_CAP)
                                       - self._rho)
            if self._consistency_fails(nu_g, s_g):
                self._distrust(t, "disagrees_with_sky")
                self._reanchor_gyro(t, g, tt, q, nu_g)
            return FixOutcome.ACCEPTED
        if abs(nu_g) > self.flip_rad:
            # an ambiguity flip of the fix (or a bad sample): the gyro's heading stands
            jumped, replaced = gyro.reject(t, g, tt, q, z, r, self.reject_sigma,
                                           self.confirm_count, self.confirm_s,
                                           self.max_propagation_s)
            if jumped:
                self.reset_counter += 1
                self._sync_sky()
                return FixOutcome.DISCONTINUITY
            if replaced:
                # rejected fixes that agree neither with the gyro nor with each other in the
                # gyro's offset space: the gyro is turning the wrong way, fast
                self._distrust(t, "disagrees_with_sky")
                return self._sky_correct(t, z, r, nu_g)
            return FixOutcome.REJECTED
        # the gyro disagrees with the sky: the sky wins, and the output stays honest about it
        self._distrust(t, "disagrees_with_sky")
        outcome = self._sky_correct(t, z, r, nu_g)
        self._reanchor_gyro(t, g, tt, q, nu_g)
        return outcome

    def _correct_distrusted(self, t: float, g: float, tt: float, q: float, z: float, r: float,
                            gyro_agrees: bool) -> FixOutcome:
        outcome = self._sky_correct(t, z, r, math.nan)
        if outcome == FixOutcome.DISCONTINUITY:
            self.reset_counter += 1
        if outcome not in (FixOutcome.ACCEPTED, FixOutcome.DISCONTINUITY):
            return outcome  # a fix the sky itself rejects says nothing about the gyro
        gyro = self._gyro
        if gyro_agrees:
            gyro.update(t, g, tt, q, z, r)
            if gyro.p11 > self.bias_trust_sigma_rps**2:
                # agreement means little while the bias is still being learnt: the gate is wide
                self._streak_t0, self._streak_n = math.nan, 0
                return outcome
            if self._streak_n == 0:
                self._streak_t0 = t
            self._streak_n += 1
            self._maybe_retrust(t)
        else:
            nu, _ = gyro.innovation(t, g, tt, q, z, r)
            self._reanchor_gyro(t, g, tt, q, nu)
            self._streak_t0, self._streak_n = math.nan, 0
        return outcome

    def _sky_correct(self, t: float, z: float, r: float, nu_gyro: float) -> FixOutcome:
        """Apply a fix to the sky track (its own gate and candidate logic). ``nu_gyro``: how far
        the gyro's heading was from this fix (NaN: not a disagreement); an accepted fix then keeps
        the gyro's heading within two sigma."""
        sky = self._sky
        qs = self._sky_q(t)
        nu, s = sky.innovation(t, 0.0, 0.0, qs, z, r)
        if nu * nu <= self.reject_sigma**2 * s:
            sky.update(t, 0.0, 0.0, qs, z, r)
            if math.isfinite(nu_gyro):
                sky.p00 = max(sky.p00, 0.25 * nu_gyro * nu_gyro)
            return FixOutcome.ACCEPTED
        jumped, _ = sky.reject(t, 0.0, 0.0, qs, z, r, self.reject_sigma, self.confirm_count,
                               self.confirm_s, self.max_propagation_s)
        return FixOutcome.DISCONTINUITY if jumped else FixOutcome.REJECTED

    def _sync_sky(self) -> None:
        """The sky track takes the gyro track's heading and variance at its newest fix."""
        gyro, sky = self._gyro, self._sky
        g_ref, _, _ = self._gyro_angle(gyro.t_ref)
        sky.have = True
        sky.c = wrap_2pi(g_ref + gyro.c)
        sky.p00, sky.p01, sky.p11 = gyro.p00, 0.0, 0.0
        sky.t_ref, sky.tt_ref, sky.q_ref = gyro.t_ref, 0.0, self._sky_q(gyro.t_ref)
        sky.cand = None

    def _reanchor_gyro(self, t: float, g: float, tt: float, q: float, nu: float) -> None:
        """Put the gyro track on the sky track's heading at t, with the bias variance inflated to
        what a disagreement of ``nu`` (rad) over the gyro time since its last fix implies."""
        gyro, sky = self._gyro, self._sky
        h, p = sky.heading(t, 0.0, 0.0, self._sky_q(t))
        d = max(tt - gyro.tt_ref, _MIN_BIAS_INTERVAL_S)
        p_bias = max(gyro.p11, (nu / d) ** 2 + self.max_bias_rps**2)
        gyro.init(t, tt, q, wrap_pi(h - g), p, gyro.beta, p_bias)

    # ------------------------------------------------------------------ output

    def estimate(self, t_now: float) -> tuple[float, float, bool, int]:
        """(heading rad [0, 2*pi) clockwise from true north, variance rad^2, valid, reset_counter)
        propagated to monotonic time ``t_now`` (s). Before the first fix: (nan, inf, False, n)."""
        if not self._have_fix or not math.isfinite(t_now):
            return math.nan, math.inf, False, self.reset_counter
        if self._trusted:
            g, tt, q = self._gyro_angle(t_now)
            heading, variance = self._gyro.heading(t_now, g, tt, q)
            variance += self._step_variance(t_now)
        else:
            heading, variance = self._sky.heading(t_now, 0.0, 0.0, self._sky_q(t_now))
        t_fix = self._out().t_ref
        valid = abs(t_now - t_fix) <= self.max_propagation_s and math.isfinite(variance)
        return heading, variance, valid, self.reset_counter


def _is_number(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)
