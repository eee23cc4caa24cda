"""The generic image dataset: a folder of images plus ``frames.csv``, for users' own recordings.

This is the format ``skynav replay`` reads besides Nordland, and the format skynav itself records
(:class:`GenericDatasetWriter`), so that any drive can be replayed through the core later.

Layout::

    DATASET/
        frames.csv          one row per camera frame, in time order
        images/000000.png   grey or colour images (any size >= the template size; colour is
        ...                 converted to grey), paths relative to DATASET

Columns of ``frames.csv`` (header required; column order free; extra columns ignored):

==================== ========== ==========================================================
column               required   meaning
==================== ========== ==========================================================
t_s                  yes        frame time, seconds, any monotonic time base (non-decreasing)
image                yes        image file, relative to the dataset folder
heading_deg          no         absolute heading (skylight compass), degrees clockwise from
                                true north; empty or NaN = invalid (no sky fix)
heading_sigma_deg    no         its 1-sigma uncertainty, degrees (default 1.0 when a heading
                                is given); empty/NaN/inf makes the heading invalid
speed_mps            no         external forward speed (wheel odometry, GNSS), m/s; empty or
                                NaN = use the visual speed estimate
climb_mps            no         external vertical speed, m/s, up positive; empty = visual/0
gt_x_m, gt_y_m       no         ground-truth position, metres, NED: x north, y east, from any
                                fixed local origin (both or neither)
gt_heading_deg       no         ground-truth heading, degrees clockwise from true north
along_track_m        no         ground-truth distance along the route, m (used for the
                                correctness radius instead of the Euclidean distance)
session              no         session label; a change of label starts a new session (the
                                rover left the same depot again: the core is reset to the
                                first session's start pose, the map is kept)
dark                 no         1 = the image is unusable (tunnel, lens covered): not evaluated
==================== ========== ==========================================================

Errors name the file, the 1-based data row and the column (:class:`DatasetError`). With
``skip_bad`` a bad row (unparsable number, time going backwards, unreadable image) is skipped and
counted by a :class:`SkipCounter` instead; a missing required column is always fatal.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .dataset_errors import DatasetError, SkipCounter

REQUIRED_COLUMNS = ("t_s", "image")
OPTIONAL_COLUMNS = ("heading_deg", "heading_sigma_deg", "speed_mps", "climb_mps", "gt_x_m",
                    "gt_y_m", "gt_heading_deg", "along_track_m", "session", "dark")
#: 1-sigma assumed for a heading given without ``heading_sigma_deg`` (degrees).
DEFAULT_HEADING_SIGMA_DEG = 1.0


@dataclass(frozen=True)
class ReplayFrame:
    """One frame as the replay feeds it to the core (common to every dataset format).

    Angles radians clockwise from true north; positions NED metres (x north, y east); NaN marks
    an unknown value. ``index`` identifies the frame within the dataset (Nordland: the frame
    number n, the same place in both seasons; generic: the 1-based data row).
    """

    session: str
    index: int
    t_s: float
    dt_s: float
    image: np.ndarray | None  # uint8 grey (H, W)
    heading_rad: float
    heading_sigma_rad: float
    heading_valid: bool
    speed_mps: float | None
    climb_mps: float | None
    gt_north_m: float
    gt_east_m: float
    gt_heading_rad: float
    along_track_m: float
    dark: bool


@dataclass(frozen=True)
class _Row:
    line: int
    values: dict[str, str]


def _number(path: Path, row: int, col: str, text: str | None, default: float = math.nan) -> float:
    """Parse a numeric cell; empty means ``default``; anything unparsable is a DatasetError."""
    if text is None or text.strip() == "":
        return default
    try:
        return float(text)
    except ValueError:
        raise DatasetError(path, f"not a number: {text!r}", row, col) from None


def read_frames_csv(folder: str | Path) -> tuple[Path, list[_Row], list[str]]:
    """Open ``folder/frames.csv``; check the header; return (path, raw rows, header)."""
    path = Path(folder) / "frames.csv"
    if not path.is_file():
        raise DatasetError(path, "missing (a generic dataset is a folder with frames.csv)")
    try:
        with path.open(newline="", encoding="utf-8") as fh:
            reader = csv.DictReader(fh)
            header = [h.strip() for h in (reader.fieldnames or [])]
            for col in REQUIRED_COLUMNS:
                if col not in header:
                    raise DatasetError(path, "missing required column", None, col)
            if ("gt_x_m" in header) != ("gt_y_m" in header):
                missing = "gt_y_m" if "gt_x_m" in header else "gt_x_m"
                raise DatasetError(path, "gt_x_m and gt_y_m go together", None, missing)
            rows = []
            for i, rec in enumerate(reader, start=1):
                clean = {(k or "").strip(): (v if isinstance(v, str) else "")
                         for k, v in rec.items()}
                rows.append(_Row(i, clean))
    except UnicodeDecodeError as exc:  # a binary file where the CSV should be
        raise DatasetError(path, f"not UTF-8 text (byte {exc.start}: {exc.reason}); frames.csv "
                                 "is a CSV file") from None
    return path, rows, header


def iter_generic(dataset: str | Path, skip_bad: bool = False, limit: int | None = None,
                 skip: SkipCounter | None = None) -> Iterator[ReplayFrame]:
    """Yield the frames of a generic dataset in file order, loading images lazily.

    ``limit`` keeps the first N frames of each session. Raises :class:`DatasetError` (file, row,
    column) on the first bad row unless ``skip_bad``, which counts it in ``skip`` and goes on.
    """
    root = Path(dataset)
    skip = skip or SkipCounter(skip_bad)
    path, rows, _ = read_frames_csv(root)
    last_t = -math.inf
    prev_t: dict[str, float] = {}
    per_session: dict[str, int] = {}
    for r in rows:
        v = r.values
        try:
            t = _number(path, r.line, "t_s", v.get("t_s"))
            if not math.isfinite(t):
                raise DatasetError(path, f"not a finite time: {v.get('t_s')!r}", r.line, "t_s")
            if t < last_t:
                raise DatasetError(path, f"time goes backwards ({t} after {last_t})", r.line,
                                   "t_s")
            session = v.get("session", "").strip() or "0"
            if limit is not None and per_session.get(session, 0) >= limit:
                continue
            hdg = _number(path, r.line, "heading_deg", v.get("heading_deg"))
            sig = _number(path, r.line, "heading_sigma_deg", v.get("heading_sigma_deg"),
                          DEFAULT_HEADING_SIGMA_DEG)
            valid = math.isfinite(hdg) and math.isfinite(sig) and sig >= 0.0
            speed = _number(path, r.line, "speed_mps", v.get("speed_mps"))
            climb = _number(path, r.line, "climb_mps", v.get("climb_mps"))
            gx = _number(path, r.line, "gt_x_m", v.get("gt_x_m"))
            gy = _number(path, r.line, "gt_y_m", v.get("gt_y_m"))
            gh = _number(path, r.line, "gt_heading_deg", v.get("gt_heading_deg"))
            along = _number(path, r.line, "along_track_m", v.get("along_track_m"))
            dark_txt = v.get("dark", "").strip()
            if dark_txt not in ("", "0", "1"):
                raise DatasetError(path, f"expected 0 or 1, got {dark_txt!r}", r.line, "dark")
            name = v.get("image", "").strip()
            if not name:
                raise DatasetError(path, "empty image name", r.line, "image")
            img_path = root / name
            image = cv2.imread(str(img_path), cv2.IMREAD_GRAYSCALE) if img_path.is_file() else None
            if image is None:
                raise DatasetError(path, f"unreadable or missing image {name!r}", r.line, "image")
        except DatasetError as err:
            skip.handle(err)
            continue
        last_t = t
        dt = t - prev_t[session] if session in prev_t else 0.0
        prev_t[session] = t
        per_session[session] = per_session.get(session, 0) + 1
        yield ReplayFrame(
            session=session, index=r.line, t_s=t, dt_s=dt, image=image,
            heading_rad=math.radians(hdg) % (2 * math.pi) if valid else math.nan,
            heading_sigma_rad=math.radians(sig) if valid else math.inf, heading_valid=valid,
            speed_mps=speed if math.isfinite(speed) else None,
            climb_mps=climb if math.isfinite(climb) else None,
            gt_north_m=gx, gt_east_m=gy,
            gt_heading_rad=math.radians(gh) % (2 * math.pi) if math.isfinite(gh) else math.nan,
            along_track_m=along, dark=dark_txt == "1",
        )


def is_generic_dataset(folder: str | Path) -> bool:
    """True when ``folder/frames.csv`` exists and its header has the required columns."""
    path = Path(folder) / "frames.csv"
    if not path.is_file():
        return False
    try:
        with path.open(newline="", encoding="utf-8") as fh:
            header = [h.strip() for h in (next(csv.reader(fh), None) or [])]
    except UnicodeDecodeError:
        raise DatasetError(path, "not UTF-8 text (frames.csv is a CSV file)") from None
    return all(c in header for c in REQUIRED_COLUMNS)


def _cell(x: float | None) -> str:
    """A CSV cell: empty for None / NaN (the reader's "invalid"), repr-exact floats otherwise."""
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return ""
    return repr(float(x))


class GenericDatasetWriter:
    """Records frames in the generic format (what skynav writes when asked to record a drive).

    Usage::

        with GenericDatasetWriter(folder) as rec:
            rec.add(t_s, grey_image, heading_deg=..., heading_sigma_deg=..., speed_mps=...)

    Images are written as PNG under ``images/``; ``frames.csv`` is flushed after every row so a
    crash loses at most the frame being written. Times must not go backwards (DatasetError).
    """

    COLUMNS = ("t_s", "image", "heading_deg", "heading_sigma_deg", "speed_mps", "climb_mps",
               "gt_x_m", "gt_y_m", "gt_heading_deg", "along_track_m", "session", "dark")

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        (self.folder / "images").mkdir(parents=True, exist_ok=True)
        self._path = self.folder / "frames.csv"
        if self._path.exists():
            raise DatasetError(self._path, "already exists (refusing to overwrite a recording)")
        self._fh = self._path.open("w", newline="", encoding="utf-8")
        self._csv = csv.writer(self._fh)
        self._csv.writerow(self.COLUMNS)
        self._fh.flush()
        self._n = 0
        self._last_t = -math.inf

    def add(self, t_s: float, image: np.ndarray, heading_deg: float | None = None,
            heading_sigma_deg: float | None = None, speed_mps: float | None = None,
            climb_mps: float | None = None, gt_x_m: float | None = None,
            gt_y_m: float | None = None, gt_heading_deg: float | None = None,
            along_track_m: float | None = None, session: str = "", dark: bool = False) -> Path:
        """Append one frame (units as in the module docstring); returns the image path."""
        if not (math.isfinite(t_s) and t_s >= self._last_t):
            raise DatasetError(self._path, f"time goes backwards or is not finite ({t_s!r} after "
                               f"{self._last_t})", self._n + 1, "t_s")
        name = f"images/{self._n:06d}.png"
        if not cv2.imwrite(str(self.folder / name), np.asarray(image)):
            raise DatasetError(self.folder / name, "could not be written", self._n + 1, "image")
        self._csv.writerow([
            repr(float(t_s)), name, _cell(heading_deg), _cell(heading_sigma_deg),
            _cell(speed_mps), _cell(climb_mps), _cell(gt_x_m), _cell(gt_y_m),
            _cell(gt_heading_deg), _cell(along_track_m), session, "1" if dark else "0",
        ])
        self._fh.flush()
        self._n += 1
        self._last_t = t_s
        return self.folder / name

    def close(self) -> None:
        self._fh.close()

    def __enter__(self) -> GenericDatasetWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
