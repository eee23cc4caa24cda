"""E1 (docs/evaluation.md): absolute heading from the real sky, replayed through the sky compass.

Usage::

    python -m skynav.replay.skylight_eval DATASET --out DIR [--skip-bad] [--no-calibration]
        [--no-sky-model] [--no-sun-side] [--half A|B] [--phi-sigma-deg X] [--sigma-floor-deg Y]
        [--cost-min-sun-alt-deg Z] [--calibration-from-previous]

DATASET is a skylight session folder or a folder of them (see
:mod:`skynav.replay.skylight_sessions`). Every sample goes $PSKYR sentences -> parser ->
calibration -> :class:`skynav.core.compass.SkyCompass` with the site and the sample's UTC time
(the robot was levelled: roll = pitch = 0). The IMU reaches the compass nowhere; it gives the
calibration spin its relative heading (as a gyro would) and the evaluation its reference.

Calibration, per session, from its first recording only (the start-up spin): dark offsets from the
dataset's night samples, the two identity gains, then the sky-model step (analyser rotation and
(0, 90) gain ratio per unit), see :mod:`skynav.replay.skylight_calibration`.

References (the IMU yaw is counter-clockwise positive, so heading = offset - imu_yaw):

* session reference (the E1 metric): one offset per session, the circular median of
  (estimate + imu_yaw) over its valid samples. A session whose offset is beyond +-20 deg is
  failed (the IMU was zeroed facing magnetic north, so a 180-deg ambiguity error would otherwise
  hide in the offset); its errors are then taken against offset 0 so that they count as the
  false-valid samples they are.
* recording reference (diagnostic and sigma coverage): one offset per recording (a 40-s turn).
  It removes what is wrong with the reference itself between recordings: the IMU was
  re-initialised every 3-4 recordings (steps of up to 10 deg) and drifts between them, and each
  recording's UTC start is a model good to +-4..10 min (up to 6 deg of sun azimuth at noon).
  It also removes any compass error that is constant over a whole turn, so it is never used for
  the failed-session test.
* IMU-initialisation reference: one offset per run of recordings between two IMU
  initialisations, which the recordings show themselves (``imu_initialisations``): a freshly
  initialised IMU starts its first recording at |yaw| < 0.3 deg, while "turn back to IMU zero"
  before the others stops 0.35-0.65 deg short (every session of dev). It removes the steps of the
  re-initialisations, found without the compass, and keeps everything else (the drift inside a
  run, the UTC model's error, a compass error that changes between recordings) charged to the
  compass: 3 or 4 offsets per session against 12 for the recording reference.

Sigma coverage: the fraction of valid samples whose |error| is within 1, 2, 3 declared sigma.
``sigma_coverage_k`` uses the recording reference (the reference's own errors removed, a
turn-constant compass error removed with them); ``sigma_coverage_session_k`` uses the session
reference (every reference error counted against the compass). The honest figure lies between
the two; nothing is added to sigma for the reference.

Halves: ``split_halves`` orders the sessions of each sky class by mean sun altitude and deals
them alternately to A and B, so both halves span the day; parameters were tuned on A only.

Writes DIR/samples.csv (one row per sample), DIR/metrics.json and three PNG plots.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..core.compass import CompassParams, SkyCompass, calibrate_channels, unit_intensities
from ..core.skylight import ring_mount
from ..core.sun import sun_position
from .metrics import circular_median, wrap_pi_array
from .skylight_calibration import (
    ChannelCalibration,
    SkyModelCalibration,
    calibrate_recordings,
    dark_offsets,
    fit_sky_model,
)
from .skylight_sessions import SATURATION_COUNTS, Session, read_dataset

FAILED_OFFSET_DEG = 20.0
MAX_PAIR_MISMATCH = 0.3
"""Pair-sum check of a unit's sample (see calibrate_channels): healthy units stay within about
0.2 even uncalibrated, glitching channels (ADC overflow to 32768, jumps to ~10^4) are far off."""
FALSE_VALID_DEG = 20.0
NIGHT_SUN_DEG = -5.0
SUN_BANDS_DEG = (-90.0, 0.0, 15.0, 30.0, 45.0, 60.0, 75.0, 90.0)
"""Edges of the sun-altitude bands of the per-band table [deg]; a band is (lo, hi]."""
LOG_COLUMNS = (
    "session", "half", "open_sky", "recording", "t_s", "unix_time_s", "imu_yaw_deg",
    "sun_azimuth_deg", "sun_altitude_deg", "psi_deg", "sigma_deg", "valid", "status",
    "resolved_by", "n_units_used", "reference_deg", "error_deg", "error_recording_offset_deg",
    "imu_init", "error_imu_init_offset_deg", "step_ms",
)


def unit_mounts(
    session: Session, analyser_rotation_rad: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(d, r1, r2) (K, 3) ring mounts of the session's units in the body frame (FRD), with an
    optional analyser rotation per unit [rad] (from the sky-model calibration)."""
    g = session.geometry
    rot = np.zeros(g.n_units) if analyser_rotation_rad is None else analyser_rotation_rad
    mounts = [
        ring_mount(math.radians(a), math.radians(e), float(r))
        for a, e, r in zip(g.azimuth_deg, g.elevation_deg, rot, strict=True)
    ]
    return tuple(np.array([m[i] for m in mounts]) for i in range(3))  # type: ignore[return-value]


