"""``skynav eval``: the markdown report and the plots, on hand-made run folders."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
from skynav.map_store import MapStore
from skynav.replay.report import (
    IMAGE_ROWS,
    evaluate,
    example_recognitions,
    format_value,
    is_skylight_run,
    load_run,
    main,
    metrics_table,
    plot_error_vs_distance,
    plot_matched_pairs,
    plot_pr,
    plot_relocalizations,
    plot_trajectory,
    read_frames_log,
)

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _image_run(folder: Path, precision: float, mode: str) -> None:
    folder.mkdir(parents=True)
    metrics = {
        "mode": mode, "template_kind": "scanline", "frames": 4, "evaluated_frames": 2,
        "vt_cross_precision": precision, "vt_cross_recall": 0.25, "vt_cross_r1": None,
        "ate_rms_m": 12.5, "false_loops": 0, "step_ms_median": 1.25,
        "pr_cross_score": [0.99, 0.9, 0.5], "pr_cross_precision": [1.0, 1.0, 0.5],
        "pr_cross_recall": [0.0, 0.25, 0.5],
        "seqslam": {"ds10": {"r1": 0.5, "recall_at_p100": 0.1, "recall_at_p99": 0.2,
                             "recall_at_p95": 0.3}},
    }
    (folder / "metrics.json").write_text(json.dumps(metrics))
    with (folder / "frames.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["session", "t_s", "gt_north_m", "gt_east_m", "heading_deg",
                    "gt_heading_deg"])
        for k in range(4):
            w.writerow(["s", k, 10.0 * k, 0.0, 359.0 + k, 1.0 + k if k != 2 else ""])
    with MapStore.open(folder / "map.sqlite", vehicle="replay") as st:
        st.add_template(0, np.zeros(8, np.float32), 0.0, 0)
        for i in range(3):
            st.add_node(i, np.array([10.0 * i, 1.0, 0.0, 0.0]), 0, np.zeros(3), np.zeros(2),
                        float(i))
        st.add_edge(0, 0, 1, np.array([10.0, 0.0, 0.0]), 0.0)
        st.add_edge(1, 1, 2, np.array([10.0, 0.0, 0.0]), 0.0)
        st.add_edge(2, 2, 0, np.array([-20.0, 0.0, 0.0]), math.pi)  # a loop closure


def _sky_run(folder: Path) -> None:
    folder.mkdir(parents=True)
    (folder / "metrics.json").write_text(json.dumps({
        "frames": 100, "heading_median_deg": 4.25, "heading_p95_deg": 20.0,
        "valid_fraction": 0.9, "false_valid_fraction": 0.0, "failed_sessions": ["s07"],
    }))


def test_format_value() -> None:
    assert format_value(None, ".3f") == "—"
    assert format_value(float("nan"), ".3f") == "—"
    assert format_value(0.98765, ".3f") == "0.988"
    assert format_value(12.0, "d") == "12"
    assert format_value([], "s") == "none"
    assert format_value(["a", "b"], "s") == "a, b"


def test_metrics_table_side_by_side() -> None:
    table = metrics_table([("x", {"vt_cross_precision": 0.5}),
                           ("y", {"vt_cross_precision": 1.0})], IMAGE_ROWS)
    lines = table.splitlines()
    assert lines[0] == "| metric | x | y |"
    assert "| cross-session precision (default) | 0.500 | 1.000 |" in lines
    assert len(lines) == 3  # rows that no run has are left out


def test_skylight_detection() -> None:
    assert is_skylight_run({"heading_median_deg": 3.0})
    assert not is_skylight_run({"vt_precision": 1.0, "heading_rmse_deg": 2.0})
    assert not is_skylight_run({"vt_cross_r1": 1.0, "heading_rmse_deg": 2.0})


def test_evaluate_two_image_runs_and_a_skylight_run(tmp_path: Path) -> None:
    a, b, s = tmp_path / "runs" / "abs", tmp_path / "runs" / "base", tmp_path / "runs" / "sky"
    _image_run(a, 0.75, "absolute")
    _image_run(b, 0.5, "baseline")
    _sky_run(s)
    report = evaluate([a, b, s], tmp_path / "report")
    text = report.read_text()
    assert "| metric | abs | base |" in text
    assert "| cross-session precision (default) | 0.750 | 0.500 |" in text
    assert "| cross-session top-1 correct | — | — |" in text  # null in metrics.json
    assert "| abs | ds10 | 0.500 | 0.100 | 0.200 | 0.300 |" in text  # the SeqSLAM reference
    assert "| metric | sky |" in text and "| heading error median (deg) | 4.25 |" in text
    assert "| failed sessions | s07 |" in text
    for png in ("pr_curves.png", "map_abs.png", "map_base.png", "heading_abs.png"):
        path = tmp_path / "report" / png
        assert path.read_bytes()[:8] == PNG_MAGIC, png
        assert f"]({png})" in text
    assert main([str(a), "--out", str(tmp_path / "cli")]) == 0
    assert (tmp_path / "cli" / "report.md").is_file()


def test_read_frames_log_parses_numbers_and_blanks(tmp_path: Path) -> None:
    _image_run(tmp_path / "r", 1.0, "absolute")
    log = read_frames_log(tmp_path / "r")
    assert log is not None
    np.testing.assert_array_equal(log["gt_north_m"], [0.0, 10.0, 20.0, 30.0])
    assert math.isnan(log["gt_heading_deg"][2])
    assert log["session"].tolist() == ["s"] * 4  # text columns stay text


def test_missing_or_bad_metrics_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="metrics.json"):
        load_run(tmp_path)
    (tmp_path / "metrics.json").write_text("{not json")
    with pytest.raises(ValueError, match="metrics.json"):
        load_run(tmp_path)


def test_the_skylight_report_has_sigma_coverage_and_the_sun_bands_of_both_halves(
    tmp_path: Path,
) -> None:
    """Bands built by the evaluation's own band_table from hand-made samples whose coverage is
    known: errors of 0.5, 1.5 and 2.5 sigma put 1/3, 2/3 and 3/3 of them within 1, 2, 3 sigma."""
    from skynav.replay.skylight_eval import band_table

    def rows(alt: float, half: str) -> list[dict]:
        return [{"valid": True, "error_deg": k * 1.0, "error_recording_offset_deg": k * 1.0,
                 "sigma_deg": 2.0, "sun_altitude_deg": alt, "recording": 2, "half": half,
                 "open_sky": True} for k in (1.0, 3.0, 5.0)]

    a, b = rows(20.0, "A") + rows(65.0, "A"), rows(65.0, "B")
    sky = tmp_path / "sky"
    sky.mkdir()
    (sky / "metrics.json").write_text(json.dumps({
        "frames": 9, "heading_median_deg": 3.0, "sigma_coverage_1": 1 / 3,
        "sigma_coverage_2": 2 / 3, "sigma_coverage_3": 1.0, "by_sun_band": band_table(a + b),
        "halves": {"A": {"sessions": ["s1"], "by_sun_band": band_table(a)},
                   "B": {"sessions": ["s2"], "by_sun_band": band_table(b)}},
    }))
    text = evaluate([sky], tmp_path / "report").read_text()
    assert "| within 1 sigma (per-recording reference; honest: 0.68) | 0.333 |" in text
    assert "open sky by sun altitude" in text and "Half A (s1):" in text and "Half B (s2):" in text
    band_rows = [ln for ln in text.splitlines() if ln.startswith("| 60..75 |")]
    assert len(band_rows) == 3  # overall, half A, half B
    assert all("0.333 / 0.667 / 1.000" in ln for ln in band_rows)


# ---------------------------------------------------------------------- the SLAM engineer's plots

LOG_COLUMNS = ("session", "index", "t_s", "gt_north_m", "gt_east_m", "est_north_m", "est_east_m",
               "localized", "node_id", "node_event", "place_frame", "recognised", "place_cross",
               "place_correct")


def _two_session_log(folder: Path) -> None:
    """frames.csv of a map drive ("summer", frames 0..50) and a second drive ("winter") that
    starts lost, relocalizes at its third frame, closes a loop, and recognises summer places:
    all right but the one at winter frame 40 (its summer frame is 30 m away)."""
    folder.mkdir(parents=True, exist_ok=True)
    with (folder / "frames.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(LOG_COLUMNS)
        for k in range(6):
            w.writerow(["summer", 10 * k, k, 10.0 * k, 0.0, 10.0 * k, 1.0, 1, k, "created", -1,
                        0, 0, 0])
        events = ["stayed", "stayed", "relocalized", "revisited", "closed_loop", "revisited"]
        for k in range(6):
            place = 30 if k == 4 else 10 * k
            w.writerow(["winter", 10 * k, 100 + k, 10.0 * k, 0.0, 10.0 * k + 5, 2.0,
                        int(k >= 2), k if k >= 2 else -1, events[k], place if k >= 2 else -1,
                        int(k >= 2), int(k >= 2), int(k >= 2 and k != 4)])


def _dataset(folder: Path) -> None:
    """The sessions' images: SESSION/frames.csv (frame, image) and small grey PNGs."""
    import matplotlib.pyplot as plt

    rng = np.random.default_rng(0)
    for session in ("summer", "winter"):
        (folder / session).mkdir(parents=True)
        with (folder / session / "frames.csv").open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["frame", "image"])
            for k in range(6):
                name = f"images-{10 * k:05d}.png"
                plt.imsave(folder / session / name, rng.random((8, 16)), cmap="gray")
                w.writerow([10 * k, name])


