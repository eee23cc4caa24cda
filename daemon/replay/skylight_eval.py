"""E1 (EVALUATION.md): absolute heading from the real sky, replayed through the sky compass.

Usage::

    python -m skynav.replay.skylight_eval DATASET --out DIR [--skip-bad] [--no-calibration]

DATASET is a skylight session folder or a folder of them (see
:mod:`skynav.replay.skylight_sessions`). Every sample goes $PSKYR sentences -> parser ->
calibration -> :class:`skynav.core.compass.SkyCompass` with the site and the sample's UTC time
(the robot was levelled: roll = pitch = 0). Nothing from the IMU reaches the compass.

Reference heading = offset - imu_yaw (the IMU yaw is counter-clockwise positive), one offset per
session: the circular median of (estimate + imu_yaw) over its valid samples. A session whose
offset is beyond +-20 deg is failed (the IMU was zeroed facing magnetic north, so a 180-deg
ambiguity error would otherwise hide in the offset); its errors are then taken against offset 0
so that they count as the false-valid samples they are.

Writes DIR/samples.csv (one row per sample), DIR/metrics.json and two PNG plots.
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
from .skylight_calibration import ChannelCalibration, calibrate_recordings, dark_offsets
from .skylight_sessions import SATURATION_COUNTS, Session, read_dataset

FAILED_OFFSET_DEG = 20.0
MAX_PAIR_MISMATCH = 0.3
"""Pair-sum check of a unit's sample (see calibrate_channels): healthy units stay within about
0.2 even uncalibrated, glitching channels (ADC overflow to 32768, jumps to ~10^4) are far off."""
FALSE_VALID_DEG = 20.0
NIGHT_SUN_DEG = -5.0
LOG_COLUMNS = (
    "session", "open_sky", "recording", "t_s", "unix_time_s", "imu_yaw_deg", "sun_azimuth_deg",
    "sun_altitude_deg", "psi_deg", "sigma_deg", "valid", "status", "resolved_by",
    "n_units_used", "reference_deg", "error_deg", "error_recording_offset_deg", "step_ms",
)


def unit_mounts(session: Session) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(d, r1, r2) (K, 3) ring mounts of the session's units in the body frame (FRD)."""
    g = session.geometry
    mounts = [
        ring_mount(math.radians(a), math.radians(e))
        for a, e in zip(g.azimuth_deg, g.elevation_deg, strict=True)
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


def night_offsets(sessions: Sequence[Session]) -> tuple[np.ndarray | None, int]:
    """Dark offsets (K, 4) from every night sample (sun < -5 deg) of the dataset, and how many
    samples gave them; (None, 0) when the data has no night samples."""
    chunks = []
    for s in sessions:
        for r, alt in zip(s.recordings, _sun_altitudes_deg(s), strict=True):
            chunks.append(r.raw[alt < NIGHT_SUN_DEG])
    night = np.concatenate(chunks, axis=0) if chunks else np.empty((0, 0, 4))
    if night.shape[0] == 0:
        return None, 0
    return dark_offsets(night), int(night.shape[0])


def _stats(err: np.ndarray) -> tuple[float, float]:
    if err.size == 0:
        return math.nan, math.nan
    return float(np.median(err)), float(np.percentile(err, 95))


def _summary(rows: list[dict[str, object]], sessions: list[dict[str, object]]) -> dict:
    """Pooled metrics of one sky class from its per-sample dicts and per-session entries."""
    if not rows:
        return {"frames": 0, "sessions": 0}
    valid = np.array([bool(r["valid"]) for r in rows])
    err = np.array([float(r["error_deg"]) for r in rows])
    alt = np.array([float(r["sun_altitude_deg"]) for r in rows])
    rec = np.array([int(r["recording"]) for r in rows])
    med, p95 = _stats(err[valid])
    med_h, p95_h = _stats(err[valid & (rec > 1)])
    err_rec = np.array([float(r["error_recording_offset_deg"]) for r in rows])
    med_r, p95_r = _stats(err_rec[valid])
    day = alt > 0.0
    n_valid = int(valid.sum())
    return {
        "frames": len(rows),
        "sessions": len(sessions),
        "heading_median_deg": med,
        "heading_p95_deg": p95,
        "heading_median_deg_heldout": med_h,
        "heading_p95_deg_heldout": p95_h,
        "diagnostic_median_deg_recording_offset": med_r,
        "diagnostic_p95_deg_recording_offset": p95_r,
        "valid_fraction": float(valid.mean()),
        "valid_fraction_sun_above_0": float(valid[day].mean()) if day.any() else math.nan,
        "false_valid_fraction": float((err[valid] > FALSE_VALID_DEG).sum() / n_valid)
        if n_valid
        else math.nan,
        "failed_sessions": [s["session"] for s in sessions if s["failed"]],
        "failed_sessions_sun_above_0": [
            s["session"] for s in sessions if s["failed"] and s["sun_altitude_deg_max"] > 0.0
        ],
        "night_samples": int((alt < NIGHT_SUN_DEG).sum()),
        "night_samples_valid": int((valid & (alt < NIGHT_SUN_DEG)).sum()),
    }


def evaluate_session(
    session: Session,
    params: CompassParams,
    offsets: np.ndarray | None,
    calibrate: bool = True,
    calibration_recordings: Sequence[int] = (1,),
) -> tuple[list[dict[str, object]], dict[str, object]]:
    """Run the compass over a session: (per-sample rows, per-session summary)."""
    k = session.geometry.n_units
    if calibrate:
        cal = calibrate_recordings(
            [r for r in session.recordings if r.index in set(calibration_recordings)], k, offsets
        )
    else:
        cal = ChannelCalibration.identity(k)
    d, r1, r2 = unit_mounts(session)
    compass = SkyCompass(d, r1, r2, session.geometry.weights, params)
    rows: list[dict[str, object]] = []
    for rec in session.recordings:
        for i in range(rec.n_samples):
            t0 = time.perf_counter()
            raw = rec.raw[i]
            phis, dops = calibrate_channels(
                raw, cal.offsets, cal.gains, SATURATION_COUNTS, MAX_PAIR_MISMATCH
            )
            s0 = unit_intensities(raw, cal.offsets, cal.gains, MAX_PAIR_MISMATCH)
            fix = compass.update(
                float(rec.unix_time_s[i]), session.lat_deg, session.lon_deg, phis, dops, 0.0,
                0.0, intensities=s0,
            )
            step_ms = 1000.0 * (time.perf_counter() - t0)
            rows.append({
                "session": session.name,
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
    # Diagnostic only (not an EVALUATION.md metric): one offset per recording removes the jumps of
    # the IMU's re-initialisations from the reference; it could hide a flip of a whole recording,
    # so it is never used for the failed-session test.
    err_rec = np.full(len(rows), np.nan)
    for number in np.unique(rec_no):
        sel = (rec_no == number) & valid
        if sel.any():
            off_r = circular_median(psi[sel] + yaw[sel])
            err_rec[sel] = np.degrees(np.abs(wrap_pi_array(psi[sel] - (off_r - yaw[sel]))))
    for r, e_r in zip(rows, err_rec, strict=True):
        r["error_recording_offset_deg"] = float(e_r)
    e_valid = err[valid]
    med, p95 = _stats(e_valid)
    med_h, p95_h = _stats(err[valid & (rec_no > 1)])
    by = [str(r["resolved_by"]) for r in rows if r["valid"]]
    summary: dict[str, object] = {
        "session": session.name,
        "open_sky": session.open_sky,
        "frames": len(rows),
        "sun_altitude_deg_min": float(alt.min()) if alt.size else math.nan,
        "sun_altitude_deg_max": float(alt.max()) if alt.size else math.nan,
        "offset_deg": offset_deg,
        "failed": failed,
        "heading_median_deg": med,
        "heading_p95_deg": p95,
        "heading_median_deg_heldout": med_h,
        "heading_p95_deg_heldout": p95_h,
        "diagnostic_median_deg_recording_offset": _stats(err_rec[valid])[0],
        "diagnostic_p95_deg_recording_offset": _stats(err_rec[valid])[1],
        "valid_fraction": float(valid.mean()) if valid.size else math.nan,
        "false_valid_fraction": float((e_valid > FALSE_VALID_DEG).mean())
        if e_valid.size
        else math.nan,
        "resolved_by": {name: by.count(name) for name in sorted(set(by))},
        "calibrated_units": [int(i) for i in np.flatnonzero(cal.fitted)],
        "gains": np.round(cal.gains, 4).tolist(),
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
    return names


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
) -> dict[str, object]:
    """Replay a skylight dataset through the compass; write the log, metrics.json and plots.

    ``seed`` is recorded only (the replay is deterministic); ``max_rows`` caps the samples per
    recording; ``session_names`` selects sessions by folder name. Returns the metrics dict.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    params = params if params is not None else CompassParams()
    sessions, skip = read_dataset(
        dataset, skip_bad=skip_bad, session_names=session_names, max_rows=max_rows
    )
    offsets, n_night = night_offsets(sessions) if calibrate else (None, 0)

    iterator = sessions
    if progress:
        from tqdm import tqdm

        iterator = tqdm(sessions, desc="skylight sessions", unit="session")
    rows: list[dict[str, object]] = []
    summaries: list[dict[str, object]] = []
    parsed = rejected = 0
    for s in iterator:
        s_rows, summary = evaluate_session(s, params, offsets, calibrate)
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

    open_rows = [r for r in rows if r["open_sky"]]
    canopy_rows = [r for r in rows if not r["open_sky"]]
    open_sum = _summary(open_rows, [s for s in summaries if s["open_sky"]])
    canopy_sum = _summary(canopy_rows, [s for s in summaries if not s["open_sky"]])
    steps = np.array([float(r["step_ms"]) for r in rows])
    metrics: dict[str, object] = {
        "dataset": str(dataset),
        "seed": seed,
        "calibrated": calibrate,
        "dark_offsets_counts": None if offsets is None else np.round(offsets, 2).tolist(),
        "dark_offset_night_samples": n_night,
        # Headline keys of EVALUATION.md: the open-sky figures.
        "heading_median_deg": open_sum.get("heading_median_deg", math.nan),
        "heading_p95_deg": open_sum.get("heading_p95_deg", math.nan),
        "valid_fraction": open_sum.get("valid_fraction", math.nan),
        "false_valid_fraction": open_sum.get("false_valid_fraction", math.nan),
        "failed_sessions": [s["session"] for s in summaries if s["failed"]],
        "open_sky": open_sum,
        "canopy": canopy_sum,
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
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def format_table(metrics: dict[str, object]) -> str:
    """Markdown table of the per-session results."""
    lines = [
        "| session | sky | sun alt [deg] | offset [deg] | valid | median [deg] | p95 [deg] "
        "| false valid | failed |",
        "|---|---|---|---|---|---|---|---|---|",
    ]

    def f(x: object, fmt: str) -> str:
        return "–" if x is None or (isinstance(x, float) and not math.isfinite(x)) else fmt % x

    for s in metrics["sessions"]:  # type: ignore[union-attr]
        lines.append(
            f"| {s['session']} | {'open' if s['open_sky'] else 'canopy'} "
            f"| {s['sun_altitude_deg_min']:.1f}..{s['sun_altitude_deg_max']:.1f} "
            f"| {f(s['offset_deg'], '%.1f')} | {s['valid_fraction']:.2f} "
            f"| {f(s['heading_median_deg'], '%.2f')} | {f(s['heading_p95_deg'], '%.2f')} "
            f"| {f(s['false_valid_fraction'], '%.3f')} | {'yes' if s['failed'] else ''} |"
        )
    return "\n".join(lines)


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
    ap.add_argument("--no-sun-side", action="store_true",
                    help="disable the intensity (sun-side) ambiguity cue")
    ap.add_argument("--max-rows", type=int, default=None, help="samples per recording (test)")
    ap.add_argument("--session", action="append", default=None, help="only this session")
    args = ap.parse_args(argv)
    from .dataset_errors import DatasetError

    try:
        metrics = run_skylight(
            args.dataset, args.out, seed=args.seed, skip_bad=args.skip_bad,
            calibrate=not args.no_calibration, max_rows=args.max_rows,
            params=CompassParams(use_sun_side=not args.no_sun_side),
            session_names=args.session, progress=sys.stderr.isatty(),
        )
    except DatasetError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(format_table(metrics))
    for key in ("open_sky", "canopy"):
        m = metrics[key]
        print(
            f"{key}: median {m.get('heading_median_deg', math.nan):.2f} deg, "  # type: ignore
            f"p95 {m.get('heading_p95_deg', math.nan):.2f} deg, "  # type: ignore
            f"valid {m.get('valid_fraction', math.nan):.3f}, "  # type: ignore
            f"false valid {m.get('false_valid_fraction', math.nan)}, "  # type: ignore
            f"failed {m.get('failed_sessions', [])}"  # type: ignore
        )
    print(f"step ms median {metrics['step_ms_median']:.3f}, p99 {metrics['step_ms_p99']:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
