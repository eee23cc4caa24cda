"""The replay's rover-like sensors and evaluation cases, against their analytic descriptions."""

from __future__ import annotations

import math

import numpy as np
import pytest
from skynav.replay.cases import build_case, reverse_drive, route_midpoint_m, split_by_distance
from skynav.replay.generic_dataset import ReplayFrame
from skynav.replay.sensor_models import (
    _T_QUANTILES,
    CompassModel,
    OdometerModel,
    SensorModels,
    apply_models,
    fit_compass_model,
)


def test_the_t_quantiles_table_agrees_with_numpys_t_sampler() -> None:
    """The table (from scipy.stats.t.ppf, not a dependency) against 2 million draws of numpy's
    independent Student-t sampler: 50 / 95 / 99 % of |t|."""
    rng = np.random.default_rng(11)
    for nu, table in _T_QUANTILES.items():
        q = np.quantile(np.abs(rng.standard_t(nu, 2_000_000)), (0.5, 0.95, 0.99))
        np.testing.assert_allclose(q, table, rtol=0.01, err_msg=str(nu))


def test_the_odometer_has_its_scale_error_and_noise() -> None:
    rng = np.random.default_rng(1)
    v = np.full(200_000, 2.0)
    meas = OdometerModel(0.04, 0.05).speeds(v, rng)
    ratio = meas / v
    assert ratio.mean() == pytest.approx(1.04, abs=0.001)
    assert ratio.std() == pytest.approx(1.04 * 0.05, rel=0.02)
    assert np.all(meas >= 0.0)
    np.testing.assert_array_equal(OdometerModel.ideal().speeds(v, rng), v)
    with pytest.raises(ValueError, match="scale_error"):
        OdometerModel(0.9, 0.0)


def test_the_compass_errors_are_a_session_bias_plus_scaled_t() -> None:
    model = CompassModel(bias_sd_deg=0.0, outlier_rate=0.0, valid_fraction=0.93)
    rng = np.random.default_rng(2)
    truth = rng.uniform(0, 2 * math.pi, 400_000)
    meas, valid = model.headings(truth, rng)
    assert valid.mean() == pytest.approx(0.93, abs=0.002)
    assert np.all(np.isnan(meas[~valid]))
    err = np.degrees(np.abs(np.remainder(meas[valid] - truth[valid] + math.pi, 2 * math.pi)
                            - math.pi))
    np.testing.assert_allclose(np.quantile(err, (0.5, 0.95, 0.99)),
                               np.asarray(_T_QUANTILES[5.0]) * model.scale_deg, rtol=0.02)
    # one bias per session: the signed error's median is the session's bias, spread across
    # sessions as bias_sd_deg
    biased = CompassModel(bias_sd_deg=2.3, outlier_rate=0.0, valid_fraction=1.0)
    medians = []
    for seed in range(300):
        r = np.random.default_rng(seed)
        t = np.zeros(200)
        m, _ = biased.headings(t, r)
        medians.append(math.degrees(float(np.median(np.remainder(m + math.pi, 2 * math.pi)
                                                      - math.pi))))
    assert float(np.std(medians)) == pytest.approx(2.3, rel=0.12)
    # outliers: uniform on the circle at the given rate
    wild = CompassModel(bias_sd_deg=0.0, outlier_rate=0.01, valid_fraction=1.0)
    m, _ = wild.headings(np.zeros(200_000), np.random.default_rng(3))
    far = np.abs(np.remainder(m + math.pi, 2 * math.pi) - math.pi) > math.radians(30)
    assert far.mean() == pytest.approx(0.01 * (1 - 60 / 360), rel=0.1)


def test_the_gaussian_compass_is_the_ideal_option() -> None:
    g = CompassModel.gaussian(1.0)
    rng = np.random.default_rng(4)
    m, valid = g.headings(np.full(100_000, 1.0), rng)
    assert valid.all()
    assert math.degrees(float(np.std(m - 1.0))) == pytest.approx(1.0, rel=0.02)