@pytest.mark.parametrize("plot", [plot_trajectory, plot_error_vs_distance, plot_relocalizations])
def test_each_log_plot_writes_a_png_and_refuses_an_empty_log(tmp_path: Path, plot) -> None:
    _two_session_log(tmp_path / "run")
    log = read_frames_log(tmp_path / "run")
    assert plot(log, "run", tmp_path / "a.png") is True
    assert (tmp_path / "a.png").read_bytes()[:8] == PNG_MAGIC
    for empty in (None, {}, {"session": np.asarray(["s"])}):
        assert plot(empty, "run", tmp_path / "b.png") is False
    assert not (tmp_path / "b.png").exists()


def test_example_recognitions_spread_over_the_second_drive_and_never_hide_a_wrong_one(
    tmp_path: Path,
) -> None:
    _two_session_log(tmp_path / "run")
    log = read_frames_log(tmp_path / "run")
    assert log is not None
    # recognitions: winter rows 8..11 (rows 6, 7 are lost; summer rows never count)
    assert example_recognitions(log, 4) == [8, 9, 10, 11]
    assert example_recognitions(log, 2) == [8, 10]  # spread: the first and the wrong one
    assert example_recognitions(log, 1) == [10]  # the wrong one replaces the only pick
    assert example_recognitions(log, 0) == []
    none = dict(log, recognised=np.zeros_like(log["recognised"]))
    assert example_recognitions(none, 4) == []