def _sun_altitudes_deg(session: Session) -> list[np.ndarray]:
    out = []
    for r in session.recordings:
        alt = np.array(
            [sun_position(float(t), session.lat_deg, session.lon_deg)[1] for t in r.unix_time_s]
        )
        out.append(np.degrees(alt))
    return out


def night_offsets(
    sessions: Sequence[Session], altitudes: dict[str, list[np.ndarray]] | None = None
) -> tuple[np.ndarray | None, int]:
    """Dark offsets (K, 4) from every night sample (sun < -5 deg) of the dataset, and how many
    samples gave them; (None, 0) when the data has no night samples. ``altitudes`` (per session
    name, per recording, deg) saves recomputing the sun."""
    chunks = []
    for s in sessions:
        alts = altitudes[s.name] if altitudes is not None else _sun_altitudes_deg(s)
        for r, alt in zip(s.recordings, alts, strict=True):
            chunks.append(r.raw[alt < NIGHT_SUN_DEG])
    night = np.concatenate(chunks, axis=0) if chunks else np.empty((0, 0, 4))
    if night.shape[0] == 0:
        return None, 0
    return dark_offsets(night), int(night.shape[0])


def split_halves(
    sessions: Sequence[Session], altitudes: dict[str, list[np.ndarray]]
) -> dict[str, str]:
    """Session name -> "A" or "B": per sky class (open, canopy), sessions ordered by mean sun
    altitude (then name) and dealt alternately, the lowest to A."""
    halves: dict[str, str] = {}
    for open_sky in (True, False):
        group = [s for s in sessions if s.open_sky == open_sky]

        def mean_alt(s: Session) -> float:
            alts = [a for a in altitudes[s.name] if a.size]
            return float(np.mean(np.concatenate(alts))) if alts else math.nan

        group.sort(key=lambda s: (mean_alt(s), s.name))
        for i, s in enumerate(group):
            halves[s.name] = "AB"[i % 2]
    return halves


def _start_time(session: Session) -> float:
    """UTC of the session's first sample [s] (NaN without samples)."""
    starts = [float(r.unix_time_s[0]) for r in session.recordings if r.n_samples]
    return min(starts) if starts else math.nan


def _previous_sessions(sessions: Sequence[Session]) -> dict[str, Session]:
    """Session name -> the session of the same UTC day and sky class that started last before
    it (sessions with the sun below the horizon at their start are not used as calibrations)."""
    out = {}
    for s in sessions:
        t = _start_time(s)
        earlier = [
            p for p in sessions
            if p.open_sky == s.open_sky and _start_time(p) < t
            and math.floor(_start_time(p) / 86400.0) == math.floor(t / 86400.0)
            and sun_position(_start_time(p), p.lat_deg, p.lon_deg)[1] > 0.0
        ]
        if earlier:
            out[s.name] = max(earlier, key=_start_time)
    return out


# A recording whose first IMU yaw is within this of zero starts a new IMU initialisation (deg).
IMU_INIT_START_DEG = 0.3


def imu_initialisations(first_yaw_deg: Sequence[float]) -> list[int]:
    """The IMU initialisation (0, 1, ...) each recording of a session belongs to, from the first
    IMU yaw of each recording (deg, in order): the first recording starts one, and so does any
    recording that starts within ``IMU_INIT_START_DEG`` of zero (a fresh IMU); the others were
    turned back to the IMU's zero, which the robot's controller leaves 0.35-0.65 deg short."""
    out: list[int] = []
    block = -1
    for k, y in enumerate(first_yaw_deg):
        if k == 0 or abs(y) < IMU_INIT_START_DEG:
            block += 1
        out.append(block)
    return out


def _stats(err: np.ndarray) -> tuple[float, float]:
    if err.size == 0:
        return math.nan, math.nan
    return float(np.median(err)), float(np.percentile(err, 95))


def sigma_coverage(err_deg: np.ndarray, sigma_deg: np.ndarray) -> tuple[float, float, float]:
    """Fractions of samples with |err| <= 1, 2, 3 sigma (NaN errors count as not covered: a
    valid sample without a reference error is not expected). NaN when there is no sample."""
    err = np.abs(np.asarray(err_deg, dtype=np.float64))
    sig = np.asarray(sigma_deg, dtype=np.float64)
    if err.size == 0:
        return math.nan, math.nan, math.nan
    z = np.where(np.isfinite(err) & (sig > 0.0), err / np.where(sig > 0.0, sig, 1.0), np.inf)
    return tuple(float(np.mean(z <= k)) for k in (1.0, 2.0, 3.0))  # type: ignore[return-value]


def _columns(rows: list[dict[str, object]]) -> dict[str, np.ndarray]:
    return {
        "valid": np.array([bool(r["valid"]) for r in rows], dtype=bool),
        "err": np.array([float(r["error_deg"]) for r in rows]),
        "err_rec": np.array([float(r["error_recording_offset_deg"]) for r in rows]),
        "err_init": np.array([float(r.get("error_imu_init_offset_deg", math.nan))  # type: ignore[arg-type]
                              for r in rows]),
        "sigma": np.array([float(r["sigma_deg"]) for r in rows]),
        "alt": np.array([float(r["sun_altitude_deg"]) for r in rows]),
        "rec": np.array([int(r["recording"]) for r in rows]),
    }


