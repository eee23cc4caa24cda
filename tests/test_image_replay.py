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
    _start_pose,
    build_params,
    cross_keys,
    main,
    nordland_params,
    run_image_replay,
    yaw_quaternion,
)
from skynav.replay.speed_variants import speed_profile, vary_speed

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


def _two_session_dataset(folder: Path, n: int = 60, start2: int = 15) -> None:
    """A straight drive (one random texture per place), then the same route again from place
    ``start2`` with sensor noise: session 2 starts somewhere it is not told."""
    rng = np.random.default_rng(7)
    images = [rng.integers(0, 256, (32, 64), dtype=np.uint8) for _ in range(n)]
    h = math.radians(HEADING_DEG)
    with GenericDatasetWriter(folder) as rec:
        for s, t0, first in (("first", 0.0, 0), ("second", 1000.0, start2)):
            for k in range(first, n):
                noisy = np.clip(images[k] + rng.normal(0, 6, (32, 64)), 0, 255).astype(np.uint8)
                rec.add(t0 + k, noisy, heading_deg=HEADING_DEG, heading_sigma_deg=1.0,
                        speed_mps=STEP_M, climb_mps=0.0, gt_x_m=k * STEP_M * math.cos(h),
                        gt_y_m=k * STEP_M * math.sin(h), gt_heading_deg=HEADING_DEG,
                        along_track_m=k * STEP_M, session=s)


SYNTH = NavParams(node_spacing_m=STEP_M, seq_length_m=8 * STEP_M, seq_step_m=STEP_M,
                  place_radius_m=STEP_M, pos_sigma0_m=STEP_M, pos_gate_min_m=8 * STEP_M,
                  pos_gate_max_m=200.0)


# ------------------------------------------------------------------------------- small functions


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
    assert _distance(a, b) == 600.0
    assert _distance(a, c) == 5.0  # no along-track distance: Euclidean 3-4-5


def test_start_pose_uses_the_first_moving_course() -> None:
    frames = [
        _frame(gt_north_m=1.0, gt_east_m=2.0, speed_mps=0.0, gt_heading_rad=0.0),
        _frame(gt_north_m=1.5, gt_east_m=2.0, speed_mps=5.0, gt_heading_rad=1.2),
    ]
    assert _start_pose(frames) == (1.0, 2.0, 1.2)


def test_cross_keys_hand_made() -> None:
    # 5 evaluated frames: the most probable place is a first-session node for 4 of them (3 right,
    # the wrong one with the top score), a later-session node for one (no part in cross keys)
    log = {
        "place_cross": np.array([1, 1, 1, 1, 0], bool),
        "place_correct": np.array([0, 1, 1, 1, 1], bool),
        "place_score": np.array([0.99, 0.95, 0.9, 0.5, 0.999]),
        "recognised": np.array([1, 1, 1, 0, 1], bool),
        "node_from_first_session": np.array([1, 1, 1, 0, 0], bool),
    }
    k = cross_keys(log, np.ones(5, bool))
    assert k["vt_cross_r1"] == 3 / 5
    # the most confident match is wrong: precision 1 is never reached, 0.99 neither
    assert k["vt_cross_recall_at_p100"] == 0.0 and k["vt_cross_recall_at_p99"] == 0.0
    # at precision >= 0.95? best is 3/4 = 0.75 at the lowest threshold: none qualifies
    assert k["vt_cross_recall_at_p95"] == 0.0
    # the merges made: 3 into first-session nodes, 2 right
    assert k["vt_cross_matched"] == 3
    assert k["vt_cross_precision"] == pytest.approx(2 / 3) and k["vt_cross_recall"] == 2 / 5
    log["place_score"] = np.array([0.5, 0.95, 0.9, 0.8, 0.999])  # now the wrong one is last
    k = cross_keys(log, np.ones(5, bool))
    assert k["vt_cross_recall_at_p100"] == 3 / 5


