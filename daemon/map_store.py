"""Crash-safe SQLite store of the topological map (nodes, edges) and its visual templates.

The map is written as it grows, one small transaction per call (or per ``batch()``), so that a power
cut or a SIGKILL loses at most the row being written and a restart continues the same map. The
schema, BLOB encodings, durability argument and migration rules are described in docs/map-store.md.

Frames and units of the stored arrays (the same as the core's ``TopoMap`` / ``TemplateStore``):

* ``pos`` (N, 4) float64: x north [m], y east [m], z down [m] in the local NED map frame, heading
  [rad] clockwise from true north in [0, 2*pi).
* ``template_id`` (N,) int32: index of the node's visual template, or -1 for none.
* ``gc_centre`` (N, 3) float32 and ``hd_centre`` (N, 2) float32: activity-packet centres in cells.
* ``created_t`` (N,) float64: creation time [s] on the caller's clock (NaN if unknown).
* ``edge_src``, ``edge_dst`` (E,) int32 node indices; ``edge_delta`` (E, 3) float64 NED displacement
  [m] from src to dst; ``edge_bearing`` (E,) float64 absolute bearing [rad] from src to dst.
* ``kind`` "scanline" | "patch2d"; ``data`` (T, W) or (T, H, W) float32; ``headings`` (T,) float64
  [rad]; ``tags`` (T,) int64.

Indices are append-only: the k-th node written has index k (likewise templates and edges), so a
loaded array's row is the object's index. NaN in a scalar REAL column is stored as SQL NULL (SQLite
has no NaN) and read back as NaN; the sign of -0.0 is not preserved.

Thread safety: one lock serialises all calls, so the supervisor and the core's worker thread may
share a store. Writes block for an fsync (milliseconds); call them off the event loop.
"""

from __future__ import annotations

import logging
import math
import operator
import os
import secrets
import sqlite3
import threading
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from types import TracebackType
from typing import Any, TypedDict

import numpy as np
from skynav.core.errors import ParameterError

__all__ = [
    "APPLICATION_ID",
    "MIGRATIONS",
    "SCHEMA_VERSION",
    "MapArrays",
    "MapStore",
    "MapStoreError",
    "MapStoreWriteError",
]

log = logging.getLogger(__name__)

#: ``PRAGMA application_id`` of every skynav map: ASCII "SkNv" as a big-endian int32.
APPLICATION_ID = 0x536B4E76
#: Schema version this code writes (``PRAGMA user_version``, mirrored in meta.schema_version).
SCHEMA_VERSION = 2
#: meta.format of every skynav map.
FORMAT_NAME = "skynav-map"
TEMPLATE_KINDS = ("scanline", "patch2d")
#: meta keys owned by the store; ``set_meta`` refuses them.
RESERVED_META_KEYS = frozenset(
    {"format", "schema_version", "vehicle", "created_utc", "template_kind", "template_shape"}
)

_SQLITE_MAGIC = b"SQLite format 3\x00"
# Errors after which the connection itself is suspect (opened read-only, file replaced, I/O
# fault): the next write attempt reconnects instead of reusing it.
_RECONNECT_ERRORS = ("SQLITE_READONLY", "SQLITE_CANTOPEN", "SQLITE_IOERR", "SQLITE_NOTADB")

# BLOB encodings: little-endian IEEE floats, C order, no header (shape from the schema / meta).
_F4 = np.dtype("<f4")
_GC_BYTES = 3 * _F4.itemsize
_HD_BYTES = 2 * _F4.itemsize

# Current schema (version 2). Columns per version are listed in _COLUMNS for validation.
_SCHEMA_DDL = (
    "CREATE TABLE meta (key TEXT PRIMARY KEY NOT NULL, value TEXT NOT NULL)",
    "CREATE TABLE templates (idx INTEGER PRIMARY KEY, data BLOB NOT NULL, heading REAL,"
    " tag INTEGER NOT NULL)",
    "CREATE TABLE nodes (idx INTEGER PRIMARY KEY, x REAL, y REAL, z REAL, heading REAL,"
    " template_id INTEGER NOT NULL, gc_centre BLOB NOT NULL, hd_centre BLOB NOT NULL,"
    " created_t REAL)",
    "CREATE TABLE edges (idx INTEGER PRIMARY KEY, src INTEGER NOT NULL, dst INTEGER NOT NULL,"
    " dx REAL, dy REAL, dz REAL, bearing REAL)",
)
_COLUMNS: dict[int, dict[str, tuple[str, ...]]] = {
    1: {
        "meta": ("key", "value"),
        "templates": ("idx", "data", "heading", "tag"),
        "nodes": ("idx", "x", "y", "z", "heading", "template_id", "gc_centre", "hd_centre"),
        "edges": ("idx", "src", "dst", "dx", "dy", "dz"),
    },
}
_COLUMNS[2] = {
    **_COLUMNS[1],
    "nodes": (*_COLUMNS[1]["nodes"], "created_t"),
    "edges": (*_COLUMNS[1]["edges"], "bearing"),
}