def _error_keys(c: dict[str, np.ndarray], sel: np.ndarray) -> dict[str, object]:
    """Error, validity and coverage figures of the samples ``sel`` (a boolean mask)."""
    valid = c["valid"] & sel
    n_valid = int(valid.sum())
    med, p95 = _stats(c["err"][valid])
    med_h, p95_h = _stats(c["err"][valid & (c["rec"] > 1)])
    med_r, p95_r = _stats(c["err_rec"][valid])
    cov = sigma_coverage(c["err_rec"][valid], c["sigma"][valid])
    cov_s = sigma_coverage(c["err"][valid], c["sigma"][valid])
    med_i, p95_i = _stats(c["err_init"][valid])
    cov_i = sigma_coverage(c["err_init"][valid], c["sigma"][valid])
    n = int(sel.sum())
    return {
        "frames": n,
        "valid_fraction": float(valid.sum() / n) if n else math.nan,
        "heading_median_deg": med,
        "heading_p95_deg": p95,
        "heading_median_deg_heldout": med_h,
        "heading_p95_deg_heldout": p95_h,
        "diagnostic_median_deg_recording_offset": med_r,
        "diagnostic_p95_deg_recording_offset": p95_r,
        "false_valid_fraction": float((c["err"][valid] > FALSE_VALID_DEG).sum() / n_valid)
        if n_valid
        else math.nan,
        "sigma_median_deg": float(np.median(c["sigma"][valid])) if n_valid else math.nan,
        "sigma_coverage_1": cov[0],
        "sigma_coverage_2": cov[1],
        "sigma_coverage_3": cov[2],
        "sigma_coverage_session_1": cov_s[0],
        "sigma_coverage_session_2": cov_s[1],
        "sigma_coverage_session_3": cov_s[2],
        "median_deg_imu_init_offset": med_i,
        "p95_deg_imu_init_offset": p95_i,
        "sigma_coverage_imu_init_1": cov_i[0],
        "sigma_coverage_imu_init_2": cov_i[1],
        "sigma_coverage_imu_init_3": cov_i[2],
    }


def band_table(rows: list[dict[str, object]]) -> list[dict[str, object]]:
    """One entry per sun-altitude band (SUN_BANDS_DEG) with the samples of ``rows`` in it."""
    if not rows:
        return []
    c = _columns(rows)
    out = []
    for lo, hi in zip(SUN_BANDS_DEG[:-1], SUN_BANDS_DEG[1:], strict=True):
        sel = (c["alt"] > lo) & (c["alt"] <= hi)
        if sel.any():
            out.append({"sun_altitude_deg": [lo, hi], **_error_keys(c, sel)})
    return out


def _summary(rows: list[dict[str, object]], sessions: list[dict[str, object]]) -> dict:
    """Pooled metrics of one group of samples and its per-session entries."""
    if not rows:
        return {"frames": 0, "sessions": 0}
    c = _columns(rows)
    everything = np.ones(len(rows), dtype=bool)
    day = c["alt"] > 0.0
    out: dict[str, object] = {"sessions": len(sessions), **_error_keys(c, everything)}
    out["valid_fraction_sun_above_0"] = float(c["valid"][day].mean()) if day.any() else math.nan
    out["failed_sessions"] = [s["session"] for s in sessions if s["failed"]]
    out["failed_sessions_sun_above_0"] = [
        s["session"] for s in sessions if s["failed"] and s["sun_altitude_deg_max"] > 0.0
    ]
    out["night_samples"] = int((c["alt"] < NIGHT_SUN_DEG).sum())
    out["night_samples_valid"] = int((c["valid"] & (c["alt"] < NIGHT_SUN_DEG)).sum())
    return out


def calibrate_session(
    session: Session,
    offsets: np.ndarray | None,
    calibrate: bool = True,
    sky_model: bool = True,
    calibration_recordings: Sequence[int] = (1,),
) -> tuple[ChannelCalibration, SkyModelCalibration]:
    """The channel calibration of a session, fitted on ``calibration_recordings`` only."""
    k = session.geometry.n_units
    if not calibrate:
        return ChannelCalibration.identity(k), SkyModelCalibration.identity(k)
    recs = [r for r in session.recordings if r.index in set(calibration_recordings)]
    cal = calibrate_recordings(recs, k, offsets)
    if not (sky_model and recs):
        return cal, SkyModelCalibration.identity(k)
    d, r1, r2 = unit_mounts(session)
    sky = fit_sky_model(
        np.concatenate([r.raw for r in recs]),
        np.concatenate([r.unix_time_s for r in recs]),
        # The IMU yaw is counter-clockwise: the clockwise heading change is its negative. Only
        # changes within one recording are used, so pool recordings only when they share a zero.
        -np.radians(np.concatenate([r.imu_yaw_deg for r in recs])),
        session.lat_deg, session.lon_deg, d, r1, r2, session.geometry.weights, cal,
        MAX_PAIR_MISMATCH,
    )
    return cal, sky