def test_the_fit_recovers_a_known_model() -> None:
    """Samples drawn from bias + 1.5 * t_4 in 30 sessions, 2 % of them invalid: the fit finds the
    tail (nu 4), the scale and the spread of the biases."""
    rng = np.random.default_rng(5)
    rows = []
    biases = rng.normal(1.0, 0.8, 30)
    for s, b in enumerate(biases):
        err = b + 1.5 * rng.standard_t(4.0, 3000)
        for e in err:
            valid = rng.random() > 0.02
            rows.append({"session": f"s{s}", "open_sky": "True", "sun_altitude_deg": "20",
                         "valid": str(valid), "error_deg": f"{e}" if valid else "nan",
                         "sigma_deg": "1.3"})
    rows.append({"session": "night", "open_sky": "True", "sun_altitude_deg": "-5",
                 "valid": "False", "error_deg": "nan", "sigma_deg": "nan"})
    f = fit_compass_model(rows)
    assert f.nu == 4.0
    assert f.scale_deg == pytest.approx(1.5, rel=0.05)
    assert f.bias_mean_deg == pytest.approx(float(np.median(biases)), abs=0.4)
    assert f.bias_sd_deg == pytest.approx(float(np.std(biases, ddof=1)), rel=0.15)
    assert f.valid_fraction == pytest.approx(0.98, abs=0.005)  # the night sample is left out
    assert f.sigma_median_deg == pytest.approx(1.3)


def _frames(n: int, session: str = "s", step_m: float = 100.0) -> list[ReplayFrame]:
    return [ReplayFrame(session=session, index=i, t_s=10.0 * i, dt_s=0.0 if i == 0 else 10.0,
                        image=None, heading_rad=0.0, heading_sigma_rad=0.01, heading_valid=True,
                        speed_mps=0.0 if i == 0 else step_m / 10.0, climb_mps=0.0,
                        gt_north_m=i * step_m, gt_east_m=0.0, gt_heading_rad=0.0,
                        along_track_m=i * step_m, dark=i == 3) for i in range(n)]


def test_models_replace_the_truth_per_session_and_keep_the_ground_truth() -> None:
    fr = _frames(50)
    out = apply_models(fr, SensorModels(), seed=1)
    assert [f.gt_north_m for f in out] == [f.gt_north_m for f in fr]
    assert not out[3].heading_valid  # no sky in the tunnel
    assert out[1].speed_mps != fr[1].speed_mps
    again = apply_models(fr, SensorModels(), seed=1)
    assert [f.heading_rad for f in again[:10]] == [f.heading_rad for f in out[:10]]
    ideal = apply_models(fr, SensorModels.ideal(), seed=1)
    assert [f.speed_mps for f in ideal] == [f.speed_mps for f in fr]


def test_the_unmapped_case_never_shows_the_query_a_mapped_place() -> None:
    summer, winter = _frames(40, "summer"), _frames(40, "winter")
    mid = route_midpoint_m(summer)
    a, b = split_by_distance(summer, mid)
    assert a and b and max(f.along_track_m for f in a) < min(f.along_track_m for f in b)
    m, q = build_case("unmapped", [summer, winter])
    assert max(f.along_track_m for f in m) < min(f.along_track_m for f in q)
    m, q = build_case("unmapped-b", [summer, winter])
    assert min(f.along_track_m for f in m) > max(f.along_track_m for f in q)
    assert q[0].dt_s == 0.0 and q[0].t_s == winter[0].t_s


def test_the_reversed_drive_retraces_each_step_backwards() -> None:
    fr = _frames(10)
    back = reverse_drive(fr)
    assert [f.index for f in back] == list(range(9, -1, -1))
    assert all(f.gt_heading_rad == pytest.approx(math.pi) for f in back)
    assert back[0].dt_s == 0.0
    # each step covers the recorded step it retraces: speed * dt is the distance between them
    for prev, f in zip(back[:-1], back[1:], strict=True):
        assert f.speed_mps * f.dt_s == pytest.approx(abs(prev.gt_north_m - f.gt_north_m))
    assert all(b.t_s > a.t_s for a, b in zip(back[:-1], back[1:], strict=True))


def test_three_sessions_and_bad_cases() -> None:
    s = build_case("sessions3", [_frames(30, "summer"), _frames(30, "winter")])
    assert [x[0].session for x in s] == ["summer", "winter", "winter-again"]
    assert s[2][0].t_s > s[1][-1].t_s
    with pytest.raises(ValueError, match="unknown case"):
        build_case("sideways", [_frames(3)])
    with pytest.raises(ValueError, match="two sessions"):
        build_case("reversed", [_frames(3)])
