"""The generic dataset format: reading, writing, and the errors that name file, row and column."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from skynav.replay.dataset_errors import DatasetError, SkipCounter
from skynav.replay.generic_dataset import (
    DEFAULT_HEADING_SIGMA_DEG,
    GenericDatasetWriter,
    is_generic_dataset,
    iter_generic,
)


def _image(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (32, 64), dtype=np.uint8)


def _write_csv(folder: Path, header: str, rows: list[str], images: int = 3) -> None:
    (folder / "images").mkdir(parents=True, exist_ok=True)
    for i in range(images):
        cv2.imwrite(str(folder / "images" / f"{i}.png"), _image(i))
    (folder / "frames.csv").write_text(header + "\n" + "\n".join(rows) + "\n", encoding="utf-8")


def test_writer_reader_round_trip(tmp_path: Path) -> None:
    with GenericDatasetWriter(tmp_path) as rec:
        rec.add(10.0, _image(0), heading_deg=90.0, heading_sigma_deg=2.0, speed_mps=1.5,
                gt_x_m=1.0, gt_y_m=-2.0, gt_heading_deg=91.0, session="a")
        rec.add(10.5, _image(1), heading_deg=None, speed_mps=None, session="a")
        rec.add(20.0, _image(2), heading_deg=-30.0, session="b", dark=True)
    assert is_generic_dataset(tmp_path)
    frames = list(iter_generic(tmp_path))
    assert [f.session for f in frames] == ["a", "a", "b"]
    f0, f1, f2 = frames
    assert f0.heading_valid and f0.heading_rad == pytest.approx(math.pi / 2)
    assert f0.heading_sigma_rad == pytest.approx(math.radians(2.0))
    assert f0.speed_mps == 1.5 and f0.gt_north_m == 1.0 and f0.gt_east_m == -2.0
    assert f0.gt_heading_rad == pytest.approx(math.radians(91.0))
    np.testing.assert_array_equal(f0.image, _image(0))  # PNG is lossless
    assert not f1.heading_valid and math.isnan(f1.heading_rad) and f1.speed_mps is None
    assert f1.dt_s == pytest.approx(0.5)
    # -30 deg wraps to 330 deg; a heading without sigma gets the documented default
    assert f2.heading_rad == pytest.approx(math.radians(330.0))
    assert f2.heading_sigma_rad == pytest.approx(math.radians(DEFAULT_HEADING_SIGMA_DEG))
    assert f2.dark and f2.dt_s == 0.0  # the first frame of a session has no predecessor
    assert math.isnan(f1.gt_north_m)


def test_writer_refuses_time_going_backwards(tmp_path: Path) -> None:
    with GenericDatasetWriter(tmp_path) as rec:
        rec.add(5.0, _image(0))
        with pytest.raises(DatasetError, match="row 2.*'t_s'"):
            rec.add(4.0, _image(1))
    with pytest.raises(DatasetError, match="already exists"):
        GenericDatasetWriter(tmp_path)


def test_missing_required_column_names_it(tmp_path: Path) -> None:
    _write_csv(tmp_path, "t_s,heading_deg", ["0,1"])
    with pytest.raises(DatasetError) as ei:
        list(iter_generic(tmp_path, skip_bad=True))  # a missing column is fatal even so
    assert ei.value.column == "image" and ei.value.path.endswith("frames.csv")
    assert not is_generic_dataset(tmp_path)


def test_half_ground_truth_is_an_error(tmp_path: Path) -> None:
    _write_csv(tmp_path, "t_s,image,gt_x_m", ["0,images/0.png,1"])
    with pytest.raises(DatasetError) as ei:
        list(iter_generic(tmp_path))
    assert ei.value.column == "gt_y_m"


@pytest.mark.parametrize(
    ("rows", "row", "column"),
    [
        (["0,images/0.png,1", "1,images/missing.png,1", "2,images/2.png,1"], 2, "image"),
        (["0,images/0.png,1", "2,images/1.png,1", "1,images/2.png,1"], 3, "t_s"),
        (["0,images/0.png,1", "1,images/1.png,north", "2,images/2.png,1"], 2, "heading_deg"),
    ],
    ids=["unreadable image", "time backwards", "not a number"],
)
def test_bad_row_names_row_and_column_and_skip_bad_counts_it(
    tmp_path: Path, rows: list[str], row: int, column: str
) -> None:
    _write_csv(tmp_path, "t_s,image,heading_deg", rows)
    with pytest.raises(DatasetError) as ei:
        list(iter_generic(tmp_path))
    assert (ei.value.row, ei.value.column) == (row, column)
    assert f"row {row}" in str(ei.value) and "frames.csv" in str(ei.value)

    skip = SkipCounter(True)
    frames = list(iter_generic(tmp_path, skip_bad=True, skip=skip))
    assert skip.count == 1 and len(frames) == 2
    assert f"row {row}" in skip.examples[0]


def test_corrupt_image_file_is_unreadable(tmp_path: Path) -> None:
    _write_csv(tmp_path, "t_s,image", ["0,images/0.png", "1,images/1.png"], images=2)
    (tmp_path / "images" / "1.png").write_bytes(b"not a png at all")
    with pytest.raises(DatasetError) as ei:
        list(iter_generic(tmp_path))
    assert (ei.value.row, ei.value.column) == (2, "image")


def test_limit_per_session(tmp_path: Path) -> None:
    _write_csv(tmp_path, "t_s,image,session",
               ["0,images/0.png,a", "1,images/1.png,a", "2,images/2.png,a",
                "3,images/0.png,b", "4,images/1.png,b"])
    frames = list(iter_generic(tmp_path, limit=2))
    assert [(f.session, f.t_s) for f in frames] == [("a", 0), ("a", 1), ("b", 3), ("b", 4)]
