"""Convert the public Nordland frames and GPS logs to the replay's layout (E2, E3).

Usage::

    python -m skynav.replay.convert_nordland --summer-images DIR --winter-images DIR \\
        --summer-gps summer.csv --winter-gps winter.csv --out DIR \\
        [--summer-start 05:35:15] [--first-frame 10] [--last-frame 17880] [--link]

Inputs, as published:

* frames: ``images-NNNNN.png``, frame n of the 1 fps, position-synchronised Nordland video
  (Sünderhauf et al. 2013; the 64 x 32 grey subset ``datasets/nordland_trimmed/{summer,winter}``
  of github TimQuelch/seqslam keeps every 10th frame);
* GPS: NRK's 1 Hz logs as ``datasets/nordland/gpsData/{summer,winter}.csv`` of github
  mchancan/deepseqslam, columns ``tid,lat,lon,speed,course,alt``: ``tid`` the UTC time of day
  as HHMMSScc (hundredths), ``lat``/``lon`` in 1e-5 degrees, ``speed`` in 0.01 knots, ``course``
  in 0.01 degrees clockwise from true north, ``alt`` in 0.01 m.

Output: ``DIR/{summer,winter}/frames.csv`` with the images beside them (copied, or linked with
``--link``), the columns :mod:`skynav.replay.nordland` reads (docs/data.md):

* summer: frame n is at GPS time ``--summer-start`` + n s (05:35:15 UTC: the video runs in real
  time, and the offset fits tunnels to GPS gaps, docs/data.md); its position is the GPS
  interpolated linearly in time (``pos_source`` ``gps`` with a fix within 1.5 s, else
  ``interp``, held at the ends), course and speed those of the nearest fix;
* winter: the videos are synchronised by position, so winter frame n is where the winter track
  passes summer frame n's position: the summer position is projected onto the winter track,
  searching forward only (the train does not go back), and winter's time, position, course and
  speed are read at that point; ``match_xtrack_m`` is the distance to the track there,
  ``sync_ref_gap`` 1 if the summer position was itself interpolated;
* both: ``x_m``, ``y_m`` east and north in metres in one tangent plane at the first summer fix
  (WGS84, on the ellipsoid), ``along_track_m`` the distance along the summer track (the same
  for a place in both seasons), ``dark`` 1 when the image's mean grey level is below 20.

Not reproduced: the shared set's ``winter_track`` fallback for 115 summer frames far from any
summer fix (a 740 s GPS outage and long tunnels) keeps the interpolated summer position here.
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import re
import shutil
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .dataset_errors import DatasetError

KNOT_MPS = 1852.0 / 3600.0
GAP_S = 1.5
"""A frame with no fix within this many seconds of its time is in a GPS gap."""
DARK_MEAN = 20.0
"""Mean grey level (of 255) below which a frame is dark (a tunnel, the black lead-in)."""
SUMMER_START = "05:35:15"
SEARCH_AHEAD_S = 900.0
"""How far along the winter track (s) the position match may jump from the last one."""
_IMAGE = re.compile(r"^images-(\d+)\.png$")

# WGS84 (NIMA TR8350.2): semi-major axis and first eccentricity squared.
_A = 6378137.0
_E2 = 6.69437999014e-3


def enu_m(lat_deg: np.ndarray, lon_deg: np.ndarray, lat0_deg: float,
          lon0_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """East and north (m) of points on the WGS84 ellipsoid in the tangent plane at (lat0, lon0).

    Geodetic -> ECEF -> the local ENU rotation, heights 0. Written out (a dozen lines of the
    standard formulas) rather than adding a geodesy package for one transform.
    """
    def ecef(lat: np.ndarray, lon: np.ndarray) -> np.ndarray:
        lat, lon = np.radians(lat), np.radians(lon)
        n = _A / np.sqrt(1.0 - _E2 * np.sin(lat) ** 2)
        return np.stack([n * np.cos(lat) * np.cos(lon), n * np.cos(lat) * np.sin(lon),
                         n * (1.0 - _E2) * np.sin(lat)])

    origin = ecef(np.array(lat0_deg, float), np.array(lon0_deg, float))
    d = ecef(np.asarray(lat_deg, float), np.asarray(lon_deg, float))
    d = d - origin.reshape((3,) + (1,) * (d.ndim - 1))
    la, lo = math.radians(lat0_deg), math.radians(lon0_deg)
    east = -math.sin(lo) * d[0] + math.cos(lo) * d[1]
    north = (-math.sin(la) * math.cos(lo) * d[0] - math.sin(la) * math.sin(lo) * d[1]
             + math.cos(la) * d[2])
    return east, north


@dataclass(frozen=True)
class GpsLog:
    """A season's fixes, sorted by time: UTC second of day, WGS84 degrees, m/s, degrees
    clockwise from north, metres."""

    t_s: np.ndarray
    lat: np.ndarray
    lon: np.ndarray
    speed_mps: np.ndarray
    course_deg: np.ndarray
    alt_m: np.ndarray


def parse_tid(text: str) -> float:
    """HHMMSScc (hundredths) -> seconds of the day."""
    if not re.fullmatch(r"\d{7,8}", text):
        raise ValueError(f"tid {text!r} is not HHMMSScc")
    v = int(text)
    hh, mm, ss, cc = v // 1_000_000, v // 10_000 % 100, v // 100 % 100, v % 100
    if hh > 23 or mm > 59 or ss > 59:
        raise ValueError(f"tid {text!r} is not a time of day")
    return hh * 3600.0 + mm * 60.0 + ss + cc / 100.0


def read_gps(path: Path) -> tuple[GpsLog, list[str]]:
    """Read a ``tid,lat,lon,speed,course,alt`` log; rows that do not parse are left out and
    named (file, row), as are repeated times. Raises DatasetError when no fix is left."""
    rows: list[tuple[float, ...]] = []
    problems: list[str] = []
    try:
        with path.open(newline="") as fh:
            reader = csv.DictReader(fh)
            need = ("tid", "lat", "lon", "speed", "course", "alt")
            if reader.fieldnames is None or any(c not in reader.fieldnames for c in need):
                raise DatasetError(path, f"header is {reader.fieldnames}, needs {list(need)}")
            for row_no, r in enumerate(reader, start=1):
                try:
                    rows.append((parse_tid(r["tid"].strip()), int(r["lat"]) * 1e-5,
                                 int(r["lon"]) * 1e-5, int(r["speed"]) * 0.01 * KNOT_MPS,
                                 int(r["course"]) * 0.01, int(r["alt"]) * 0.01))
                except (ValueError, TypeError, AttributeError) as exc:
                    problems.append(str(DatasetError(path, f"left out ({exc})", row_no)))
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise DatasetError(path, f"unreadable ({exc})") from None
    if not rows:
        raise DatasetError(path, "no fix")
    a = np.array(sorted(rows))
    keep = np.concatenate([[True], np.diff(a[:, 0]) > 0])
    if not keep.all():
        problems.append(str(DatasetError(path, f"{int((~keep).sum())} repeated times left out")))
    a = a[keep]
    return GpsLog(*(a[:, i].copy() for i in range(6))), problems


@dataclass
class Fix:
    """The season's GPS at one time: position, course, speed, and whether a fix was near."""

    t_s: float
    lat: float
    lon: float
    alt_m: float
    course_deg: float
    speed_mps: float
    gap: bool


