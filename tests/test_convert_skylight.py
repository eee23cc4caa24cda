"""The Sardinia converter: the public JSON recordings -> the replay's session layout.

Rows the test writes in the public format (CelestialCompassAnalysis json_data/: pol_op_<k>
counts in the order 135, 45, 90, 0 deg; azimuths and yaw in radians) must come out as the
documented columns, load through the replay's own reader (skylight_sessions, i.e. $PSKYR
through the serial parser), and, where ../shared/data is present, a recording rebuilt into the
public format from the shared CSV must convert back to the same rows.
"""

from __future__ import annotations

import csv
import gzip
import json
import math
from pathlib import Path

import numpy as np
import pytest
from skynav.replay import skylight_sessions
from skynav.replay.convert_skylight import aop_dop, convert_session, main

AZIMUTHS = [0, 90, 180, 270, 45, 135, 225, 315]
DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
SHARED_SESSION = DATA / "skylight" / "dev" / "06-32__Saturday_14-05-22"


def write_public_session(root: Path, recordings: dict[int, dict]) -> Path:
    session = root / "json_data" / "tod_data" / "Saturday_14-05-22" / "06-32__Saturday_14-05-22"
    session.mkdir(parents=True)
    (session / "Saturday_14-05-22_06-32-27_CEST.jpg").write_bytes(b"")  # the sky photo's name
    for k, rec in recordings.items():
        (session / f"{k}.json").write_text(json.dumps(rec))
    return session


def public_recording(counts: np.ndarray, yaw_rad: list[float]) -> dict:
    """counts (N, K, 4) in the file's order (I135, I045, I090, I000)."""
    rec = {f"pol_op_{u}": counts[:, u, :].astype(int).tolist() for u in range(counts.shape[1])}
    rec["azimuths"] = [math.radians(a) for a in AZIMUTHS[: counts.shape[1]]]
    rec["yaw"] = yaw_rad
    return rec


def read_rows(path: Path) -> list[dict[str, str]]:
    with gzip.open(path, "rt", newline="") as fh:
        return list(csv.DictReader(fh))


def test_rows_the_test_writes_come_out_as_documented(tmp_path: Path) -> None:
    # unit 0's first sample is docs/serial-protocol.md's example: I000 80, I045 124, I090 185,
    # I135 87 -> AoP 80.29 deg, DoP 0.4678 (the dataset's own converter's figures)
    counts = np.array([[[87, 124, 185, 80], [100, 100, 100, 100]],
                       [[87, 124, 185, 80], [10500, 100, 100, 100]],  # unit 1 saturated
                       [[90, 120, 180, 85], [0, 100, 100, 100]]])     # unit 1 dark
    yaw = [0.0, math.radians(-90.0), math.pi]
    src = write_public_session(tmp_path, {1: public_recording(counts, yaw),
                                          2: public_recording(counts[:2], yaw[:2])})
    out, problems = convert_session(src, tmp_path / "out")
    assert problems == []
    rows = read_rows(out / "rec_01.csv.gz")
    assert [r["t_s"] for r in rows] == ["0.0", "0.1", "0.2"]
    # the sky photo at 06:32:27 CEST = 04:32:27 UTC, recording 1 starts 60 s later
    assert [r["utc_iso"] for r in rows] == ["2022-05-14T04:33:27.000Z", "2022-05-14T04:33:27.100Z",
                                            "2022-05-14T04:33:27.200Z"]
    # counter-clockwise positive degrees, wrapped to (-180, 180]
    assert [float(r["imu_yaw_deg"]) for r in rows] == [0.0, -90.0, 180.0]
    r0 = rows[0]
    assert (r0["u0_i135"], r0["u0_i045"], r0["u0_i090"], r0["u0_i000"]) == ("87", "124", "185",
                                                                             "80")
    assert (r0["u0_aop_deg"], r0["u0_dop"]) == ("80.29", "0.4678")
    assert (r0["u1_aop_deg"], r0["u1_dop"]) == ("0.00", "0.0000")  # unpolarized
    assert rows[1]["u1_aop_deg"] == rows[1]["u1_dop"] == ""  # saturated: empty
    assert rows[2]["u1_aop_deg"] == rows[2]["u1_dop"] == ""  # a channel at 0: empty
    meta = json.loads((out / "session.json").read_text())
    assert meta["category"] == "tod_data"
    assert meta["unit_geometry"]["unit_azimuth_body_deg"] == [0.0, 90.0]
    assert [r["recording"] for r in meta["recordings"]] == [1, 2]
    assert meta["recordings"][1]["utc_start"] == "2022-05-14T04:34:29Z"  # + 62 s
    assert meta["recordings"][1]["utc_uncertainty_s"] == 270.0
    assert meta["recordings"][0]["saturated_fraction_per_unit"] == [0.0, round(1 / 3, 4)]
    # the replay's reader takes it: every sample through $PSKYR and the parser
    session = skylight_sessions.read_session(out, exclude_units=[])
    assert [r.n_samples for r in session.recordings] == [3, 2]
    assert session.recordings[0].raw.shape == (3, 2, 4)
    # on the wire the order is I0, I45, I90, I135
    assert session.recordings[0].raw[0, 0].tolist() == [80.0, 124.0, 185.0, 87.0]


