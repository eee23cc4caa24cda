"""Heading propagator: gyro-integrated between skylight fixes, corrected at every valid fix.

One state, the absolute heading psi (radians clockwise from true north, [0, 2*pi)), kept as

    psi(t) = G(t) + b        (mod 2*pi)

where G is the integral of the measured Euler yaw rate (the "gyro angle", unwrapped) and b the
offset between the gyro angle and true north. Between fixes b is a random walk whose variance grows
by ``gyro_noise_rps**2 * dt`` (rad^2): a rate error that is white noise of density
``gyro_noise_rps`` (rad/s/sqrt(Hz), i.e. an angle random walk in rad/sqrt(s)). Each fix is a scalar
Kalman update of b with the wrapped innovation. This offset form is the same filter as a Kalman
filter on psi with the rate as its control input, but it lets a fix be applied at its own
measurement time however the fix and the rate samples interleave: G(t) is a function of time that
any fix can read, in the past as well as the present.

Rate integration
----------------
Rate samples are instantaneous values; G is integrated with the trapezoidal rule between consecutive
samples (exact for a rate that is linear in time) and extrapolated with the last rate held for at
most ``max_rate_age_s`` after the newest sample. Where no rate is known (before the first sample,
more than ``max_rate_age_s`` after the last one, or in a gap between two samples that is longer than
that) the heading is held and the variance grows by ``no_rate_noise_rps**2 * dt`` instead: an
honest, much larger uncertainty for a vehicle that may be turning unseen.

Which rate: ``propagate_rate`` takes the Euler yaw rate psi_dot (rad/s). Both of skynav's attitude
sources give *body* rates (FRD p, q, r: the local IMU's gyro, and MAVLink ATTITUDE's rollspeed,
pitchspeed, yawspeed, which PX4 and ArduPilot fill with body angular rates), and the body r equals
psi_dot only when level. :meth:`HeadingFilter.propagate_attitude` converts an
:class:`~skynav.drivers.samples.AttitudeSample` with :func:`euler_yaw_rate`:
psi_dot = (q sin(roll) + r cos(roll)) / cos(pitch).

Rejection and discontinuities (the rule behind ``reset_counter``)
-----------------------------------------------------------------
A fix whose wrapped innovation nu exceeds ``reject_sigma`` standard deviations of the innovation
(nu**2 > reject_sigma**2 * (P + R)) is rejected: an ambiguity flip (pi away) or a bad sample must
not pull the heading. Rejected fixes are collected as a *candidate* offset (fused by the same update
in offset space, so a turning vehicle does not break the agreement). The candidate is accepted as a
discontinuity when it is persistent: at least ``confirm_count`` consecutive rejected fixes, all
mutually consistent within ``reject_sigma``, spanning at least ``confirm_s`` seconds. Then the
filter jumps to the candidate's offset and variance and ``reset_counter`` steps by one. Any accepted
fix discards the candidate (so fixes that alternate between the two roots never flip the heading); a
rejected fix that disagrees with the candidate replaces it; a candidate older than
``max_propagation_s`` is dropped. ``reset_counter`` also steps when the filter restarts after the
clock jumped backwards (see below). It never steps on the first fix, nor when fixes resume after a
timeout (the heading is absolute: a fix after an outage is not a frame change).

Validity, time and robustness
-----------------------------
``estimate(t)`` is valid only after a fix was applied and while |t - t_fix| <= ``max_propagation_s``
(t_fix: the newest applied fix). Timestamps are host monotonic seconds. Rate samples must arrive in
time order; an older or duplicate one is dropped and counted. Fixes may arrive late: a fix older
than the newest applied one (but within ``max_propagation_s`` of it) is applied as a measurement of
the current offset with its noise inflated by the process variance over the gap, which over-states
the posterior variance a little and never under-states it. A fix older than that, or older than
the gyro history (``history_s``), is ignored. An exact duplicate fix (same time, value and
variance) is ignored, so it cannot shrink the variance twice. A timestamp more than
``clock_jump_s`` older than the newest one seen means the clock jumped backwards: the filter
restarts (no fix, invalid until the next one) and ``reset_counter`` steps.
"""

from __future__ import annotations

import bisect
import enum
import math

from skynav.core.errors import ParameterError
from skynav.drivers.samples import AttitudeSample