def evaluate_session(
    session: Session,
    params: CompassParams,
    offsets: np.ndarray | None,
    calibrate: bool = True,
    sky_model: bool = True,
    calibration_recordings: Sequence[int] = (1,),
    half: str = "",
    calibration: tuple[ChannelCalibration, SkyModelCalibration] | None = None,
) -> tuple[list[dict[str, object]], dict[str, object]]:
    """Run the compass over a session: (per-sample rows, per-session summary).

    ``calibration`` replaces the session's own (e.g. one fitted earlier in the day, to measure
    how a calibration ages)."""
    if calibration is None:
        calibration = calibrate_session(
            session, offsets, calibrate, sky_model, calibration_recordings
        )
    cal, sky = calibration
    gains = sky.apply_gains(cal.gains)
    d, r1, r2 = unit_mounts(session, sky.analyser_rotation_rad)
    compass = SkyCompass(d, r1, r2, session.geometry.weights, params)
    rows: list[dict[str, object]] = []
    for rec in session.recordings:
        for i in range(rec.n_samples):
            t0 = time.perf_counter()
            raw = rec.raw[i]
            phis, dops = calibrate_channels(
                raw, cal.offsets, gains, SATURATION_COUNTS, MAX_PAIR_MISMATCH
            )
            s0 = unit_intensities(raw, cal.offsets, gains, MAX_PAIR_MISMATCH)
            fix = compass.update(
                float(rec.unix_time_s[i]), session.lat_deg, session.lon_deg, phis, dops, 0.0,
                0.0, intensities=s0,
            )
            step_ms = 1000.0 * (time.perf_counter() - t0)
            rows.append({
                "session": session.name,
                "half": half,
                "open_sky": session.open_sky,
                "recording": rec.index,
                "t_s": float(rec.t_s[i]),
                "unix_time_s": float(rec.unix_time_s[i]),
                "imu_yaw_deg": float(rec.imu_yaw_deg[i]),
                "sun_azimuth_deg": math.degrees(fix.sun_azimuth_rad),
                "sun_altitude_deg": math.degrees(fix.sun_altitude_rad),
                "psi_deg": math.degrees(fix.psi_rad),
                "sigma_deg": math.degrees(math.sqrt(fix.variance_rad2)),
                "valid": fix.valid,
                "status": fix.status_name,
                "resolved_by": fix.resolved_by,
                "n_units_used": fix.n_units_used,
                "step_ms": step_ms,
            })
    psi = np.radians(np.array([float(r["psi_deg"]) for r in rows]))
    yaw = np.radians(np.array([float(r["imu_yaw_deg"]) for r in rows]))
    valid = np.array([bool(r["valid"]) for r in rows], dtype=bool)
    offset = circular_median(psi[valid] + yaw[valid]) if valid.any() else math.nan
    offset_deg = math.degrees(float(wrap_pi_array(offset))) if math.isfinite(offset) else math.nan
    failed = math.isfinite(offset_deg) and abs(offset_deg) > FAILED_OFFSET_DEG
    ref_offset = 0.0 if failed or not math.isfinite(offset) else offset
    ref = np.mod(ref_offset - yaw, 2.0 * math.pi)
    err = np.degrees(np.abs(wrap_pi_array(psi - ref)))
    for r, ref_i, err_i in zip(rows, ref, err, strict=True):
        r["reference_deg"] = math.degrees(ref_i)
        r["error_deg"] = float(err_i) if r["valid"] else math.nan
    alt = np.array([float(r["sun_altitude_deg"]) for r in rows])
    rec_no = np.array([int(r["recording"]) for r in rows])
    # The recording reference (module docstring): never used for the failed-session test.
    err_rec = np.full(len(rows), np.nan)
    rec_offsets = {}
    for number in np.unique(rec_no):
        sel = (rec_no == number) & valid
        if sel.any():
            off_r = circular_median(psi[sel] + yaw[sel])
            rec_offsets[int(number)] = math.degrees(float(wrap_pi_array(off_r - offset)))
            err_rec[sel] = np.degrees(np.abs(wrap_pi_array(psi[sel] - (off_r - yaw[sel]))))
    for r, e_r in zip(rows, err_rec, strict=True):
        r["error_recording_offset_deg"] = float(e_r)
    # The IMU-initialisation reference: the same, over the runs between IMU initialisations.
    blocks = dict(zip((rec.index for rec in session.recordings),
                      imu_initialisations([float(rec.imu_yaw_deg[0]) if rec.n_samples else 1.0
                                           for rec in session.recordings]), strict=True))
    block_no = np.array([blocks[int(n)] for n in rec_no])
    err_init = np.full(len(rows), np.nan)
    init_offsets = {}
    for number in np.unique(block_no):
        sel = (block_no == number) & valid
        if sel.any():
            off_b = circular_median(psi[sel] + yaw[sel])
            init_offsets[int(number)] = math.degrees(float(wrap_pi_array(off_b - offset)))
            err_init[sel] = np.degrees(np.abs(wrap_pi_array(psi[sel] - (off_b - yaw[sel]))))
    for r, e_i, b in zip(rows, err_init, block_no, strict=True):
        r["error_imu_init_offset_deg"] = float(e_i)
        r["imu_init"] = int(b)
    by = [str(r["resolved_by"]) for r in rows if r["valid"]]
    summary: dict[str, object] = {
        "session": session.name,
        "half": half,
        "open_sky": session.open_sky,
        "sun_altitude_deg_min": float(alt.min()) if alt.size else math.nan,
        "sun_altitude_deg_max": float(alt.max()) if alt.size else math.nan,
        "offset_deg": offset_deg,
        "failed": failed,
        **_error_keys(_columns(rows), np.ones(len(rows), dtype=bool)),
        "recording_offsets_deg": rec_offsets,
        "imu_initialisations": {int(k): int(v) for k, v in blocks.items()},
        "imu_init_offsets_deg": init_offsets,
        "resolved_by": {name: by.count(name) for name in sorted(set(by))},
        "calibrated_units": [int(i) for i in np.flatnonzero(cal.fitted)],
        "gains": np.round(gains, 4).tolist(),
        "analyser_rotation_deg": np.round(np.degrees(sky.analyser_rotation_rad), 2).tolist(),
        "pair_ratio": np.round(sky.pair_ratio, 3).tolist(),
        "sky_model_misfit_deg": np.round(np.degrees(sky.misfit_rad), 2).tolist(),
        "sky_model_units": [int(i) for i in np.flatnonzero(sky.fitted)],
    }
    return rows, summary