def gps_at(log: GpsLog, t: float) -> Fix:
    """Position interpolated linearly in time (held at the ends); course and speed of the
    nearest fix; ``gap`` when no fix is within GAP_S."""
    lat = float(np.interp(t, log.t_s, log.lat))
    lon = float(np.interp(t, log.t_s, log.lon))
    alt = float(np.interp(t, log.t_s, log.alt_m))
    i = int(np.clip(np.searchsorted(log.t_s, t), 1, len(log.t_s) - 1)) if len(log.t_s) > 1 else 0
    j = i if len(log.t_s) == 1 or abs(log.t_s[i] - t) < abs(log.t_s[i - 1] - t) else i - 1
    return Fix(t, lat, lon, alt, float(log.course_deg[j]), float(log.speed_mps[j]),
               bool(abs(log.t_s[j] - t) > GAP_S))


def match_on_track(px: float, py: float, tx: np.ndarray, ty: np.ndarray, start: float,
                   ahead: int) -> tuple[float, float]:
    """The point of the polyline (tx, ty) nearest (px, py), searched from fractional index
    ``start`` over the next ``ahead`` segments and never before ``start``. Returns (fractional
    index, distance m)."""
    n = len(tx)
    if n == 1:
        return 0.0, math.hypot(px - tx[0], py - ty[0])
    i0 = min(int(start), n - 2)
    i1 = min(n - 1, i0 + max(ahead, 1))
    ax, ay = tx[i0:i1], ty[i0:i1]
    dx, dy = tx[i0 + 1:i1 + 1] - ax, ty[i0 + 1:i1 + 1] - ay
    seg2 = dx * dx + dy * dy
    with np.errstate(invalid="ignore", divide="ignore"):
        u = np.where(seg2 > 0, ((px - ax) * dx + (py - ay) * dy) / seg2, 0.0)
    u = np.clip(u, 0.0, 1.0)
    u[0] = max(u[0], start - i0)  # not behind the last match
    dist = np.hypot(ax + u * dx - px, ay + u * dy - py)
    k = int(np.argmin(dist))
    return i0 + k + float(u[k]), float(dist[k])


