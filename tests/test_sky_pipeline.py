"""The sky pipeline with the real compass and heading filter: readings from a Rayleigh sky (the
forward model of ``skynav.core.skylight``) for a known heading.

* Gyro faults: a simulated turning rover, sky fixes at 10 Hz, a biased or spoofed yaw rate at 20
  and 50 Hz, the estimate sampled at 50 Hz; >= 99 % of the valid estimates within 3 sigma of the
  truth (the harness is ``benchmarks/gyro_faults.py``, which prints the figures of a larger grid).
* The sensor's status: a flagged sample never becomes (part of) a heading, counted per reason;
  a sensor that keeps flagging says so.
* A non-finite attitude is not used and ages like a missing one; only a valid fix refreshes the
  fix time (with the sun near the zenith the heading is invalid and the fix age grows).
"""

from __future__ import annotations

import functools
import importlib.util
import math
import sys
from pathlib import Path

import numpy as np
import pytest
from skynav.core.angles import body_to_nav
from skynav.core.compass import CompassParams
from skynav.core.skylight import rayleigh_channels
from skynav.core.sun import sun_position, sun_vector_ned
from skynav.drivers.samples import AttitudeSample, PolarizationSample
from skynav.heading_filter import HeadingFilter
from skynav.sky_pipeline import SkyPipeline, UnitMount, mount_vectors

ROOT = Path(__file__).resolve().parents[1]
TAU = 2.0 * math.pi
LAT, LON = 39.258648, 8.440184
UNIX0 = 1_652_349_600.0  # 2022-05-12 10:00 UTC: the sun about 60 deg high at the site
MOUNTS = [UnitMount(0, 0.0, 90.0)] + [UnitMount(1 + i, az, 45.0) for i, az in
                                      enumerate((0.0, 90.0, 180.0, 270.0))]


