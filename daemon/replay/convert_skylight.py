"""Convert the public Sardinia skylight recordings to the replay's session layout (E1).

Usage::

    python -m skynav.replay.convert_skylight SRC [SRC ...] --out DIR [--start-utc ISO]
        [--utc-offset-h 2] [--bad-units 4,5,7] [--occlusion clear] [--elevation-deg 45]

SRC is a session folder of InsectRobotics/CelestialCompassAnalysis's ``json_data/`` (commit
04300c5b: ``<category>/<Day_dd-mm-yy>/<HH-MM__Day_dd-mm-yy>/<k>.json``, one file per recording,
and the sky photo ``<Day_dd-mm-yy_HH-MM-SS>_CEST.jpg``), or any folder above such folders (every
folder holding a ``1.json`` is a session). Each session becomes ``DIR/<session>/`` with
``session.json`` and ``rec_<kk>.csv.gz``, the layout :mod:`skynav.replay.skylight_sessions` reads
(docs/data.md).

The raw format, one JSON object per recording:

* ``pol_op_<k>``: a list of samples ``[ch0, ch1, ch2, ch3]`` of unit k, raw counts of the
  analysers 135°, 45°, 90°, 0° in that order (the authors' ``S2I = ["135","045","090","000"]``),
  already abs() of the signed ADC counts;
* ``azimuths``: the units' body azimuths (radians, clockwise from forward seen from above);
* ``yaw``: the IMU yaw per sample (radians, ROS: counter-clockwise positive), 10 Hz.

Times. The files carry no clock. The session starts at the sky photo's time (local time,
``--utc-offset-h`` hours ahead of UTC: CEST = 2), or at the folder name's minute when there is no
photo, or at ``--start-utc``; recording k is taken to start 60 s + 62 s x (k - 1) after it, good
to +-(240 + 30 (k - 1)) s (60 s more from a folder name): the model the two rosbag sessions
checked (docs/data.md). A sample's time is the recording's start + index / 10 s.

Derived columns follow the data's README: ``u<k>_aop_deg`` = 0.5 atan2(I045 - I135,
I000 - I090) (degrees), ``u<k>_dop`` = sqrt((I000 - I090)^2 + (I045 - I135)^2) / (sum / 2), both
empty when a channel is >= 10500 counts (saturated) or <= 0. They are not calibrated.

A recording whose lists disagree in length, or whose values are not numbers, is reported and
left out (its session keeps the others); the command exits 1 if any was left out.
"""

from __future__ import annotations

import argparse
import csv
import datetime as dt
import gzip
import json
import math
import re
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core.sun import sun_position
from .dataset_errors import DatasetError
from .skylight_sessions import CSV_CHANNELS, SATURATION_COUNTS

SAMPLE_RATE_HZ = 10.0
SITE_LAT_DEG, SITE_LON_DEG = 39.258648, 8.440184
"""The recording site (the authors' templates/image_processing.py coordinates)."""
SITE = {"name": "Sardinia (Italy)", "latitude_deg": SITE_LAT_DEG, "longitude_deg": SITE_LON_DEG}
AUTHORS_BAD_UNITS = (4, 5, 7)
"""Units the authors excluded (analysis.py uses units 0, 1, 2, 3 and 6 only)."""
FIRST_RECORDING_DELAY_S = 60.0
RECORDING_PERIOD_S = 62.0
UTC_UNCERTAINTY_S = 240.0
UTC_UNCERTAINTY_GROWTH_S = 30.0

_PHOTO = re.compile(r"^[A-Za-z]+_(\d\d)-(\d\d)-(\d\d)_(\d\d)-(\d\d)-(\d\d)_[A-Z]+\.jpe?g$")
_FOLDER = re.compile(r"^(\d\d)-(\d\d)__[A-Za-z]+_(\d\d)-(\d\d)-(\d\d)$")


@dataclass(frozen=True)
class SessionStart:
    """The session's start (UTC, timezone-aware), where it came from, and its extra uncertainty
    (s) on top of the recording model's."""

    utc: dt.datetime
    source: str
    extra_uncertainty_s: float