def image_mean(path: Path) -> float:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise DatasetError(path, "not a readable image")
    return float(img.mean())


def list_frames(folder: Path, first: int, last: int) -> dict[int, Path]:
    out = {}
    for p in folder.iterdir():
        m = _IMAGE.match(p.name)
        if m and first <= int(m.group(1)) <= last:
            out[int(m.group(1))] = p
    if not out:
        raise DatasetError(folder, f"no images-NNNNN.png with {first} <= n <= {last}")
    return dict(sorted(out.items()))


def _hms(t: float, decimals: int) -> str:
    h, rem = divmod(t, 3600.0)
    m, s = divmod(rem, 60.0)
    width = 2 if decimals == 0 else 3 + decimals
    return f"{int(h):02d}:{int(m):02d}:{s:0{width}.{decimals}f}"


def _place(src: Path, dst: Path, link: bool) -> None:
    if dst.exists() or dst.is_symlink():
        dst.unlink()
    if link:
        os.symlink(src.resolve(), dst)
    else:
        shutil.copy2(src, dst)


def convert(summer_images: Path, winter_images: Path, summer_gps: Path, winter_gps: Path,
            out: Path, *, summer_start: str = SUMMER_START, first_frame: int = 10,
            last_frame: int = 17880, link: bool = False) -> list[str]:
    """Write ``out/{summer,winter}/frames.csv`` and the images; returns the problems found."""
    s_log, problems = read_gps(summer_gps)
    w_log, w_problems = read_gps(winter_gps)
    problems += w_problems
    start = parse_tid(summer_start.replace(":", "") + "00")
    s_frames = list_frames(summer_images, first_frame, last_frame)
    w_frames = list_frames(winter_images, first_frame, last_frame)
    common = [n for n in s_frames if n in w_frames]
    missing = sorted(set(s_frames) ^ set(w_frames))
    if missing:
        problems.append(f"frames in one season only, left out: {missing[:10]}"
                        + (" ..." if len(missing) > 10 else ""))
    lat0, lon0 = float(s_log.lat[0]), float(s_log.lon[0])
    # the summer track (fixes) in the plane, and its cumulative length
    sx, sy = enu_m(s_log.lat, s_log.lon, lat0, lon0)
    s_along = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(sx), np.diff(sy)))])
    wx, wy = enu_m(w_log.lat, w_log.lon, lat0, lon0)
    ahead = int(np.searchsorted(w_log.t_s, w_log.t_s[0] + SEARCH_AHEAD_S)) + 1
    header = ["frame", "image", "utc_time_of_day", "utc_sec_of_day", "lat", "lon", "alt_m",
              "course_deg", "speed_mps", "x_m", "y_m", "along_track_m", "gps_gap", "dark",
              "img_mean", "pos_source"]
    (out / "summer").mkdir(parents=True, exist_ok=True)
    (out / "winter").mkdir(parents=True, exist_ok=True)
    with (out / "summer" / "frames.csv").open("w", newline="") as fs, \
            (out / "winter" / "frames.csv").open("w", newline="") as fw:
        ws, ww = csv.writer(fs), csv.writer(fw)
        ws.writerow(header)
        ww.writerow([*header, "match_xtrack_m", "sync_ref_gap"])
        w_pos = 0.0
        for n in common:
            fix = gps_at(s_log, start + n)
            x, y = (float(v) for v in enu_m(np.array(fix.lat), np.array(fix.lon), lat0, lon0))
            along = float(np.interp(fix.t_s, s_log.t_s, s_along))
            mean = image_mean(s_frames[n])
            ws.writerow([n, s_frames[n].name, _hms(fix.t_s, 0), f"{fix.t_s:.1f}",
                         f"{fix.lat:.6f}", f"{fix.lon:.6f}", f"{fix.alt_m:.1f}",
                         f"{fix.course_deg:.2f}", f"{fix.speed_mps:.3f}", f"{x:.2f}", f"{y:.2f}",
                         f"{along:.1f}", int(fix.gap), int(mean < DARK_MEAN), f"{mean:.2f}",
                         "interp" if fix.gap else "gps"])
            _place(s_frames[n], out / "summer" / s_frames[n].name, link)
            # winter: where the winter track passes this summer position
            w_pos, xtrack = match_on_track(x, y, wx, wy, w_pos, ahead)
            t_w = float(np.interp(w_pos, np.arange(len(w_log.t_s)), w_log.t_s))
            wfix = gps_at(w_log, t_w)
            wxm, wym = (float(v) for v in enu_m(np.array(wfix.lat), np.array(wfix.lon),
                                                lat0, lon0))
            mean_w = image_mean(w_frames[n])
            ww.writerow([n, w_frames[n].name, _hms(t_w, 1), f"{t_w:.1f}", f"{wfix.lat:.6f}",
                         f"{wfix.lon:.6f}", f"{wfix.alt_m:.1f}", f"{wfix.course_deg:.2f}",
                         f"{wfix.speed_mps:.3f}", f"{wxm:.2f}", f"{wym:.2f}", f"{along:.1f}",
                         int(wfix.gap), int(mean_w < DARK_MEAN), f"{mean_w:.2f}",
                         "interp" if wfix.gap else "gps", f"{xtrack:.2f}", int(fix.gap)])
            _place(w_frames[n], out / "winter" / w_frames[n].name, link)
    return problems


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m skynav.replay.convert_nordland",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--summer-images", type=Path, required=True)
    ap.add_argument("--winter-images", type=Path, required=True)
    ap.add_argument("--summer-gps", type=Path, required=True)
    ap.add_argument("--winter-gps", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--summer-start", default=SUMMER_START,
                    help="UTC time of day of summer frame 0, HH:MM:SS (default %(default)s)")
    ap.add_argument("--first-frame", type=int, default=10)
    ap.add_argument("--last-frame", type=int, default=17880)
    ap.add_argument("--link", action="store_true", help="symlink the images instead of copying")
    args = ap.parse_args(argv)
    try:
        problems = convert(args.summer_images, args.winter_images, args.summer_gps,
                           args.winter_gps, args.out, summer_start=args.summer_start,
                           first_frame=args.first_frame, last_frame=args.last_frame,
                           link=args.link)
    except (DatasetError, ValueError, OSError) as exc:
        print(f"convert_nordland: {exc}", file=sys.stderr)
        return 2
    for p in problems:
        print(f"convert_nordland: {p}", file=sys.stderr)
    print(args.out)
    return 1 if problems else 0


if __name__ == "__main__":
    raise SystemExit(main())
