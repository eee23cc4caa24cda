"""Heading honesty under gyro faults: a biased or spoofed yaw rate against the real sky pipeline.

    python benchmarks/gyro_faults.py [--seconds 60] [--seed 1] [--rate-hz 20 50]

A simulated rover (``skynav.hil.rover_sim``: a square route with turns, terrain tilt, a Rayleigh
sky from the real sun position, photodiode gains, offsets and noise) gives the truth. The real
:class:`~skynav.sky_pipeline.SkyPipeline` solves the four-analyser readings at 10 Hz and feeds the
real :class:`~skynav.heading_filter.HeadingFilter`; the attitude samples carry the true roll and
pitch and a yaw rate that is biased or spoofed between ``t_on`` and ``t_off``; the estimate is
sampled at 50 Hz, as the publisher does. For every case it prints, over the estimates marked
valid during the fault (and over the whole run): how many are within 3 sigma of the truth, the
largest and 95th-percentile error, the median sigma, and how long the filter reported the gyro as
distrusted. Nothing is asserted here; ``tests/test_sky_pipeline.py`` asserts the target on a
shorter grid with the same harness.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from skynav.core.compass import CompassParams
from skynav.drivers.samples import AttitudeSample, PolarizationSample
from skynav.heading_filter import HeadingFilter
from skynav.hil.rover_sim import RoverSim, SimConfig
from skynav.sky_pipeline import SkyPipeline, mounts_from_config

TAU = 2.0 * math.pi
FORGED_HZ = 100.0  # rate of the forger's ATTITUDE


@dataclass(frozen=True)
class Fault:
    """What the attitude source reports as the body yaw rate while the fault is on (rad/s).

    kind: "none"; "bias" (truth + value); "constant" (value, whatever the vehicle does);
    "noise" (truth + white noise of standard deviation value); "square" (truth + value, the sign
    alternating every second: a bias that keeps changing); "forged": the genuine samples go on
    unchanged, and a forger (unsigned MAVLink from the autopilot's address) adds ATTITUDE at
    ``FORGED_HZ`` with zero roll and pitch and the yaw rate ``value``, interleaved with them."""

    kind: str
    value: float = 0.0
    t_on: float = 10.0
    t_off: float = math.inf

    @property
    def name(self) -> str:
        return "none" if self.kind == "none" else f"{self.kind} {self.value:g} rad/s"

    def rate(self, t: float, true_rate: float, rng: np.random.Generator) -> float:
        if self.kind in ("none", "forged") or not self.t_on <= t < self.t_off:
            return true_rate
        if self.kind == "bias":
            return true_rate + self.value
        if self.kind == "constant":
            return self.value
        if self.kind == "noise":
            return true_rate + float(rng.normal(0.0, self.value))
        if self.kind == "square":
            return true_rate + (self.value if int(t - self.t_on) % 2 == 0 else -self.value)
        raise ValueError(f"unknown fault kind {self.kind!r}")


@dataclass(frozen=True)
class CaseResult:
    fault: Fault
    rate_hz: float
    n_valid_fault: int  # valid estimates while the fault is on
    within_3sigma_fault: float  # fraction of those within 3 sigma of the truth
    max_err_deg_fault: float
    p95_err_deg_fault: float
    median_sigma_deg_fault: float
    n_valid_all: int
    within_3sigma_all: float
    valid_fraction_all: float
    distrusted_s: float  # time the filter reported the gyro distrusted
    resets: int


def _errors(h: np.ndarray, truth: np.ndarray) -> np.ndarray:
    return np.abs((h - truth + math.pi) % TAU - math.pi)


def run_case(
    fault: Fault,
    rate_hz: float = 50.0,
    seconds: float = 40.0,
    seed: int = 1,
    sky_hz: float = 10.0,
    estimate_hz: float = 50.0,
    make_filter: Callable[[], HeadingFilter] | None = None,
    variance_scale: float = 1.0,
    trace: list[tuple[float, float, float, bool]] | None = None,
) -> CaseResult:
    """One simulated run; see the module docstring. ``variance_scale`` multiplies the variance
    of every fix the filter gets (the compass over-states it on this simulator: its fixes' rms
    error is about 0.2 of their sigma; 0.045 makes them honest), to show that the result does not
    rest on that margin. ``trace``, when given, receives (t s, error rad, sigma rad, valid) of
    every estimate."""
    sim_cfg = SimConfig(seed=seed, side_m=12.0, speed_mps=1.5)
    sim = RoverSim(sim_cfg)
    units: list[dict[str, object]] = [{"unit": 0, "azimuth_deg": 0.0, "elevation_deg": 90.0}]
    units += [
        {"unit": 1 + i, "azimuth_deg": az, "elevation_deg": sim_cfg.ring_elevation_deg}
        for i, az in enumerate(sim_cfg.ring_azimuths_deg)
    ]
    for j, u in enumerate(units):  # the simulated photodiodes' factory calibration
        u["offsets"] = [float(x) for x in sim.offsets[j]]
        u["gains"] = [float(1.0 / g) for g in sim.gains[j]]
    hf = make_filter() if make_filter is not None else HeadingFilter()
    if variance_scale != 1.0:
        correct = hf.correct
        hf.correct = lambda t, z, r: correct(t, z, r * variance_scale)  # type: ignore[method-assign]
    now = [0.0]
    sky = SkyPipeline(
        mounts_from_config(units),  # type: ignore[arg-type]
        CompassParams(),
        hf,
        sim_cfg.latitude_deg,
        sim_cfg.longitude_deg,
        clock=lambda: now[0],
        unix_time=lambda t: sim_cfg.start_unix_s + t,
    )
    rng = np.random.default_rng(seed + 77)

    # one merged timeline: (time, order, kind); rates, sky readings and estimates interleave
    events: list[tuple[float, int, str]] = []
    events += [(k / rate_hz, 0, "rate") for k in range(int(seconds * rate_hz))]
    events += [(k / sky_hz + 0.003, 1, "sky") for k in range(int(seconds * sky_hz))]
    events += [(k / estimate_hz + 0.0041, 2, "est") for k in range(int(seconds * estimate_hz))]
    if fault.kind == "forged":
        first, last = fault.t_on, min(fault.t_off, seconds)
        events += [(first + (k + 0.37) / FORGED_HZ, 0, "forged")
                   for k in range(int((last - first) * FORGED_HZ))]
    events.sort()
    est_t, est_h, est_var, est_valid, est_truth, est_distrusted = [], [], [], [], [], []
    prev_pitch = None
    for t, _, kind in events:
        now[0] = t
        tr = sim.truth(t)
        if kind == "rate":
            # body rates consistent with the Euler rates of the truth (roll rate not needed)
            pitch_dot = 0.0 if prev_pitch is None else (tr.pitch_rad - prev_pitch) * rate_hz
            prev_pitch = tr.pitch_rad
            cr, sr, cp = math.cos(tr.roll_rad), math.sin(tr.roll_rad), math.cos(tr.pitch_rad)
            q = pitch_dot * cr + tr.yaw_rate_rps * sr * cp
            r = -pitch_dot * sr + tr.yaw_rate_rps * cr * cp
            r = fault.rate(t, r, rng)
            sky.on_attitude(
                AttitudeSample(t, tr.roll_rad, tr.pitch_rad, math.nan, 0.0, q, r, "simulation")
            )
        elif kind == "forged":
            sky.on_attitude(AttitudeSample(t, 0.0, 0.0, math.nan, 0.0, 0.0, fault.value, "forger"))
        elif kind == "sky":
            channels, _, _ = sim.sky(tr)
            t_ms = round(t * 1000.0)
            for unit, ch in enumerate(channels):
                raw = (float(ch[0]), float(ch[1]), float(ch[2]), float(ch[3]))
                sky.on_sample(PolarizationSample(t, t_ms, unit, math.nan, math.nan, 0, raw))
        else:
            h, var, valid, _ = hf.estimate(t)
            est_t.append(t)
            est_h.append(h)
            est_var.append(var)
            est_valid.append(valid)
            est_truth.append(tr.heading_rad)
            est_distrusted.append(bool(getattr(hf, "gyro_distrusted", False)))
    ts = np.array(est_t)
    h = np.array(est_h)
    sigma = np.sqrt(np.array(est_var))
    valid = np.array(est_valid)
    err = _errors(h, np.array(est_truth))
    inside = err <= 3.0 * sigma
    if trace is not None:
        trace.extend(zip(ts.tolist(), err.tolist(), sigma.tolist(), valid.tolist(), strict=True))
    on = (ts >= fault.t_on) & (ts < fault.t_off) if fault.kind != "none" else ts >= 0.0
    vf, va = valid & on, valid

    def frac(mask: np.ndarray) -> float:
        return float(inside[mask].mean()) if mask.any() else math.nan

    def pct(x: np.ndarray, q: float) -> float:
        return float(np.percentile(x, q)) if x.size else math.nan

    return CaseResult(
        fault=fault,
        rate_hz=rate_hz,
        n_valid_fault=int(vf.sum()),
        within_3sigma_fault=frac(vf),
        max_err_deg_fault=math.degrees(float(err[vf].max())) if vf.any() else math.nan,
        p95_err_deg_fault=math.degrees(pct(err[vf], 95)),
        median_sigma_deg_fault=math.degrees(pct(sigma[vf], 50)),
        n_valid_all=int(va.sum()),
        within_3sigma_all=frac(va),
        valid_fraction_all=float(valid.mean()),
        distrusted_s=float(np.sum(est_distrusted)) / estimate_hz,
        resets=hf.reset_counter,
    )


# Forged yaw rates (rad/s): none (a still vehicle), slow and fast turns either way.
FORGED_RATES = (0.0, 0.2, -0.2, 0.5, 1.0)

DEFAULT_FAULTS = (
    Fault("none"),
    *(Fault("bias", b) for b in (0.01, 0.02, 0.05, -0.05, 0.1, -0.1)),
    Fault("bias", 0.05, 10.0, 20.0),  # the case: off by 0.05 rad/s for 10 s
    *(Fault("bias", b) for b in (0.3, 1.0, 3.0)),
    *(Fault("constant", c) for c in (0.0, 0.3, 3.0, -30.0)),
    Fault("noise", 1.0),
    Fault("square", 0.3),
    *(Fault("forged", v) for v in FORGED_RATES),
)


def format_row(r: CaseResult) -> str:
    return (
        f"| {r.fault.name:<20} | {r.rate_hz:4.0f} | {r.n_valid_fault:5d} | "
        f"{100 * r.within_3sigma_fault:6.2f} % | {r.max_err_deg_fault:7.2f} | "
        f"{r.p95_err_deg_fault:6.2f} | {r.median_sigma_deg_fault:6.2f} | "
        f"{100 * r.within_3sigma_all:6.2f} % | {100 * r.valid_fraction_all:5.1f} % | "
        f"{r.distrusted_s:6.1f} | {r.resets:3d} |"
    )


HEADER = (
    "| fault (from t = 10 s)  | Hz   | valid | in 3 sigma | max deg | p95 deg | med sigma | "
    "whole run in 3 sigma | valid | distrusted s | resets |\n"
    "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="simulated seconds per case")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--rate-hz", type=float, nargs="+", default=[20.0, 50.0],
                    help="attitude (yaw rate) sample rates to run")
    ap.add_argument("--variance-scale", type=float, default=1.0,
                    help="multiply the compass's fix variances (0.045: honest on this simulator)")
    args = ap.parse_args()
    print(HEADER)
    worst = 1.0
    for fault in DEFAULT_FAULTS:
        for hz in args.rate_hz:
            r = run_case(fault, hz, args.seconds, args.seed, variance_scale=args.variance_scale)
            worst = min(worst, r.within_3sigma_fault)
            print(format_row(r), flush=True)
    print(f"\nworst case: {100 * worst:.2f} % of the valid estimates within 3 sigma")


if __name__ == "__main__":
    main()
