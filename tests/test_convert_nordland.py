"""The Nordland converter: frame folders and NRK GPS logs -> the replay's frames.csv layout.

A track the test writes along a meridian has analytic answers (north = meridian radius x the
latitude step, the winter time where the winter train reached the same northing, the 5 m
cross-track offset of the winter line); the result must load through the replay's reader.
Where ../shared/data is present, GPS logs rebuilt from the shared frames.csv (every 10th fix)
must give the shared positions back.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from skynav.replay.convert_nordland import KNOT_MPS, convert, enu_m, main, parse_tid
from skynav.replay.nordland import iter_nordland

A, E2 = 6378137.0, 6.69437999014e-3
LAT0, LON0 = 63.0, 10.0
DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "nordland" / "dev"


def meridian_radius(lat_deg: float) -> float:
    s = math.sin(math.radians(lat_deg))
    return A * (1 - E2) / (1 - E2 * s * s) ** 1.5


def normal_radius(lat_deg: float) -> float:
    return A / math.sqrt(1 - E2 * math.sin(math.radians(lat_deg)) ** 2)


def tid(t: float) -> str:
    h, rem = divmod(round(t * 100), 360000)
    m, rem = divmod(rem, 6000)
    s, cc = divmod(rem, 100)
    return f"{h:02d}{m:02d}{s:02d}{cc:02d}"


def write_gps(path: Path, rows: list[tuple[float, float, float, float, float, float]]) -> None:
    """rows: (t_s, lat, lon, speed m/s, course deg, alt m) -> the public raw units."""
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["tid", "lat", "lon", "speed", "course", "alt"])
        for t, lat, lon, v, c, alt in rows:
            w.writerow([tid(t), round(lat * 1e5), round(lon * 1e5), round(v / KNOT_MPS * 100),
                        round(c * 100), round(alt * 100)])


def write_images(folder: Path, frames: list[int], grey: dict[int, int]) -> None:
    folder.mkdir(parents=True)
    for n in frames:
        cv2.imwrite(str(folder / f"images-{n:05d}.png"), np.full((32, 64, 3), grey[n], np.uint8))


def read_csv(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


def test_tid_is_hhmmss_and_hundredths() -> None:
    assert parse_tid("05380000") == 5 * 3600 + 38 * 60
    assert parse_tid("05380150") == 5 * 3600 + 38 * 60 + 1.5
    with pytest.raises(ValueError):
        parse_tid("05386000")


def test_a_meridian_track_gives_the_analytic_positions_and_winter_times(tmp_path: Path) -> None:
    m = meridian_radius(LAT0)
    t_first_fix = 20280.0  # 05:38:00, the summer log's first row
    v_s, v_w, t_w0 = 20.0, 10.0, 21600.0
    summer = [(t, LAT0 + math.degrees(v_s * (t - t_first_fix) / m), LON0, v_s, 0.0, 10.0)
              for t in np.arange(t_first_fix, t_first_fix + 400.0)
              if not 20350.0 <= t <= 20360.0]  # a GPS gap
    east_5m = math.degrees(5.0 / (normal_radius(LAT0) * math.cos(math.radians(LAT0))))
    winter = [(t, LAT0 + math.degrees(v_w * (t - t_w0) / m), LON0 + east_5m, v_w, 0.0, 12.0)
              for t in np.arange(t_w0, t_w0 + 900.0)]
    write_gps(tmp_path / "summer.csv", summer)
    write_gps(tmp_path / "winter.csv", winter)
    frames = list(range(10, 310, 10))
    grey = {n: 10 if n < 170 else 100 for n in frames}  # the black lead-in is dark
    write_images(tmp_path / "s", frames, grey)
    write_images(tmp_path / "w", frames, grey)
    out = tmp_path / "out"
    problems = convert(tmp_path / "s", tmp_path / "w", tmp_path / "summer.csv",
                       tmp_path / "winter.csv", out)
    assert problems == []
    s_rows = read_csv(out / "summer" / "frames.csv")
    w_rows = read_csv(out / "winter" / "frames.csv")
    assert [int(r["frame"]) for r in s_rows] == frames == [int(r["frame"]) for r in w_rows]
    for s, w in zip(s_rows, w_rows, strict=True):
        n = int(s["frame"])
        t = 20115.0 + n  # 05:35:15 + n s
        assert float(s["utc_sec_of_day"]) == t
        north = v_s * max(0.0, t - t_first_fix)  # held at the first fix before it
        assert float(s["y_m"]) == pytest.approx(north, abs=0.6)  # 1e-5 deg of latitude: 1.1 m
        assert float(s["x_m"]) == pytest.approx(0.0, abs=0.01)
        assert float(s["along_track_m"]) == pytest.approx(north, abs=0.6)
        in_gap = t < t_first_fix - 1.5 or 20350.0 - 1.5 < t < 20360.0 + 1.5
        assert s["gps_gap"] == str(int(in_gap)) and s["pos_source"] == (
            "interp" if in_gap else "gps")
        assert s["dark"] == str(int(n < 170))
        if not in_gap:
            assert float(s["speed_mps"]) == pytest.approx(v_s, abs=0.01)
        # winter: the time the winter train reached this northing, 5 m east of the summer line
        assert float(w["utc_sec_of_day"]) == pytest.approx(t_w0 + north / v_w, abs=0.1)
        assert float(w["match_xtrack_m"]) == pytest.approx(5.0, abs=0.6)
        assert float(w["x_m"]) == pytest.approx(5.0, abs=0.6)
        assert w["along_track_m"] == s["along_track_m"]
        assert w["sync_ref_gap"] == s["gps_gap"]
    # the replay reads what was written
    got = list(iter_nordland(out))
    assert len(got) == 2 * len(frames)


def test_bad_gps_rows_are_named_and_left_out(tmp_path: Path, capsys) -> None:
    write_gps(tmp_path / "summer.csv", [(20280.0 + k, LAT0, LON0, 0.0, 0.0, 0.0)
                                        for k in range(30)])
    with (tmp_path / "summer.csv").open("a") as fh:
        fh.write("0538xx00,1,2,3,4,5\n")
    write_gps(tmp_path / "winter.csv", [(21600.0 + k, LAT0, LON0, 0.0, 0.0, 0.0)
                                        for k in range(30)])
    write_images(tmp_path / "s", [10], {10: 50})
    write_images(tmp_path / "w", [10], {10: 50})
    code = main(["--summer-images", str(tmp_path / "s"), "--winter-images", str(tmp_path / "w"),
                 "--summer-gps", str(tmp_path / "summer.csv"),
                 "--winter-gps", str(tmp_path / "winter.csv"), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 1 and "row 31" in err and "summer.csv" in err
    assert len(read_csv(tmp_path / "out" / "summer" / "frames.csv")) == 1


def test_the_plane_is_the_wgs84_tangent_plane() -> None:
    # a point 0.1 deg north and east of the origin: against the radii of curvature
    e, n = enu_m(np.array([LAT0 + 0.01]), np.array([LON0 + 0.01]), LAT0, LON0)
    assert float(n[0]) == pytest.approx(meridian_radius(LAT0) * math.radians(0.01), rel=1e-3)
    assert float(e[0]) == pytest.approx(normal_radius(LAT0) * math.cos(math.radians(LAT0 + 0.01))
                                        * math.radians(0.01), rel=1e-3)


@pytest.mark.data
@pytest.mark.skipif(not (DATA / "summer" / "frames.csv").is_file(),
                    reason="needs ../shared/data/nordland/dev")
def test_logs_rebuilt_from_the_shared_frames_give_the_shared_positions(tmp_path: Path) -> None:
    last = 2000  # the first 200 frames (about 40 km) keep the test short
    logs = {}
    for season in ("summer", "winter"):
        rows = [r for r in read_csv(DATA / season / "frames.csv")
                if r["pos_source"] == "gps" and int(r["frame"]) <= last]
        logs[season] = rows
        write_gps(tmp_path / f"{season}.csv",
                  [(float(r["utc_sec_of_day"]), float(r["lat"]), float(r["lon"]),
                    float(r["speed_mps"]), float(r["course_deg"]), float(r["alt_m"]))
                   for r in rows])
    out = tmp_path / "out"
    convert(DATA / "summer", DATA / "winter", tmp_path / "summer.csv", tmp_path / "winter.csv",
            out, last_frame=last, link=True)
    mine = {int(r["frame"]): r for r in read_csv(out / "summer" / "frames.csv")}
    n_checked = 0
    for r in logs["summer"]:
        got = mine[int(r["frame"])]
        # the same frame time, and the same plane (the data's own projection) to the rounding of
        # the rebuilt log's 1e-5 deg (about 1 m)
        assert float(got["utc_sec_of_day"]) == float(r["utc_sec_of_day"])
        assert float(got["x_m"]) == pytest.approx(float(r["x_m"]), abs=1.5)
        assert float(got["y_m"]) == pytest.approx(float(r["y_m"]), abs=1.5)
        assert float(got["speed_mps"]) == pytest.approx(float(r["speed_mps"]), abs=0.01)
        assert got["dark"] == r["dark"]
        n_checked += 1
    assert n_checked > 150
    # winter: the matched times of the rebuilt (10 s) track against the shared (1 s) ones
    w_mine = {int(r["frame"]): r for r in read_csv(out / "winter" / "frames.csv")}
    dt = [abs(float(w_mine[int(r["frame"])]["utc_sec_of_day"]) - float(r["utc_sec_of_day"]))
          for r in logs["winter"] if int(r["frame"]) in w_mine and r["sync_ref_gap"] == "0"]
    print(f"\n[nordland] winter matched time vs the shared set: median {np.median(dt):.2f} s, "
          f"p95 {np.percentile(dt, 95):.2f} s over {len(dt)} frames")
    assert np.median(dt) < 2.0