def test_matched_pairs_need_the_dataset_images(tmp_path: Path) -> None:
    _two_session_log(tmp_path / "run")
    log = read_frames_log(tmp_path / "run")
    _dataset(tmp_path / "ds")
    assert plot_matched_pairs(log, tmp_path / "ds", "run", tmp_path / "p.png") is True
    assert (tmp_path / "p.png").read_bytes()[:8] == PNG_MAGIC
    (tmp_path / "nothing").mkdir()
    assert plot_matched_pairs(log, tmp_path / "nothing", "run", tmp_path / "q.png") is False
    assert plot_matched_pairs(None, tmp_path / "ds", "run", tmp_path / "q.png") is False
    assert not (tmp_path / "q.png").exists()


def test_the_pr_plot_takes_seqslam_curves_and_refuses_runs_without_a_curve(tmp_path: Path) -> None:
    seq = {"ds10": {"r1": 0.5, "pr_precision": [1.0, 1.0, 0.75], "pr_recall": [0.25, 0.5, 0.75]}}
    run = {"pr_cross_precision": [1.0, None, 0.5], "pr_cross_recall": [0.0, 0.25, 0.5],
           "seqslam": seq}
    assert plot_pr([("a", run)], tmp_path / "pr.png") is True
    assert (tmp_path / "pr.png").read_bytes()[:8] == PNG_MAGIC
    # a run with only the reference's curve (or nothing) has no navigator curve to plot
    assert plot_pr([("b", {"seqslam": seq})], tmp_path / "none.png") is False
    assert plot_pr([], tmp_path / "none.png") is False
    assert not (tmp_path / "none.png").exists()


def test_evaluate_with_the_dataset_adds_the_new_plots(tmp_path: Path) -> None:
    _two_session_log(tmp_path / "run")
    (tmp_path / "run" / "metrics.json").write_text(json.dumps({"vt_cross_r1": 1.0}))
    _dataset(tmp_path / "ds")
    text = evaluate([tmp_path / "run"], tmp_path / "rep", dataset=tmp_path / "ds").read_text()
    for png in ("trajectory_run.png", "error_distance_run.png", "relocalizations_run.png",
                "pairs_run.png"):
        assert (tmp_path / "rep" / png).read_bytes()[:8] == PNG_MAGIC, png
        assert f"]({png})" in text
    text = evaluate([tmp_path / "run"], tmp_path / "rep2").read_text()
    assert "pairs_run.png" not in text  # no dataset, no image pairs


def test_the_e1_per_session_grid_writes_a_png_and_refuses_no_rows(tmp_path: Path) -> None:
    from skynav.replay.skylight_eval import plot_sessions

    rows = [{"session": s, "recording": rec, "t_s": 0.1 * k, "valid": s == "day",
             "open_sky": True, "error_deg": 1.0 + 0.01 * k}
            for s in ("day", "night") for rec in (1, 2) for k in range(20)]
    assert plot_sessions(rows, tmp_path / "grid.png") is True  # one session with no valid one
    assert (tmp_path / "grid.png").read_bytes()[:8] == PNG_MAGIC
    assert plot_sessions([], tmp_path / "none.png") is False
    assert not (tmp_path / "none.png").exists()
