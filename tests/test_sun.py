"""Tests of skynav.core.sun against the SPA report's worked example, pvlib and published delta T."""

from __future__ import annotations

import datetime as dt
import math

import numpy as np
import pytest
from skynav.core.errors import ParameterError
from skynav.core.sun import (
    delta_t_estimate,
    earth_heliocentric,
    nutation,
    sun_position,
    sun_positions,
    sun_vector_ned,
)

pvlib = pytest.importorskip("pvlib", reason="pvlib is the independent reference (test extra)")
pd = pytest.importorskip("pandas", reason="pvlib needs pandas")
from pvlib import solarposition  # noqa: E402

T_1950 = dt.datetime(1950, 1, 1, tzinfo=dt.UTC).timestamp()
T_2100 = dt.datetime(2100, 1, 1, tzinfo=dt.UTC).timestamp()


def _wrapped_deg(a: np.ndarray) -> np.ndarray:
    return (np.asarray(a) + 180.0) % 360.0 - 180.0


# --- The worked example of Reda & Andreas (2004), NREL/TP-560-34302, Table A5.1 -----------------
# 2003-10-17 12:30:30 local time, UTC-7; lat 39.742476, lon -105.1786, elevation 1830.14 m,
# pressure 820 mbar, temperature 11 C, delta T 67 s, delta UT1 0.
EXAMPLE_T = dt.datetime(2003, 10, 17, 19, 30, 30, tzinfo=dt.UTC).timestamp()
EXAMPLE_SITE = (39.742476, -105.1786, 1830.14)


def _spa_refraction_deg(e0_deg: float, pressure_mbar: float, temp_c: float) -> float:
    """SPA eq. 42, written out here independently of the module (which returns true altitude)."""
    return (
        pressure_mbar / 1010.0
        * 283.0 / (273.0 + temp_c)
        * 1.02 / (60.0 * math.tan(math.radians(e0_deg + 10.3 / (e0_deg + 5.11))))
    )


def test_spa_report_worked_example() -> None:
    az, alt = sun_position(EXAMPLE_T, *EXAMPLE_SITE, 67.0)
    e0 = math.degrees(alt)
    zenith = 90.0 - (e0 + _spa_refraction_deg(e0, 820.0, 11.0))
    # The report prints 5 decimals: 50.11162 and 194.34024.
    assert zenith == pytest.approx(50.11162, abs=1e-5)
    assert math.degrees(az) == pytest.approx(194.34024, abs=1e-5)


def test_spa_report_intermediate_values() -> None:
    jd = EXAMPLE_T / 86400.0 + 2440587.5
    jce = (jd + 67.0 / 86400.0 - 2451545.0) / 36525.0
    lon, lat, radius = earth_heliocentric(jce / 10.0)
    assert lon == pytest.approx(24.0182616917, abs=1e-9)
    assert lat == pytest.approx(-0.0001011219, abs=1e-9)
    assert radius == pytest.approx(0.9965422974, abs=1e-9)
    d_psi, d_eps = nutation(jce)
    assert d_psi == pytest.approx(-0.00399840, abs=1e-8)
    assert d_eps == pytest.approx(0.00166657, abs=1e-8)


def test_against_pvlib_spa_random_cases() -> None:
    rng = np.random.default_rng(20240517)
    n = 1200
    t = rng.uniform(T_1950, T_2100, n)
    lat = rng.uniform(-80.0, 80.0, n)
    lon = rng.uniform(-180.0, 180.0, n)
    elev = rng.uniform(0.0, 4000.0, n)
    # Any delta T will do as long as both get the same one; use the estimate with some spread.
    delta_t = np.array([delta_t_estimate(1970.0 + x / 31556952.0) for x in t])
    delta_t += rng.uniform(-5.0, 5.0, n)

    times = pd.to_datetime(t, unit="s", utc=True)
    ref = solarposition.spa_python(times, lat, lon, elev, delta_t=delta_t)
    # The array call broadcasts per case; confirm on a few cases with scalar calls.
    for i in (0, 17, n - 1):
        one = solarposition.spa_python(times[i : i + 1], lat[i], lon[i], elev[i],
                                       delta_t=delta_t[i])
        assert one["azimuth"].iloc[0] == pytest.approx(ref["azimuth"].iloc[i], abs=1e-9)

    ours = np.array([sun_position(t[i], lat[i], lon[i], elev[i], delta_t[i]) for i in range(n)])
    az_err = np.abs(_wrapped_deg(np.degrees(ours[:, 0]) - ref["azimuth"].to_numpy()))
    alt_err = np.abs(np.degrees(ours[:, 1]) - ref["elevation"].to_numpy())
    defined = ref["elevation"].to_numpy() <= 89.5
    print(f"\nSPA vs pvlib over {n} cases: max |azimuth error| {az_err[defined].max():.2e} deg "
          f"({defined.sum()} cases), max |altitude error| {alt_err.max():.2e} deg")
    assert defined.sum() > 0.99 * n
    assert az_err[defined].max() <= 0.01
    assert alt_err.max() <= 0.01
    assert np.all((ours[:, 0] >= 0.0) & (ours[:, 0] < 2.0 * math.pi))