def _plots(rows: list[dict[str, object]], out_dir: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    valid = [r for r in rows if r["valid"]]
    names = []
    for x_key, x_label, fname in (
        ("unix_time_s", "UTC time of day [h]", "error_vs_time.png"),
        ("sun_altitude_deg", "sun altitude [deg]", "error_vs_sun_altitude.png"),
    ):
        fig, ax = plt.subplots(figsize=(9, 4.5), dpi=110)
        for open_sky, colour, label in ((True, "tab:blue", "open sky"),
                                        (False, "tab:green", "canopy")):
            sel = [r for r in valid if r["open_sky"] == open_sky]
            if not sel:
                continue
            x = np.array([float(r[x_key]) for r in sel])
            if x_key == "unix_time_s":
                x = np.mod(x, 86400.0) / 3600.0
            y = np.array([float(r["error_deg"]) for r in sel])
            ax.scatter(x, y, s=2, alpha=0.3, color=colour, label=label, rasterized=True)
        ax.axhline(FALSE_VALID_DEG, color="tab:red", lw=0.8, ls="--", label="false-valid limit")
        ax.set_yscale("symlog", linthresh=1.0)
        ax.set_ylim(0.0, 180.0)  # a flipped heading would show near 180
        ax.set_xlabel(x_label)
        ax.set_ylabel("|heading error| [deg] (valid samples)")
        ax.legend(loc="upper right", markerscale=4)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(out_dir / fname)
        plt.close(fig)
        names.append(fname)
    # Declared sigma against the error (recording reference): the k-sigma lines should hold
    # 68 / 95 / 99.7 % of the points below them.
    fig, ax = plt.subplots(figsize=(6, 5), dpi=110)
    sig = np.array([float(r["sigma_deg"]) for r in valid])
    err = np.array([float(r["error_recording_offset_deg"]) for r in valid])
    ax.scatter(sig, err, s=2, alpha=0.2, color="tab:blue", rasterized=True)
    top = float(np.nanmax(sig)) if sig.size else 10.0
    for k, style in ((1, "-"), (2, "--"), (3, ":")):
        ax.plot([0.0, top], [0.0, k * top], color="tab:red", ls=style, lw=0.9, label=f"{k} sigma")
    ax.set_xlabel("declared sigma [deg]")
    ax.set_ylabel("|error| against the recording reference [deg]")
    ax.legend(loc="upper left")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out_dir / "error_vs_sigma.png")
    plt.close(fig)
    names.append("error_vs_sigma.png")
    if plot_sessions(rows, out_dir / "error_by_session.png"):
        names.append("error_by_session.png")
    return names