class MapStoreError(Exception):
    """The map file cannot be used: missing, corrupt, foreign, too new, or the store is closed.

    The message names the file and what is wrong; the file has not been modified.
    """

    def __init__(self, path: os.PathLike[str] | str, problem: str) -> None:
        super().__init__(f"map store {os.fspath(path)!r}: {problem}")
        self.path = os.fspath(path)
        self.problem = problem


class MapStoreWriteError(MapStoreError):
    """A write could not be committed (disk full, read-only, I/O error, locked).

    The rows stay queued (``MapStore.pending``) and are retried, in order, by the next write or
    ``flush()``; the caller's in-memory map remains valid. The daemon reports Degraded.MAP_STORE.
    """


class MapArrays(TypedDict):
    """Everything ``MapStore.load`` returns (shapes and units in the module docstring)."""

    pos: np.ndarray
    template_id: np.ndarray
    gc_centre: np.ndarray
    hd_centre: np.ndarray
    created_t: np.ndarray
    edge_src: np.ndarray
    edge_dst: np.ndarray
    edge_delta: np.ndarray
    edge_bearing: np.ndarray
    kind: str
    data: np.ndarray
    headings: np.ndarray
    tags: np.ndarray


# --------------------------------------------------------------------------------------------
# Migrations: MIGRATIONS[k - 1] turns a version-k file into version k + 1. Each runs inside the
# one transaction that open() wraps around all pending migrations, so a failure changes nothing.


def _bearing_of(dx: float | None, dy: float | None) -> float | None:
    """Absolute bearing [rad, 0..2pi) of a NED displacement; None (SQL NULL = NaN) if unknown."""
    if dx is None or dy is None:
        return None
    return math.atan2(dy, dx) % (2.0 * math.pi)


def _migrate_1_to_2(conn: sqlite3.Connection) -> None:
    """v1 (pre-release layout) lacked node creation times and edge bearings.

    created_t becomes NULL (unknown, read as NaN); bearing is recomputed from the stored NED
    displacement as atan2(dy, dx), which is its definition (MODEL.md 5.2).
    """
    conn.execute("ALTER TABLE nodes ADD COLUMN created_t REAL")
    conn.execute("ALTER TABLE edges ADD COLUMN bearing REAL")
    conn.create_function("skynav_bearing", 2, _bearing_of, deterministic=True)
    conn.execute("UPDATE edges SET bearing = skynav_bearing(dx, dy)")


MIGRATIONS: list[Callable[[sqlite3.Connection], None]] = [_migrate_1_to_2]


# --------------------------------------------------------------------------------------------
# Opening: everything that can reject a file runs before any read-write connection exists.


@dataclass(frozen=True, slots=True)
class _Inspection:
    version: int
    meta: dict[str, str]


def _wal_has_frames(path: Path) -> bool:
    wal = Path(f"{path}-wal")
    return wal.exists() and wal.stat().st_size > 0


def _check_header(path: Path) -> None:
    """Reject non-SQLite, foreign and visibly truncated files from the raw 100-byte header."""
    size = path.stat().st_size
    if size == 0:
        raise MapStoreError(path, "file is empty (0 bytes), not a skynav map")
    with path.open("rb") as f:
        hdr = f.read(100)
    if not hdr[: len(_SQLITE_MAGIC)] == _SQLITE_MAGIC[: len(hdr)]:
        raise MapStoreError(path, "not an SQLite database (bad header magic)")
    if len(hdr) < 100:
        raise MapStoreError(path, f"truncated: only {size} bytes, shorter than an SQLite header")
    app_id = int.from_bytes(hdr[68:72], "big", signed=True)
    if app_id != APPLICATION_ID:
        raise MapStoreError(
            path,
            f"an SQLite database of another application (application_id {app_id:#010x}, "
            f"skynav maps have {APPLICATION_ID:#010x})",
        )
    page_size = int.from_bytes(hdr[16:18], "big")
    page_size = 65536 if page_size == 1 else page_size
    n_pages = int.from_bytes(hdr[28:32], "big")
    # The in-header page count is trustworthy only when the change counter matches
    # version-valid-for (SQLite file format 1.3.8). With WAL frames present a crash during a
    # checkpoint can legitimately leave the file short, so leave that case to quick_check.
    header_valid = hdr[24:28] == hdr[92:96] and n_pages > 0
    if header_valid and not _wal_has_frames(path) and size < n_pages * page_size:
        raise MapStoreError(
            path, f"truncated: {size} bytes but the header says {n_pages} pages of {page_size} B"
        )