def test_sun_positions_array_at_one_site_against_pvlib() -> None:
    lat, lon, elev = 39.258648, 8.440184, 0.0  # the Sardinia recordings' site
    t = dt.datetime(2022, 5, 12, tzinfo=dt.UTC).timestamp() + np.arange(0.0, 86400.0, 600.0)
    az, alt = sun_positions(t, lat, lon, elev, 69.2)
    ref = solarposition.spa_python(pd.to_datetime(t, unit="s", utc=True), lat, lon, elev,
                                   delta_t=69.2)
    assert np.abs(_wrapped_deg(np.degrees(az) - ref["azimuth"].to_numpy())).max() < 1e-4
    assert np.abs(np.degrees(alt) - ref["elevation"].to_numpy()).max() < 1e-4


def test_nan_delta_t_uses_the_estimate() -> None:
    t = dt.datetime(2022, 5, 12, 10, tzinfo=dt.UTC).timestamp()
    year = 2022.0 + (31 + 28 + 31 + 30 + 11 + 10 / 24) / 365.0
    explicit = sun_position(t, 39.26, 8.44, 0.0, delta_t_estimate(year))
    implicit = sun_position(t, 39.26, 8.44)
    # The module's decimal year differs from this calendar one by hours: delta T by microseconds.
    assert implicit[0] == pytest.approx(explicit[0], abs=1e-9)
    assert implicit[1] == pytest.approx(explicit[1], abs=1e-9)


# --- delta T ------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("year", "observed_s"),
    # Observed delta T (IERS / Astronomical Almanac, as tabulated by Espenak & Meeus), seconds.
    [(1955.0, 31.07), (1960.0, 33.15), (1965.0, 35.73), (1970.0, 40.18), (1975.0, 45.48),
     (1980.0, 50.54), (1985.0, 54.34), (1990.0, 56.86), (1995.0, 60.78), (2000.0, 63.83),
     (2005.0, 64.69)],
)
def test_delta_t_matches_observed_values(year: float, observed_s: float) -> None:
    assert delta_t_estimate(year) == pytest.approx(observed_s, abs=1.0)


def test_delta_t_agrees_with_pvlib_polynomials() -> None:
    from pvlib import spa

    years = np.repeat(np.arange(1700, 2200), 12)
    months = np.tile(np.arange(1, 13), 500)
    ref = spa.calculate_deltat(years, months)
    ours = np.array([delta_t_estimate(y + (m - 0.5) / 12.0) for y, m in zip(years, months,
                                                                            strict=True)])
    assert np.abs(ours - ref).max() < 1e-6


# --- sun vector and parameter checks ---------------------------------------------------------


@pytest.mark.parametrize(
    ("az_deg", "alt_deg", "expected"),
    [(0.0, 0.0, [1.0, 0.0, 0.0]), (90.0, 0.0, [0.0, 1.0, 0.0]), (180.0, 0.0, [-1.0, 0.0, 0.0]),
     (0.0, 90.0, [0.0, 0.0, -1.0]), (45.0, 30.0,
                                     [0.75**0.5 * 0.5**0.5, 0.75**0.5 * 0.5**0.5, -0.5])],
)
def test_sun_vector_ned(az_deg: float, alt_deg: float, expected: list[float]) -> None:
    v = sun_vector_ned(math.radians(az_deg), math.radians(alt_deg))
    np.testing.assert_allclose(v, expected, atol=1e-15)


@pytest.mark.parametrize(
    ("lat", "lon", "elev", "name"),
    [(91.0, 0.0, 0.0, "lat_deg"), (math.nan, 0.0, 0.0, "lat_deg"), (0.0, math.inf, 0.0, "lon_deg"),
     (0.0, 0.0, 1.0e6, "elevation_m")],
)
def test_bad_site_raises_parameter_error(lat: float, lon: float, elev: float, name: str) -> None:
    with pytest.raises(ParameterError) as info:
        sun_position(EXAMPLE_T, lat, lon, elev)
    assert info.value.name == name


def test_nonfinite_time_raises_parameter_error() -> None:
    with pytest.raises(ParameterError):
        sun_position(math.nan, 0.0, 0.0)
    with pytest.raises(ParameterError):
        sun_positions(np.array([0.0, math.inf]), 0.0, 0.0)