def plot_sessions(rows: list[dict[str, object]], path: Path, columns: int = 6,
                  stride: int = 4) -> bool:
    """A small grid, one panel a session: |heading error| (deg, session reference) of the valid
    samples against the recorded time (s) with the session's recordings (40-s turns) put back
    to back, a grey line between two, open sky and canopy in their colours, the session's valid
    fraction in its title. Every ``stride``-th valid sample
    is drawn (a recording's 10 Hz samples overlap at this size; the PNG stays small). False
    when no row is given."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sessions = list(dict.fromkeys(str(r["session"]) for r in rows))
    if not sessions:
        return False
    n_rows = math.ceil(len(sessions) / columns)
    cols = min(columns, len(sessions))
    fig, axes = plt.subplots(n_rows, cols, figsize=(2.2 * cols + 0.4, 1.7 * n_rows + 0.6),
                             sharey=True, squeeze=False)
    for ax in axes.flat[len(sessions):]:
        ax.set_visible(False)
    for ax, name in zip(axes.flat, sessions, strict=False):
        mine = [r for r in rows if str(r["session"]) == name]
        recs = list(dict.fromkeys(int(r["recording"]) for r in mine))
        length = {k: max(float(r["t_s"]) for r in mine if int(r["recording"]) == k) for k in recs}
        start = dict(zip(recs, np.r_[0.0, np.cumsum([length[k] for k in recs])], strict=False))
        for k in recs[1:]:
            ax.axvline(start[k], color="0.8", lw=0.4)
        for open_sky, colour in ((True, "tab:blue"), (False, "tab:green")):
            sel = [r for r in mine if r["valid"] and r["open_sky"] == open_sky][::stride]
            t = np.array([start[int(r["recording"])] + float(r["t_s"]) for r in sel])
            e = np.array([float(r["error_deg"]) for r in sel])
            ax.scatter(t, e, s=0.5, alpha=0.4, color=colour, linewidths=0)
        if not any(r["valid"] for r in mine):
            ax.text(0.5, 0.5, "no valid sample", transform=ax.transAxes, ha="center",
                    fontsize=7)
        ax.axhline(FALSE_VALID_DEG, color="tab:red", lw=0.6, ls="--")
        ax.set_yscale("symlog", linthresh=1.0)
        ax.set_ylim(0.0, 180.0)
        valid = np.mean([bool(r["valid"]) for r in mine])
        ax.set_title(f"{name.replace('__', ' ')} (valid {valid:.0%})", fontsize=6)
        ax.tick_params(labelsize=6)
        ax.grid(alpha=0.3)
    for ax in axes[:, 0]:
        ax.set_ylabel("|error| [deg]", fontsize=7)
    for i, ax in enumerate(axes.flat[:len(sessions)]):
        if i + cols >= len(sessions):  # the lowest panel of its column
            ax.set_xlabel("recorded time [s]", fontsize=7)
    fig.suptitle("heading error per session (valid samples; blue: open sky, green: canopy; "
                 "dashed: false-valid limit)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return True


def run_skylight(
    dataset: str | Path,
    out_dir: str | Path,
    seed: int = 0,
    skip_bad: bool = False,
    params: CompassParams | None = None,
    calibrate: bool = True,
    max_rows: int | None = None,
    session_names: Sequence[str] | None = None,
    plots: bool = True,
    progress: bool = False,
    sky_model: bool = True,
    half: str | None = None,
    calibration_from_previous: bool = False,
) -> dict[str, object]:
    """Replay a skylight dataset through the compass; write the log, metrics.json and plots.

    ``seed`` is recorded only (the replay is deterministic); ``max_rows`` caps the samples per
    recording; ``session_names`` selects sessions by folder name; ``half`` ("A" or "B") keeps
    only that half (see :func:`split_halves`; the dark offsets still come from every night
    sample of the dataset). With ``calibration_from_previous`` every session is run with the
    calibration of the previous session of the same UTC day and sky class (a calibration
    30-120 min old; the age is in the session entry), and sessions without one are left out.
    Returns the metrics dict.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    params = params if params is not None else CompassParams()
    sessions, skip = read_dataset(
        dataset, skip_bad=skip_bad, session_names=session_names, max_rows=max_rows
    )
    altitudes = {s.name: _sun_altitudes_deg(s) for s in sessions}
    offsets, n_night = night_offsets(sessions, altitudes) if calibrate else (None, 0)
    halves = split_halves(sessions, altitudes)
    if half is not None:
        sessions = [s for s in sessions if halves[s.name] == half]

    iterator = sessions
    if progress:
        from tqdm import tqdm

        iterator = tqdm(sessions, desc="skylight sessions", unit="session")
    previous = _previous_sessions(sessions) if calibration_from_previous else {}
    rows: list[dict[str, object]] = []
    summaries: list[dict[str, object]] = []
    parsed = rejected = 0
    for s in iterator:
        calibration, age_min = None, 0.0
        if calibration_from_previous:
            if s.name not in previous:
                continue
            p = previous[s.name]
            calibration = calibrate_session(p, offsets, calibrate, sky_model)
            age_min = (_start_time(s) - _start_time(p)) / 60.0
        s_rows, summary = evaluate_session(
            s, params, offsets, calibrate, sky_model, half=halves[s.name],
            calibration=calibration,
        )
        summary["calibration_age_min"] = age_min
        rows.extend(s_rows)
        summaries.append(summary)
        parsed += sum(r.sentences_parsed for r in s.recordings)
        rejected += sum(r.sentences_rejected for r in s.recordings)

    with (out / "samples.csv").open("w", newline="", encoding="utf-8") as fh:
        writer = csv.DictWriter(fh, fieldnames=LOG_COLUMNS)
        writer.writeheader()
        for r in rows:
            writer.writerow({
                c: (f"{r[c]:.6g}" if isinstance(r[c], float) else r[c]) for c in LOG_COLUMNS
            })

    def group(open_sky: bool, which: str | None = None) -> dict:
        g_rows = [r for r in rows if r["open_sky"] == open_sky and which in (None, r["half"])]
        g_sessions = [
            s for s in summaries if s["open_sky"] == open_sky and which in (None, s["half"])
        ]
        return _summary(g_rows, g_sessions)

    open_sum, canopy_sum = group(True), group(False)
    steps = np.array([float(r["step_ms"]) for r in rows])
    metrics: dict[str, object] = {
        "dataset": str(dataset),
        "seed": seed,
        "calibrated": calibrate,
        "sky_model_calibration": calibrate and sky_model,
        "half": half,
        "calibration_from_previous": calibration_from_previous,
        "dark_offsets_counts": None if offsets is None else np.round(offsets, 2).tolist(),
        "dark_offset_night_samples": n_night,
        # Headline keys of docs/evaluation.md (E1): the open-sky figures.
        "heading_median_deg": open_sum.get("heading_median_deg", math.nan),
        "heading_p95_deg": open_sum.get("heading_p95_deg", math.nan),
        "valid_fraction": open_sum.get("valid_fraction", math.nan),
        "false_valid_fraction": open_sum.get("false_valid_fraction", math.nan),
        "failed_sessions": [s["session"] for s in summaries if s["failed"]],
        "sigma_coverage_1": open_sum.get("sigma_coverage_1", math.nan),
        "sigma_coverage_2": open_sum.get("sigma_coverage_2", math.nan),
        "sigma_coverage_3": open_sum.get("sigma_coverage_3", math.nan),
        "sigma_coverage_session_1": open_sum.get("sigma_coverage_session_1", math.nan),
        "sigma_coverage_session_2": open_sum.get("sigma_coverage_session_2", math.nan),
        "sigma_coverage_session_3": open_sum.get("sigma_coverage_session_3", math.nan),
        "open_sky": open_sum,
        "canopy": canopy_sum,
        "by_sun_band": band_table([r for r in rows if r["open_sky"]]),
        "halves": {
            h: {
                "sessions": sorted(n for n, x in halves.items() if x == h),
                "open_sky": group(True, h),
                "canopy": group(False, h),
                "by_sun_band": band_table([r for r in rows if r["open_sky"] and r["half"] == h]),
            }
            for h in ("A", "B")
        },
        "sessions": summaries,
        "frames": len(rows),
        "step_ms_median": float(np.median(steps)) if steps.size else math.nan,
        "step_ms_p99": float(np.percentile(steps, 99)) if steps.size else math.nan,
        "sentences_parsed": parsed,
        "sentences_rejected": rejected,
        "rows_skipped": skip.count,
        "skip_examples": skip.examples,
        "params": {
            f: getattr(params, f) for f in params.__dataclass_fields__
        },
    }
    if plots and rows:
        metrics["plots"] = _plots(rows, out)
    (out / "metrics.json").write_text(
        json.dumps(_json_safe(metrics), indent=2, allow_nan=False), encoding="utf-8"
    )
    return metrics


