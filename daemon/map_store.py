"""Crash-safe, checksummed SQLite store of the topological map (nodes, edges) and its templates.

The map is written as it grows, one small transaction per call (or per ``batch()``), so that a power
cut or a SIGKILL loses at most the row being written and a restart continues the same map. Every
row carries a CRC-32 of its canonical encoding (``map_rows``); rows that fail it, or the schema's
types, or refer to rows that do not exist, are never used: they are reported, moved to the
``quarantine`` table, and the rest of the map loads without them. Rows that cannot be committed at
shutdown are kept in a journal file (``map_journal``) and replayed by the next open. Everything
that may refuse a file before it is opened read-write, and the schema and its migrations, live in
``map_file``. The schema, the encodings, the durability argument, quarantine, the journal and the
migration rules are in docs/map-store.md.

Frames and units of the arrays ``load`` returns (the same as the core's ``TopoMap`` /
``TemplateStore``); row k of every array is slot k (the k-th object ever written):

* ``pos`` (N, 4) float64: x north [m], y east [m], z down [m] in the local NED map frame, heading
  [rad] clockwise from true north in [0, 2*pi).
* ``template_id`` (N,) int32: index of the node's visual template, or -1 for none.
* ``gc_centre`` (N, 3) float32 and ``hd_centre`` (N, 2) float32: activity-packet centres in cells.
* ``created_t`` (N,) float64: creation time [s] on the caller's clock (NaN if unknown).
* ``edge_src``, ``edge_dst`` (E,) int32 node indices; ``edge_delta`` (E, 3) float64 NED displacement
  [m] from src to dst; ``edge_bearing`` (E,) float64 absolute bearing [rad] from src to dst.
* ``kind`` "scanline" | "patch2d"; ``data`` (T, W) or (T, H, W) float32; ``headings`` (T,) float64
  [rad]; ``tags`` (T,) int64.
* ``node_ok`` (N,), ``edge_ok`` (E,), ``template_ok`` (T,) bool: False for a slot whose row is
  damaged or missing (its values are NaN / -1), and for an intact edge one of whose nodes is.

NaN in a scalar REAL column is stored as SQL NULL (SQLite has no NaN) and read back as NaN; the sign
of -0.0 is not preserved.

Thread safety: one lock serialises all calls, so the supervisor and the core's worker thread may
share a store. Writes block for an fsync (milliseconds); call them off the event loop.
"""

from __future__ import annotations

import json
import logging
import math
import operator
import os
import sqlite3
import stat
import threading
from collections.abc import Iterator, Sequence
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from types import TracebackType
from typing import Any, TypedDict

import numpy as np
from skynav.core.errors import ParameterError

from .map_file import (
    APPLICATION_ID,
    COUNT_KEYS,
    ESSENTIAL_META_KEYS,
    MIGRATIONS,
    RESERVED_META_KEYS,
    SCHEMA_VERSION,
    TABLES,
    TEMPLATE_KINDS,
    MapStoreError,
    MapStoreWriteError,
    ReadOnlyConnection,
    check_header,
    check_regular,
    check_resolved,
    connect_readonly,
    create_map,
    error_name,
    inspect_file,
    put_meta,
    refuse_links,
    side_files,
)
from .map_journal import Journal, JournalError, find_journals, read_journal, write_journal
from .map_rows import (
    EdgeRow,
    MetaRow,
    NodeRow,
    Row,
    RowError,
    TemplateRow,
    canon_real,
    register_sql_functions,
    verified,
)

__all__ = [
    "APPLICATION_ID",
    "EXIT_JOURNALED",
    "EXIT_LOST",
    "default_spill_dirs",
    "MIGRATIONS",
    "SCHEMA_VERSION",
    "CloseResult",
    "MapArrays",
    "MapDamage",
    "MapStore",
    "MapStoreBacklogError",
    "MapStoreError",
    "MapStoreWriteError",
    "PendingSummary",
]

log = logging.getLogger(__name__)

#: Rows (templates, nodes, edges) that may wait for a failing disk before new ones are refused.
DEFAULT_MAX_PENDING_ROWS = 10_000
#: Exit statuses for a daemon whose map could not take its last rows (sysexits.h meanings):
#: EX_TEMPFAIL, they are kept in a journal and replayed at the next start; EX_IOERR, they are lost.
EXIT_JOURNALED = 75
EXIT_LOST = 74
# Where a journal goes outside systemd (no $RUNTIME_DIRECTORY): a RAM filesystem of this user, which
# a full disk does not affect.
_USER_RUNTIME_NAME = "skynav"
_SHM_DIR = Path("/dev/shm")

# Errors after which the connection itself is suspect (opened read-only, file replaced, I/O
# fault): the next write attempt reconnects instead of reusing it.
_RECONNECT_ERRORS = ("SQLITE_READONLY", "SQLITE_CANTOPEN", "SQLITE_IOERR", "SQLITE_NOTADB")

# BLOB encodings: little-endian IEEE floats, C order, no header (shape from the schema / meta).
_F4 = np.dtype("<f4")

_ROW_TYPES: dict[str, Any] = {"templates": TemplateRow, "nodes": NodeRow, "edges": EdgeRow}


class MapStoreBacklogError(MapStoreWriteError):
    """The row was *not* accepted: ``max_pending_rows`` rows already wait for a failing disk.

    The store's counters did not advance; offer the row again once ``pending`` has drained.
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
    node_ok: np.ndarray
    edge_ok: np.ndarray
    template_ok: np.ndarray


def _ranges(ids: Sequence[int], limit: int = 12) -> str:
    """'3, 7-9, 12' (at most ``limit`` runs, then '...')."""
    runs: list[str] = []
    s = sorted(ids)
    i = 0
    while i < len(s):
        j = i
        while j + 1 < len(s) and s[j + 1] == s[j] + 1:
            j += 1
        runs.append(str(s[i]) if i == j else f"{s[i]}-{s[j]}")
        i = j + 1
    return ", ".join(runs[:limit]) + (", ..." if len(runs) > limit else "")


@dataclass(frozen=True)
class MapDamage:
    """What of the map file cannot be used (slot indices; empty tuples when the map is intact).

    templates, nodes, edges: slots whose row is damaged (checksum, types, impossible values) or
    missing. edges_cut: intact edges dropped because one of their nodes is damaged.
    nodes_untemplated: intact nodes whose template is damaged (loaded with template_id -1).
    meta_keys: free meta keys whose row is damaged (dropped). found_now: damaged rows still in the
    tables when this was assessed (the others were moved to the quarantine table earlier).
    """

    templates: tuple[int, ...] = ()
    nodes: tuple[int, ...] = ()
    edges: tuple[int, ...] = ()
    edges_cut: tuple[int, ...] = ()
    nodes_untemplated: tuple[int, ...] = ()
    meta_keys: tuple[str, ...] = ()
    found_now: int = 0

    def __bool__(self) -> bool:
        return bool(self.n_slots or self.found_now)

    @property
    def n_slots(self) -> int:
        """Damaged or missing rows (templates + nodes + edges + meta keys)."""
        return len(self.templates) + len(self.nodes) + len(self.edges) + len(self.meta_keys)

    def describe(self) -> str:
        """One line, e.g. 'unusable: nodes 17, 40-41 (3); 5 intact edges of those nodes dropped;
        3 rows that fail their checks are moved to the quarantine table'."""
        if not self:
            return "no damage"
        parts = []
        for name, ids in (("templates", self.templates), ("nodes", self.nodes),
                          ("edges", self.edges)):
            if ids:
                parts.append(f"{name} {_ranges(ids)} ({len(ids)})")
        if self.meta_keys:
            parts.append(f"meta keys {', '.join(self.meta_keys)}")
        text = "unusable: " + ("; ".join(parts) if parts else "no slot of the map")
        if self.edges_cut:
            text += f"; {len(self.edges_cut)} intact edges of those nodes dropped"
        if self.nodes_untemplated:
            text += (f"; {len(self.nodes_untemplated)} intact nodes lost their template and can "
                     "no longer be recognised")
        return text