TAU = 2.0 * math.pi
# |cos(pitch)| below this makes the Euler yaw rate meaningless (gimbal lock); such samples are
# dropped. A rover never gets there; 1e-3 is pitch within 0.06 deg of +-90 deg.
_MIN_COS_PITCH = 1e-3
# Gyro angle above which the knots are rebased by a multiple of 2*pi, so that float precision of G
# never degrades on a vehicle that keeps turning the same way (1e4 rad ~ 1600 turns).
_REBASE_G_RAD = 1.0e4


def wrap_pi(a: float) -> float:
    """Wrap an angle difference to (-pi, pi] (radians)."""
    w = a - TAU * math.floor(a / TAU + 0.5)
    return w + TAU if w <= -math.pi else w


def wrap_2pi(a: float) -> float:
    """Wrap a heading to [0, 2*pi) (radians)."""
    w = a - TAU * math.floor(a / TAU)
    return w - TAU if w >= TAU else w


def euler_yaw_rate(roll: float, pitch: float, q_rps: float, r_rps: float) -> float:
    """Euler yaw rate psi_dot (rad/s) from FRD body rates q (pitch axis) and r (yaw axis), for the
    Z-Y-X attitude (roll, pitch in radians): psi_dot = (q sin(roll) + r cos(roll)) / cos(pitch).
    NaN when cos(pitch) is (nearly) zero."""
    cp = math.cos(pitch)
    if abs(cp) < _MIN_COS_PITCH:
        return math.nan
    return (q_rps * math.sin(roll) + r_rps * math.cos(roll)) / cp


class FixOutcome(enum.Enum):
    """What :meth:`HeadingFilter.correct` did with a fix."""

    INITIALISED = "initialised"  # first fix (or first after a restart)
    ACCEPTED = "accepted"
    REJECTED = "rejected"  # outside the gate; kept as (part of) a candidate discontinuity
    DISCONTINUITY = "discontinuity"  # a persistent candidate was accepted; reset_counter stepped
    IGNORED = "ignored"  # invalid input, exact duplicate, or older than max_propagation_s


class _Candidate:
    """Offset implied by consecutive rejected fixes (offset space, radians)."""

    __slots__ = ("b", "p", "q_ref", "t_first", "t_last", "count")

    def __init__(self, b: float, p: float, q_ref: float, t: float) -> None:
        self.b, self.p, self.q_ref = b, p, q_ref
        self.t_first = self.t_last = t
        self.count = 1


