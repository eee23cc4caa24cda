"""Rover-like sensors for replays: a wheel odometer and a skylight compass with measured errors.

A replay of a recorded drive knows the truth (GPS positions and course); a rover does not. Feeding
the core the truth hides what breaks a map (docs/replay.md, "Inputs"): an odometer with a scale
error makes every sequence longer or shorter than the map's, and a compass whose errors have a
bias and a heavy tail turns every dead-reckoned path. These models turn the truth into what a
rover's sensors would give, seeded, one draw per session (a session is one drive: its bias and
scale are its own).

Odometer (:class:`OdometerModel`)::

    v_meas = v_true * (1 + scale_error) * (1 + noise * n_k),   n_k ~ N(0, 1) per frame

``scale_error`` is the calibration error of the wheel circumference (a worn or under-inflated
tyre: a few per cent), ``noise`` the relative per-frame error (slip, quantisation). The default
(+4 %, 5 %) is a poorly calibrated rover; ``OdometerModel.ideal()`` feeds the true speed.

Compass (:class:`CompassModel`): the error distribution E1 measures on the real sky
(``skynav.replay.skylight_eval`` on the Sardinia recordings, docs/results.md)::

    psi_meas = psi_true + b + s * t_nu,      b ~ N(bias_mean, bias_sd) once per session,
                                             t_nu Student's t with nu degrees of freedom
    valid with probability valid_fraction (a cloud, the sun behind a tree: no fix);
    a fraction outlier_rate of the valid samples is uniform on the circle (a confidently wrong
    fix); the declared sigma is ``sigma_deg``.

The parameters are fitted by :func:`fit_compass_model` from E1's ``samples.csv`` (open sky,
valid samples, the error against the session reference): the bias of a session is its median
error, the scale and nu match the 50 / 95 / 99 % quantiles of the residuals' magnitude. The
defaults below are that fit on ``skylight/dev`` (reproduce:
``python -m skynav.replay.sensor_models fit out/e1/samples.csv`` after E1; the fit itself is tested
on samples drawn from a known model, ``tests/test_sensor_models.py``).
``CompassModel.gaussian(1.0)`` is the ideal option (the GPS course plus N(0, 1 deg)).

Pure functions of their seeds; numpy only.
"""

from __future__ import annotations

import argparse
import csv
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .generic_dataset import ReplayFrame

TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class OdometerModel:
    """A wheel odometer (module docstring). scale_error, noise: dimensionless (0.04 = 4 %)."""

    scale_error: float = 0.04
    noise: float = 0.05

    def __post_init__(self) -> None:
        if not (math.isfinite(self.scale_error) and -0.5 < self.scale_error < 0.5):
            raise ValueError(f"odometer scale_error must be in (-0.5, 0.5), got {self.scale_error}")
        if not (math.isfinite(self.noise) and 0.0 <= self.noise < 0.5):
            raise ValueError(f"odometer noise must be in [0, 0.5), got {self.noise}")

    @classmethod
    def ideal(cls) -> OdometerModel:
        return cls(0.0, 0.0)

    @property
    def is_ideal(self) -> bool:
        return self.scale_error == 0.0 and self.noise == 0.0

    def speeds(self, true_mps: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Measured speeds (m/s) for the true speeds ``true_mps`` (m/s, NaN kept). A reading is
        never negative (an odometer counts distance)."""
        v = np.asarray(true_mps, dtype=np.float64)
        n = rng.standard_normal(v.shape[0])
        return np.maximum(v * (1.0 + self.scale_error) * (1.0 + self.noise * n), 0.0)


@dataclass(frozen=True)
class CompassModel:
    """A skylight compass (module docstring). Angles in degrees; rates dimensionless.

    kind "e1": bias + scaled Student t (the fit of E1); kind "gaussian": N(0, scale_deg), no bias,
    always valid, no outliers (the ideal option)."""

    kind: str = "e1"
    bias_mean_deg: float = 0.0
    bias_sd_deg: float = 2.3
    scale_deg: float = 1.43
    nu: float = 5.0
    valid_fraction: float = 0.93
    outlier_rate: float = 0.0005
    sigma_deg: float = 1.4

    def __post_init__(self) -> None:
        if self.kind not in ("e1", "gaussian"):
            raise ValueError(f"compass model kind must be 'e1' or 'gaussian', got {self.kind!r}")
        for name in ("bias_sd_deg", "scale_deg", "sigma_deg"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"compass {name} must be a finite number >= 0, got {v}")
        if not (math.isfinite(self.nu) and self.nu > 2.0):
            raise ValueError(f"compass nu must be > 2 (a finite variance), got {self.nu}")
        if not 0.0 < self.valid_fraction <= 1.0:
            raise ValueError(f"compass valid_fraction must be in (0, 1], got {self.valid_fraction}")
        if not 0.0 <= self.outlier_rate < 0.5:
            raise ValueError(f"compass outlier_rate must be in [0, 0.5), got {self.outlier_rate}")

    @classmethod
    def gaussian(cls, sigma_deg: float = 1.0) -> CompassModel:
        return cls(kind="gaussian", bias_mean_deg=0.0, bias_sd_deg=0.0, scale_deg=sigma_deg,
                   nu=1e9, valid_fraction=1.0, outlier_rate=0.0, sigma_deg=sigma_deg)

    def headings(self, true_rad: np.ndarray, rng: np.random.Generator
                 ) -> tuple[np.ndarray, np.ndarray]:
        """(measured headings rad in [0, 2 pi), NaN where invalid; valid flags) for the true
        headings ``true_rad`` (rad, NaN = no truth: invalid). One session: one bias draw."""
        psi = np.asarray(true_rad, dtype=np.float64)
        n = psi.shape[0]
        if self.kind == "gaussian":
            err = math.radians(self.scale_deg) * rng.standard_normal(n)
            valid = np.isfinite(psi)
        else:
            bias = math.radians(self.bias_mean_deg + self.bias_sd_deg * rng.standard_normal())
            err = bias + math.radians(self.scale_deg) * rng.standard_t(self.nu, n)
            outlier = rng.random(n) < self.outlier_rate
            err = np.where(outlier, rng.uniform(-math.pi, math.pi, n), err)
            valid = np.isfinite(psi) & (rng.random(n) < self.valid_fraction)
        meas = np.where(valid, np.mod(psi + err, TWO_PI), np.nan)
        return meas, valid


@dataclass(frozen=True)
class SensorModels:
    """The odometer and compass a replay feeds the core (rover-like by default)."""

    odometer: OdometerModel = OdometerModel()
    compass: CompassModel = CompassModel()

    @classmethod
    def ideal(cls) -> SensorModels:
        """The true speed and the GPS course plus N(0, 1 deg), as earlier releases replayed."""
        return cls(OdometerModel.ideal(), CompassModel.gaussian(1.0))

    def describe(self) -> dict[str, object]:
        return {"odometer": self.odometer.__dict__.copy(), "compass": self.compass.__dict__.copy()}


def apply_models(frames: Sequence[ReplayFrame], models: SensorModels, seed: int
                 ) -> list[ReplayFrame]:
    """One session's frames with the modelled sensors' readings in place of the truth.

    The truth the models start from: ``gt_heading_rad`` (the course) where it is known, else the
    frame's heading; ``speed_mps`` (the dataset's ground speed). A dark frame keeps an invalid
    heading (no sky in a tunnel). Ground-truth fields are kept as they are (the metrics use them).
    """
    if not frames:
        return []
    rng = np.random.default_rng(seed)
    true_psi = np.array([
        f.gt_heading_rad if math.isfinite(f.gt_heading_rad)
        else (f.heading_rad if f.heading_valid else math.nan) for f in frames])
    true_psi = np.where([f.dark for f in frames], np.nan, true_psi)
    speeds = np.array([np.nan if f.speed_mps is None else f.speed_mps for f in frames])
    psi, valid = models.compass.headings(true_psi, rng)
    v = models.odometer.speeds(speeds, rng)
    sigma = math.radians(models.compass.sigma_deg)
    out = []
    for f, h, ok, s in zip(frames, psi, valid, v, strict=True):
        out.append(replace(
            f, heading_rad=float(h) if ok else math.nan, heading_valid=bool(ok),
            heading_sigma_rad=sigma,
            speed_mps=None if f.speed_mps is None else float(s)))
    return out


# --------------------------------------------------------------------------------------------------
# fitting the compass model to E1
# --------------------------------------------------------------------------------------------------

#: The quantiles of Student's t (0.75, 0.975, 0.995: |t| at 50 / 95 / 99 %) for the nu tried by
#: the fit, from scipy.stats.t.ppf (printed once; scipy is not a dependency). The test checks
#: them against numpy's t sampler.
_T_QUANTILES = {
    3.0: (0.7649, 3.1824, 5.8409),
    4.0: (0.7407, 2.7764, 4.6041),
    5.0: (0.7267, 2.5706, 4.0321),
    6.0: (0.7176, 2.4469, 3.7074),
    8.0: (0.7064, 2.3060, 3.3554),
    12.0: (0.6955, 2.1788, 3.0545),
    30.0: (0.6828, 2.0423, 2.7500),
}


@dataclass(frozen=True)
class CompassFit:
    sessions: int
    samples: int
    bias_mean_deg: float
    bias_sd_deg: float
    scale_deg: float
    nu: float
    valid_fraction: float
    sigma_median_deg: float
    residual_q50_q95_q99_deg: tuple[float, float, float]


def fit_compass_model(rows: Iterable[dict[str, str]], sun_up_only: bool = True) -> CompassFit:
    """Fit :class:`CompassModel`'s parameters to E1 samples (``samples.csv`` rows: ``session``,
    ``open_sky``, ``valid``, ``error_deg``, ``sigma_deg``, ``sun_altitude_deg``).

    Open-sky samples only, with the sun above the horizon when ``sun_up_only`` (a night sample is
    never valid: it says nothing of the availability by day)."""
    errs: dict[str, list[float]] = {}
    sig: list[float] = []
    n_all = n_valid = 0
    for r in rows:
        if r.get("open_sky") != "True":
            continue
        alt = float(r.get("sun_altitude_deg") or "nan")
        if sun_up_only and not alt > 0.0:
            continue
        n_all += 1
        e = float(r.get("error_deg") or "nan")
        if r.get("valid") == "True" and math.isfinite(e):
            n_valid += 1
            errs.setdefault(r["session"], []).append(e)
            sig.append(float(r["sigma_deg"]))
    if not errs:
        raise ValueError("no valid open-sky samples to fit")
    biases = np.array([np.median(v) for v in errs.values()])
    res = np.concatenate([np.asarray(v) - b for v, b in zip(errs.values(), biases, strict=True)])
    q = np.quantile(np.abs(res), (0.5, 0.95, 0.99))
    # nu: the tail shape (q99 / q50, q95 / q50 against t's); scale from the median
    best_nu, best_cost = 5.0, math.inf
    for nu, tq in _T_QUANTILES.items():
        cost = (math.log(q[1] / q[0]) - math.log(tq[1] / tq[0])) ** 2 + (
            math.log(q[2] / q[0]) - math.log(tq[2] / tq[0])) ** 2
        if cost < best_cost:
            best_nu, best_cost = nu, cost
    scale = float(q[0] / _T_QUANTILES[best_nu][0])
    return CompassFit(
        sessions=len(errs), samples=int(res.size), bias_mean_deg=float(biases.mean()),
        bias_sd_deg=float(biases.std(ddof=1)) if biases.size > 1 else 0.0, scale_deg=scale,
        nu=best_nu, valid_fraction=n_valid / n_all if n_all else math.nan,
        sigma_median_deg=float(np.median(sig)),
        residual_q50_q95_q99_deg=(float(q[0]), float(q[1]), float(q[2])),
    )


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m skynav.replay.sensor_models",
        description="Fit the replay's compass model to E1's samples.csv and print it.")
    sub = ap.add_subparsers(dest="cmd", required=True)
    fit = sub.add_parser("fit", help="fit the compass model to an E1 samples.csv")
    fit.add_argument("samples", type=Path, help="samples.csv written by skylight_eval")
    a = ap.parse_args(argv)
    with a.samples.open(newline="", encoding="utf-8") as fh:
        f = fit_compass_model(csv.DictReader(fh))
    print(f"sessions {f.sessions}, valid samples {f.samples}")
    print(f"bias: mean {f.bias_mean_deg:.2f} deg, sd between sessions {f.bias_sd_deg:.2f} deg")
    print("residual |e| q50 / q95 / q99: " + " / ".join(
        f"{x:.2f}" for x in f.residual_q50_q95_q99_deg) + " deg")
    print(f"Student t: nu {f.nu:g}, scale {f.scale_deg:.2f} deg")
    print(f"valid fraction (sun up) {f.valid_fraction:.3f}, declared sigma median "
          f"{f.sigma_median_deg:.2f} deg")
    print("model bias_sd (rms of the session biases about 0): "
          f"{math.hypot(f.bias_mean_deg, f.bias_sd_deg):.2f} deg")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