def test_speed_variant_spans_the_range_and_takes_the_speed_from_the_distance() -> None:
    f = speed_profile(500, seed=1)
    assert f.min() == pytest.approx(0.6) and f.max() == pytest.approx(1.6)
    assert np.max(np.abs(np.diff(f))) < 0.1  # smooth
    frames = [_frame(index=k, t_s=10.0 * k, dt_s=10.0, gt_north_m=100.0 * k, gt_east_m=0.0,
                     along_track_m=100.0 * k, speed_mps=10.0) for k in range(300)]
    out, used = vary_speed(frames, seed=1)
    idx = np.array([g.index for g in out])
    assert np.all(np.diff(idx) >= 0) and idx[0] == 0
    assert np.any(np.diff(idx) == 0) and np.any(np.diff(idx) >= 2)  # repeated and dropped
    speeds = np.array([g.speed_mps for g in out[1:]])
    np.testing.assert_allclose(speeds, 100.0 * np.diff(idx) / 10.0)
    assert len(out) == len(used)


def test_build_params_overrides_and_profile() -> None:
    p = build_params(Path("."), "baseline", "nordland", "patch2d", ["vt_threshold=0.3"])
    assert p.mode == "baseline" and p.template_kind == "patch2d" and p.vt_threshold == 0.3
    assert p.camera_fov_deg == nordland_params().camera_fov_deg
    assert build_params(Path("."), "absolute", "nordland", None, []).template_kind == "hog"
    assert build_params(Path("."), "absolute", "default", None, []) == NavParams()


# ------------------------------------------------------------------------------- synthetic run


def test_kidnapped_second_session_relocalizes_and_reuses_the_map(tmp_path: Path) -> None:
    data = tmp_path / "ds"
    _two_session_dataset(data)
    m = run_image_replay(data, tmp_path / "out", "absolute", SYNTH, progress=False,
                         radius_m=STEP_M)
    assert m["evaluated_frames"] == 45
    # the second session knew nothing of its start, relocalized after about one sequence...
    assert m["relocalized_after_m_session2"] <= 10 * STEP_M
    # ... and from then on every recognition is the right first-session place
    assert m["vt_cross_precision"] == 1.0
    assert m["vt_cross_recall"] > 0.7 and m["vt_cross_r1"] > 0.7
    assert m["false_loops"] == 0
    assert m["nodes_per_km_session2"] < 0.2 * m["nodes_per_km_session1"]
    # the reference SeqSLAM ran on the same frames
    assert set(m["seqslam"]) == {"ds10", "ds10_gate60", "ds20", "ds20_gate60"}
    rows = list(csv.DictReader((tmp_path / "out" / "frames.csv").open()))
    second = [r for r in rows if r["session"] == "second"]
    assert second[0]["localized"] == "0" and second[-1]["localized"] == "1"
    with MapStore.open(tmp_path / "out" / "map.sqlite", vehicle="replay", create=False) as st:
        arr = st.load()
        assert st.meta()["descriptor_kind"] == "hog"
    assert arr["pos"].shape[0] == m["nodes"]



def test_the_replay_map_file_loads_as_the_daemon_loads_its_own(tmp_path: Path) -> None:
    # a daemon whose [map] path is <replay>/map.sqlite: its MapSync.restore must give a navigator
    # holding what the replay's navigator held at its end (same rows, same edges).
    from skynav.core.navigator import Navigator
    from skynav.map_sync import MapSync

    data = tmp_path / "ds"
    _two_session_dataset(data, n=30, start2=5)
    m = run_image_replay(data, tmp_path / "out", "absolute", SYNTH, progress=False,
                         radius_m=STEP_M)
    with MapStore.open(tmp_path / "out" / "map.sqlite", vehicle="replay", create=False) as st:
        stored = st.load()
        nav = Navigator(SYNTH)
        damage = MapSync(st).restore(nav)
    assert not damage
    assert nav.map.n_nodes == m["nodes"] and len(nav.templates) == m["templates"]
    assert nav.map.n_edges == stored["edge_src"].shape[0] >= m["nodes"] - 1
    assert nav.templates.kind == "hog" and not nav.localized
    loaded = nav.map.to_arrays()
    np.testing.assert_array_equal(loaded["pos"], stored["pos"])
    np.testing.assert_array_equal(loaded["edge_src"], stored["edge_src"])
    np.testing.assert_array_equal(np.asarray(nav.templates.tags), stored["tags"])
    np.testing.assert_array_equal(np.asarray(nav.templates.templates), stored["data"])