def session_start(folder: Path, utc_offset_h: float, start_utc: str | None) -> SessionStart:
    """The session's start: ``start_utc``, else the sky photo's name, else the folder's name."""
    if start_utc is not None:
        stamp = dt.datetime.fromisoformat(start_utc.replace("Z", "+00:00"))
        if stamp.tzinfo is None:
            raise ValueError(f"--start-utc {start_utc!r} has no time zone")
        return SessionStart(stamp.astimezone(dt.UTC), "--start-utc", 0.0)
    offset = dt.timedelta(hours=utc_offset_h)
    for photo in sorted(folder.iterdir()):
        m = _PHOTO.match(photo.name)
        if m:
            dd, mo, yy, hh, mi, ss = (int(x) for x in m.groups())
            local = dt.datetime(2000 + yy, mo, dd, hh, mi, ss)
            return SessionStart((local - offset).replace(tzinfo=dt.UTC),
                                f"sky image {photo.name}", 0.0)
    m = _FOLDER.match(folder.name)
    if m:
        hh, mi, dd, mo, yy = (int(x) for x in m.groups())
        local = dt.datetime(2000 + yy, mo, dd, hh, mi)
        return SessionStart((local - offset).replace(tzinfo=dt.UTC),
                            f"folder name {folder.name} (minute only)", 60.0)
    raise ValueError(f"{folder}: no sky image and no HH-MM__Day_dd-mm-yy name; give --start-utc")


def aop_dop(i000: float, i045: float, i090: float, i135: float) -> tuple[float, float]:
    """The README's uncalibrated angle (degrees) and degree of polarization; NaN, NaN when a
    channel is saturated (>= 10500 counts) or <= 0."""
    ch = (i000, i045, i090, i135)
    if any(c >= SATURATION_COUNTS or c <= 0 for c in ch):
        return math.nan, math.nan
    s1, s2 = i000 - i090, i045 - i135
    return (math.degrees(0.5 * math.atan2(s2, s1)),
            math.hypot(s1, s2) / (0.5 * (i000 + i045 + i090 + i135)))


@dataclass(frozen=True)
class RawRecording:
    """One recording of the public format: counts (N, K, 4) in the file's channel order
    (ch0..ch3 = I135, I045, I090, I000), body azimuths (K,) radians, IMU yaw (N,) radians."""

    counts: np.ndarray
    azimuths_rad: np.ndarray
    yaw_rad: np.ndarray


def read_raw_recording(path: Path) -> RawRecording:
    """Read ``<k>.json``; DatasetError naming the key for anything malformed."""
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DatasetError(path, f"not readable JSON ({exc})") from None
    if not isinstance(data, dict):
        raise DatasetError(path, "not a JSON object")
    units = sorted((int(k.rsplit("_", 1)[1]), k) for k in data if re.fullmatch(r"pol_op_\d+", k))
    if not units or [u for u, _ in units] != list(range(len(units))):
        raise DatasetError(path, "pol_op_0 .. pol_op_<K-1> missing or not consecutive")
    try:
        yaw = np.asarray(data["yaw"], dtype=float)
        azimuths = np.asarray(data["azimuths"], dtype=float)
        counts = np.stack([np.asarray(data[key], dtype=float) for _, key in units], axis=1)
    except KeyError as exc:
        raise DatasetError(path, "missing key", column=str(exc.args[0])) from None
    except (TypeError, ValueError) as exc:
        raise DatasetError(path, f"lists of unequal length or not numbers ({exc})") from None
    n, k = yaw.shape[0], len(units)
    if yaw.ndim != 1 or counts.shape != (n, k, 4):
        raise DatasetError(path, f"yaw has {yaw.shape}, counts {counts.shape}: expected "
                                 f"({n},) and ({n}, {k}, 4)")
    if azimuths.shape != (k,):
        raise DatasetError(path, f"{azimuths.shape[0]} azimuths for {k} units", column="azimuths")
    if not (np.isfinite(counts).all() and np.isfinite(yaw).all()):
        raise DatasetError(path, "a count or yaw is not a finite number")
    return RawRecording(counts, azimuths, yaw)


def _wrap_deg(a: float) -> float:
    """Degrees wrapped to (-180, 180]."""
    w = math.remainder(a, 360.0)
    return 180.0 if w == -180.0 else w