def test_a_malformed_recording_is_left_out_and_named(tmp_path: Path, capsys) -> None:
    good = public_recording(np.full((2, 2, 4), 100), [0.0, 0.1])
    bad = public_recording(np.full((2, 2, 4), 100), [0.0, 0.1])
    bad["pol_op_1"] = bad["pol_op_1"][:1]  # one sample short
    src = write_public_session(tmp_path, {1: good, 2: bad})
    code = main([str(tmp_path / "json_data"), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 1
    assert "left out" in err and "2.json" in err
    meta = json.loads((tmp_path / "out" / src.name / "session.json").read_text())
    assert [r["recording"] for r in meta["recordings"]] == [1]


def test_the_formulas_agree_with_malus_law() -> None:
    for phi, d in ((10.0, 0.3), (-60.0, 0.8), (89.0, 0.05)):
        i = {a: 1000 * (1 + d * math.cos(2 * math.radians(phi - a))) for a in (0, 45, 90, 135)}
        aop, dop = aop_dop(i[0], i[45], i[90], i[135])
        assert aop == pytest.approx(phi, abs=1e-9) and dop == pytest.approx(d, abs=1e-12)


@pytest.mark.data
@pytest.mark.skipif(not (SHARED_SESSION / "rec_01.csv.gz").is_file(),
                    reason="needs ../shared/data/skylight/dev/06-32__Saturday_14-05-22")
def test_a_shared_recording_rebuilt_in_the_public_format_converts_back(tmp_path: Path) -> None:
    session_dir = SHARED_SESSION
    rows = read_rows(session_dir / "rec_01.csv.gz")
    k = 8
    counts = np.array([[[float(r[f"u{u}_{c}"]) for c in ("i135", "i045", "i090", "i000")]
                        for u in range(k)] for r in rows])
    yaw = [math.radians(float(r["imu_yaw_deg"])) for r in rows]
    src = write_public_session(tmp_path, {1: public_recording(counts, yaw)})
    out, problems = convert_session(src, tmp_path / "out")
    assert problems == []
    got = read_rows(out / "rec_01.csv.gz")
    assert len(got) == len(rows)
    for mine, theirs in zip(got, rows, strict=True):
        assert mine["utc_iso"] == theirs["utc_iso"]  # the same start model
        assert float(mine["imu_yaw_deg"]) == pytest.approx(float(theirs["imu_yaw_deg"]),
                                                           abs=1e-4)
        for u in range(k):
            for c in ("i135", "i045", "i090", "i000"):
                assert float(mine[f"u{u}_{c}"]) == float(theirs[f"u{u}_{c}"])
            # the data's own converter computed these; 2 and 4 decimals as written
            for col, tol in ((f"u{u}_aop_deg", 0.0051), (f"u{u}_dop", 0.000051)):
                if theirs[col] == "":
                    assert mine[col] == ""
                else:
                    diff = float(mine[col]) - float(theirs[col])
                    if col.endswith("aop_deg"):
                        diff = math.remainder(diff, 180.0)
                    assert abs(diff) <= tol, (col, mine[col], theirs[col])
