"""Tests of the skylight replay: the session reader ($PSKYR path), bad datasets, the E1 run.

References: the CSV values read plainly here with the csv module, counts of sentences expected
from the data's shape, hand-written malformed files, and a synthetic night.
"""

from __future__ import annotations

import csv
import gzip
import json
import math
from pathlib import Path

import numpy as np
import pytest
from skynav.replay.dataset_errors import DatasetError
from skynav.replay.skylight_eval import run_skylight
from skynav.replay.skylight_sessions import read_dataset, read_session

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
SESSION = DATA / "skylight" / "dev" / "16-01__Thursday_12-05-22"
needs_data = pytest.mark.skipif(
    not (SESSION / "session.json").is_file(),
    reason="needs ../shared/data/skylight/dev (the Sardinia recordings) next to the repository",
)

CHANNELS = ("i135", "i045", "i090", "i000")  # the CSV's ch0..ch3


# --- a small synthetic dataset ------------------------------------------------------------------


def write_session(folder: Path, rows: list[dict[str, str]] | None = None, n: int = 6,
                  drop: str | None = None) -> Path:
    """A minimal session: session.json and one rec_01.csv.gz with n samples of 8 units."""
    folder.mkdir(parents=True, exist_ok=True)
    meta = {
        "session": folder.name,
        "category": "tod_data",
        "site": {"latitude_deg": 39.258648, "longitude_deg": 8.440184},
        "sky_condition": {"occlusion": "clear"},
        "unit_geometry": {
            "unit_azimuth_body_deg": [0, 90, 180, 270, 45, 135, 225, 315],
            "unit_elevation_deg_nominal": 45.0,
            "bad_units": {"7": "dead"},
        },
        "recordings": [{"recording": 1, "csv": "rec_01.csv.gz", "utc_uncertainty_s": 1.0}],
    }
    (folder / "session.json").write_text(json.dumps(meta))
    header = ["t_s", "utc_iso", "imu_yaw_deg"] + [
        f"u{k}_{c}" for k in range(8) for c in (*CHANNELS, "aop_deg", "dop")
    ]
    if rows is None:
        rows = default_rows(n)
    if drop is not None:
        header.remove(drop)
    with gzip.open(folder / "rec_01.csv.gz", "wt", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=header, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    return folder


def default_rows(n: int = 6) -> list[dict[str, str]]:
    """n samples 0.1 s apart; CSV channel j of unit k in sample i reads 1000 + 10 k + j + i."""
    tmp = []
    base = np.datetime64("2022-05-12T14:02:44.000", "ms")
    for i in range(n):
        r = {"t_s": f"{0.1 * i:.1f}", "utc_iso": str(base + np.timedelta64(100 * i, "ms")) + "Z",
             "imu_yaw_deg": "0.0"}
        for k in range(8):
            for j, c in enumerate(CHANNELS):
                r[f"u{k}_{c}"] = str(1000 + 10 * k + j + i)
        tmp.append(r)
    return tmp


# --- the reader and the $PSKYR path -----------------------------------------------------------


def test_synthetic_session_goes_through_the_parser(tmp_path):
    folder = write_session(tmp_path / "s1", n=7)
    s = read_session(folder)
    rec = s.recordings[0]
    assert rec.n_samples == 7
    assert rec.sentences_parsed == 7 * 8 and rec.sentences_rejected == 0
    # Wire order [I0, I45, I90, I135]: CSV channel j of unit k holds 1000 + 10 k + j + i.
    for i in (0, 6):
        for k in (0, 5):
            expect = [1000 + 10 * k + 3 + i, 1000 + 10 * k + 1 + i, 1000 + 10 * k + 2 + i,
                      1000 + 10 * k + 0 + i]
            np.testing.assert_array_equal(rec.raw[i, k], expect)
    assert s.geometry.weights.tolist() == [1, 1, 1, 1, 1, 1, 1, 0]
    assert rec.unix_time_s[1] - rec.unix_time_s[0] == pytest.approx(0.1)
    # A configurable exclusion list overrides session.json.
    s2 = read_session(folder, exclude_units=[4, 5])
    assert s2.geometry.weights.tolist() == [1, 1, 1, 1, 0, 0, 1, 1]


@needs_data
def test_real_session_slice_matches_the_csv_and_counts_sentences():
    s = read_session(SESSION, recordings=[3], max_rows=50)
    rec = s.recordings[0]
    assert rec.n_samples == 50
    assert rec.sentences_parsed == 50 * 8  # samples x units, through encode/parse
    assert rec.sentences_rejected == 0
    with gzip.open(SESSION / "rec_03.csv.gz", "rt", newline="") as fh:
        rows = [r for _, r in zip(range(50), csv.DictReader(fh), strict=False)]
    for i in (0, 17, 49):
        for k in range(8):
            plain = [float(rows[i][f"u{k}_i000"]), float(rows[i][f"u{k}_i045"]),
                     float(rows[i][f"u{k}_i090"]), float(rows[i][f"u{k}_i135"])]
            np.testing.assert_array_equal(rec.raw[i, k], plain)
        assert rec.imu_yaw_deg[i] == float(rows[i]["imu_yaw_deg"])
    assert s.open_sky and s.geometry.bad_units == (4, 5, 7)


@needs_data
def test_real_slice_gives_finite_sane_metrics(tmp_path):
    m = run_skylight(SESSION, tmp_path, max_rows=100, plots=False)
    assert m["frames"] == 12 * 100
    assert m["sentences_parsed"] == 12 * 100 * 8
    for key in ("heading_median_deg", "heading_p95_deg", "valid_fraction", "step_ms_median",
                "step_ms_p99"):
        assert math.isfinite(m[key]), key
    # A clear afternoon sky (sun ~48 deg): a few degrees, most samples valid, no flip.
    assert m["heading_median_deg"] < 6.0
    assert m["valid_fraction"] > 0.5
    assert m["false_valid_fraction"] <= 0.01
    assert m["failed_sessions"] == []
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["frames"] == 1200 and saved["sessions"][0]["failed"] is False
    with (tmp_path / "samples.csv").open() as fh:
        assert sum(1 for _ in fh) == 1200 + 1


def test_synthetic_night_is_all_invalid_and_plots_are_written(tmp_path):
    # 2022-05-12 22:00 UTC is midnight local time: the sun is ~ -25 deg at the site. Readings
    # are a polarized pattern (all units agree), so only the night gate can stop them.
    rows = default_rows(40)
    base = np.datetime64("2022-05-12T22:00:00.000", "ms")
    rng = np.random.default_rng(3)
    for i, r in enumerate(rows):
        r["utc_iso"] = str(base + np.timedelta64(100 * i, "ms")) + "Z"
        for k in range(8):
            i0, i45, i90, i135 = 1500.0, 1000.0, 500.0, 1000.0 + rng.normal(0, 5)
            for c, v in zip(("i000", "i045", "i090", "i135"), (i0, i45, i90, i135), strict=True):
                r[f"u{k}_{c}"] = f"{v:.0f}"
    folder = write_session(tmp_path / "night", rows=rows)
    m = run_skylight(folder, tmp_path / "out", plots=True)
    assert m["frames"] == 40
    assert m["open_sky"]["night_samples"] == 40
    assert m["open_sky"]["night_samples_valid"] == 0
    assert m["valid_fraction"] == 0.0
    assert (tmp_path / "out" / "metrics.json").is_file()


# --- malformed datasets -----------------------------------------------------------------------


def test_missing_session_json(tmp_path):
    folder = write_session(tmp_path / "s")
    (folder / "session.json").unlink()
    with pytest.raises(DatasetError) as info:
        read_session(folder)
    assert "session.json" in str(info.value)
    # A folder of sessions with one broken: skip_bad counts it and keeps the rest.
    write_session(tmp_path / "t")
    with pytest.raises(DatasetError):
        read_dataset(tmp_path)
    sessions, skip = read_dataset(tmp_path, skip_bad=True)
    assert [s.name for s in sessions] == ["t"] and skip.count == 1


def test_missing_column_names_it(tmp_path):
    folder = write_session(tmp_path / "s", drop="u3_i090")
    with pytest.raises(DatasetError) as info:
        read_session(folder)
    err = info.value
    assert err.column == "u3_i090" and err.path.endswith("rec_01.csv.gz")
    assert "u3_i090" in str(err)


def test_bad_number_names_file_row_column_and_skip_bad_drops_the_row(tmp_path):
    rows = default_rows(6)
    rows[2]["u1_i045"] = "12x4"  # data row 3 (1-based)
    folder = write_session(tmp_path / "s", rows=rows)
    with pytest.raises(DatasetError) as info:
        read_session(folder)
    err = info.value
    assert (err.row, err.column) == (3, "u1_i045")
    assert "rec_01.csv.gz" in str(err) and "row 3" in str(err) and "'12x4'" in str(err)
    s = read_session(folder, skip_bad=True)
    rec = s.recordings[0]
    assert rec.n_samples == 5 and rec.rows_skipped == 1
    assert rec.sentences_parsed == 5 * 8


def test_time_going_backwards_names_the_row(tmp_path):
    rows = default_rows(6)
    rows[4]["t_s"] = "0.2"  # after 0.3
    folder = write_session(tmp_path / "s", rows=rows)
    with pytest.raises(DatasetError) as info:
        read_session(folder)
    assert (info.value.row, info.value.column) == (5, "t_s")


def test_counts_beyond_the_wire_range_and_bad_utc_are_located(tmp_path):
    rows = default_rows(4)
    rows[1]["u6_i000"] = "70000"  # the $PSKYR encoder accepts 0..65535
    folder = write_session(tmp_path / "s", rows=rows)
    with pytest.raises(DatasetError) as info:
        read_session(folder)
    assert info.value.row == 2 and "u6" in str(info.value.column)
    rows = default_rows(4)
    rows[3]["utc_iso"] = "yesterday"
    folder = write_session(tmp_path / "u", rows=rows)
    with pytest.raises(DatasetError) as info:
        read_session(folder)
    assert (info.value.row, info.value.column) == (4, "utc_iso")