def test_run_is_deterministic_and_cli_writes_outputs(tmp_path: Path) -> None:
    data = tmp_path / "ds"
    _two_session_dataset(data, n=20, start2=5)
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
    for key in ("vt_cross_r1", "vt_cross_recall_at_p100", "vt_cross_recall_at_p99",
                "vt_cross_recall_at_p95", "vt_cross_precision", "vt_cross_recall",
                "merged_fraction"):
        v = m[key]
        assert v is None or (isinstance(v, float) and (math.isnan(v) or 0.0 <= v <= 1.0)), key
    for key in ("ate_rms_m", "ate_median_m", "vt_match_ms_median", "nodes_per_km",
                "vt_match_ms_p99", "vt_comparisons_per_frame", "step_ms_median", "step_ms_p99"):
        assert math.isfinite(float(m[key])) and float(m[key]) >= 0.0, key  # type: ignore[arg-type]
    loaded = json.loads((out / "metrics.json").read_text())
    assert loaded["frames"] == m["frames"] and loaded["mode"] == m["mode"]
    assert len(loaded["pr_cross_precision"]) == len(loaded["pr_cross_recall"]) > 0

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
    if mode == "absolute":
        # the kidnapped winter drive relocalizes in the summer map and merges correctly
        assert math.isfinite(m["relocalized_after_m_session2"])
        assert m["vt_cross_precision"] >= 0.95 and m["vt_cross_recall"] >= 0.5
    # absolute mode: the heading is the modelled skylight compass (the course plus a session
    # bias and Student-t noise of E1's fit, sensor_models.CompassModel) whenever the frame is not
    # dark and the model gives a fix: about its bias, its errors are those of E1's residuals
    rows = list(csv.DictReader((tmp_path / "frames.csv").open()))
    if mode == "absolute":
        diff = [math.degrees(math.remainder(math.radians(
            float(r["heading_deg"]) - float(r["gt_heading_deg"])), 2 * math.pi))
            for r in rows if r["heading_valid"] == "1"]
        winter = [d for d, r in zip(diff, [r for r in rows if r["heading_valid"] == "1"],
                                    strict=True) if r["session"] == "winter"]
        resid = np.abs(np.asarray(winter) - np.median(winter))
        assert len(winter) > 100
        assert 0.7 < float(np.median(resid)) < 1.4  # E1: 1.04 deg
        assert float(np.percentile(resid, 99)) < 10.0  # E1: 5.9 deg


def test_kidnapped_restarts_relocalize_truly_and_write_their_summary(tmp_path: Path) -> None:
    """Three restarts at seeded points of the second drive, each relocalizing within about one
    sequence at the right place, none falsely (skynav.replay.kidnap on the synthetic route)."""
    from skynav.replay.kidnap import run_kidnapped

    data = tmp_path / "ds"
    _two_session_dataset(data)
    s = run_kidnapped(data, tmp_path / "kid", restarts=3, seed=0, params=SYNTH,
                      after_km=5 * STEP_M / 1000.0, min_left_km=20 * STEP_M / 1000.0)
    assert s["restarts"] == 3 and s["relocalized"] == 3
    assert all(r["first_relocalization_true"] for r in s["runs"])
    assert s["false_relocalizations"] == 0 and s["false_loops"] == 0
    assert s["relocalized_after_km_max"] <= 12 * STEP_M / 1000.0
    assert len({r["start_frame"] for r in s["runs"]}) == 3
    assert s["sensors"] == "recorded"
    saved = json.loads((tmp_path / "kid" / "kidnap.json").read_text())
    assert saved["restarts"] == 3