def _connect_readonly(path: Path) -> sqlite3.Connection:
    """A connection that cannot write the main file (mode=ro; immutable on a read-only medium)."""
    uri = f"{path.resolve().as_uri()}?mode=ro"
    conn = sqlite3.connect(uri, uri=True, isolation_level=None, check_same_thread=False)
    try:
        conn.execute("PRAGMA schema_version").fetchone()  # forces the open
        return conn
    except sqlite3.OperationalError as exc:
        conn.close()
        # A WAL database needs a -shm file; on a read-only medium without one SQLite cannot open
        # it at all. With no WAL frames the main file is the whole database: immutable=1 is exact.
        if _error_name(exc) != "SQLITE_CANTOPEN" or _wal_has_frames(path):
            raise
    conn = sqlite3.connect(
        f"{path.resolve().as_uri()}?mode=ro&immutable=1",
        uri=True,
        isolation_level=None,
        check_same_thread=False,
    )
    conn.execute("PRAGMA schema_version").fetchone()
    return conn


def _inspect(path: Path, vehicle: str) -> _Inspection:
    """Validate an existing map through a read-only connection. Raises MapStoreError."""
    side = [Path(f"{path}-wal"), Path(f"{path}-shm")]
    existed = [p.exists() for p in side]
    try:
        conn = _connect_readonly(path)
    except sqlite3.Error as exc:
        raise MapStoreError(path, f"cannot be opened for reading: {exc}") from exc
    ok = False
    try:
        try:
            rows = conn.execute("PRAGMA quick_check").fetchall()
            version = int(conn.execute("PRAGMA user_version").fetchone()[0])
            if rows != [("ok",)]:
                problems = "; ".join(str(r[0]) for r in rows[:3])
                raise MapStoreError(path, f"corrupt: PRAGMA quick_check reports: {problems}")
            if version > SCHEMA_VERSION:
                raise MapStoreError(
                    path,
                    f"written by a newer skynav (schema version {version}; this version reads "
                    f"up to {SCHEMA_VERSION}); upgrade skynav, the file was left unchanged",
                )
            if version not in _COLUMNS:
                raise MapStoreError(path, f"unknown schema version {version}")
            for table, wanted in _COLUMNS[version].items():
                cols = tuple(r[1] for r in conn.execute(f"PRAGMA table_info({table})"))
                if not cols:
                    raise MapStoreError(path, f"not a skynav map: table {table!r} is missing")
                if cols != wanted:
                    raise MapStoreError(
                        path,
                        f"not a skynav map or damaged: table {table!r} has columns {cols}, "
                        f"schema v{version} has {wanted}",
                    )
            meta = dict(conn.execute("SELECT key, value FROM meta").fetchall())
        except sqlite3.DatabaseError as exc:
            raise MapStoreError(path, f"corrupt: {exc}") from exc
        if meta.get("format") != FORMAT_NAME:
            raise MapStoreError(path, f"not a skynav map: meta.format is {meta.get('format')!r}")
        if meta.get("schema_version") != str(version):
            raise MapStoreError(
                path,
                f"inconsistent: meta.schema_version {meta.get('schema_version')!r} but "
                f"PRAGMA user_version {version}",
            )
        if meta.get("vehicle") != vehicle:
            raise MapStoreError(
                path, f"belongs to vehicle {meta.get('vehicle')!r}, not {vehicle!r}"
            )
        ok = True
        return _Inspection(version=version, meta=meta)
    finally:
        conn.close()
        if not ok:
            # Do not leave behind the empty -wal/-shm a read-only open may create next to a
            # rejected file; never touch ones that were there before (they may hold data).
            for p, was_there in zip(side, existed, strict=True):
                try:
                    created_here = not was_there and p.exists()
                    if created_here and (p.name.endswith("-shm") or p.stat().st_size == 0):
                        p.unlink()
                except OSError:
                    pass


