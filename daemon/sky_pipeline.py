"""From polarization samples to heading fixes: group the units of one sensor reading, add the sun
and the tilt, solve, and hand valid fixes to the heading filter.

Runs on the event loop (the solve is a few tens of microseconds), so that a skylight sample reaches
the fixed-rate publisher without waiting for the camera-rate core step.

What never becomes a heading:

* a sample whose ``status`` is not 0 (the sensor's, or the driver's saturation and dark bits, see
  docs/serial-protocol.md): its unit counts as missing in that reading, and it is counted per
  reason (``fault_saturated``, ``fault_dark``, ``fault_other``); a reading whose units are all
  flagged has the status ``sensor_fault``. :meth:`SkyPipeline.state` says ``sensor_fault`` while
  at least ``FAULT_MIN_SAMPLES`` and ``FAULT_MIN_SHARE`` of the samples of the last
  ``FAULT_WINDOW_S`` seconds were flagged (``Degraded.SENSOR_FAULT``);
* an attitude with a non-finite or impossible (|angle| >= 90 deg) roll or pitch: it is counted
  (``attitude_invalid``) and not used for the tilt, so the attitude's age grows as if it were
  missing (``Degraded.NO_ATTITUDE``); its rate still goes to the filter, which drops what is not
  finite;
* a reading older than ``max_age_s`` when it arrives (a backlog after a stall).

The heading filter's estimate is the compass's prior for the polarization ambiguity only while the
gyro is trusted, and with a standard deviation widened by ``max_rate_rps / 3`` per second since the
filter's last fix: then no rate the filter would accept can carry the prior to the other root
(the prior's margin test needs six of its sigmas); a prior too wide to decide anything is not
passed, and the compass uses its own continuity instead.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from skynav.drivers.samples import AttitudeSample, GnssFix, PolarizationSample

from .core.compass import (
    CompassParams,
    HeadingFix,
    SkyCompass,
    calibrate_channels,
    unit_intensities,
)
from .core.skylight import ring_mount, zenith_mount
from .heading_filter import HeadingFilter

# Sensor-reported faults: the share of flagged samples over a sliding window that makes the
# sensor "keep flagging faults" (Degraded.SENSOR_FAULT). One flagged unit out of five units
# (20 %) at 10 Hz stays below the share only if it flags fewer than one reading in four.
FAULT_WINDOW_S = 2.0
FAULT_MIN_SHARE = 0.05
FAULT_MIN_SAMPLES = 3
# Status bits (docs/serial-protocol.md): bit 0 saturated, bit 1 dark; others sensor-defined.
_STATUS_SATURATED = 1
_STATUS_DARK = 2
# An attitude angle at or beyond this is not a rover's (and not Z-Y-X Euler's pitch range).
_MAX_TILT_RAD = 0.5 * math.pi
# A roll or pitch that jumps between consecutive attitude samples by more than a rover tilts
# (_TILT_JITTER_RAD plus _MAX_TILT_RATE_RPS times their interval), _TILT_JUMPS times within
# _TILT_JUMP_WINDOW_S, is two sources interleaved on one stream (ATTITUDE forged from the
# autopilot's address): the tilt is then unknown for _TILT_SUSPECT_HOLD_S after the last jump, as
# when the attitude is missing (level, with the unknown-tilt variance). A forged tilt taken at its
# word turns into a heading error the fix's variance does not cover (10 deg for a 4 deg tilt).
# A rover that really rocks that fast (a wheel off a rock, back and forth) costs only accuracy:
# 5 s of fixes with the unknown-tilt variance. (A yaw rate the heading filter found inconsistent
# is not used here: a noisy gyro does not make its roll and pitch wrong.)
_TILT_JITTER_RAD = math.radians(0.3)
_MAX_TILT_RATE_RPS = 1.0
_MIN_TILT_INTERVAL_S = 0.02
_TILT_JUMPS = 3
_TILT_JUMP_WINDOW_S = 1.0
_TILT_SUSPECT_HOLD_S = 5.0


# A raw unit whose pair sums disagree, |(I0 + I90) - (I45 + I135)| > this x S0, is not used: healthy
# units stay within about 0.2 even uncalibrated, glitching channels (ADC overflow, jumps) are far
# off, and with DoP-squared weights a glitch reading DoP 1 would otherwise weigh most
# (docs/e1-skylight.md). Saturated channels are flagged by the driver (saturation_counts).
MAX_PAIR_MISMATCH = 0.3


@dataclass(frozen=True)
class UnitMount:
    unit: int
    azimuth_deg: float
    elevation_deg: float
    rotation_deg: float = 0.0  # a zenith unit's 0-degree analyser axis, from forward
    analyser_rotation_deg: float = 0.0  # a ring unit's analysers, as fitted (docs/e1-skylight.md)
    weight: float = 1.0
    # photodiode calibration, analyser order I0, I45, I90, I135: I' = gain * (I - offset)
    offsets: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    gains: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)


def mounts_from_config(units: list[dict[str, float]]) -> list[UnitMount]:
    return [
        UnitMount(
            int(u["unit"]),
            float(u["azimuth_deg"]),
            float(u["elevation_deg"]),
            float(u.get("rotation_deg", 0.0)),
            float(u.get("analyser_rotation_deg", 0.0)),
            float(u.get("weight", 1.0)),
            tuple(float(x) for x in u.get("offsets", (0.0,) * 4)),  # type: ignore[arg-type]
            tuple(float(x) for x in u.get("gains", (1.0,) * 4)),  # type: ignore[arg-type]
        )
        for u in units
    ]


def mount_vectors(mounts: list[UnitMount]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(d, r1, r2) arrays (K, 3) in the body frame; elevation 90 deg = a zenith unit whose 0-degree
    analyser axis is rotated by ``rotation_deg`` from forward (clockwise seen from above)."""
    rows = []
    for m in mounts:
        if m.elevation_deg >= 89.999:
            rows.append(zenith_mount(math.radians(m.rotation_deg)))
        else:
            rows.append(ring_mount(math.radians(m.azimuth_deg), math.radians(m.elevation_deg),
                                   math.radians(m.analyser_rotation_deg)))
    return (
        np.array([r[0] for r in rows]),
        np.array([r[1] for r in rows]),
        np.array([r[2] for r in rows]),
    )


