"""Image-dataset replay: outputs, metrics against hand-computed cases, and a real Nordland slice."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
from skynav.core.params import NavParams
from skynav.map_store import MapStore
from skynav.replay.generic_dataset import GenericDatasetWriter, ReplayFrame
from skynav.replay.image_replay import (
    _distance,
    _half_metrics,
    _max_precision,
    _start_pose,
    build_params,
    cross_session_pr,
    main,
    nordland_params,
    run_image_replay,
    yaw_quaternion,
)

NORDLAND = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "nordland" / "dev"

STEP_M = 2.0  # synthetic rover: 2 m per frame
HEADING_DEG = 60.0


def _frame(**kw: object) -> ReplayFrame:
    base = dict(session="s", index=1, t_s=0.0, dt_s=0.0, image=None, heading_rad=math.nan,
                heading_sigma_rad=math.inf, heading_valid=False, speed_mps=None, climb_mps=None,
                gt_north_m=math.nan, gt_east_m=math.nan, gt_heading_rad=math.nan,
                along_track_m=math.nan, dark=False)
    base.update(kw)
    return ReplayFrame(**base)  # type: ignore[arg-type]


def _two_session_dataset(folder: Path, n: int = 12) -> None:
    """The same straight drive twice (identical random-texture images per place): session 2 must
    recognise every place of session 1 exactly (template distance 0)."""
    rng = np.random.default_rng(7)
    images = [rng.integers(0, 256, (32, 64), dtype=np.uint8) for _ in range(n)]
    h = math.radians(HEADING_DEG)
    with GenericDatasetWriter(folder) as rec:
        for s, t0 in (("first", 0.0), ("second", 100.0)):
            for k in range(n):
                rec.add(t0 + k, images[k], heading_deg=HEADING_DEG, heading_sigma_deg=1.0,
                        speed_mps=STEP_M, climb_mps=0.0, gt_x_m=k * STEP_M * math.cos(h),
                        gt_y_m=k * STEP_M * math.sin(h), gt_heading_deg=HEADING_DEG, session=s)


# ------------------------------------------------------------------------------- helpers


def test_yaw_quaternion_rotates_north_onto_the_heading() -> None:
    for h in (0.0, 0.3, math.pi / 2, 2.5, 5.9):
        qx, qy, qz, qw = yaw_quaternion(h)
        assert math.isclose(qx * qx + qy * qy + qz * qz + qw * qw, 1.0)
        # rotation matrix of a unit quaternion (Hamilton), applied to the NED x (north) axis
        r00 = 1 - 2 * (qy * qy + qz * qz)
        r10 = 2 * (qx * qy + qz * qw)
        # the heading direction in NED is (cos h north, sin h east)
        assert math.isclose(r00, math.cos(h), abs_tol=1e-12)
        assert math.isclose(r10, math.sin(h), abs_tol=1e-12)


def test_distance_prefers_along_track() -> None:
    a = _frame(gt_north_m=0.0, gt_east_m=0.0, along_track_m=100.0)
    b = _frame(gt_north_m=3.0, gt_east_m=4.0, along_track_m=700.0)
    c = _frame(gt_north_m=3.0, gt_east_m=4.0)
    assert _distance([a, b], 0, 1) == 600.0
    assert _distance([a, c], 0, 1) == 5.0  # no along-track distance: Euclidean 3-4-5


def test_start_pose_uses_the_first_moving_course() -> None:
    frames = [
        _frame(gt_north_m=1.0, gt_east_m=2.0, speed_mps=0.0, gt_heading_rad=0.0),
        _frame(gt_north_m=1.5, gt_east_m=2.0, speed_mps=5.0, gt_heading_rad=1.2),
    ]
    assert _start_pose(frames) == (1.0, 2.0, 1.2)


def test_cross_session_pr_hand_made() -> None:
    # 4 evaluated frames: two matched earlier-session templates (one correct), one matched its
    # own session's template (correct, but not a cross-session recognition), one unmatched.
    log = {
        "evaluated": np.array([1, 1, 1, 1, 0], bool),
        "cross_session": np.array([1, 1, 0, 0, 1], bool),
        "correct": np.array([1, 0, 1, 0, 1], bool),
    }
    pr = cross_session_pr(log)
    assert (pr.matched, pr.correct, pr.evaluated) == (2, 1, 4)
    assert pr.precision == 0.5 and pr.recall == 0.25


def test_half_metrics_and_max_precision() -> None:
    matched = np.array([1, 1, 0, 1, 1, 0], bool)
    correct = np.array([1, 0, 0, 1, 1, 0], bool)
    fs_ok = np.array([1, 0, 0, 0, 1, 1], bool)
    h = _half_metrics(matched, correct, fs_ok)
    assert h["vt_precision_part1"] == 0.5 and h["vt_recall_part1"] == pytest.approx(1 / 3)
    assert h["vt_precision_part2"] == 1.0 and h["vt_recall_part2"] == pytest.approx(2 / 3)
    assert h["vt_first_session_best_correct_part2"] == pytest.approx(2 / 3)
    assert _max_precision([1.0, 0.8, 0.5], [0.001, 0.02, 0.3], 0.01) == 0.8
    assert math.isnan(_max_precision([1.0], [0.0], 0.01))


def test_build_params_overrides_and_profile() -> None:
    p = build_params(Path("."), "baseline", "nordland", "patch2d", ["vt_threshold=0.3"])
    assert p.mode == "baseline" and p.template_kind == "patch2d" and p.vt_threshold == 0.3
    assert p.camera_fov_deg == nordland_params().camera_fov_deg
    assert build_params(Path("."), "absolute", "default", None, []) == NavParams()


# ------------------------------------------------------------------------------- synthetic run


def test_identical_revisit_is_recognised_and_merged(tmp_path: Path) -> None:
    data = tmp_path / "ds"
    _two_session_dataset(data)
    m = run_image_replay(data, tmp_path / "out", "absolute", NavParams(), progress=False,
                         radius_m=0.5 * STEP_M)
    # every frame of the second session sees exactly a first-session image at the same place
    assert m["evaluated_frames"] == 12
    assert m["vt_precision"] == 1.0 and m["vt_recall"] == 1.0
    assert m["vt_cross_precision"] == 1.0 and m["vt_cross_recall"] == 1.0
    assert m["vt_first_session_best_correct_fraction"] == 1.0
    assert m["merged_fraction"] == 1.0
    # exact speeds and headings: nodes sit on the ground truth (dead reckoning is exact)
    assert m["ate_rms_m"] < 1e-6 and m["traj_ate_rms_m"] < 1e-6
    assert m["templates"] == 12 and m["nodes"] == 12

    rows = list(csv.DictReader((tmp_path / "out" / "frames.csv").open()))
    second = [r for r in rows if r["session"] == "second"]
    # template tags are the creating rows (1-based rows of the first session)
    assert [int(r["template_frame"]) for r in second] == list(range(1, 13))
    with MapStore.open(tmp_path / "out" / "map.sqlite", vehicle="replay", create=False) as st:
        arr = st.load()
    assert arr["tags"].tolist() == list(range(1, 13))
    assert arr["pos"].shape == (12, 4)


def test_run_is_deterministic_and_cli_writes_outputs(tmp_path: Path) -> None:
    data = tmp_path / "ds"
    _two_session_dataset(data, n=6)
    for out in ("a", "b"):
        assert main([str(data), "--out", str(tmp_path / out), "--mode", "baseline",
                     "--profile", "default", "--quiet"]) == 0

    def strip(path: Path) -> list[list[str]]:
        rows = list(csv.DictReader(path.open()))
        return [[v for k, v in r.items() if not k.endswith("_ms")] for r in rows]

    assert strip(tmp_path / "a" / "frames.csv") == strip(tmp_path / "b" / "frames.csv")
    assert (tmp_path / "a" / "trajectory.tum").read_text() == (
        tmp_path / "b" / "trajectory.tum").read_text()
    assert main([str(tmp_path / "nothing-here"), "--out", str(tmp_path / "c")]) == 2


# ------------------------------------------------------------------------------- real data


def _check_outputs(out: Path, m: dict[str, object]) -> None:
    for name in ("trajectory.tum", "groundtruth.tum", "frames.csv", "map.sqlite",
                 "metrics.json"):
        assert (out / name).is_file(), name
    for key in ("vt_precision", "vt_recall", "vt_f1", "vt_cross_precision",
                "vt_first_session_best_correct_fraction", "merged_fraction"):
        v = m[key]
        assert v is None or (isinstance(v, float) and (math.isnan(v) or 0.0 <= v <= 1.0)), key
    for key in ("ate_rms_m", "ate_median_m", "traj_ate_rms_m", "vt_match_ms_median",
                "vt_match_ms_p99", "vt_comparisons_per_frame", "step_ms_median", "step_ms_p99"):
        assert math.isfinite(float(m[key])) and float(m[key]) >= 0.0, key  # type: ignore[arg-type]
    loaded = json.loads((out / "metrics.json").read_text())
    assert loaded["frames"] == m["frames"] and loaded["mode"] == m["mode"]
    assert len(loaded["pr_precision"]) == len(loaded["pr_recall"]) > 0

    tum = np.loadtxt(out / "trajectory.tum", comments="#")
    assert tum.shape == (m["frames"], 8)
    assert np.all(np.diff(tum[:, 0]) >= 0)
    np.testing.assert_allclose(np.linalg.norm(tum[:, 4:], axis=1), 1.0, atol=1e-6)
    rows = list(csv.DictReader((out / "frames.csv").open()))
    heading = np.radians([float(r["heading_deg"]) for r in rows])
    # the TUM quaternion encodes the logged heading: yaw = 2 atan2(qz, qw)
    yaw = 2.0 * np.arctan2(tum[:, 6], tum[:, 7])
    np.testing.assert_allclose(np.cos(yaw - heading), 1.0, atol=1e-6)
    with MapStore.open(out / "map.sqlite", vehicle="replay", create=False) as st:
        arr = st.load()
    assert arr["pos"].shape[0] == m["nodes"] and arr["data"].shape[0] == m["templates"]
    # every template tag is a Nordland frame number that occurs in the log
    frames_seen = {int(r["index"]) for r in rows}
    assert set(arr["tags"].tolist()) <= frames_seen


@pytest.mark.data
@pytest.mark.parametrize("mode", ["absolute", "baseline"])
def test_nordland_slice(tmp_path: Path, mode: str) -> None:
    if not (NORDLAND / "summer" / "frames.csv").is_file():
        pytest.skip(f"Nordland data not found at {NORDLAND} (../shared/data is absent)")
    # skip_bad: the summer CSV has rows with an empty course (GPS outage) that the Nordland
    # reader rejects while parsing the whole file, even for a slice
    m = run_image_replay(NORDLAND, tmp_path, mode, seed=3, skip_bad=True, limit=150,
                         progress=False)
    assert m["frames"] == 300 and m["mode"] == mode
    assert m["evaluated_frames"] > 100  # winter frames that are not dark
    _check_outputs(tmp_path, m)
    # absolute mode: the heading is the emulated compass (GPS course + 1 deg noise) whenever
    # the frame is not dark, so the logged heading error is a few degrees at most
    rows = list(csv.DictReader((tmp_path / "frames.csv").open()))
    if mode == "absolute":
        diff = [math.radians(float(r["heading_deg"]) - float(r["gt_heading_deg"]))
                for r in rows if r["heading_valid"] == "1"]
        err = [abs(math.remainder(d, 2 * math.pi)) for d in diff]
        assert len(err) > 100 and math.degrees(float(np.percentile(err, 99))) < 5.0