def _fsync_dir(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _create(path: Path, vehicle: str) -> None:
    """Create an empty map atomically: build it under a temporary name, then link it into place,
    so that a crash during creation never leaves a half-made file under the map's name."""
    tmp = path.with_name(f".{path.name}.creating-{os.getpid()}-{secrets.token_hex(4)}")
    try:
        conn = sqlite3.connect(tmp, isolation_level=None)
        try:
            conn.execute("PRAGMA journal_mode=WAL")  # persistent: stored in the file header
            conn.execute("PRAGMA synchronous=FULL")
            conn.execute(f"PRAGMA application_id={APPLICATION_ID}")
            conn.execute("BEGIN IMMEDIATE")
            for ddl in _SCHEMA_DDL:
                conn.execute(ddl)
            conn.executemany(
                "INSERT INTO meta (key, value) VALUES (?, ?)",
                [
                    ("format", FORMAT_NAME),
                    ("schema_version", str(SCHEMA_VERSION)),
                    ("vehicle", vehicle),
                    ("created_utc", datetime.now(UTC).isoformat(timespec="seconds")),
                ],
            )
            conn.execute(f"PRAGMA user_version={SCHEMA_VERSION}")
            conn.execute("COMMIT")
            # Fold the WAL into the main file so the file alone is complete before it is linked.
            conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
        finally:
            conn.close()
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        try:
            os.link(tmp, path)  # fails instead of replacing a file that appeared meanwhile
        except FileExistsError as exc:
            raise MapStoreError(path, "appeared while a new map was being created") from exc
        except OSError:
            if path.exists():
                raise MapStoreError(path, "appeared while a new map was being created") from None
            os.replace(tmp, path)  # filesystems without hard links (vfat)
        _fsync_dir(path.parent)
    except (sqlite3.Error, OSError) as exc:
        raise MapStoreWriteError(path, f"cannot create a new map: {exc}") from exc
    finally:
        for p in (tmp, Path(f"{tmp}-wal"), Path(f"{tmp}-shm")):
            with suppress(FileNotFoundError):
                p.unlink()


def _error_name(exc: BaseException) -> str:
    return str(getattr(exc, "sqlite_errorname", "") or "")


# --------------------------------------------------------------------------------------------


class MapStore:
    """The on-disk topological map of one vehicle. Create with ``MapStore.open``."""

    def __init__(
        self, path: Path, vehicle: str, conn: sqlite3.Connection, busy_timeout_s: float
    ) -> None:
        """Private: use ``MapStore.open``."""
        self._path = path
        self._vehicle = vehicle
        self._conn: sqlite3.Connection | None = conn  # None while disconnected after a fault
        self._closed = False
        self._busy_timeout_s = busy_timeout_s
        self._lock = threading.RLock()
        self._batch_depth = 0
        self._reconnect = False
        self._degraded = False
        # Pending writes, applied in this order in one transaction: inserts (in call order), then
        # the latest position of each moved node, then meta. Coalescing positions keeps the queue
        # bounded by the map size while relaxation rewrites the same nodes every step.
        self._pending_inserts: list[tuple[str, tuple[Any, ...]]] = []
        self._pending_pos: dict[int, tuple[float, float, float, float]] = {}
        self._pending_meta: dict[str, str] = {}
        self._read_counts()

    # ---------------------------------------------------------------- opening and closing

    @classmethod
    def open(
        cls,
        path: os.PathLike[str] | str,
        *,
        vehicle: str,
        create: bool = True,
        busy_timeout_s: float = 2.0,
    ) -> MapStore:
        """Open (or create) the map of ``vehicle`` at ``path``.

        Parameters
        ----------
        path : the SQLite file; its directory must exist. ``<path>-wal``/``-shm`` live beside it.
        vehicle : vehicle name recorded at creation; opening another vehicle's map is an error.
        create : create an empty map if ``path`` does not exist (otherwise an error).
        busy_timeout_s : how long [s] a write waits for a lock held by another connection
            (e.g. an operator's sqlite3 shell) before failing with MapStoreWriteError.

        Raises
        ------
        MapStoreError : missing, not SQLite, truncated, corrupt, foreign, other vehicle's, newer
            schema, or a failed migration. The file is not modified in any of these cases.
        MapStoreWriteError : a new map cannot be created (read-only or full filesystem).
        """
        if not isinstance(vehicle, str) or not vehicle:
            raise ParameterError("vehicle", vehicle, "a non-empty string")
        if not busy_timeout_s >= 0.0:
            raise ParameterError("busy_timeout_s", busy_timeout_s, ">= 0 seconds")
        p = Path(path)
        if not p.parent.is_dir():
            raise MapStoreError(p, f"directory {os.fspath(p.parent)!r} does not exist")
        if not p.exists():
            if not create:
                raise MapStoreError(p, "does not exist (and create=False)")
            _create(p, vehicle)
        if not p.is_file():
            raise MapStoreError(p, "is not a regular file")
        _check_header(p)
        found = _inspect(p, vehicle)
        conn = cls._connect_writable(p, busy_timeout_s)
        try:
            if found.version < SCHEMA_VERSION:
                cls._migrate(p, conn, found.version)
            return cls(p, vehicle, conn, busy_timeout_s)
        except BaseException:
            conn.close()
            raise

    @staticmethod
    def _connect_writable(path: Path, busy_timeout_s: float) -> sqlite3.Connection:
        """Read-write connection with the durability settings; falls back to read-only (the map
        still loads, writes then fail with MapStoreWriteError and are retried)."""
        conn: sqlite3.Connection | None = None
        try:
            conn = sqlite3.connect(
                path, timeout=busy_timeout_s, isolation_level=None, check_same_thread=False
            )
            # synchronous=FULL: in WAL mode the WAL is fsynced at every commit, so a committed
            # row survives a power cut (NORMAL only survives a process crash: commits since the
            # last checkpoint may be rolled back by a power loss).
            conn.execute("PRAGMA synchronous=FULL")
            conn.execute(f"PRAGMA busy_timeout={int(busy_timeout_s * 1000)}")
            mode = conn.execute("PRAGMA journal_mode=WAL").fetchone()[0]
            if str(mode).lower() != "wal":
                log.warning("map store %s: journal mode is %s, not wal", path, mode)
            conn.execute("PRAGMA journal_size_limit=4194304")  # keep a reused WAL <= 4 MiB
            return conn
        except sqlite3.OperationalError as exc:
            if conn is not None:
                conn.close()
            log.warning("map store %s: cannot open read-write (%s); read-only", path, exc)
            try:
                return _connect_readonly(path)
            except sqlite3.Error as exc2:
                raise MapStoreError(path, f"cannot be opened: {exc2}") from exc2

    @staticmethod
    def _migrate(path: Path, conn: sqlite3.Connection, version: int) -> None:
        """Apply MIGRATIONS[version-1:] and bump the version, all in one transaction."""
        try:
            conn.execute("BEGIN IMMEDIATE")
            try:
                for k in range(version, SCHEMA_VERSION):
                    MIGRATIONS[k - 1](conn)
                conn.execute(f"PRAGMA user_version={SCHEMA_VERSION}")
                conn.execute(
                    "UPDATE meta SET value = ? WHERE key = 'schema_version'", (str(SCHEMA_VERSION),)
                )
                conn.execute("COMMIT")
            except BaseException:
                if conn.in_transaction:
                    conn.execute("ROLLBACK")
                raise
        except Exception as exc:
            raise MapStoreError(
                path,
                f"migration from schema v{version} to v{SCHEMA_VERSION} failed ({exc}); "
                "the file was left unchanged",
            ) from exc
        log.info("map store %s: migrated schema v%d -> v%d", path, version, SCHEMA_VERSION)

    def _read_counts(self) -> None:
        conn = self._live_conn()
        counts: dict[str, int] = {}
        for table in ("templates", "nodes", "edges"):
            n, top = conn.execute(
                f"SELECT COUNT(*), COALESCE(MAX(idx), -1) FROM {table}"
            ).fetchone()
            if top != n - 1:
                raise MapStoreError(
                    self._path, f"corrupt: {table} indices are not 0..{n - 1} (max index {top})"
                )
            counts[table] = int(n)
        self._n_templates = counts["templates"]
        self._n_nodes = counts["nodes"]
        self._n_edges = counts["edges"]
        meta = self._read_meta(conn)
        self._template_kind = meta.get("template_kind")
        shape = meta.get("template_shape")
        self._template_shape = tuple(int(s) for s in shape.split(",")) if shape else None
        if self._n_templates and (self._template_kind is None or self._template_shape is None):
            raise MapStoreError(self._path, "corrupt: templates present but their format unknown")

    def close(self) -> None:
        """Write what is pending, checkpoint the WAL into the file and close.

        Raises MapStoreWriteError (after closing) if pending rows could not be written: they are
        lost from the file, though the caller's in-memory map still has them.
        """
        with self._lock:
            if self._closed:
                return
            failure: MapStoreWriteError | None = None
            try:
                if self.pending:
                    self._flush()
            except MapStoreWriteError as exc:
                failure = exc
            self._closed = True
            if self._conn is not None:
                # TRUNCATE folds the WAL into the main file so that the .db alone is complete
                # (copying or inspecting it then needs no side files). Best effort.
                with suppress(sqlite3.Error):
                    self._conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
                self._conn.close()
                self._conn = None
            if failure is not None:
                raise failure

    def __enter__(self) -> MapStore:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        try:
            self.close()
        except MapStoreWriteError:
            if exc is None:
                raise
            log.exception("map store %s: pending rows lost while closing", self._path)

    # ---------------------------------------------------------------- properties

    @property
    def path(self) -> Path:
        """The map file."""
        return self._path

    @property
    def vehicle(self) -> str:
        """The vehicle this map belongs to."""
        return self._vehicle

    @property
    def n_nodes(self) -> int:
        """Nodes written or pending: the index the next ``add_node`` must use."""
        return self._n_nodes

    @property
    def n_edges(self) -> int:
        """Edges written or pending: the index the next ``add_edge`` must use."""
        return self._n_edges

    @property
    def n_templates(self) -> int:
        """Templates written or pending: the index the next ``add_template`` must use."""
        return self._n_templates

    @property
    def pending(self) -> int:
        """Rows accepted but not yet committed to the file (non-zero after a write error)."""
        return len(self._pending_inserts) + len(self._pending_pos) + len(self._pending_meta)

    @property
    def degraded(self) -> bool:
        """True while the last write attempt failed (Degraded.MAP_STORE)."""
        return self._degraded

    # ---------------------------------------------------------------- writes

    def add_template(self, idx: int, data_row: np.ndarray, heading: float, tag: int) -> None:
        """Append visual template ``idx`` (== n_templates).

        ``data_row``: (W,) scan-line profile ("scanline") or (H, W) patch ("patch2d"), stored as
        float32; the first template fixes kind and shape for the map. ``heading`` [rad] absolute
        heading at which it was seen (NaN if unknown); ``tag`` an int64 label.
        """
        with self._lock:
            self._check_open()
            self._check_next("idx", idx, self._n_templates)
            data = np.ascontiguousarray(data_row, dtype=_F4)
            if data.ndim not in (1, 2) or data.size == 0:
                raise ParameterError("data_row", data.shape, "a non-empty (W,) or (H, W) array")
            tag_i = operator.index(tag)
            if not -(2**63) <= tag_i < 2**63:
                raise ParameterError("tag", tag, "an int64")
            if self._template_shape is None:
                self._template_kind = TEMPLATE_KINDS[data.ndim - 1]
                self._template_shape = data.shape
                self._pending_meta["template_kind"] = self._template_kind
                self._pending_meta["template_shape"] = ",".join(str(s) for s in data.shape)
            elif data.shape != self._template_shape:
                raise ParameterError(
                    "data_row", data.shape, f"shape {self._template_shape} (this map's templates)"
                )
            self._pending_inserts.append(
                (
                    "INSERT INTO templates (idx, data, heading, tag) VALUES (?, ?, ?, ?)",
                    (self._n_templates, data.tobytes(), float(heading), tag_i),
                )
            )
            self._n_templates += 1
            self._submit()

    def add_node(
        self,
        idx: int,
        pos_row: np.ndarray,
        template_id: int,
        gc_centre_row: np.ndarray,
        hd_centre_row: np.ndarray,
        created_t: float,
    ) -> None:
        """Append node ``idx`` (== n_nodes).

        ``pos_row`` (4,): x north, y east, z down [m] (NED), heading [rad]; ``template_id`` an
        existing template index or -1; ``gc_centre_row`` (3,) and ``hd_centre_row`` (2,) activity
        centres [cells] (stored float32); ``created_t`` [s], caller's clock.
        """
        with self._lock:
            self._check_open()
            self._check_next("idx", idx, self._n_nodes)
            pos = self._vector("pos_row", pos_row, 4, np.float64)
            tid = operator.index(template_id)
            if not -1 <= tid < self._n_templates:
                raise ParameterError(
                    "template_id",
                    template_id,
                    f"-1 or an existing template (< {self._n_templates})",
                )
            gc = self._vector("gc_centre_row", gc_centre_row, 3, _F4)
            hd = self._vector("hd_centre_row", hd_centre_row, 2, _F4)
            self._pending_inserts.append(
                (
                    "INSERT INTO nodes (idx, x, y, z, heading, template_id, gc_centre, hd_centre,"
                    " created_t) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                    (
                        self._n_nodes,
                        *map(float, pos),
                        tid,
                        gc.tobytes(),
                        hd.tobytes(),
                        float(created_t),
                    ),
                )
            )
            self._n_nodes += 1
            self._submit()

    def add_edge(self, idx: int, src: int, dst: int, delta_row: np.ndarray, bearing: float) -> None:
        """Append edge ``idx`` (== n_edges) from node ``src`` to node ``dst`` (both existing).

        ``delta_row`` (3,): NED displacement [m] from src to dst; ``bearing`` [rad] absolute
        bearing from src to dst, clockwise from true north.
        """
        with self._lock:
            self._check_open()
            self._check_next("idx", idx, self._n_edges)
            ends = []
            for name, value in (("src", src), ("dst", dst)):
                i = operator.index(value)
                if not 0 <= i < self._n_nodes:
                    raise ParameterError(name, value, f"an existing node index (< {self._n_nodes})")
                ends.append(i)
            delta = self._vector("delta_row", delta_row, 3, np.float64)
            self._pending_inserts.append(
                (
                    "INSERT INTO edges (idx, src, dst, dx, dy, dz, bearing)"
                    " VALUES (?, ?, ?, ?, ?, ?, ?)",
                    (self._n_edges, *ends, *map(float, delta), float(bearing)),
                )
            )
            self._n_edges += 1
            self._submit()

    def update_positions(self, ids: Sequence[int] | np.ndarray, pos_rows: np.ndarray) -> None:
        """Overwrite the ``pos`` rows (K, 4) of nodes ``ids`` (K,), e.g. after map relaxation."""
        with self._lock:
            self._check_open()
            idx = np.asarray(ids)
            if idx.ndim != 1 or (idx.size and idx.dtype.kind not in "iu"):
                raise ParameterError("ids", idx.shape, "a 1-D integer array")
            rows = np.asarray(pos_rows, dtype=np.float64)
            if rows.shape != (idx.size, 4):
                raise ParameterError("pos_rows", rows.shape, f"shape ({idx.size}, 4)")
            if idx.size and not (idx.min() >= 0 and idx.max() < self._n_nodes):
                raise ParameterError("ids", "out of range", f"node indices < {self._n_nodes}")
            for i, row in zip(idx.tolist(), rows.tolist(), strict=True):
                self._pending_pos[int(i)] = (row[0], row[1], row[2], row[3])
            self._submit()

    def set_meta(self, key: str, value: str) -> None:
        """Store a free-form string in the meta table (keys owned by the store are refused)."""
        with self._lock:
            self._check_open()
            if not isinstance(key, str) or not key or key in RESERVED_META_KEYS:
                raise ParameterError(
                    "key", key, f"a non-empty str not in {sorted(RESERVED_META_KEYS)}"
                )
            if not isinstance(value, str):
                raise ParameterError("value", value, "a str")
            self._pending_meta[key] = value
            self._submit()

    @contextmanager
    def batch(self) -> Iterator[MapStore]:
        """Group several writes into one commit (one fsync); nests. A crash inside the block
        loses the whole block, never part of it. Raises MapStoreWriteError on exit on failure.
        If the block raises, its rows stay pending and go out with the next write."""
        with self._lock:
            self._check_open()
            self._batch_depth += 1
            try:
                yield self
            finally:
                self._batch_depth -= 1
            if self._batch_depth == 0 and self.pending:
                self._flush()

    def flush(self) -> None:
        """Retry the pending rows now (e.g. periodically while degraded). MapStoreWriteError."""
        with self._lock:
            self._check_open()
            if self.pending:
                self._flush()

    # ---------------------------------------------------------------- reads

    def meta(self) -> dict[str, str]:
        """The committed meta table (format, schema_version, vehicle, created_utc, …)."""
        with self._lock:
            return self._read_meta(self._live_conn())

    def load(self) -> MapArrays:
        """Read the whole committed map (pending rows are not included).

        A new map gives empty arrays of the documented dtypes; with no template yet, ``kind``
        is "scanline" and ``data`` has shape (0, 0). Raises MapStoreError if the file is
        inconsistent (bad references, wrong BLOB sizes).
        """
        with self._lock:
            conn = self._live_conn()
            try:
                return self._load(conn)
            except sqlite3.DatabaseError as exc:
                raise MapStoreError(self._path, f"corrupt: {exc}") from exc

    def _load(self, conn: sqlite3.Connection) -> MapArrays:
        bad = self._path
        meta = self._read_meta(conn)
        kind = meta.get("template_kind", TEMPLATE_KINDS[0])
        shape_txt = meta.get("template_shape")
        shape = tuple(int(s) for s in shape_txt.split(",")) if shape_txt else (0,)
        if kind not in TEMPLATE_KINDS or len(shape) != TEMPLATE_KINDS.index(kind) + 1:
            raise MapStoreError(bad, f"inconsistent: template kind {kind!r}, shape {shape}")

        trows = conn.execute("SELECT data, heading, tag FROM templates ORDER BY idx").fetchall()
        nbytes = int(np.prod(shape)) * _F4.itemsize
        for i, r in enumerate(trows):
            if not isinstance(r[0], bytes) or len(r[0]) != nbytes:
                raise MapStoreError(bad, f"inconsistent: template {i} data is not {nbytes} B")
        data = np.frombuffer(b"".join(r[0] for r in trows), dtype=_F4).astype(np.float32)
        data = data.reshape((len(trows), *shape))
        headings = np.array([r[1] for r in trows], dtype=np.float64)
        tags = np.array([r[2] for r in trows], dtype=np.int64)
        n_t = len(trows)

        nrows = conn.execute(
            "SELECT x, y, z, heading, template_id, gc_centre, hd_centre, created_t"
            " FROM nodes ORDER BY idx"
        ).fetchall()
        for i, r in enumerate(nrows):
            if not (
                isinstance(r[5], bytes)
                and len(r[5]) == _GC_BYTES
                and isinstance(r[6], bytes)
                and len(r[6]) == _HD_BYTES
            ):
                raise MapStoreError(bad, f"inconsistent: node {i} has malformed cell centres")
        pos = np.array([r[0:4] for r in nrows], dtype=np.float64).reshape(-1, 4)
        template_id = np.array([r[4] for r in nrows], dtype=np.int64)
        gc = np.frombuffer(b"".join(r[5] for r in nrows), dtype=_F4).astype(np.float32)
        hd = np.frombuffer(b"".join(r[6] for r in nrows), dtype=_F4).astype(np.float32)
        created_t = np.array([r[7] for r in nrows], dtype=np.float64)
        n_n = len(nrows)
        wrong = np.flatnonzero((template_id < -1) | (template_id >= n_t))
        if wrong.size:
            raise MapStoreError(
                bad,
                f"inconsistent: node {wrong[0]} refers to template {template_id[wrong[0]]}, "
                f"but the map has {n_t} templates",
            )

        erows = conn.execute(
            "SELECT src, dst, dx, dy, dz, bearing FROM edges ORDER BY idx"
        ).fetchall()
        src = np.array([r[0] for r in erows], dtype=np.int64)
        dst = np.array([r[1] for r in erows], dtype=np.int64)
        delta = np.array([r[2:5] for r in erows], dtype=np.float64).reshape(-1, 3)
        bearing = np.array([r[5] for r in erows], dtype=np.float64)
        wrong = np.flatnonzero((src < 0) | (src >= n_n) | (dst < 0) | (dst >= n_n))
        if wrong.size:
            e = int(wrong[0])
            raise MapStoreError(
                bad,
                f"inconsistent: edge {e} ({src[e]} -> {dst[e]}) refers to a missing node; "
                f"the map has {n_n} nodes",
            )
        return MapArrays(
            pos=pos,
            template_id=template_id.astype(np.int32),
            gc_centre=gc.reshape(n_n, 3),
            hd_centre=hd.reshape(n_n, 2),
            created_t=created_t,
            edge_src=src.astype(np.int32),
            edge_dst=dst.astype(np.int32),
            edge_delta=delta,
            edge_bearing=bearing,
            kind=kind,
            data=data if n_t else np.zeros((0, *shape), dtype=np.float32),
            headings=headings,
            tags=tags,
        )

    # ---------------------------------------------------------------- internals

    def _check_open(self) -> None:
        if self._closed:
            raise MapStoreError(self._path, "the store is closed")

    def _live_conn(self) -> sqlite3.Connection:
        """The connection, reconnecting first if a fault made the current one suspect."""
        self._check_open()
        if self._reconnect or self._conn is None:
            self._reopen()
        assert self._conn is not None
        return self._conn

    @staticmethod
    def _read_meta(conn: sqlite3.Connection) -> dict[str, str]:
        return dict(conn.execute("SELECT key, value FROM meta").fetchall())

    @staticmethod
    def _check_next(name: str, value: int, expected: int) -> None:
        if operator.index(value) != expected:
            raise ParameterError(
                name, value, f"the next index, {expected} (indices are append-only)"
            )

    @staticmethod
    def _vector(name: str, value: np.ndarray, n: int, dtype: Any) -> np.ndarray:
        arr = np.ascontiguousarray(value, dtype=dtype)
        if arr.shape != (n,):
            raise ParameterError(name, arr.shape, f"shape ({n},)")
        return arr

    def _submit(self) -> None:
        if self._batch_depth == 0 and self.pending:
            self._flush()

    def _flush(self) -> None:
        """Commit every pending row in one transaction, or keep them all and raise."""
        try:
            conn = self._live_conn()
            conn.execute("BEGIN IMMEDIATE")
            try:
                for sql, params in self._pending_inserts:
                    conn.execute(sql, params)
                conn.executemany(
                    "UPDATE nodes SET x = ?, y = ?, z = ?, heading = ? WHERE idx = ?",
                    [(*p, i) for i, p in self._pending_pos.items()],
                )
                conn.executemany(
                    "INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)",
                    list(self._pending_meta.items()),
                )
                conn.execute("COMMIT")
            except BaseException:
                # SQLite may or may not have rolled back by itself after FULL/IOERR.
                if conn.in_transaction:
                    try:
                        conn.execute("ROLLBACK")
                    except sqlite3.Error:
                        self._reconnect = True
                raise
        except (sqlite3.Error, MapStoreError) as exc:
            name = _error_name(exc)
            if name.startswith(_RECONNECT_ERRORS) or isinstance(exc, MapStoreError):
                self._reconnect = True
            if not self._degraded:
                log.error("map store %s: write failed (%s); degraded", self._path, exc)
            self._degraded = True
            raise MapStoreWriteError(
                self._path,
                f"write failed ({name or type(exc).__name__}: {exc}){self._access_hint()}; "
                f"{self.pending} rows kept pending for retry",
            ) from exc
        self._pending_inserts.clear()
        self._pending_pos.clear()
        self._pending_meta.clear()
        if self._degraded:
            log.warning("map store %s: writes succeed again", self._path)
        self._degraded = False

    def _access_hint(self) -> str:
        """Name the files this process cannot write (a -wal/-shm created while the map was
        read-only keeps that mode, so fixing the map's own permissions is not enough)."""
        files = [self._path, Path(f"{self._path}-wal"), Path(f"{self._path}-shm")]
        locked = [f.name for f in files if f.exists() and not os.access(f, os.W_OK)]
        return f" [not writable: {', '.join(locked)}]" if locked else ""

    def _reopen(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None
        self._conn = self._connect_writable(self._path, self._busy_timeout_s)
        self._reconnect = False