class HeadingFilter:
    """One-state heading propagator on the circle (see the module docstring for the model).

    Parameters
    ----------
    max_propagation_s : longest time (s) from the newest applied fix for which the estimate is
        valid.
    gyro_noise_rps : rate noise density (rad/s/sqrt(Hz)); variance grows by its square times dt
        (rad^2) while a rate is known. The default, 0.01, over-bounds a MEMS gyro's white noise on
        purpose, to cover an uncalibrated bias of the order of 0.5 deg/s over ~1 s.
    reject_sigma : gate on the normalised innovation (standard deviations).
    no_rate_noise_rps : noise density (rad/s/sqrt(Hz)) used where no rate is known.
    max_rate_age_s : how long (s) the last rate is held beyond its sample; also the longest gap
        between two rate samples that is still integrated.
    confirm_count, confirm_s : persistence needed to accept a rejected heading as a discontinuity
        (number of consecutive consistent rejected fixes, and the time they must span, s).
    history_s : how far back (s) the gyro angle is kept for late fixes (>= max_propagation_s).
    clock_jump_s : a timestamp this much older (s) than the newest seen restarts the filter.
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
    ) -> None:
        positive = {
            "max_propagation_s": max_propagation_s, "gyro_noise_rps": gyro_noise_rps,
            "reject_sigma": reject_sigma, "no_rate_noise_rps": no_rate_noise_rps,
            "max_rate_age_s": max_rate_age_s, "clock_jump_s": clock_jump_s,
        }
        for name, value in positive.items():
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ParameterError(name, value, "a finite number > 0")
        if not (isinstance(confirm_count, int) and confirm_count >= 1):
            raise ParameterError("confirm_count", confirm_count, "an integer >= 1")
        if not (isinstance(confirm_s, int | float) and math.isfinite(confirm_s) and confirm_s >= 0):
            raise ParameterError("confirm_s", confirm_s, "a finite number >= 0")
        if not (math.isfinite(history_s) and history_s >= max_propagation_s):
            raise ParameterError(
                "history_s", history_s, f">= max_propagation_s ({max_propagation_s})"
            )
        self.max_propagation_s = float(max_propagation_s)
        self.q_gyro = float(gyro_noise_rps) ** 2  # rad^2/s
        self.q_none = float(no_rate_noise_rps) ** 2  # rad^2/s
        self.reject_sigma = float(reject_sigma)
        self.max_rate_age_s = float(max_rate_age_s)
        self.confirm_count = confirm_count
        self.confirm_s = float(confirm_s)
        self.history_s = float(history_s)
        self.clock_jump_s = float(clock_jump_s)
        self.reset_counter = 0
        self.counts: dict[str, int] = dict.fromkeys(
            ("fixes_accepted", "fixes_rejected", "discontinuities", "fixes_late", "fixes_stale",
             "fixes_duplicate", "fixes_invalid", "rates", "rates_stale", "rates_invalid",
             "clock_jumps"),
            0,
        )
        self._restart()

    # ------------------------------------------------------------------ state

    def restart(self) -> None:
        """Forget the heading (invalid until the next fix); ``reset_counter`` steps if there was
        one. For an input known to have been wrong, e.g. after a step of the UTC time."""
        had_fix = self._have_fix
        self._restart()
        if had_fix:
            self.reset_counter += 1

    def _restart(self) -> None:
        # Knots of the gyro angle: time (s), G (rad, unwrapped), cumulative process variance Q
        # (rad^2, only differences matter) and the rate (rad/s) at each rate sample.
        self._kt: list[float] = []
        self._kg: list[float] = []
        self._kq: list[float] = []
        self._kr: list[float] = []
        self._have_fix = False
        self._b = 0.0  # offset psi - G (rad)
        self._pb = math.inf  # offset variance at the newest fix (rad^2)
        self._t_fix = -math.inf
        self._q_fix = 0.0  # Q at the newest fix
        self._last_fix: tuple[float, float, float] | None = None
        self._cand: _Candidate | None = None
        self._t_newest = -math.inf  # newest timestamp seen on any input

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
        """Monotonic time (s) of the newest applied fix; -inf before the first."""
        return self._t_fix

    # ------------------------------------------------------------------ gyro angle

    def _gyro_angle(self, t: float) -> tuple[float, float]:
        """(G(t), Q(t)) at monotonic time t (s): interpolated between knots (trapezoidal rule, i.e.
        a linear rate), extrapolated with the held rate after the newest knot."""
        kt = self._kt
        if not kt:
            return 0.0, self.q_none * t
        i = bisect.bisect_right(kt, t) - 1
        if i < 0:  # before the oldest knot kept: no rate information there
            return self._kg[0], self._kq[0] - self.q_none * (kt[0] - t)
        tau = t - kt[i]
        g, q, r = self._kg[i], self._kq[i], self._kr[i]
        if i + 1 < len(kt):
            h = kt[i + 1] - kt[i]
            if h <= self.max_rate_age_s:
                slope = (self._kr[i + 1] - r) / h
                return g + r * tau + 0.5 * slope * tau * tau, q + self.q_gyro * tau
        # after the newest knot, or inside a gap: held rate for max_rate_age_s, then unknown
        held = min(tau, self.max_rate_age_s)
        return g + r * held, q + self.q_gyro * held + self.q_none * (tau - held)

    def propagate_rate(self, t_mono: float, yaw_rate_rps: float) -> bool:
        """Add a rate sample: Euler yaw rate psi_dot (rad/s, clockwise seen from above) measured at
        monotonic time ``t_mono`` (s). Returns False (and counts it) when the sample is dropped:
        not finite, or not newer than the previous rate sample."""
        if not (math.isfinite(t_mono) and math.isfinite(yaw_rate_rps)):
            self.counts["rates_invalid"] += 1
            return False
        self._check_clock(t_mono)
        kt = self._kt
        if kt and t_mono <= kt[-1]:
            self.counts["rates_stale"] += 1
            return False
        if kt:
            h = t_mono - kt[-1]
            if h <= self.max_rate_age_s:
                g = self._kg[-1] + 0.5 * (self._kr[-1] + yaw_rate_rps) * h
                q = self._kq[-1] + self.q_gyro * h
            else:
                g, q = self._gyro_angle(t_mono)
        else:
            g, q = self._gyro_angle(t_mono)
        kt.append(t_mono)
        self._kg.append(g)
        self._kq.append(q)
        self._kr.append(float(yaw_rate_rps))
        self.counts["rates"] += 1
        self._trim(t_mono)
        if abs(g) > _REBASE_G_RAD:
            # psi = G + b mod 2*pi: removing whole turns from every knot changes nothing else.
            shift = TAU * round(g / TAU)
            self._kg = [x - shift for x in self._kg]
        return True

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
            for lst in (self._kt, self._kg, self._kq, self._kr):
                del lst[:cut]

    def yaw_rate(self, t_now: float) -> float:
        """The held Euler yaw rate (rad/s) at ``t_now`` (s); NaN when no recent rate is known."""
        if not self._kt or not 0.0 <= t_now - self._kt[-1] <= self.max_rate_age_s:
            return math.nan
        return self._kr[-1]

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
        z = wrap_2pi(heading_rad)
        r = float(variance_rad2)
        if self._last_fix == (t_mono, z, r):
            self.counts["fixes_duplicate"] += 1
            return FixOutcome.IGNORED
        g, q = self._gyro_angle(t_mono)
        implied_b = wrap_pi(z - g)  # the offset this fix alone says
        if not self._have_fix:
            self._set_state(implied_b, r, t_mono, q)
            self._last_fix = (t_mono, z, r)
            self.counts["fixes_accepted"] += 1
            return FixOutcome.INITIALISED
        if (t_mono < self._t_fix - self.max_propagation_s
                or t_mono < self._t_newest - self.history_s):
            self.counts["fixes_stale"] += 1
            return FixOutcome.IGNORED
        self._last_fix = (t_mono, z, r)
        dq = abs(q - self._q_fix)
        if t_mono >= self._t_fix:
            p_prior, r_eff = self._pb + dq, r
        else:  # late fix: a measurement of the current offset, noise inflated over the gap
            p_prior, r_eff = self._pb, r + dq
            self.counts["fixes_late"] += 1
        nu = wrap_pi(implied_b - self._b)
        s = p_prior + r_eff
        if nu * nu <= self.reject_sigma**2 * s:
            k = p_prior / s
            b = wrap_pi(self._b + k * nu)
            if t_mono >= self._t_fix:
                self._set_state(b, (1.0 - k) * p_prior, t_mono, q)
            else:
                self._b, self._pb = b, (1.0 - k) * p_prior
            self._cand = None
            self.counts["fixes_accepted"] += 1
            return FixOutcome.ACCEPTED
        self.counts["fixes_rejected"] += 1
        return self._reject(t_mono, implied_b, r, q)

    def _set_state(self, b: float, p: float, t: float, q: float) -> None:
        self._b, self._pb, self._t_fix, self._q_fix = b, p, t, q
        self._have_fix = True

    def _reject(self, t: float, implied_b: float, r: float, q: float) -> FixOutcome:
        c = self._cand
        if c is not None and t - c.t_last > self.max_propagation_s:
            c = None
        if c is not None:
            dq = abs(q - c.q_ref)
            s = c.p + dq + r
            nu = wrap_pi(implied_b - c.b)
            if nu * nu <= self.reject_sigma**2 * s:
                if t >= c.t_last:
                    p_prior, r_eff = c.p + dq, r
                else:
                    p_prior, r_eff = c.p, r + dq
                k = p_prior / (p_prior + r_eff)
                c.b = wrap_pi(c.b + k * nu)
                c.p = (1.0 - k) * p_prior
                if t >= c.t_last:
                    c.t_last, c.q_ref = t, q
                c.t_first = min(c.t_first, t)
                c.count += 1
            else:
                c = None
        if c is None:
            c = _Candidate(implied_b, r, q, t)
        self._cand = c
        if c.count >= self.confirm_count and c.t_last - c.t_first >= self.confirm_s:
            self._set_state(c.b, c.p, c.t_last, c.q_ref)
            self._cand = None
            self.reset_counter += 1
            self.counts["discontinuities"] += 1
            return FixOutcome.DISCONTINUITY
        return FixOutcome.REJECTED

    # ------------------------------------------------------------------ output

    def estimate(self, t_now: float) -> tuple[float, float, bool, int]:
        """(heading rad [0, 2*pi) clockwise from true north, variance rad^2, valid, reset_counter)
        propagated to monotonic time ``t_now`` (s). Before the first fix: (nan, inf, False, n)."""
        if not self._have_fix or not math.isfinite(t_now):
            return math.nan, math.inf, False, self.reset_counter
        g, q = self._gyro_angle(t_now)
        heading = wrap_2pi(g + self._b)
        variance = self._pb + abs(q - self._q_fix)
        valid = abs(t_now - self._t_fix) <= self.max_propagation_s and math.isfinite(variance)
        return heading, variance, valid, self.reset_counter