@dataclass(frozen=True)
class PendingSummary:
    """Rows accepted by the store but not in the map file: index ranges per table (first, last
    inclusive; None when there are none), position updates and meta keys."""

    templates: tuple[int, int] | None = None
    nodes: tuple[int, int] | None = None
    edges: tuple[int, int] | None = None
    positions: int = 0
    meta_keys: tuple[str, ...] = ()

    @property
    def n_rows(self) -> int:
        n = sum(r[1] - r[0] + 1 for r in (self.templates, self.nodes, self.edges) if r)
        return n + self.positions + len(self.meta_keys)

    def describe(self) -> str:
        parts = [f"{name} {r[0]}-{r[1]} ({r[1] - r[0] + 1})" if r[0] != r[1] else f"{name} {r[0]}"
                 for name, r in (("templates", self.templates), ("nodes", self.nodes),
                                 ("edges", self.edges)) if r]
        if self.positions:
            parts.append(f"{self.positions} position updates")
        if self.meta_keys:
            parts.append(f"meta {', '.join(self.meta_keys)}")
        return ", ".join(parts) if parts else "nothing"


def _refuse_special_side_files(path: Path) -> None:
    """``<map>-wal`` and ``-shm`` must be regular files when they exist: SQLite would open a FIFO,
    a device or a socket in their place and then block on it, read garbage from it, or silently
    fall back to a read-only map."""
    for side in (Path(f"{path}-wal"), Path(f"{path}-shm")):
        try:
            st = os.lstat(side)
        except FileNotFoundError:
            continue
        if not stat.S_ISREG(st.st_mode):
            kind = ("a FIFO" if stat.S_ISFIFO(st.st_mode) else
                    "a directory" if stat.S_ISDIR(st.st_mode) else
                    "a socket" if stat.S_ISSOCK(st.st_mode) else "a device or special file")
            raise MapStoreError(path, f"{side.name} is {kind}, not a regular file; SQLite's side "
                                      "files must be files: remove it (the map itself is intact)")


def _private_dir(path: Path) -> Path | None:
    """``path`` as a directory only this user can enter: created 0700 if missing; an existing one
    must be a real directory (not a link) owned by this user with no group or other access (a
    directory someone else made in a shared place could be read or swapped under us)."""
    with suppress(FileExistsError, OSError):
        path.mkdir(mode=0o700)
    try:
        st = os.lstat(path)
    except OSError:
        return None
    if not stat.S_ISDIR(st.st_mode) or st.st_uid != os.geteuid() or st.st_mode & 0o077:
        log.warning("map store: not using %r for the shutdown journal (not a private directory "
                    "of this user)", os.fspath(path))
        return None
    return path


def default_spill_dirs(map_dir: Path, environ: os._Environ[str] | dict[str, str] | None = None,
                       shm_dir: Path = _SHM_DIR) -> list[Path]:
    """Where ``close`` keeps rows a full disk refused, in order: the unit's runtime directories
    (``$RUNTIME_DIRECTORY``, RAM under systemd); outside systemd ``$XDG_RUNTIME_DIR/skynav``, or
    else ``/dev/shm/skynav-<uid>`` (both RAM, private to this user); then the map's directory. A
    RAM directory survives a restart of the process, not a reboot: the next start replays it."""
    env = os.environ if environ is None else environ
    runtime = [Path(p) for p in env.get("RUNTIME_DIRECTORY", "").split(":") if p]
    if not runtime:
        xdg = env.get("XDG_RUNTIME_DIR", "")
        candidates = ([Path(xdg) / _USER_RUNTIME_NAME] if xdg and Path(xdg).is_dir() else [])
        candidates.append(shm_dir / f"skynav-{os.geteuid()}")
        for c in candidates:
            if c.parent.is_dir() and (d := _private_dir(c)) is not None:
                runtime = [d]
                break
    return [*runtime, map_dir]


@dataclass(frozen=True)
class CloseResult:
    """What ``MapStore.close`` achieved. ``committed``: every row the store accepted is in the map
    file. Otherwise ``unwritten`` says which rows are not, ``error`` why, and ``journal`` where they
    were kept (None: nowhere, they are lost). ``not_offered``: rows the caller still held that
    never reached the store (set by ``MapWriter.close`` when the writer was stalled): lost."""

    path: Path
    committed: bool
    unwritten: PendingSummary = field(default_factory=PendingSummary)
    journal: Path | None = None
    error: str = ""
    not_offered: int = 0

    @property
    def lost(self) -> bool:
        """Rows are neither in the map file nor in a journal."""
        return (not self.committed and self.journal is None) or self.not_offered > 0

    @property
    def exit_code(self) -> int:
        """0; EXIT_JOURNALED (75) when rows wait in a journal; EXIT_LOST (74) when rows are lost."""
        if self.lost:
            return EXIT_LOST
        return 0 if self.committed else EXIT_JOURNALED

    def describe(self) -> str:
        if self.committed and not self.not_offered:
            return f"map {os.fspath(self.path)!r}: everything committed"
        text = f"map {os.fspath(self.path)!r}: "
        if not self.committed:
            where = (f"kept in {os.fspath(self.journal)!r}, replayed at the next start"
                     if self.journal is not None else "LOST (no journal could be written)")
            text += (f"{self.unwritten.n_rows} rows could not be written "
                     f"({self.unwritten.describe()}): {self.error}; {where}")
        if self.not_offered:
            text += ("; " if not self.committed else "") + (
                f"{self.not_offered} rows held only in memory were never written (LOST)")
        return text


def _raw_json(values: Sequence[Any]) -> str:
    """The values of a damaged row as read, for the quarantine table (BLOBs as hex)."""
    return json.dumps([{"hex": v.hex()} if isinstance(v, bytes) else v for v in values])


