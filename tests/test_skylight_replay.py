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
from skynav.replay.skylight_eval import (
    band_table,
    run_skylight,
    sigma_coverage,
    split_halves,
)
from skynav.replay.skylight_sessions import read_dataset, read_session

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
SESSION = DATA / "skylight" / "dev" / "16-01__Thursday_12-05-22"
HIGH_SUN = DATA / "skylight" / "dev" / "13-00__Thursday_12-05-22"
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


# --- sigma coverage, halves, bands --------------------------------------------------------------


def test_sigma_coverage_counts_hand_made_cases():
    err = np.array([0.5, -1.5, 2.5, 10.0, np.nan])
    sig = np.array([1.0, 1.0, 1.0, 1.0, 1.0])
    # |err| / sigma = 0.5, 1.5, 2.5, 10, and a missing error that is never covered.
    assert sigma_coverage(err, sig) == pytest.approx((0.2, 0.4, 0.6))
    assert sigma_coverage(np.array([1.0]), np.array([1.0])) == (1.0, 1.0, 1.0)  # k sigma inclusive
    assert all(math.isnan(c) for c in sigma_coverage(np.array([]), np.array([])))


def test_split_halves_alternate_by_sun_altitude_within_each_sky_class():
    class S:
        def __init__(self, name, open_sky):
            self.name, self.open_sky = name, open_sky

    sessions = [S("a", True), S("b", True), S("c", True), S("d", True), S("e", False),
                S("f", False)]
    alts = {"a": [np.array([50.0])], "b": [np.array([5.0])], "c": [np.array([30.0])],
            "d": [np.array([70.0, 60.0])], "e": [np.array([40.0])], "f": [np.array([10.0])]}
    halves = split_halves(sessions, alts)
    # open sky by altitude: b (5), c (30), a (50), d (65) -> A, B, A, B; canopy: f, e -> A, B
    assert halves == {"b": "A", "c": "B", "a": "A", "d": "B", "f": "A", "e": "B"}


def test_band_table_puts_samples_in_their_band():
    rows = []
    for alt, err, valid in ((10.0, 1.0, True), (10.0, 3.0, True), (50.0, 2.0, True),
                            (50.0, math.nan, False), (-10.0, math.nan, False)):
        rows.append({"valid": valid, "error_deg": err, "error_recording_offset_deg": err,
                     "error_imu_init_offset_deg": err / 2, "sigma_deg": 2.0,
                     "sun_altitude_deg": alt, "recording": 2})
    bands = {tuple(b["sun_altitude_deg"]): b for b in band_table(rows)}
    assert set(bands) == {(-90.0, 0.0), (0.0, 15.0), (45.0, 60.0)}
    low = bands[(0.0, 15.0)]
    assert low["frames"] == 2 and low["heading_median_deg"] == pytest.approx(2.0)
    assert low["sigma_coverage_1"] == pytest.approx(0.5)  # 1 of 2 within 2 deg
    assert low["sigma_coverage_imu_init_1"] == pytest.approx(1.0)  # 0.5 and 1.5 deg: both
    assert low["median_deg_imu_init_offset"] == pytest.approx(1.0)
    assert bands[(45.0, 60.0)]["valid_fraction"] == pytest.approx(0.5)
    assert bands[(-90.0, 0.0)]["valid_fraction"] == 0.0


@needs_data
def test_sky_model_calibration_improves_a_high_sun_session(tmp_path):
    """13-00 Thursday (sun 68 deg): fitted on recording 1 only, the sky-model step must lower
    the error of the held-out recordings against their own reference, and the report must carry
    the coverage keys for the session, its half and its sun band."""
    if not (HIGH_SUN / "session.json").is_file():
        pytest.skip("needs the 13-00__Thursday_12-05-22 session of ../shared/data/skylight/dev")
    with_model = run_skylight(HIGH_SUN, tmp_path / "with", plots=False)
    without = run_skylight(HIGH_SUN, tmp_path / "without", plots=False, sky_model=False)
    a, b = with_model["sessions"][0], without["sessions"][0]
    print(f"\n13-00 recording-reference p95: {a['diagnostic_p95_deg_recording_offset']:.2f} "
          f"with, {b['diagnostic_p95_deg_recording_offset']:.2f} without the sky model")
    assert a["diagnostic_p95_deg_recording_offset"] < 0.6 * b["diagnostic_p95_deg_recording_offset"]
    assert a["false_valid_fraction"] == 0.0 and not a["failed"]
    assert len(a["sky_model_units"]) == 5  # units 0, 1, 2, 3, 6
    for key in ("sigma_coverage_1", "sigma_coverage_2", "sigma_coverage_3",
                "sigma_coverage_session_1"):
        assert 0.0 < with_model[key] <= 1.0, key
    band = [x for x in with_model["by_sun_band"] if x["sun_altitude_deg"] == [60.0, 75.0]]
    assert band and band[0]["frames"] == with_model["frames"]
    half = with_model["halves"][a["half"]]["open_sky"]
    assert half["frames"] == with_model["frames"]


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