@dataclass(frozen=True, slots=True)
class SkyPipelineState:
    """What the health monitor reads from the sky pipeline at monotonic time ``t`` (s).

    ``last_status``: the last reading's outcome, lower case: "" before the first, a compass status
    ("valid", "low_dop", "sun_near_zenith", "singular", "ambiguous", ...), or "no_time",
    "no_position" (the sun is unknown) or "sensor_fault" (every unit flagged). ``fix_age_s``:
    seconds since the last *valid* fix (inf before the first); ``reading_age_s``: since the last
    reading of any outcome. ``attitude_age_s``: since the newest usable attitude (inf: none).
    ``sensor_fault``: the sensor keeps flagging its samples (see the module docstring).
    ``tilt_untrusted``: the attitude stream looks like two interleaved sources (its tilt jumps back
    and forth): the tilt is taken as unknown.
    """

    t: float
    last_status: str
    fix_age_s: float
    reading_age_s: float
    attitude_age_s: float
    sensor_fault: bool
    have_time: bool
    have_position: bool
    tilt_untrusted: bool = False


class SkyPipeline:
    """Collects the units' samples of one sensor timestamp, solves for the heading, and feeds the
    heading filter.

    ``unix_time(t_mono)`` gives the trusted UTC (NaN when unknown: no sun, no heading), e.g.
    :meth:`skynav.time_source.TimeSource.unix_time`; ``gnss()`` the latest GNSS fix or None; the
    site's fallback position is used while there is no fix. Attitude samples come through
    :meth:`on_attitude`. ``clock`` is the host monotonic clock (s), used to judge a sample's age
    on arrival.
    """

    def __init__(
        self,
        mounts: list[UnitMount],
        compass_params: CompassParams,
        heading_filter: HeadingFilter,
        fallback_lat_deg: float = math.nan,
        fallback_lon_deg: float = math.nan,
        on_fix: Callable[[HeadingFix, float], None] | None = None,
        max_age_s: float = 0.5,
        unix_time: Callable[[float], float] | None = None,
        gnss: Callable[[], GnssFix | None] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.mounts = mounts
        self.index = {m.unit: i for i, m in enumerate(mounts)}
        d, r1, r2 = mount_vectors(mounts)
        weights = np.array([m.weight for m in mounts])
        self.compass = SkyCompass(d, r1, r2, weights, compass_params)
        self.filter = heading_filter
        self.fallback = (fallback_lat_deg, fallback_lon_deg)
        self.on_fix = on_fix
        self._clock = clock
        k = len(mounts)
        self._seen = np.zeros(k, dtype=bool)  # units heard from in the current reading
        self._phis = np.full(k, np.nan)
        self._dops = np.full(k, np.nan)
        self._raw = np.full((k, 4), np.nan)  # raw counts I0, I45, I90, I135 ($PSKYR units)
        self._offsets = np.array([m.offsets for m in mounts], dtype=np.float64)
        self._gains = np.array([m.gains for m in mounts], dtype=np.float64)
        self._t_ms: int | None = None
        self._t_mono = math.nan
        self._unix_time = unix_time if unix_time is not None else (lambda t: math.nan)
        self._gnss = gnss if gnss is not None else (lambda: None)
        self.attitude: AttitudeSample | None = None  # the newest usable one
        self.last_fix: HeadingFix | None = None
        self.last_status = ""
        self.last_fix_t = -math.inf  # the newest *valid* fix
        self.last_reading_t = -math.inf  # the newest reading, whatever its outcome
        self.attitude_max_age_s = 1.0
        self.max_age_s = max_age_s
        self.unknown_tilt_sigma_rad = math.radians(5.0)
        self._flags: deque[tuple[float, bool]] = deque()  # (t_mono, flagged) of recent samples
        self._tilt_jumps: deque[float] = deque()  # t_mono of recent implausible tilt jumps
        self._tilt_suspect_until = -math.inf
        self.counts = {
            "readings": 0,
            "fixes_valid": 0,
            "fixes_invalid": 0,
            "no_time": 0,
            "no_position": 0,
            "stale": 0,
            "samples_flagged": 0,
            "fault_saturated": 0,
            "fault_dark": 0,
            "fault_other": 0,
            "readings_all_flagged": 0,
            "attitude_invalid": 0,
            "attitude_tilt_jumps": 0,
            "readings_tilt_untrusted": 0,
        }

    # ------------------------------------------------------------------ context
    def unix_time(self, t_mono: float) -> float:
        """UTC (Unix s) at monotonic time t_mono (NaN: unknown or not trusted)."""
        return self._unix_time(t_mono)

    def position(self) -> tuple[float, float]:
        """The site (degrees): the GNSS fix when there is one, else the configured fallback."""
        g = self._gnss()
        if g is not None and g.fix_type >= 2:
            return g.lat_deg, g.lon_deg
        return self.fallback

    def state(self, now: float | None = None) -> SkyPipelineState:
        """A snapshot for the health monitor (``now``: monotonic s, the clock's if None)."""
        t = self._clock() if now is None else now
        self._prune_flags(t)
        n = len(self._flags)
        flagged = sum(1 for _, f in self._flags if f)
        lat, lon = self.position()
        att = self.attitude
        return SkyPipelineState(
            t=t,
            last_status=self.last_status,
            fix_age_s=t - self.last_fix_t,
            reading_age_s=t - self.last_reading_t,
            attitude_age_s=t - att.t_mono if att is not None else math.inf,
            sensor_fault=flagged >= FAULT_MIN_SAMPLES and flagged >= FAULT_MIN_SHARE * n,
            have_time=math.isfinite(self.unix_time(t)),
            have_position=math.isfinite(lat) and math.isfinite(lon),
            tilt_untrusted=self._tilt_untrusted(t),
        )

    def _tilt_untrusted(self, t: float) -> bool:
        """Whether the attitude's roll and pitch cannot be believed at t (see the constants)."""
        return t < self._tilt_suspect_until

    def _prune_flags(self, now: float) -> None:
        flags = self._flags
        while flags and flags[0][0] < now - FAULT_WINDOW_S:
            flags.popleft()

    # ------------------------------------------------------------------ samples
    def on_sample(self, s: PolarizationSample) -> None:
        i = self.index.get(s.unit)
        if i is None:
            return
        if self._clock() - s.t_mono > self.max_age_s:
            self.counts["stale"] += 1  # a backlog after a stall: old skies are not headings now
            return
        if self._t_ms is not None and s.t_sensor_ms != self._t_ms:
            self._solve()
        if self._t_ms is None or s.t_sensor_ms != self._t_ms:
            self._t_ms = s.t_sensor_ms
            self._t_mono = s.t_mono
            self._seen[:] = False
            self._phis[:] = np.nan
            self._dops[:] = np.nan
            self._raw[:] = np.nan
        self._seen[i] = True
        flagged = s.status != 0
        self._flags.append((s.t_mono, flagged))
        self._prune_flags(s.t_mono)
        if flagged:
            self._count_fault(s.status)  # the unit stays missing in this reading
        else:
            self._phis[i] = s.aop_rad
            self._dops[i] = s.dop
            if s.raw is not None:
                self._raw[i] = s.raw
        if self._seen.all():
            self._solve()

    def _count_fault(self, status: int) -> None:
        c = self.counts
        c["samples_flagged"] += 1
        if status & _STATUS_SATURATED:
            c["fault_saturated"] += 1
        if status & _STATUS_DARK:
            c["fault_dark"] += 1
        if status & ~(_STATUS_SATURATED | _STATUS_DARK):
            c["fault_other"] += 1

    def _prior(self, t: float) -> tuple[float, float]:
        """(heading, sigma) for the compass's root choice, or (nan, nan): see the module doc."""
        hf = self.filter
        if not hf.gyro_trusted:
            return math.nan, math.nan
        h, var, valid, _ = hf.estimate(t)
        if not valid:
            return math.nan, math.nan
        widen = hf.max_rate_rps / 3.0 * abs(t - hf.last_fix_t)
        sigma = math.sqrt(var + widen * widen)
        if 6.0 * sigma >= math.pi:  # no margin can pass the compass's six-sigma test
            return math.nan, math.nan
        return h, sigma

    def _solve(self) -> None:
        if self._t_ms is None:
            return
        t = self._t_mono
        self._t_ms = None
        self.counts["readings"] += 1
        self.last_reading_t = t
        if np.isnan(self._phis).all() and np.isnan(self._raw).all():
            # every unit of this reading was flagged by the sensor: nothing to solve
            self.counts["readings_all_flagged"] += 1
            self.last_fix = None
            self.last_status = "sensor_fault"
            self.counts["fixes_invalid"] += 1
            return
        unix = self.unix_time(t)
        lat, lon = self.position()
        if not math.isfinite(unix) or not (math.isfinite(lat) and math.isfinite(lon)):
            # the sun is unknown without UTC time and a position: no heading at all
            reason = "no_time" if not math.isfinite(unix) else "no_position"
            self.counts[reason] += 1
            self.last_fix = None
            self.last_status = reason
            return
        att = self.attitude
        tilt_known = att is not None and t - att.t_mono <= self.attitude_max_age_s
        if tilt_known and self._tilt_untrusted(t):
            tilt_known = False
            self.counts["readings_tilt_untrusted"] += 1
        # without a fresh attitude the sensor is taken as level, and the fix's variance grows by
        # what an unknown tilt of up to `unknown_tilt_sigma_rad` does to the heading (order 1:1 at
        # a mid-height sun), so an autopilot loss never makes a falsely confident heading
        roll = att.roll if tilt_known else 0.0  # type: ignore[union-attr]
        pitch = att.pitch if tilt_known else 0.0  # type: ignore[union-attr]
        prior, prior_sigma = self._prior(t)
        phis, dops, s0 = self._phis.copy(), self._dops.copy(), None
        raw_rows = np.isfinite(self._raw).all(axis=1)
        if raw_rows.any():
            # raw units: apply the photodiode calibration before the Stokes parameters, and give
            # the compass the units' total intensities for the sun-side cue
            cal_phis, cal_dops = calibrate_channels(self._raw, self._offsets, self._gains,
                                                    max_pair_mismatch=MAX_PAIR_MISMATCH)
            phis[raw_rows] = cal_phis[raw_rows]
            dops[raw_rows] = cal_dops[raw_rows]
            s0 = unit_intensities(self._raw, self._offsets, self._gains, MAX_PAIR_MISMATCH)
        fix = self.compass.update(unix, lat, lon, phis, dops, roll, pitch, prior, prior_sigma, s0)
        self.last_fix = fix
        self.last_status = fix.status_name.lower()
        if fix.valid:
            self.last_fix_t = t
            self.counts["fixes_valid"] += 1
            var = fix.variance_rad2 + (0.0 if tilt_known else self.unknown_tilt_sigma_rad**2)
            self.filter.correct(t, fix.psi_rad, var)
        else:
            self.counts["fixes_invalid"] += 1
        if self.on_fix is not None:
            self.on_fix(fix, t)

    def _judge_tilt_step(self, prev: AttitudeSample | None, a: AttitudeSample) -> None:
        if prev is None or not a.t_mono > prev.t_mono:
            return
        dt = max(a.t_mono - prev.t_mono, _MIN_TILT_INTERVAL_S)
        step = max(abs(a.roll - prev.roll), abs(a.pitch - prev.pitch))
        if step <= _TILT_JITTER_RAD + _MAX_TILT_RATE_RPS * dt:
            return
        self.counts["attitude_tilt_jumps"] += 1
        jumps = self._tilt_jumps
        jumps.append(a.t_mono)
        while jumps and a.t_mono - jumps[0] > _TILT_JUMP_WINDOW_S:
            jumps.popleft()
        if len(jumps) >= _TILT_JUMPS:
            self._tilt_suspect_until = a.t_mono + _TILT_SUSPECT_HOLD_S

    def on_attitude(self, a: AttitudeSample) -> None:
        """An attitude sample: its roll and pitch tilt the next readings, its rates go to the
        heading filter. One whose roll or pitch is not finite or not a rover's is not used for
        the tilt (counted in ``attitude_invalid``)."""
        if (math.isfinite(a.roll) and math.isfinite(a.pitch) and math.isfinite(a.t_mono)
                and abs(a.roll) < _MAX_TILT_RAD and abs(a.pitch) < _MAX_TILT_RAD):
            self._judge_tilt_step(self.attitude, a)
            self.attitude = a
        else:
            self.counts["attitude_invalid"] += 1
        self.filter.propagate_attitude(a)