def _iso(t: dt.datetime) -> str:
    return t.strftime("%Y-%m-%dT%H:%M:%S.") + f"{t.microsecond // 1000:03d}Z"


def write_recording_csv(rec: RawRecording, start: dt.datetime, path: Path) -> dict:
    """Write ``rec_<kk>.csv.gz`` (README columns); returns the recording's summary for
    session.json (sample count, duration, yaw, saturation)."""
    n, k, _ = rec.counts.shape
    header = ["t_s", "utc_iso", "imu_yaw_deg"]
    for u in range(k):
        header += [f"u{u}_{ch}" for ch in CSV_CHANNELS] + [f"u{u}_aop_deg", f"u{u}_dop"]
    saturated = np.zeros(k)
    with gzip.open(path, "wt", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(header)
        for i in range(n):
            t_s = i / SAMPLE_RATE_HZ
            row = [f"{t_s:.1f}", _iso(start + dt.timedelta(seconds=t_s)),
                   f"{_wrap_deg(math.degrees(rec.yaw_rad[i])):.4f}"]
            for u in range(k):
                i135, i045, i090, i000 = (float(x) for x in rec.counts[i, u])
                aop, dop = aop_dop(i000, i045, i090, i135)
                saturated[u] += any(c >= SATURATION_COUNTS for c in (i000, i045, i090, i135))
                row += [f"{c:g}" for c in rec.counts[i, u]]
                row += ["" if math.isnan(aop) else f"{aop:.2f}",
                        "" if math.isnan(dop) else f"{dop:.4f}"]
            w.writerow(row)
    yaw_deg = np.degrees(np.unwrap(rec.yaw_rad)) if n else np.zeros(0)
    return {
        "n_samples": int(n),
        "duration_s": round((n - 1) / SAMPLE_RATE_HZ, 1) if n else 0.0,
        "imu_yaw_start_deg": round(float(np.degrees(rec.yaw_rad[0])), 3) if n else None,
        "imu_total_rotation_deg": round(float(np.ptp(yaw_deg)), 2) if n else 0.0,
        "saturated_fraction_per_unit": [round(float(s / n), 4) if n else 0.0
                                        for s in saturated],
    }


def _sun(t: dt.datetime) -> tuple[float, float]:
    az, alt = sun_position(t.timestamp(), SITE_LAT_DEG, SITE_LON_DEG)
    return round(math.degrees(az), 3), round(math.degrees(alt), 3)


def convert_session(src: Path, out_root: Path, *, utc_offset_h: float = 2.0,
                    start_utc: str | None = None, bad_units: Sequence[int] = AUTHORS_BAD_UNITS,
                    occlusion: str = "clear",
                    elevation_deg: float = 45.0) -> tuple[Path, list[str]]:
    """Convert one session folder; returns the output folder and the problems found (one line
    per recording left out)."""
    start = session_start(src, utc_offset_h, start_utc)
    numbered = sorted((int(p.stem), p) for p in src.glob("*.json") if p.stem.isdigit())
    out = out_root / src.name
    out.mkdir(parents=True, exist_ok=True)
    problems: list[str] = []
    recordings: list[dict] = []
    azimuths: np.ndarray | None = None
    for k, path in numbered:
        try:
            rec = read_raw_recording(path)
        except DatasetError as err:
            problems.append(f"left out: {err}")
            continue
        if azimuths is None:
            azimuths = rec.azimuths_rad
        rec_start = start.utc + dt.timedelta(
            seconds=FIRST_RECORDING_DELAY_S + RECORDING_PERIOD_S * (k - 1))
        name = f"rec_{k:02d}.csv.gz"
        summary = write_recording_csv(rec, rec_start, out / name)
        dur = summary["duration_s"]
        suns = [_sun(rec_start + dt.timedelta(seconds=s)) for s in (0.0, dur / 2, dur)]
        source = path.relative_to(src.parents[2]) if len(src.parents) > 2 else path.name
        recordings.append({
            "recording": k,
            "source_file": str(source),
            "csv": name,
            **summary,
            "utc_start": _iso(rec_start).replace(".000Z", "Z"),
            "utc_source": f"model: {start.source} + {FIRST_RECORDING_DELAY_S:g} s + "
                          f"{RECORDING_PERIOD_S:g} s*(k-1)",
            "utc_uncertainty_s": UTC_UNCERTAINTY_S + UTC_UNCERTAINTY_GROWTH_S * (k - 1)
                                 + start.extra_uncertainty_s,
            "sun_azimuth_deg_start_mid_end": [s[0] for s in suns],
            "sun_elevation_deg_start_mid_end": [s[1] for s in suns],
        })
    if azimuths is None:
        raise DatasetError(src, "no readable recording (<k>.json)")
    category = src.parents[1].name if len(src.parents) > 1 else ""
    sun_az, sun_el = _sun(start.utc)
    meta = {
        "session": src.name,
        "category": category,
        "site": {**SITE, "timezone": f"UTC{utc_offset_h:+g} h at the site (CEST = +2)"},
        "session_start_utc": _iso(start.utc).replace(".000Z", "Z"),
        "session_start_source": start.source,
        "sun_at_session_start": {"azimuth_deg": sun_az, "apparent_elevation_deg": sun_el,
                                 "model": "skynav.core.sun.sun_position",
                                 "azimuth_convention": "deg clockwise from true north"},
        "sky_condition": {"occlusion": occlusion, "source": "convert_skylight --occlusion"},
        "sample_rate_hz": SAMPLE_RATE_HZ,
        "unit_geometry": {
            "unit_azimuth_body_deg": [round(math.degrees(a) % 360.0, 6) for a in azimuths],
            "azimuth_sense": "clockwise seen from above, 0 = robot forward (unit 0)",
            "unit_elevation_deg_nominal": float(elevation_deg),
            "channels": {"ch0": "I135", "ch1": "I045", "ch2": "I090", "ch3": "I000"},
            "bad_units": {str(u): "excluded (convert_skylight --bad-units)" for u in bad_units},
        },
        "columns_note": "see docs/data.md",
        "recordings": recordings,
    }
    (out / "session.json").write_text(json.dumps(meta, indent=1) + "\n")
    return out, problems


def find_sessions(src: Path) -> list[Path]:
    """``src`` if it holds ``1.json``, else every folder below it that does (sorted)."""
    if (src / "1.json").is_file():
        return [src]
    return sorted(p.parent for p in src.rglob("1.json"))


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m skynav.replay.convert_skylight",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("src", nargs="+", type=Path, help="session folder(s) of json_data/, or above")
    ap.add_argument("--out", type=Path, required=True, help="output folder (sessions go inside)")
    ap.add_argument("--start-utc", help="the session's start, ISO with a zone (one session only)")
    ap.add_argument("--utc-offset-h", type=float, default=2.0,
                    help="local time of the photo / folder name minus UTC, hours (CEST: 2)")
    ap.add_argument("--bad-units", default=",".join(map(str, AUTHORS_BAD_UNITS)),
                    help="units to exclude, comma-separated ('' for none)")
    ap.add_argument("--occlusion", default="clear", help="sky_condition.occlusion to record")
    ap.add_argument("--elevation-deg", type=float, default=45.0, help="the units' elevation")
    args = ap.parse_args(argv)
    bad = [int(x) for x in args.bad_units.split(",") if x.strip()]
    sessions = [s for src in args.src for s in find_sessions(src)]
    if not sessions:
        print("convert_skylight: no session folder (one holding 1.json) found", file=sys.stderr)
        return 2
    if args.start_utc is not None and len(sessions) > 1:
        print("convert_skylight: --start-utc applies to one session only", file=sys.stderr)
        return 2
    failed = False
    for src in sessions:
        try:
            out, problems = convert_session(
                src, args.out, utc_offset_h=args.utc_offset_h, start_utc=args.start_utc,
                bad_units=bad, occlusion=args.occlusion, elevation_deg=args.elevation_deg)
        except (DatasetError, ValueError, OSError) as exc:
            print(f"convert_skylight: {exc}", file=sys.stderr)
            failed = True
            continue
        for p in problems:
            print(f"convert_skylight: {p}", file=sys.stderr)
        failed |= bool(problems)
        print(f"{out}")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