@functools.cache
def _load_harness():
    """benchmarks/gyro_faults.py, the same harness that prints the benchmark's figures."""
    spec = importlib.util.spec_from_file_location("gyro_faults", ROOT / "benchmarks" /
                                                  "gyro_faults.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def ang_err(a: float, b: float) -> float:
    return abs(math.remainder(a - b, TAU))


class Sky:
    """A level sensor of MOUNTS under a Rayleigh sky; ``now`` is the pipeline's clock."""

    def __init__(self, params: CompassParams | None = None) -> None:
        self.now = 0.0
        self.filter = HeadingFilter()
        # UTC known from the start (set ``self.utc_known = False`` to take it away)
        self.utc_known = True
        self.pipe = SkyPipeline(MOUNTS, params or CompassParams(), self.filter, LAT, LON,
                                clock=lambda: self.now, unix_time=self.unix_time)
        self.d, self.r1, self.r2 = mount_vectors(MOUNTS)

    def unix_time(self, t_mono: float) -> float:
        return UNIX0 + t_mono if self.utc_known else math.nan

    def channels(self, t: float, heading: float) -> np.ndarray:
        az, alt = sun_position(UNIX0 + t, LAT, LON)
        c_bn = body_to_nav(0.0, 0.0, heading)
        sun = sun_vector_ned(az, alt)
        return np.array([rayleigh_channels(sun, c_bn, self.d[k], self.r1[k], self.r2[k], 4000.0,
                                           0.6) for k in range(len(MOUNTS))])

    def reading(self, t: float, heading: float, status: dict[int, int] | None = None,
                garbage: dict[int, tuple[float, float, float, float]] | None = None) -> None:
        """One reading of every unit at time t; ``status`` flags units, ``garbage`` replaces a
        unit's channels."""
        self.now = t
        ch = self.channels(t, heading)
        for unit in range(len(MOUNTS)):
            raw = tuple(float(x) for x in ch[unit])
            if garbage and unit in garbage:
                raw = garbage[unit]
            st = (status or {}).get(unit, 0)
            self.pipe.on_sample(PolarizationSample(t, round(t * 1000), unit, math.nan, math.nan,
                                                   st, raw))  # type: ignore[arg-type]

    def attitude(self, t: float, rate: float = 0.0, roll: float = 0.0,
                 pitch: float = 0.0) -> None:
        self.now = t
        self.pipe.on_attitude(AttitudeSample(t, roll, pitch, math.nan, 0.0, 0.0, rate, "test"))


# ----------------------------------------------------------------------------- gyro faults

GRID = [
    ("bias", 0.05), ("bias", -0.05), ("bias", 0.1), ("bias", -0.1),  # biases <= 0.1 rad/s
    ("bias", 0.3), ("bias", 3.0), ("constant", 0.0), ("constant", -30.0),  # spoofs
    ("noise", 1.0), ("square", 0.3),
]


@pytest.mark.parametrize("rate_hz", [20.0, 50.0])
@pytest.mark.parametrize(("kind", "value"), GRID)
def test_valid_estimates_stay_within_three_sigma_under_gyro_faults(kind, value, rate_hz):
    gf = _load_harness()
    fault = gf.Fault(kind, value, t_on=10.0)
    r = gf.run_case(fault, rate_hz=rate_hz, seconds=30.0, seed=3)
    assert r.n_valid_fault > 800  # the heading stays available (20 s at 50 Hz: 1000)
    assert r.within_3sigma_fault >= 0.99, gf.format_row(r)
    if abs(value) >= 0.3 or kind in ("constant", "noise"):
        assert r.distrusted_s > 15.0, gf.format_row(r)  # and it says why


def test_without_a_fault_the_gyro_stays_trusted_and_confident():
    gf = _load_harness()
    r = gf.run_case(gf.Fault("none"), rate_hz=50.0, seconds=30.0, seed=3)
    assert r.within_3sigma_all >= 0.99 and r.distrusted_s == 0.0
    assert r.median_sigma_deg_fault < 2.0


def test_the_issue_figures_are_gone_for_a_bias_of_0_05_for_ten_seconds():
    # issue: off by 0.05 rad/s for 10 s gave 386 of 500 messages outside 3 sigma
    gf = _load_harness()
    r = gf.run_case(gf.Fault("bias", 0.05, 10.0, 20.0), rate_hz=20.0, seconds=30.0, seed=3)
    assert r.n_valid_fault >= 490
    assert r.within_3sigma_fault >= 0.99, gf.format_row(r)


def test_the_prior_is_withheld_while_the_gyro_is_distrusted_and_widened_with_age():
    sky = Sky()
    for k in range(20):
        sky.attitude(k * 0.1)
        sky.reading(k * 0.1 + 0.003, 1.0)
    t = 1.903 + 0.1
    h, var, valid, _ = sky.filter.estimate(t)
    prior, sigma = sky.pipe._prior(t)
    assert valid and prior == h
    widen = sky.filter.max_rate_rps / 3.0 * (t - sky.filter.last_fix_t)
    assert sigma == pytest.approx(math.sqrt(var + widen**2))
    assert sky.filter.propagate_rate(2.0, 40.0) is False  # implausible: distrusts the gyro
    assert math.isnan(sky.pipe._prior(t)[0])


# ----------------------------------------------------------------------------- sensor status


def test_a_flagged_unit_is_left_out_and_counted_per_reason():
    sky = Sky()
    for k in range(10):
        sky.attitude(k * 0.1)
        sky.reading(k * 0.1, 2.0)
    h0, _, valid, _ = sky.filter.estimate(0.9)
    assert valid and ang_err(h0, 2.0) < math.radians(1.0)
    # unit 1 now sends nonsense flagged as saturated, unit 2 as a sensor-specific fault: if either
    # were used the heading would move or the fit would fail
    nonsense = (65535.0, 10.0, 65535.0, 40000.0)
    for k in range(10, 20):
        sky.attitude(k * 0.1)
        sky.reading(k * 0.1, 2.0, status={1: 1, 2: 4 | 2}, garbage={1: nonsense, 2: nonsense})
    c = sky.pipe.counts
    assert c["samples_flagged"] == 20
    assert c["fault_saturated"] == 10 and c["fault_dark"] == 10 and c["fault_other"] == 10
    assert sky.pipe.last_status == "valid" and sky.pipe.last_fix is not None
    assert sky.pipe.last_fix.n_units_used == 3
    h, _, valid, _ = sky.filter.estimate(1.9)
    assert valid and ang_err(h, 2.0) < math.radians(1.0)
    assert sky.pipe.state(1.9).sensor_fault  # 20 of 50 samples in the last 2 s


def test_a_reading_whose_units_are_all_flagged_is_no_heading():
    sky = Sky()
    fixes_before = sky.filter.counts["fixes_accepted"]
    for k in range(5):
        sky.attitude(k * 0.1)
        sky.reading(k * 0.1, 2.0, status={u: 8 for u in range(5)})
    assert sky.filter.counts["fixes_accepted"] == fixes_before == 0
    assert not sky.filter.has_fix
    st = sky.pipe.state(0.45)
    assert st.last_status == "sensor_fault" and st.sensor_fault
    assert st.fix_age_s == math.inf
    assert sky.pipe.counts["readings_all_flagged"] == 5


def test_a_rare_flag_is_not_a_sensor_fault():
    sky = Sky()
    for k in range(40):  # one flagged sample in 4 s of 5 units at 10 Hz
        sky.attitude(k * 0.1)
        sky.reading(k * 0.1, 2.0, status={3: 1} if k == 20 else None)
    assert not sky.pipe.state(3.95).sensor_fault
    assert sky.pipe.counts["samples_flagged"] == 1


# ----------------------------------------------------------------------------- attitude, fix age


def test_a_nan_attitude_is_not_used_and_ages_like_a_missing_one():
    sky = Sky()
    sky.attitude(0.0, roll=0.02, pitch=-0.01)
    for k in range(1, 30):
        t = k * 0.1
        sky.now = t
        sky.pipe.on_attitude(AttitudeSample(t, math.nan, math.nan, math.nan, math.nan, math.nan,
                                            math.nan, "autopilot"))
        sky.reading(t + 0.003, 2.0)
    st = sky.pipe.state(3.0)
    assert sky.pipe.counts["attitude_invalid"] == 29
    assert st.attitude_age_s == pytest.approx(3.0)
    # the heading stays valid, taken as level with the unknown-tilt variance
    h, var, valid, _ = sky.filter.estimate(2.95)
    assert valid and ang_err(h, 2.0) < 3.0 * math.sqrt(var)
    assert var >= sky.pipe.unknown_tilt_sigma_rad**2 / 10.0


def test_only_a_valid_fix_refreshes_the_fix_time_sun_near_zenith():
    # a 45 deg limit puts this 60 deg sun "near the zenith" for the compass
    sky = Sky(CompassParams(max_sun_alt_rad=math.radians(45.0)))
    for k in range(30):
        sky.attitude(k * 0.1)
        sky.reading(k * 0.1, 2.0)
    st = sky.pipe.state(3.0)
    assert st.last_status == "sun_near_zenith"
    assert st.reading_age_s == pytest.approx(0.1)
    assert st.fix_age_s == math.inf  # no valid fix ever
    assert not sky.filter.has_fix


# ----------------------------------------------------------------------------- forged tilt


def _tilted_reading(sky: Sky, t: float, heading: float, roll: float, pitch: float) -> None:
    """One reading of every unit of a sensor tilted by (roll, pitch), at time t."""
    sky.now = t
    az, alt = sun_position(UNIX0 + t, LAT, LON)
    sun, c_bn = sun_vector_ned(az, alt), body_to_nav(roll, pitch, heading)
    for k in range(len(MOUNTS)):
        ch = rayleigh_channels(sun, c_bn, sky.d[k], sky.r1[k], sky.r2[k], 4000.0, 0.6)
        sky.pipe.on_sample(PolarizationSample(t, round(t * 1000), k, math.nan, math.nan, 0,
                                              tuple(float(x) for x in ch)))  # type: ignore[arg-type]


@pytest.mark.parametrize("forged", [True, False])
def test_a_tilt_that_jumps_back_and_forth_is_not_believed(forged: bool) -> None:
    """The vehicle stands tilted (roll 5 deg, pitch -4 deg) facing 2.0 rad; its attitude arrives at
    20 Hz. A forger interleaves ATTITUDE at 100 Hz with zero roll and pitch and the true (zero)
    rate, so that only the tilt betrays it. The tilt is then taken as unknown (level, with the
    unknown-tilt variance) and no valid estimate lies outside 3 sigma (before: the forged level
    tilt was believed, a heading error of several sigma). Without the forger nothing changes."""
    roll, pitch, heading = math.radians(5.0), math.radians(-4.0), 2.0
    sky = Sky()
    z = []
    events = [(k / 20.0, "genuine") for k in range(200)]
    events += [(k / 100.0 + 0.0031, "forged") for k in range(300, 1000)] if forged else []
    events += [(k / 10.0 + 0.005, "reading") for k in range(100)]
    events += [(k / 50.0 + 0.007, "estimate") for k in range(100, 500)]
    for t, kind in sorted(events):
        sky.now = t
        if kind == "genuine":
            sky.pipe.on_attitude(AttitudeSample(t, roll, pitch, math.nan, 0.0, 0.0, 0.0, "ap"))
        elif kind == "forged":
            sky.pipe.on_attitude(AttitudeSample(t, 0.0, 0.0, math.nan, 0.0, 0.0, 0.0, "ap"))
        elif kind == "reading":
            _tilted_reading(sky, t, heading, roll, pitch)
        else:
            h, var, valid, _ = sky.filter.estimate(t)
            if valid and t >= 3.5:  # from half a second into the forgery
                z.append(ang_err(h, heading) / math.sqrt(var))
    assert len(z) > 300
    if forged:
        assert max(z) <= 3.0, f"{sum(x > 3.0 for x in z)} of {len(z)} beyond 3 sigma"
        assert sky.pipe.state(10.0).tilt_untrusted
        assert sky.pipe.counts["readings_tilt_untrusted"] >= 60
    else:
        assert not sky.pipe.state(10.0).tilt_untrusted
        assert sky.pipe.counts["attitude_tilt_jumps"] == 0
        assert max(z) <= 3.0 and np.median(z) < 1.0