# --------------------------------------------------------------------------------------------
# Reading and verifying the rows


@dataclass(frozen=True, slots=True)
class _Damaged:
    """A row that must not be used: where it is (table, rowid) and why."""

    table: str
    rowid: int
    problem: str
    raw: str


@dataclass
class _Verified:
    """The committed rows that pass every check, by slot, and the rows that do not."""

    counts: dict[str, int]
    rows: dict[str, dict[int, Any]]
    meta: dict[str, str]
    damaged: list[_Damaged]
    bad_meta_keys: list[str]


def _template_format(meta: dict[str, str]) -> tuple[str | None, tuple[int, ...] | None]:
    kind = meta.get("template_kind")
    text = meta.get("template_shape")
    shape = tuple(int(s) for s in text.split(",")) if text else None
    return kind, shape


# --------------------------------------------------------------------------------------------


class MapStore:
    """The on-disk topological map of one vehicle. Create with ``MapStore.open``."""

    def __init__(
        self,
        path: Path,
        vehicle: str,
        conn: sqlite3.Connection,
        busy_timeout_s: float,
        spill_dirs: Sequence[Path],
        max_pending_rows: int,
    ) -> None:
        """Private: use ``MapStore.open``."""
        self._path = path
        self._vehicle = vehicle
        self._conn: sqlite3.Connection | None = conn  # None while disconnected after a fault
        self._closed = False
        self._close_result: CloseResult | None = None
        self._busy_timeout_s = busy_timeout_s
        self._spill_dirs = tuple(spill_dirs)
        self._max_pending_rows = max_pending_rows
        self._lock = threading.RLock()
        self._batch_depth = 0
        self._unbounded = 0  # open batch(bounded=False) blocks
        self._reconnect = False
        self._degraded = False
        self._last_error = ""
        # Pending writes, applied in this order in one transaction: damaged rows moved to the
        # quarantine table, inserts (in call order), the latest position of each moved node, meta.
        # Coalescing positions keeps their queue bounded by the map size; inserts are bounded by
        # max_pending_rows (MapStoreBacklogError beyond).
        self._pending_quarantine: dict[tuple[str, int], _Damaged] = {}
        self._pending_rows: list[Row] = []
        self._pending_pos: dict[int, tuple[float | None, ...]] = {}
        self._pending_meta: dict[str, str] = {}
        self._journals: list[Path] = []  # journals whose rows are pending: removed once committed
        self._damage = MapDamage()
        self._seen_damage: set[tuple[str, int]] = set()
        self._unusable: dict[str, frozenset[int]] = {t: frozenset() for t in TABLES}
        self._counters = {"commits": 0, "write_failures": 0, "rows_committed": 0,
                          "backlog_refusals": 0, "journal_rows_replayed": 0}
        self._map_id = ""
        self._committed = dict.fromkeys(TABLES, 0)
        self._n = dict.fromkeys(TABLES, 0)
        self._template_kind: str | None = None
        self._template_shape: tuple[int, ...] | None = None
        self._open_scan: tuple[_Verified, int] | None = None

    # ---------------------------------------------------------------- opening and closing

    @classmethod
    def open(
        cls,
        path: os.PathLike[str] | str,
        *,
        vehicle: str,
        create: bool = True,
        busy_timeout_s: float = 2.0,
        spill_dirs: Sequence[os.PathLike[str] | str] | None = None,
        max_pending_rows: int = DEFAULT_MAX_PENDING_ROWS,
    ) -> MapStore:
        """Open (or create) the map of ``vehicle`` at ``path``.

        Parameters
        ----------
        path : the SQLite file; its directory must exist. ``<path>-wal``/``-shm`` live beside it.
            It must not be a symbolic link nor have other hard links (directories may be links).
        vehicle : vehicle name recorded at creation; opening another vehicle's map is an error.
        create : create an empty map if ``path`` does not exist (otherwise an error).
        busy_timeout_s : how long [s] a write waits for a lock held by another connection
            (e.g. an operator's sqlite3 shell) before failing with MapStoreWriteError.
        spill_dirs : where ``close`` may keep rows it cannot commit (the first directory that
            takes the journal), and where ``open`` looks for journals to replay. Default: the
            map's own directory. Put a directory on another filesystem first (the daemon uses its
            runtime directory), so that a full disk does not also refuse the journal.
        max_pending_rows : inserts that may wait for a failing disk; beyond, while the store is
            degraded, new rows are refused with MapStoreBacklogError (the caller keeps them and
            offers them again).

        Damaged rows do not refuse the map: they are reported (``damage``, one log line) and moved
        to the quarantine table, and the map loads without them.

        Raises
        ------
        MapStoreError : missing, not SQLite, truncated, corrupt, foreign, other vehicle's, newer
            schema, a link, or a failed migration. The file is not modified in any of these cases.
        MapStoreWriteError : a new map cannot be created (read-only or full filesystem).
        """
        if not isinstance(vehicle, str) or not vehicle:
            raise ParameterError("vehicle", vehicle, "a non-empty string")
        if not busy_timeout_s >= 0.0:
            raise ParameterError("busy_timeout_s", busy_timeout_s, ">= 0 seconds")
        if isinstance(max_pending_rows, bool) or not isinstance(max_pending_rows, int) \
                or max_pending_rows < 1:
            raise ParameterError("max_pending_rows", max_pending_rows, "an integer >= 1")
        p = Path(path)
        spill = [Path(d) for d in spill_dirs] if spill_dirs is not None else [p.parent]
        if not p.parent.is_dir():
            raise MapStoreError(p, f"directory {os.fspath(p.parent)!r} does not exist")
        refuse_links(p)
        _refuse_special_side_files(p)
        if not p.exists():
            if not create:
                raise MapStoreError(p, "does not exist (and create=False)")
            create_map(p, vehicle)
        check_regular(p)
        check_header(p)
        found = inspect_file(p, vehicle)
        conn = cls._connect_writable(p, busy_timeout_s)
        try:
            if found.version < SCHEMA_VERSION:
                cls._migrate(p, conn, found.version)
            store = cls(p, vehicle, conn, busy_timeout_s, spill, max_pending_rows)
            store._start()
            return store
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
            check_resolved(conn, path)
            # synchronous=FULL: in WAL mode the WAL is fsynced at every commit, so a committed
            # row survives a power cut (NORMAL only survives a process crash: commits since the
            # last checkpoint may be rolled back by a power loss).
            conn.execute("PRAGMA synchronous=FULL")
            conn.execute(f"PRAGMA busy_timeout={int(busy_timeout_s * 1000)}")
            mode = conn.execute("PRAGMA journal_mode=WAL").fetchone()[0]
            if str(mode).lower() != "wal":
                log.warning("map store %s: journal mode is %s, not wal", path, mode)
            conn.execute("PRAGMA journal_size_limit=4194304")  # keep a reused WAL <= 4 MiB
            register_sql_functions(conn)
            return conn
        except sqlite3.OperationalError as exc:
            if conn is not None:
                conn.close()
            log.warning("map store %s: cannot open read-write (%s); read-only", path, exc)
            try:
                conn = connect_readonly(path)
            except sqlite3.Error as exc2:
                raise MapStoreError(path, f"cannot be opened: {exc2}") from exc2
            register_sql_functions(conn)
            return conn
        except BaseException:
            if conn is not None:
                conn.close()
            raise

    @staticmethod
    def _migrate(path: Path, conn: sqlite3.Connection, version: int) -> None:
        """Apply MIGRATIONS[version-1:] and bump the version, all in one transaction."""
        try:
            conn.execute("BEGIN IMMEDIATE")
            try:
                for k in range(version, SCHEMA_VERSION):
                    MIGRATIONS[k - 1](conn)
                conn.execute(f"PRAGMA user_version={SCHEMA_VERSION}")
                put_meta(conn, "schema_version", str(SCHEMA_VERSION))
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

    def _start(self) -> None:
        """Verify every row, queue the damaged ones for quarantine, replay journals, commit."""
        v = self._read_verified(self._live_conn())
        self._map_id = v.meta["map_id"]
        self._committed = dict(v.counts)
        self._n = dict(v.counts)
        self._template_kind, self._template_shape = _template_format(v.meta)
        if self._n["templates"] and (self._template_kind is None or self._template_shape is None):
            raise MapStoreError(self._path, "corrupt: templates present but their format unknown")
        self._note_damage(v, at_open=True)
        self._replay_journals(v)
        journaled = self.pending > 0
        if self._has_pending():
            with suppress(MapStoreWriteError):  # logged by _flush; the store starts degraded
                self._flush()
        if not self._pending_quarantine:
            v.damaged = []  # moved to the quarantine table by the commit above
        # The first load (the daemon's, right after open) takes these rows instead of reading
        # and checking the whole file again, unless a commit added rows meanwhile.
        if not (journaled and not self.pending):
            self._open_scan = (v, self._counters["commits"])

    def close(self, timeout_s: float | None = None) -> CloseResult:
        """Commit what is pending, checkpoint the WAL into the file and close. Never raises.

        Rows that cannot be committed are written to a journal in the first spill directory that
        takes it (replayed by the next ``open``). The result says what is not in the map file and
        where it went; it is also logged (one line). ``timeout_s``: how long to wait for a write
        in progress in another thread (None: as long as it takes); if it does not finish, the
        pending rows are journaled from a copy and the connection is left to the process exit.
        Closing twice returns the first result.
        """
        got = self._lock.acquire(timeout=-1 if timeout_s is None else max(0.0, timeout_s))
        if not got:
            return self._close_while_busy(timeout_s or 0.0)
        try:
            if self._close_result is not None:
                return self._close_result
            error = ""
            if self._has_pending():
                try:
                    self._flush()
                except MapStoreWriteError:
                    error = self._last_error
                except Exception as exc:  # noqa: BLE001 - close must not raise; say what failed
                    error = f"{type(exc).__name__}: {exc}"
            journal = None
            unwritten = self._pending_summary()
            if unwritten.n_rows:
                journal, why = self._spill(self._pending_rows, self._pending_pos,
                                           self._pending_meta)
                if journal is None:
                    error = f"{error}; {why}" if error else why
            self._closed = True
            if self._conn is not None:
                # TRUNCATE folds the WAL into the main file so that the .db alone is complete
                # (copying or inspecting it then needs no side files). Best effort: committed rows
                # are safe in the WAL either way.
                with suppress(sqlite3.Error):
                    self._conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
                with suppress(sqlite3.Error):
                    self._conn.close()
                self._conn = None
            result = CloseResult(self._path, unwritten.n_rows == 0, unwritten, journal, error)
            self._close_result = result
            if not result.committed:
                log.error("map store: %s", result.describe())
            return result
        finally:
            self._lock.release()

    def _close_while_busy(self, waited_s: float) -> CloseResult:
        """A write holds the lock past the timeout (a wedged disk). Journal a copy of the pending
        rows; the journal's replay skips rows the wedged write may still commit."""
        rows, pos, meta = list(self._pending_rows), dict(self._pending_pos), \
            dict(self._pending_meta)
        unwritten = self._pending_summary(rows, pos, meta)
        error = "a write was still in progress" + (f" after {waited_s:.1f} s" if waited_s else "") \
            + " (a stalled disk?)"
        journal = None
        if unwritten.n_rows:
            journal, why = self._spill(rows, pos, meta)
            if journal is None:
                error = f"{error}; {why}"
        result = CloseResult(self._path, unwritten.n_rows == 0, unwritten, journal, error)
        self._closed = True  # later calls are refused; the stalled write finishes on its own
        self._close_result = result
        log.error("map store: %s", result.describe() if not result.committed else error)
        return result

    def __enter__(self) -> MapStore:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()  # logs what it could not write; never raises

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
    def map_id(self) -> str:
        """Random identity given to the map at creation (names its journal)."""
        return self._map_id

    @property
    def n_nodes(self) -> int:
        """Node slots written or pending: the index the next ``add_node`` must use."""
        return self._n["nodes"]

    @property
    def n_edges(self) -> int:
        """Edge slots written or pending: the index the next ``add_edge`` must use."""
        return self._n["edges"]

    @property
    def n_templates(self) -> int:
        """Template slots written or pending: the index the next ``add_template`` must use."""
        return self._n["templates"]

    @property
    def pending(self) -> int:
        """Rows accepted but not yet committed to the file (non-zero after a write error)."""
        return len(self._pending_rows) + len(self._pending_pos) + len(self._pending_meta)

    @property
    def pending_inserts(self) -> int:
        """Templates, nodes and edges waiting (bounded by ``max_pending_rows``)."""
        return len(self._pending_rows)

    @property
    def max_pending_rows(self) -> int:
        return self._max_pending_rows

    @property
    def degraded(self) -> bool:
        """True while the last write attempt failed (Degraded.MAP_STORE)."""
        return self._degraded

    @property
    def last_error(self) -> str:
        """Why the last write failed ("" after a success)."""
        return self._last_error

    @property
    def damage(self) -> MapDamage:
        """What of the file was found unusable by ``open`` or the latest ``load``."""
        return self._damage

    def unusable(self, table: str) -> frozenset[int]:
        """Slots of ``table`` ("templates", "nodes", "edges") that ``load`` marks not ok."""
        return self._unusable[table]

    def stats(self) -> dict[str, int]:
        """Counters for the status message (all ints): commits, write_failures, rows_committed,
        backlog_refusals, journal_rows_replayed, pending_rows, pending_positions,
        damaged_slots."""
        return {
            **self._counters,
            "pending_rows": len(self._pending_rows),
            "pending_positions": len(self._pending_pos),
            "damaged_slots": self._damage.n_slots,
        }

    # ---------------------------------------------------------------- writes

    def add_template(self, idx: int, data_row: np.ndarray, heading: float, tag: int) -> None:
        """Append visual template ``idx`` (== n_templates).

        ``data_row``: (W,) scan-line profile ("scanline") or (H, W) patch ("patch2d"), stored as
        float32; the first template fixes kind and shape for the map. ``heading`` [rad] absolute
        heading at which it was seen (NaN if unknown); ``tag`` an int64 label.
        """
        with self._lock:
            self._check_open()
            self._check_next("idx", idx, self._n["templates"])
            data = np.ascontiguousarray(data_row, dtype=_F4)
            if data.ndim not in (1, 2) or data.size == 0:
                raise ParameterError("data_row", data.shape, "a non-empty (W,) or (H, W) array")
            tag_i = operator.index(tag)
            if not -(2**63) <= tag_i < 2**63:
                raise ParameterError("tag", tag, "an int64")
            if self._template_shape is not None and data.shape != self._template_shape:
                raise ParameterError(
                    "data_row", data.shape, f"shape {self._template_shape} (this map's templates)"
                )
            self._check_backlog()
            if self._template_shape is None:
                self._template_kind = TEMPLATE_KINDS[data.ndim - 1]
                self._template_shape = data.shape
                self._pending_meta["template_kind"] = self._template_kind
                self._pending_meta["template_shape"] = ",".join(str(s) for s in data.shape)
            row = TemplateRow(self._n["templates"], data.tobytes(), canon_real(heading), tag_i)
            self._pending_rows.append(row)
            self._n["templates"] += 1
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
            self._check_next("idx", idx, self._n["nodes"])
            pos = self._vector("pos_row", pos_row, 4, np.float64)
            tid = operator.index(template_id)
            if not -1 <= tid < self._n["templates"]:
                raise ParameterError(
                    "template_id",
                    template_id,
                    f"-1 or an existing template (< {self._n['templates']})",
                )
            gc = self._vector("gc_centre_row", gc_centre_row, 3, _F4)
            hd = self._vector("hd_centre_row", hd_centre_row, 2, _F4)
            self._check_backlog()
            x, y, z, h = (canon_real(v) for v in pos.tolist())
            row = NodeRow(self._n["nodes"], x, y, z, h, tid, gc.tobytes(), hd.tobytes(),
                          canon_real(created_t))
            self._pending_rows.append(row)
            self._n["nodes"] += 1
            self._submit()

    def add_edge(self, idx: int, src: int, dst: int, delta_row: np.ndarray, bearing: float) -> None:
        """Append edge ``idx`` (== n_edges) from node ``src`` to node ``dst`` (both existing).

        ``delta_row`` (3,): NED displacement [m] from src to dst; ``bearing`` [rad] absolute
        bearing from src to dst, clockwise from true north.
        """
        with self._lock:
            self._check_open()
            self._check_next("idx", idx, self._n["edges"])
            ends = []
            for name, value in (("src", src), ("dst", dst)):
                i = operator.index(value)
                if not 0 <= i < self._n["nodes"]:
                    raise ParameterError(
                        name, value, f"an existing node index (< {self._n['nodes']})"
                    )
                ends.append(i)
            delta = self._vector("delta_row", delta_row, 3, np.float64)
            self._check_backlog()
            dx, dy, dz = (canon_real(v) for v in delta.tolist())
            row = EdgeRow(self._n["edges"], ends[0], ends[1], dx, dy, dz, canon_real(bearing))
            self._pending_rows.append(row)
            self._n["edges"] += 1
            self._submit()

    def update_positions(self, ids: Sequence[int] | np.ndarray, pos_rows: np.ndarray) -> None:
        """Overwrite the ``pos`` rows (K, 4) of nodes ``ids`` (K,), e.g. after map relaxation.

        A stored row is rewritten only if it still matches its checksum (checked in the same
        statement); one that does not is left as found and quarantined by the next load.
        """
        with self._lock:
            self._check_open()
            idx = np.asarray(ids)
            if idx.ndim != 1 or (idx.size and idx.dtype.kind not in "iu"):
                raise ParameterError("ids", idx.shape, "a 1-D integer array")
            rows = np.asarray(pos_rows, dtype=np.float64)
            if rows.shape != (idx.size, 4):
                raise ParameterError("pos_rows", rows.shape, f"shape ({idx.size}, 4)")
            if idx.size and not (idx.min() >= 0 and idx.max() < self._n["nodes"]):
                raise ParameterError("ids", "out of range", f"node indices < {self._n['nodes']}")
            for i, row in zip(idx.tolist(), rows.tolist(), strict=True):
                self._pending_pos[int(i)] = tuple(canon_real(v) for v in row)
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
    def batch(self, *, commit: bool = True, bounded: bool = True) -> Iterator[MapStore]:
        """Group several writes into one commit (one fsync); nests. A crash inside the block
        loses the whole block, never part of it. Raises MapStoreWriteError on exit on failure.
        If the block raises, its rows stay pending and go out with the next write.
        ``commit=False`` (outermost block): only queue the rows, e.g. while the disk is known to
        be failing and the next retry is not yet due. ``bounded=False``: accept every row even
        past ``max_pending_rows`` (the last write before closing, which journals what fails)."""
        with self._lock:
            self._check_open()
            self._batch_depth += 1
            self._unbounded += not bounded
            try:
                yield self
            finally:
                self._batch_depth -= 1
                self._unbounded -= not bounded
            if self._batch_depth == 0 and commit and self._has_pending():
                self._flush()

    def flush(self) -> None:
        """Retry the pending rows now (e.g. periodically while degraded). MapStoreWriteError."""
        with self._lock:
            self._check_open()
            if self._has_pending():
                self._flush()

    # ---------------------------------------------------------------- reads

    def meta(self) -> dict[str, str]:
        """The committed meta table (format, schema_version, vehicle, created_utc, …), without
        rows that fail their checksum."""
        with self._lock:
            return self._read_meta(self._live_conn())[0]

    def load(self, *, committed_only: bool = False) -> MapArrays:
        """The whole map: committed rows that pass every check, plus (unless ``committed_only``)
        the rows accepted but not yet committed, such as a replayed journal's.

        A new map gives empty arrays of the documented dtypes; with no template yet, ``kind``
        is "scanline" and ``data`` has shape (0, 0). Damaged rows are not used: their slots are
        marked not ok (``node_ok``, ``edge_ok``, ``template_ok``), reported in ``damage`` and
        queued for the quarantine table (moved there with the next commit).
        """
        with self._lock:
            conn = self._live_conn()
            v = None
            if self._open_scan is not None:
                scan, commits = self._open_scan
                self._open_scan = None
                v = scan if commits == self._counters["commits"] else None
            if v is None:
                v = self._read_verified(conn)
            self._note_damage(v, at_open=False)
            rows = {t: dict(v.rows[t]) for t in TABLES}
            counts = dict(v.counts)
            pos_updates: dict[int, tuple[float | None, ...]] = {}
            kind, shape = _template_format(v.meta)
            if not committed_only:
                for r in self._pending_rows:
                    rows[r.TABLE][r.idx] = r
                counts = dict(self._n)
                pos_updates = self._pending_pos
                kind, shape = self._template_kind, self._template_shape
            return self._assemble(rows, counts, pos_updates, kind, shape)

    def _assemble(
        self,
        rows: dict[str, dict[int, Any]],
        counts: dict[str, int],
        pos_updates: dict[int, tuple[float | None, ...]],
        kind: str | None,
        shape: tuple[int, ...] | None,
    ) -> MapArrays:
        """Dense arrays over every slot; unusable slots NaN / -1 and marked not ok."""
        kind = kind or TEMPLATE_KINDS[0]
        shape = shape or (0,)
        if kind not in TEMPLATE_KINDS or len(shape) != TEMPLATE_KINDS.index(kind) + 1:
            raise MapStoreError(self._path, f"inconsistent: template kind {kind!r}, shape {shape}")
        n_t, n_n, n_e = counts["templates"], counts["nodes"], counts["edges"]

        data = np.full((n_t, *shape), np.nan, dtype=np.float32) if n_t \
            else np.zeros((0, *shape), dtype=np.float32)
        headings = np.full(n_t, np.nan)
        tags = np.zeros(n_t, dtype=np.int64)
        template_ok = np.zeros(n_t, dtype=bool)
        for i, r in rows["templates"].items():
            data[i] = np.frombuffer(r.data, dtype=_F4).reshape(shape)
            headings[i] = math.nan if r.heading is None else r.heading
            tags[i] = r.tag
            template_ok[i] = True

        def real(v: float | None) -> float:
            return math.nan if v is None else v

        pos = np.full((n_n, 4), np.nan)
        template_id = np.full(n_n, -1, dtype=np.int32)
        gc = np.full((n_n, 3), np.nan, dtype=np.float32)
        hd = np.full((n_n, 2), np.nan, dtype=np.float32)
        created_t = np.full(n_n, np.nan)
        node_ok = np.zeros(n_n, dtype=bool)
        for i, r in rows["nodes"].items():
            p = pos_updates.get(i)
            pos[i] = [real(v) for v in (p if p is not None else (r.x, r.y, r.z, r.heading))]
            tid = r.template_id
            template_id[i] = tid if tid < 0 or template_ok[tid] else -1
            gc[i] = np.frombuffer(r.gc_centre, dtype=_F4)
            hd[i] = np.frombuffer(r.hd_centre, dtype=_F4)
            created_t[i] = real(r.created_t)
            node_ok[i] = True

        src = np.full(n_e, -1, dtype=np.int32)
        dst = np.full(n_e, -1, dtype=np.int32)
        delta = np.full((n_e, 3), np.nan)
        bearing = np.full(n_e, np.nan)
        edge_ok = np.zeros(n_e, dtype=bool)
        for j, r in rows["edges"].items():
            if node_ok[r.src] and node_ok[r.dst]:
                src[j], dst[j] = r.src, r.dst
                delta[j] = [real(r.dx), real(r.dy), real(r.dz)]
                bearing[j] = real(r.bearing)
                edge_ok[j] = True
        return MapArrays(
            pos=pos, template_id=template_id, gc_centre=gc, hd_centre=hd, created_t=created_t,
            edge_src=src, edge_dst=dst, edge_delta=delta, edge_bearing=bearing, kind=kind,
            data=data if n_t else np.zeros((0, *shape), dtype=np.float32), headings=headings,
            tags=tags, node_ok=node_ok, edge_ok=edge_ok, template_ok=template_ok,
        )

    # ---------------------------------------------------------------- verification

    def _read_meta(self, conn: sqlite3.Connection) -> tuple[dict[str, str], list[_Damaged]]:
        meta: dict[str, str] = {}
        damaged: list[_Damaged] = []
        for rowid, key, value, crc in conn.execute("SELECT rowid, key, value, crc FROM meta"):
            try:
                row = verified(MetaRow, (key, value), crc)
            except RowError as exc:
                if not isinstance(key, str) or key in ESSENTIAL_META_KEYS:
                    raise MapStoreError(self._path, f"corrupt: meta row {key!r}: {exc}") from None
                damaged.append(_Damaged("meta", rowid, f"meta {key!r}: {exc}",
                                        _raw_json((key, value, crc))))
                continue
            meta[row.key] = row.value
        return meta, damaged

    def _read_verified(self, conn: sqlite3.Connection) -> _Verified:
        """Read every committed row and sort them into usable rows and damaged ones."""
        try:
            meta, damaged = self._read_meta(conn)
            counts = {}
            for table, key in COUNT_KEYS.items():
                text = meta.get(key, "")
                if not text.isdigit():
                    raise MapStoreError(self._path, f"corrupt: meta.{key} is {text!r}")
                counts[table] = int(text)
            kind, shape = _template_format(meta)
            data_bytes = int(np.prod(shape)) * _F4.itemsize if shape else None
            rows: dict[str, dict[int, Any]] = {t: {} for t in TABLES}
            for table in TABLES:
                row_type = _ROW_TYPES[table]
                decode = (lambda v: TemplateRow.from_values(v, data_bytes)) \
                    if table == "templates" else row_type.from_values
                good = rows[table]
                cols = ", ".join(row_type.COLUMNS)
                for values in conn.execute(f"SELECT {cols}, crc FROM {table}"):
                    try:
                        row = decode(values[:-1])
                        crc = values[-1]
                        if type(crc) is not int or row.crc() != crc:
                            verified(row_type, values[:-1], crc)  # raises, saying why
                        self._check_references(row, counts)
                    except RowError as exc:
                        damaged.append(_Damaged(table, int(values[0]), f"{table[:-1]} "
                                                f"{values[0]}: {exc}", _raw_json(values)))
                        continue
                    good[row.idx] = row
        except sqlite3.DatabaseError as exc:
            raise MapStoreError(self._path, f"corrupt: {exc}") from exc
        bad_meta = [json.loads(d.raw)[0] for d in damaged if d.table == "meta"]
        return _Verified(counts, rows, meta, damaged, [str(k) for k in bad_meta])

    @staticmethod
    def _check_references(row: Any, counts: dict[str, int]) -> None:
        """A row that passes its checksum must also fit the map (only a foreign writer or a
        programming error could break this, but a map is never loaded inconsistent)."""
        table = row.TABLE
        if not 0 <= row.idx < counts[table]:
            raise RowError(f"index {row.idx} beyond the map's {counts[table]} {table}")
        if table == "nodes" and not -1 <= row.template_id < counts["templates"]:
            raise RowError(f"refers to template {row.template_id}, but the map has "
                           f"{counts['templates']} templates")
        if table == "edges":
            n = counts["nodes"]
            if not (0 <= row.src < n and 0 <= row.dst < n):
                raise RowError(f"({row.src} -> {row.dst}) refers to a missing node; the map "
                               f"has {n} nodes")

    def _note_damage(self, v: _Verified, *, at_open: bool) -> None:
        """Record what is unusable, queue damaged rows for quarantine, log new findings."""
        new = [d for d in v.damaged if (d.table, d.rowid) not in self._seen_damage]
        for d in v.damaged:
            self._pending_quarantine[(d.table, d.rowid)] = d
            self._seen_damage.add((d.table, d.rowid))
        # pending rows fill slots beyond the committed counts: they are never damaged
        bad = {t: sorted(set(range(v.counts[t])) - v.rows[t].keys()) for t in TABLES}
        bad_nodes, bad_templates = set(bad["nodes"]), set(bad["templates"])
        cut = sorted(j for j, r in v.rows["edges"].items()
                     if r.src in bad_nodes or r.dst in bad_nodes)
        untemplated = sorted(i for i, r in v.rows["nodes"].items()
                             if r.template_id in bad_templates)
        damage = MapDamage(
            templates=tuple(bad["templates"]), nodes=tuple(bad["nodes"]), edges=tuple(bad["edges"]),
            edges_cut=tuple(cut), nodes_untemplated=tuple(untemplated),
            meta_keys=tuple(v.bad_meta_keys), found_now=len(v.damaged),
        )
        self._unusable = {
            "templates": frozenset(bad["templates"]),
            "nodes": frozenset(bad["nodes"]),
            "edges": frozenset(bad["edges"]) | frozenset(cut),
        }
        self._damage = damage
        if damage and (at_open or new):
            detail = "; ".join(d.problem for d in new[:3]) + ("; ..." if len(new) > 3 else "")
            log.error(
                "map store %s: %s. %s", self._path, damage.describe(),
                f"{len(new)} damaged rows are moved to its quarantine table ({detail})" if new
                else "Their rows were quarantined earlier.",
            )

    # ---------------------------------------------------------------- journals

    def _replay_journals(self, v: _Verified) -> None:
        """Queue the rows of this map's journals (written by a close that could not commit)."""
        found = find_journals(self._spill_dirs, self._map_id)
        journals = []
        for path in found:
            try:
                journals.append(read_journal(path))
            except JournalError as exc:
                self._reject_journal(path, str(exc))
        for j in sorted(journals, key=lambda j: j.written_utc):
            if v.meta.get("journal_applied") == str(j.crc):
                log.info("map store %s: journal %s was applied already; removed", self._path,
                         j.path)
                with suppress(OSError):
                    j.path.unlink()
                continue
            try:
                rows = self._journal_rows(j, v)
            except JournalError as exc:
                self._reject_journal(j.path, f"{os.fspath(j.path)}: {exc}")
                continue
            self._pending_rows.extend(rows)
            for r in rows:
                self._n[r.TABLE] += 1
            for i, p in j.positions.items():
                if 0 <= i < self._n["nodes"] and i not in self._unusable["nodes"]:
                    self._pending_pos[i] = p
            self._pending_meta.update(j.meta)
            self._pending_meta["journal_applied"] = str(j.crc)  # committed with the rows
            self._journals.append(j.path)
            self._counters["journal_rows_replayed"] += len(rows)
            log.warning(
                "map store %s: replaying %d rows kept in %s at %s (%d already in the map)",
                self._path, len(rows), j.path, j.written_utc, len(j.rows) - len(rows),
            )

    def _journal_rows(self, j: Journal, v: _Verified) -> list[Row]:
        """The journal's rows that the map does not have yet, checked to continue it exactly."""
        if j.vehicle != self._vehicle:
            raise JournalError(f"belongs to vehicle {j.vehicle!r}")
        for key, value in j.meta.items():
            if key == "journal_applied":
                continue  # a replay that was itself journaled: superseded by this journal
            if key in ("template_kind", "template_shape"):
                have = self._template_kind if key == "template_kind" else (
                    ",".join(map(str, self._template_shape)) if self._template_shape else None)
                if have is not None and have != value:
                    raise JournalError(f"meta {key} {value!r} but the map has {have!r}")
            elif key in RESERVED_META_KEYS:
                raise JournalError(f"sets the store's own meta key {key!r}")
        kind = self._template_kind or j.meta.get("template_kind")
        shape_txt = j.meta.get("template_shape")
        shape = self._template_shape or (
            tuple(int(s) for s in shape_txt.split(",")) if shape_txt else None)
        nbytes = int(np.prod(shape)) * _F4.itemsize if shape else None
        n = dict(self._n)
        pending = {(r.TABLE, r.idx): r for r in self._pending_rows}
        new: list[Row] = []
        for r in j.rows:
            t = r.TABLE
            if r.idx < n[t]:
                have = v.rows[t].get(r.idx) or pending.get((t, r.idx))
                if have is not None and have != r:
                    raise JournalError(f"{t[:-1]} {r.idx} differs from the one in the map")
                continue  # committed after all (or unusable in the file): nothing to add
            if r.idx != n[t]:
                raise JournalError(f"{t[:-1]} {r.idx} does not continue the map ({n[t]} {t})")
            if isinstance(r, TemplateRow) and nbytes is not None and len(r.data) != nbytes:
                raise JournalError(f"template {r.idx} is not {nbytes} bytes")
            if isinstance(r, NodeRow) and not -1 <= r.template_id < n["templates"]:
                raise JournalError(f"node {r.idx} refers to template {r.template_id}")
            if isinstance(r, EdgeRow) and not (0 <= r.src < n["nodes"] and 0 <= r.dst < n["nodes"]):
                raise JournalError(f"edge {r.idx} refers to a missing node")
            n[t] += 1
            new.append(r)
        if any(isinstance(r, TemplateRow) for r in new) and self._template_shape is None:
            if kind not in TEMPLATE_KINDS or shape is None:
                raise JournalError("templates without their kind and shape")
            self._template_kind, self._template_shape = kind, shape
        return new

    def _reject_journal(self, path: Path, why: str) -> None:
        """Move a journal that cannot be applied aside (kept for the operator, not retried)."""
        aside = path.with_name(f"{path.name}.rejected")
        try:
            os.replace(path, aside)
            where = f"moved to {os.fspath(aside)!r}"
        except OSError as exc:
            where = f"left in place ({exc})"
        log.error("map store %s: journal not applied: %s; %s", self._path, why, where)

    def _spill(
        self,
        rows: list[Row],
        pos: dict[int, tuple[float | None, ...]],
        meta: dict[str, str],
    ) -> tuple[Path | None, str]:
        """Write the pending rows to the first spill directory that takes them."""
        errors = []
        for d in self._spill_dirs:
            try:
                written = write_journal(
                    d, map_id=self._map_id, vehicle=self._vehicle, map_path=self._path,
                    committed=self._committed, rows=rows,
                    positions={i: (p[0], p[1], p[2], p[3]) for i, p in pos.items()}, meta=meta,
                )
            except JournalError as exc:
                errors.append(str(exc))
                continue
            for old in find_journals(self._spill_dirs, self._map_id):  # superseded copies
                if old != written:
                    with suppress(OSError):
                        old.unlink()
            return written, ""
        if not self._spill_dirs:
            return None, "no spill directory is configured"
        return None, "; ".join(errors)

    # ---------------------------------------------------------------- internals

    def _check_open(self) -> None:
        if self._closed:
            raise MapStoreError(self._path, "the store is closed")

    def _live_conn(self, *, write: bool = False) -> sqlite3.Connection:
        """The connection, reconnecting first if a fault made the current one suspect (or, for a
        write, if it is a read-only fallback)."""
        self._check_open()
        if self._reconnect or self._conn is None or (
                write and isinstance(self._conn, ReadOnlyConnection)):
            self._reopen()
        assert self._conn is not None
        return self._conn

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

    def _check_backlog(self) -> None:
        """Refuse a row while the disk fails and the queue is full (rows queued inside a batch on
        a healthy store are transient and not limited)."""
        if self._degraded and not self._unbounded \
                and len(self._pending_rows) >= self._max_pending_rows:
            self._counters["backlog_refusals"] += 1
            raise MapStoreBacklogError(
                self._path,
                f"{len(self._pending_rows)} rows already wait for the disk "
                f"({self._last_error or 'writes failing'}); row not accepted",
            )

    def _has_pending(self) -> bool:
        return bool(self.pending or self._pending_quarantine)

    def _submit(self) -> None:
        if self._batch_depth == 0 and self._has_pending():
            self._flush()

    def _pending_summary(
        self,
        rows: list[Row] | None = None,
        pos: dict[int, Any] | None = None,
        meta: dict[str, str] | None = None,
    ) -> PendingSummary:
        rows = self._pending_rows if rows is None else rows
        pos = self._pending_pos if pos is None else pos
        meta = self._pending_meta if meta is None else meta
        span: dict[str, tuple[int, int] | None] = dict.fromkeys(TABLES)
        for r in rows:
            s = span[r.TABLE]
            span[r.TABLE] = (r.idx, r.idx) if s is None else (min(s[0], r.idx), max(s[1], r.idx))
        return PendingSummary(span["templates"], span["nodes"], span["edges"], len(pos),
                              tuple(sorted(meta)))

    def _flush(self) -> None:
        """Commit every pending row in one transaction, or keep them all and raise."""
        failed_moves: list[int] = []
        try:
            conn = self._live_conn(write=True)
            conn.execute("BEGIN IMMEDIATE")
            try:
                failed_moves = self._write_pending(conn)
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
            name = error_name(exc)
            if name.startswith(_RECONNECT_ERRORS) or isinstance(exc, MapStoreError):
                self._reconnect = True
            if not self._degraded:
                log.error("map store %s: write failed (%s); degraded", self._path, exc)
            self._degraded = True
            self._counters["write_failures"] += 1
            self._last_error = f"{name or type(exc).__name__}: {exc}"
            raise MapStoreWriteError(
                self._path,
                f"write failed ({self._last_error}){self._access_hint()}; "
                f"{self.pending} rows kept pending for retry",
            ) from exc
        n_rows = len(self._pending_rows)
        if self._pending_quarantine:
            log.warning("map store %s: %d damaged rows moved to the quarantine table",
                        self._path, len(self._pending_quarantine))
        self._pending_quarantine.clear()
        self._pending_rows.clear()
        self._pending_pos.clear()
        self._pending_meta.clear()
        self._committed = dict(self._n)
        self._counters["commits"] += 1
        self._counters["rows_committed"] += n_rows
        for j in self._journals:
            with suppress(OSError):
                j.unlink()
        self._journals.clear()
        if failed_moves:
            log.error(
                "map store %s: nodes %s no longer match their checksum in the file; their new "
                "positions were not written and the rows are quarantined at the next load",
                self._path, _ranges(failed_moves),
            )
        if self._degraded:
            log.warning("map store %s: writes succeed again", self._path)
        self._degraded = False
        self._last_error = ""

    def _write_pending(self, conn: sqlite3.Connection) -> list[int]:
        """The statements of one flush (inside its transaction). Returns the nodes whose stored
        row failed its checksum when their position was to be rewritten."""
        now = datetime.now(UTC).isoformat(timespec="seconds")
        for d in self._pending_quarantine.values():
            conn.execute(
                "INSERT INTO quarantine (tbl, idx, problem, found_utc, raw) VALUES (?, ?, ?, ?, ?)",
                (d.table, d.rowid, d.problem, now, d.raw),
            )
            conn.execute(f"DELETE FROM {d.table} WHERE rowid = ?", (d.rowid,))
        for table, row_type in _ROW_TYPES.items():
            rows = [(*r.values(), r.crc()) for r in self._pending_rows if table == r.TABLE]
            if rows:
                cols = ", ".join((*row_type.COLUMNS, "crc"))
                marks = ", ".join("?" * (len(row_type.COLUMNS) + 1))
                conn.executemany(f"INSERT INTO {table} ({cols}) VALUES ({marks})", rows)
        failed: list[int] = []
        skip = self._unusable["nodes"]
        old = "idx, x, y, z, heading, template_id, gc_centre, hd_centre, created_t"
        for i, p in self._pending_pos.items():
            if i in skip:
                continue
            cur = conn.execute(
                "UPDATE nodes SET x = ?1, y = ?2, z = ?3, heading = ?4, crc = skynav_nodes_crc("
                "idx, ?1, ?2, ?3, ?4, template_id, gc_centre, hd_centre, created_t)"
                f" WHERE idx = ?5 AND crc = skynav_nodes_crc({old})",
                (*p, i),
            )
            if cur.rowcount != 1:
                failed.append(i)
        for key, value in self._pending_meta.items():
            put_meta(conn, key, value)
        for table, key in COUNT_KEYS.items():
            if self._n[table] != self._committed[table]:
                put_meta(conn, key, str(self._n[table]))
        return failed

    def _access_hint(self) -> str:
        """Name the files this process cannot write (a -wal/-shm created while the map was
        read-only keeps that mode, so fixing the map's own permissions is not enough)."""
        files = [self._path, *side_files(self._path)]
        locked = [f.name for f in files if f.exists() and not os.access(f, os.W_OK)]
        return f" [not writable: {', '.join(locked)}]" if locked else ""

    def _reopen(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None
        self._conn = self._connect_writable(self._path, self._busy_timeout_s)
        self._reconnect = False