def _json_safe(value: object) -> object:
    """NaN/inf -> None recursively (strict JSON), numpy scalars -> Python."""
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _f(x: object, fmt: str) -> str:
    return "–" if x is None or (isinstance(x, float) and not math.isfinite(x)) else fmt % x


def format_table(metrics: dict[str, object]) -> str:
    """Markdown table of the per-session results."""
    lines = [
        "| session | half | sky | sun alt [deg] | offset [deg] | valid | median [deg] "
        "| p95 [deg] | false valid | failed | median / p95, rec. ref. [deg] | sigma cov. 1/2/3 |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for s in metrics["sessions"]:  # type: ignore[union-attr]
        lines.append(
            f"| {s['session']} | {s['half']} | {'open' if s['open_sky'] else 'canopy'} "
            f"| {s['sun_altitude_deg_min']:.1f}..{s['sun_altitude_deg_max']:.1f} "
            f"| {_f(s['offset_deg'], '%.1f')} | {s['valid_fraction']:.2f} "
            f"| {_f(s['heading_median_deg'], '%.2f')} | {_f(s['heading_p95_deg'], '%.2f')} "
            f"| {_f(s['false_valid_fraction'], '%.4f')} | {'yes' if s['failed'] else ''} "
            f"| {_f(s['diagnostic_median_deg_recording_offset'], '%.2f')} / "
            f"{_f(s['diagnostic_p95_deg_recording_offset'], '%.2f')} "
            f"| {_f(s['sigma_coverage_1'], '%.2f')} / {_f(s['sigma_coverage_2'], '%.2f')} / "
            f"{_f(s['sigma_coverage_3'], '%.3f')} |"
        )
    return "\n".join(lines)


def format_band_table(bands: list[dict[str, object]]) -> str:
    """Markdown table of one ``by_sun_band`` list."""
    lines = [
        "| sun alt [deg] | samples | valid | median / p95 [deg] | median / p95, rec. ref. [deg] "
        "| false valid | sigma median [deg] | sigma cov. 1/2/3 (rec. ref.) "
        "| sigma cov. 1/2/3 (session ref.) | sigma cov. 1/2/3 (IMU-init ref.) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for b in bands:
        lo, hi = b["sun_altitude_deg"]  # type: ignore[misc]
        lines.append(
            f"| {lo:.0f}..{hi:.0f} | {b['frames']} | {b['valid_fraction']:.3f} "
            f"| {_f(b['heading_median_deg'], '%.2f')} / {_f(b['heading_p95_deg'], '%.2f')} "
            f"| {_f(b['diagnostic_median_deg_recording_offset'], '%.2f')} / "
            f"{_f(b['diagnostic_p95_deg_recording_offset'], '%.2f')} "
            f"| {_f(b['false_valid_fraction'], '%.4f')} | {_f(b['sigma_median_deg'], '%.2f')} "
            f"| {_f(b['sigma_coverage_1'], '%.3f')} / {_f(b['sigma_coverage_2'], '%.3f')} / "
            f"{_f(b['sigma_coverage_3'], '%.3f')} "
            f"| {_f(b['sigma_coverage_session_1'], '%.3f')} / "
            f"{_f(b['sigma_coverage_session_2'], '%.3f')} / "
            f"{_f(b['sigma_coverage_session_3'], '%.3f')} "
            f"| {_f(b['sigma_coverage_imu_init_1'], '%.3f')} / "
            f"{_f(b['sigma_coverage_imu_init_2'], '%.3f')} / "
            f"{_f(b['sigma_coverage_imu_init_3'], '%.3f')} |"
        )
    return "\n".join(lines)


def _headline(name: str, m: dict[str, object]) -> str:
    return (
        f"{name}: median {_f(m.get('heading_median_deg'), '%.2f')} deg, "
        f"p95 {_f(m.get('heading_p95_deg'), '%.2f')} deg, "
        f"valid {_f(m.get('valid_fraction'), '%.3f')}, "
        f"false valid {_f(m.get('false_valid_fraction'), '%.5f')}, "
        f"failed {m.get('failed_sessions', [])}, "
        f"sigma coverage {_f(m.get('sigma_coverage_1'), '%.3f')} / "
        f"{_f(m.get('sigma_coverage_2'), '%.3f')} / {_f(m.get('sigma_coverage_3'), '%.3f')} "
        f"(session ref. {_f(m.get('sigma_coverage_session_1'), '%.3f')} / "
        f"{_f(m.get('sigma_coverage_session_2'), '%.3f')} / "
        f"{_f(m.get('sigma_coverage_session_3'), '%.3f')}; IMU-init ref. "
        f"{_f(m.get('sigma_coverage_imu_init_1'), '%.3f')} / "
        f"{_f(m.get('sigma_coverage_imu_init_2'), '%.3f')} / "
        f"{_f(m.get('sigma_coverage_imu_init_3'), '%.3f')}, median / p95 "
        f"{_f(m.get('median_deg_imu_init_offset'), '%.2f')} / "
        f"{_f(m.get('p95_deg_imu_init_offset'), '%.2f')})"
    )


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m skynav.replay.skylight_eval",
        description="E1: absolute heading from the real sky (writes samples.csv, metrics.json, "
        "plots)",
    )
    ap.add_argument("dataset", help="a skylight session folder or a folder of sessions")
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--skip-bad", action="store_true", help="count and skip bad rows/files")
    ap.add_argument("--no-calibration", action="store_true", help="use raw photodiode counts")
    ap.add_argument("--no-sky-model", action="store_true",
                    help="skip the sky-model step of the calibration (analyser rotation, "
                    "(0, 90) gain ratio)")
    ap.add_argument("--no-sun-side", action="store_true",
                    help="disable the intensity (sun-side) ambiguity cue")
    ap.add_argument("--calibration-from-previous", action="store_true",
                    help="calibrate each session with the previous session of the day (how a "
                    "calibration ages)")
    ap.add_argument("--half", choices=("A", "B"), default=None,
                    help="only this half of the sessions (see split_halves)")
    defaults = CompassParams()
    ap.add_argument("--phi-sigma-deg", type=float, default=math.degrees(defaults.phi_sigma_rad),
                    help="AoP noise of a unit at DoP 1 (CompassParams.phi_sigma_rad)")
    ap.add_argument("--sigma-floor-deg", type=float,
                    default=math.degrees(defaults.sigma_floor_rad),
                    help="heading sigma added in quadrature (CompassParams.sigma_floor_rad)")
    ap.add_argument("--cost-min-sun-alt-deg", type=float,
                    default=math.degrees(defaults.cost_min_sun_alt_rad),
                    help="sun altitude below which the cost is no evidence for a root "
                    "(CompassParams.cost_min_sun_alt_rad)")
    ap.add_argument("--max-rows", type=int, default=None, help="samples per recording (test)")
    ap.add_argument("--session", action="append", default=None, help="only this session")
    args = ap.parse_args(argv)
    from .dataset_errors import DatasetError

    try:
        metrics = run_skylight(
            args.dataset, args.out, seed=args.seed, skip_bad=args.skip_bad,
            calibrate=not args.no_calibration, max_rows=args.max_rows,
            params=CompassParams(
                use_sun_side=not args.no_sun_side,
                phi_sigma_rad=math.radians(args.phi_sigma_deg),
                sigma_floor_rad=math.radians(args.sigma_floor_deg),
                cost_min_sun_alt_rad=math.radians(args.cost_min_sun_alt_deg),
            ),
            session_names=args.session, progress=sys.stderr.isatty(),
            sky_model=not args.no_sky_model, half=args.half,
            calibration_from_previous=args.calibration_from_previous,
        )
    except DatasetError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(format_table(metrics))
    print()
    print("open sky by sun altitude:")
    print(format_band_table(metrics["by_sun_band"]))  # type: ignore[arg-type]
    print()
    for key in ("open_sky", "canopy"):
        print(_headline(key, metrics[key]))  # type: ignore[arg-type]
    for h, part in metrics["halves"].items():  # type: ignore[union-attr]
        if part["open_sky"].get("frames"):
            print(_headline(f"half {h} open sky", part["open_sky"]))
    print(f"step ms median {metrics['step_ms_median']:.3f}, p99 {metrics['step_ms_p99']:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
