"""The SQLite map store: exact round trips, crash safety under SIGKILL, rejection of bad files
without touching them, migration, and degraded writes on a full or read-only filesystem.

References are independent of the store's code: the SQLite file-format specification (header
bytes), plain ``sqlite3`` queries, ``struct`` decoding of the documented BLOB layouts, the
definition of a bearing (complex argument), and brute-force loops.
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import sqlite3
import struct
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from map_testing import (
    VEHICLE,
    add_test_node,
    assert_same_map,
    check_nodes,
    expected_row,
    make_valid_map,
    random_map,
    raw_rows,
    ref_crc,
    sha256,
    tiny_tmpfs,
    write_map,
)
from skynav import map_store
from skynav.core.errors import ParameterError
from skynav.map_store import (
    APPLICATION_ID,
    SCHEMA_VERSION,
    MapStore,
    MapStoreError,
    MapStoreWriteError,
)

# ------------------------------------------------------------------------------------ basics


def test_new_map_is_empty_wal_and_tagged(tmp_path: Path) -> None:
    path = tmp_path / "map.db"
    with MapStore.open(path, vehicle=VEHICLE) as s:
        m = s.load()
        assert s.n_nodes == s.n_edges == s.n_templates == s.pending == 0
        assert s.meta()["vehicle"] == VEHICLE
        # An independent connection sees WAL, our application id and the schema version.
        with contextlib.closing(sqlite3.connect(path)) as c:
            assert c.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
            assert c.execute("PRAGMA application_id").fetchone()[0] == APPLICATION_ID
            assert c.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
    expected = {
        "pos": ((0, 4), np.float64),
        "template_id": ((0,), np.int32),
        "gc_centre": ((0, 3), np.float32),
        "hd_centre": ((0, 2), np.float32),
        "created_t": ((0,), np.float64),
        "edge_src": ((0,), np.int32),
        "edge_dst": ((0,), np.int32),
        "edge_delta": ((0, 3), np.float64),
        "edge_bearing": ((0,), np.float64),
        "headings": ((0,), np.float64),
        "tags": ((0,), np.int64),
        "data": ((0, 0), np.float32),
    }
    for key, (shape, dtype) in expected.items():
        assert m[key].shape == shape and m[key].dtype == dtype, key
    assert m["kind"] == "scanline"
    hdr = path.read_bytes()[:100]
    # SQLite file format 1.3: bytes 18/19 are 2 for WAL; 68..71 application id; 60..63 user_version.
    assert hdr[18] == 2 and hdr[19] == 2
    assert struct.unpack(">i", hdr[68:72])[0] == APPLICATION_ID
    assert struct.unpack(">I", hdr[60:64])[0] == SCHEMA_VERSION
    assert sorted(os.listdir(tmp_path)) == ["map.db"]  # close folded and removed the WAL


@pytest.mark.parametrize("kind", ["scanline", "patch2d"])
def test_round_trip_random_arrays_is_exact(tmp_path: Path, kind: str) -> None:
    rng = np.random.default_rng(11 if kind == "scanline" else 12)
    m = random_map(rng, kind)
    path = tmp_path / "map.db"
    with MapStore.open(path, vehicle=VEHICLE) as s:
        with s.batch():
            write_map(s, m)
        # Relaxation moves some nodes twice; the last write of each must win.
        ids1 = np.array([3, 9, 17, 3])
        rows1 = rng.normal(0, 100, (4, 4))
        s.update_positions(ids1, rows1)
        ids2 = np.array([9, 0])
        rows2 = rng.normal(0, 100, (2, 4))
        s.update_positions(ids2, rows2)
        s.set_meta("session_count", "3")
    for ids, rows in ((ids1, rows1), (ids2, rows2)):
        for i, row in zip(ids, rows, strict=True):  # brute-force expected state
            m["pos"][i] = row
    with MapStore.open(path, vehicle=VEHICLE, create=False) as s:
        got = s.load()
        assert s.meta()["session_count"] == "3"
        assert (s.n_nodes, s.n_edges, s.n_templates) == (40, 60, 12)
    assert_same_map(got, m)


def test_blob_and_column_encoding_matches_documentation(tmp_path: Path) -> None:
    """Decode the raw rows with struct, as docs/map-store.md describes them."""
    path = tmp_path / "map.db"
    with MapStore.open(path, vehicle=VEHICLE) as s:
        s.add_template(0, np.array([[1.5, -2.0, 3.25], [0.0, 7.0, -1.0]]), 0.25, -5)
        s.add_node(
            0,
            np.array([10.0, -20.0, 0.5, 1.0]),
            0,
            np.array([1.0, 2.0, 3.5]),
            np.array([4.0, 0.125]),
            12.0,
        )
        s.add_node(1, np.array([11.0, -21.0, 0.5, 1.5]), -1, np.zeros(3), np.zeros(2), math.nan)
        s.add_edge(0, 0, 1, np.array([1.0, -1.0, 0.0]), 7 * math.pi / 4)
    with contextlib.closing(sqlite3.connect(path)) as c:
        meta = dict(c.execute("SELECT key, value FROM meta"))
        assert meta["template_kind"] == "patch2d" and meta["template_shape"] == "2,3"
        data, heading, tag = c.execute("SELECT data, heading, tag FROM templates").fetchone()
        assert struct.unpack("<6f", data) == (1.5, -2.0, 3.25, 0.0, 7.0, -1.0)
        assert (heading, tag) == (0.25, -5)
        rows = c.execute("SELECT * FROM nodes ORDER BY idx").fetchall()
        assert rows[0][:6] == (0, 10.0, -20.0, 0.5, 1.0, 0)
        assert struct.unpack("<3f", rows[0][6]) == (1.0, 2.0, 3.5)
        assert struct.unpack("<2f", rows[0][7]) == (4.0, 0.125)
        assert rows[0][8] == 12.0 and rows[1][8] is None  # NaN is stored as NULL
        assert c.execute("SELECT src, dst, dx, dy, dz, bearing FROM edges").fetchone() == (
            0,
            1,
            1.0,
            -1.0,
            0.0,
            7 * math.pi / 4,
        )
        # Every row's crc is the CRC-32 of the documented canonical encoding (reference:
        # struct + zlib in map_testing, written from docs/map-store.md).
        for table in ("templates", "nodes", "edges", "meta"):
            for *values, crc in c.execute(f"SELECT * FROM {table}"):
                assert crc == ref_crc(table, tuple(values)), (table, values)
        assert rows[1][4] == 1.5 and rows[1][8] is None
        counts = {k: meta[k] for k in ("count_templates", "count_nodes", "count_edges")}
        assert counts == {"count_templates": "1", "count_nodes": "2", "count_edges": "1"}
        assert len(meta["map_id"]) == 16 and int(meta["map_id"], 16) >= 0


def test_wrong_arguments_are_refused_and_write_nothing(tmp_path: Path) -> None:
    path = tmp_path / "map.db"
    with MapStore.open(path, vehicle=VEHICLE) as s:
        s.add_template(0, np.zeros(8), 0.0, 0)
        s.add_node(0, np.zeros(4), 0, np.zeros(3), np.zeros(2), 0.0)
        before = sha256(path), (Path(f"{path}-wal").read_bytes())
        bad_calls = [
            lambda: s.add_template(2, np.zeros(8), 0.0, 0),  # index gap
            lambda: s.add_template(1, np.zeros(9), 0.0, 0),  # another shape
            lambda: s.add_template(1, np.zeros((2, 4)), 0.0, 0),  # another kind
            lambda: s.add_node(0, np.zeros(4), 0, np.zeros(3), np.zeros(2), 0.0),  # duplicate
            lambda: s.add_node(1, np.zeros(4), 1, np.zeros(3), np.zeros(2), 0.0),  # no template 1
            lambda: s.add_node(1, np.zeros(3), 0, np.zeros(3), np.zeros(2), 0.0),  # pos shape
            lambda: s.add_edge(0, 0, 1, np.zeros(3), 0.0),  # node 1 does not exist
            lambda: s.add_edge(0, -1, 0, np.zeros(3), 0.0),
            lambda: s.update_positions([1], np.zeros((1, 4))),
            lambda: s.update_positions([0], np.zeros((2, 4))),
            lambda: s.set_meta("vehicle", "someone-else"),  # owned by the store
        ]
        for call in bad_calls:
            with pytest.raises(ParameterError):
                call()
        assert s.pending == 0 and (s.n_nodes, s.n_edges, s.n_templates) == (1, 0, 1)
        assert (sha256(path), Path(f"{path}-wal").read_bytes()) == before


def test_batch_commits_once_and_atomically(tmp_path: Path) -> None:
    path = tmp_path / "map.db"
    with (
        MapStore.open(path, vehicle=VEHICLE) as s,
        contextlib.closing(sqlite3.connect(path)) as reader,
    ):

        def visible() -> int:
            return reader.execute("SELECT COUNT(*) FROM nodes").fetchone()[0]

        with s.batch():
            s.add_template(0, np.zeros(8), 0.0, 0)
            for i in range(5):
                s.add_node(i, np.full(4, i), 0, np.zeros(3), np.zeros(2), 0.0)
                with s.batch():  # nested: still one commit at the outer exit
                    s.add_edge(i, 0, i, np.zeros(3), 0.0)
            assert visible() == 0 and s.pending == 1 + 5 + 5 + 2  # + template kind, shape
        assert visible() == 5 and s.pending == 0


def test_rows_a_foreign_tool_wrote_are_never_used(tmp_path: Path) -> None:
    """Rows without a checksum, or with a valid one but impossible references, are reported,
    left out of the arrays and moved to the quarantine table; the map stays writable."""
    path = tmp_path / "map.db"
    with MapStore.open(path, vehicle=VEHICLE) as s:
        s.add_template(0, np.zeros(8), 0.0, 0)
        for i in range(3):
            s.add_node(i, np.full(4, float(i)), 0, np.zeros(3), np.zeros(2), 0.0)
        s.add_edge(0, 0, 1, np.ones(3), 0.5)
    bad_edge = (1, 0, 5, 0.0, 0.0, 0.0, 0.0)  # node 5 does not exist; its checksum is right
    with contextlib.closing(sqlite3.connect(path)) as c:  # damage done by a foreign tool
        c.execute("INSERT INTO edges VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                  (*bad_edge, ref_crc("edges", bad_edge)))
        c.execute("UPDATE meta SET value = '2', crc = ? WHERE key = 'count_edges'",
                  (ref_crc("meta", ("count_edges", "2")),))
        c.execute("UPDATE nodes SET x = 99.0 WHERE idx = 2")  # checksum not updated
        c.commit()
    with MapStore.open(path, vehicle=VEHICLE) as s:
        m = s.load()
        d = s.damage
        assert d.nodes == (2,) and d.edges == (1,) and d.templates == ()
        assert "nodes 2 (1)" in d.describe() and "edges 1 (1)" in d.describe()
        assert m["node_ok"].tolist() == [True, True, False]
        assert m["edge_ok"].tolist() == [True, False]
        assert np.isnan(m["pos"][2]).all() and m["template_id"][2] == -1
        assert (m["edge_src"][1], m["edge_dst"][1]) == (-1, -1)
        np.testing.assert_array_equal(m["pos"][:2], [[0.0] * 4, [1.0] * 4])
        s.add_node(3, np.full(4, 3.0), 0, np.zeros(3), np.zeros(2), 0.0)  # slots continue
    quarantined = raw_rows(path, "quarantine")
    assert sorted((q[1], q[2]) for q in quarantined) == [("edges", 1), ("nodes", 2)]
    problems = " ".join(q[3] for q in quarantined)
    assert "refers to a missing node" in problems and "checksum mismatch" in problems
    assert [r[0] for r in raw_rows(path, "nodes")] == [0, 1, 3]  # the damaged row moved out
    with MapStore.open(path, vehicle=VEHICLE) as s:  # reported again, not found again
        m = s.load()
        assert s.damage.nodes == (2,) and s.damage.found_now == 0
        assert m["node_ok"].tolist() == [True, True, False, True]


# ------------------------------------------------------------------------------------ SIGKILL

CHILD = r"""
import math, sys
import numpy as np
from skynav.map_store import MapStore

def row(i):
    return np.array([float(i), -2.0 * i, 0.5 * i, (0.01 * i) % (2 * math.pi)])

with MapStore.open(sys.argv[1], vehicle=sys.argv[2]) as s:
    if s.n_templates == 0:
        s.add_template(0, np.arange(32, dtype=np.float32), 0.0, 0)
    i = s.n_nodes
    while True:
        s.add_node(i, row(i), 0, np.array([i % 36, 1, 2]), np.array([i % 36, 0]), float(i))
        print(i, flush=True)
        if i > 0:
            s.add_edge(s.n_edges, i - 1, i, row(i)[:3] - row(i - 1)[:3], 1.0)
        i += 1
"""





def test_sigkill_loses_nothing_that_was_reported(tmp_path: Path) -> None:
    path = tmp_path / "map.db"
    rng = np.random.default_rng()
    seed = int(rng.integers(1 << 31))
    rng = np.random.default_rng(seed)
    n = 0
    for _session in range(3):
        printed: list[int] = []
        proc = subprocess.Popen(
            [sys.executable, "-c", CHILD, str(path), VEHICLE],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            want = int(rng.integers(5, 60))
            got = 0
            while got < want:
                line = proc.stdout.readline()
                assert line, f"child died: {proc.stderr.read()}"
                printed.append(int(line))
                got += 1
            time.sleep(float(rng.uniform(0.0, 0.01)))  # land the kill at a random point
            proc.send_signal(signal.SIGKILL)
            out, _ = proc.communicate(timeout=10)
            printed.extend(int(x) for x in out.split())  # printed before the kill landed
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        assert proc.returncode == -signal.SIGKILL
        with contextlib.closing(sqlite3.connect(f"file:{path}?mode=ro", uri=True)) as c:
            assert c.execute("PRAGMA quick_check").fetchall() == [("ok",)]
        with MapStore.open(path, vehicle=VEHICLE) as s:
            m = s.load()
        # The child continues from the nodes in the file; every id it reported must be there.
        assert printed == list(range(n, n + len(printed))), f"seed {seed}"
        reported = n + len(printed)
        n = len(m["pos"])
        assert n >= reported, f"seed {seed}: {reported} nodes reported, file has {n}"
        for i in range(n):  # brute force: every node is exactly what the child wrote
            np.testing.assert_array_equal(m["pos"][i], expected_row(i))
            assert m["created_t"][i] == float(i)
        for src, dst in zip(m["edge_src"], m["edge_dst"], strict=True):
            assert 0 <= src < n and dst == src + 1
    with MapStore.open(path, vehicle=VEHICLE) as s:  # the map continues after the crashes
        k = s.n_nodes
        s.add_node(k, expected_row(k), 0, np.zeros(3), np.zeros(2), float(k))
        s.add_edge(s.n_edges, k - 1, k, np.zeros(3), 0.0)
    with MapStore.open(path, vehicle=VEHICLE) as s:
        m = s.load()
        assert len(m["pos"]) == k + 1 and m["edge_dst"][-1] == k


# ------------------------------------------------------------------------------------ bad files


def _sqlite_file(path: Path, app_id: int, user_version: int, ddl: list[str]) -> None:
    with contextlib.closing(sqlite3.connect(path)) as c:
        c.execute(f"PRAGMA application_id = {app_id}")
        c.execute(f"PRAGMA user_version = {user_version}")
        for stmt in ddl:
            c.execute(stmt)
        c.commit()


def _make_bad(kind: str, path: Path) -> None:
    if kind == "empty":
        path.write_bytes(b"")
    elif kind == "text":
        path.write_text("skynav map\n" * 500)
    elif kind == "random":
        path.write_bytes(np.random.default_rng(1).bytes(16384))
    elif kind == "foreign":
        _sqlite_file(
            path,
            0,
            0,
            [
                "CREATE TABLE users (id INTEGER PRIMARY KEY, name TEXT)",
                "INSERT INTO users VALUES (1, 'x')",
            ],
        )
    elif kind == "other_app_id":
        _sqlite_file(path, 0x0F055112, 7, ["CREATE TABLE nodes (idx INTEGER)"])
    elif kind == "our_id_wrong_columns":
        _sqlite_file(path, APPLICATION_ID, SCHEMA_VERSION, ["CREATE TABLE meta (k, v)"])
    elif kind == "our_id_missing_tables":
        _sqlite_file(
            path,
            APPLICATION_ID,
            SCHEMA_VERSION,
            ["CREATE TABLE meta (key TEXT PRIMARY KEY NOT NULL, value TEXT NOT NULL, crc INTEGER)"],
        )
    elif kind.startswith("truncated"):
        make_valid_map(path)
        data = path.read_bytes()
        path.write_bytes(data[:60] if kind == "truncated_header" else data[: len(data) // 2])
    elif kind == "corrupt_page":
        make_valid_map(path)
        with contextlib.closing(sqlite3.connect(f"file:{path}?mode=ro", uri=True)) as c:
            root = c.execute("SELECT rootpage FROM sqlite_schema WHERE name = 'nodes'").fetchone()
            page_size = c.execute("PRAGMA page_size").fetchone()[0]
        raw = bytearray(path.read_bytes())
        off = (root[0] - 1) * page_size
        raw[off : off + 12] = b"\xff" * 12  # an impossible b-tree page header
        path.write_bytes(bytes(raw))
    elif kind == "newer":
        make_valid_map(path)
        with contextlib.closing(sqlite3.connect(path)) as c:
            c.execute(f"PRAGMA user_version = {SCHEMA_VERSION + 1}")
            c.execute(
                "UPDATE meta SET value = ? WHERE key = 'schema_version'", (str(SCHEMA_VERSION + 1),)
            )
            c.commit()
    elif kind == "other_vehicle":
        make_valid_map(path)
        # opened below as "rover-8"
    else:
        raise AssertionError(kind)


@pytest.mark.parametrize(
    ("kind", "message"),
    [
        ("empty", "empty"),
        ("text", "not an SQLite database"),
        ("random", "not an SQLite database"),
        ("foreign", "another application"),
        ("other_app_id", "another application"),
        ("our_id_wrong_columns", "not a skynav map or damaged: table 'meta' has columns"),
        ("our_id_missing_tables", "not a skynav map: table 'templates' is missing"),
        ("truncated_half", "truncated"),
        ("truncated_header", "truncated"),
        ("corrupt_page", "corrupt"),
        ("newer", "newer skynav"),
        ("other_vehicle", "belongs to vehicle 'rover-7'"),
    ],
)
def test_bad_files_are_rejected_and_left_byte_identical(
    tmp_path: Path, kind: str, message: str
) -> None:
    path = tmp_path / "map.db"
    _make_bad(kind, path)
    digest, listing = sha256(path), sorted(os.listdir(tmp_path))
    vehicle = "rover-8" if kind == "other_vehicle" else VEHICLE
    for create in (True, False):
        with pytest.raises(MapStoreError, match=message) as err:
            MapStore.open(path, vehicle=vehicle, create=create)
        assert "map.db" in str(err.value)
        assert not isinstance(err.value, MapStoreWriteError)
    assert sha256(path) == digest
    assert sorted(os.listdir(tmp_path)) == listing  # no side files left behind either


def test_missing_file_without_create(tmp_path: Path) -> None:
    with pytest.raises(MapStoreError, match="does not exist"):
        MapStore.open(tmp_path / "none.db", vehicle=VEHICLE, create=False)
    assert os.listdir(tmp_path) == []


def test_closed_store_refuses_calls(tmp_path: Path) -> None:
    s = MapStore.open(tmp_path / "map.db", vehicle=VEHICLE)
    s.close()
    s.close()  # idempotent
    with pytest.raises(MapStoreError, match="closed"):
        s.add_template(0, np.zeros(4), 0.0, 0)
    with pytest.raises(MapStoreError, match="closed"):
        s.load()


# ------------------------------------------------------------------------------------ migration

V1_DDL = [  # the pre-release layout, written by hand: no created_t, no bearing
    "CREATE TABLE meta (key TEXT PRIMARY KEY NOT NULL, value TEXT NOT NULL)",
    "CREATE TABLE templates (idx INTEGER PRIMARY KEY, data BLOB NOT NULL, heading REAL,"
    " tag INTEGER NOT NULL)",
    "CREATE TABLE nodes (idx INTEGER PRIMARY KEY, x REAL, y REAL, z REAL, heading REAL,"
    " template_id INTEGER NOT NULL, gc_centre BLOB NOT NULL, hd_centre BLOB NOT NULL)",
    "CREATE TABLE edges (idx INTEGER PRIMARY KEY, src INTEGER NOT NULL, dst INTEGER NOT NULL,"
    " dx REAL, dy REAL, dz REAL)",
]
V1_EDGES = [(1.0, 0.0), (0.0, 2.0), (-3.0, 0.0), (0.0, -1.0), (-1.0, -1.0), (4.0, 3.0)]


def make_v1_file(path: Path) -> None:
    with contextlib.closing(sqlite3.connect(path)) as c:
        c.execute("PRAGMA journal_mode = WAL")
        c.execute(f"PRAGMA application_id = {APPLICATION_ID}")
        c.execute("PRAGMA user_version = 1")
        for stmt in V1_DDL:
            c.execute(stmt)
        c.executemany(
            "INSERT INTO meta VALUES (?, ?)",
            [
                ("format", "skynav-map"),
                ("schema_version", "1"),
                ("vehicle", VEHICLE),
                ("created_utc", "2024-05-01T10:00:00+00:00"),
                ("template_kind", "scanline"),
                ("template_shape", "4"),
            ],
        )
        c.execute("INSERT INTO templates VALUES (0, ?, 0.5, 9)", (struct.pack("<4f", 1, 2, 3, 4),))
        for i in range(len(V1_EDGES) + 1):
            c.execute(
                "INSERT INTO nodes VALUES (?, ?, ?, 0.0, 1.0, 0, ?, ?)",
                (i, float(i), -float(i), struct.pack("<3f", i, 0, 1), struct.pack("<2f", 0, i)),
            )
        for e, (dx, dy) in enumerate(V1_EDGES):
            c.execute("INSERT INTO edges VALUES (?, ?, ?, ?, ?, 0.25)", (e, e, e + 1, dx, dy))
        c.commit()


def test_migration_from_version_1(tmp_path: Path) -> None:
    path = tmp_path / "old.db"
    make_v1_file(path)
    with MapStore.open(path, vehicle=VEHICLE) as s:
        m = s.load()
        assert s.meta()["schema_version"] == str(SCHEMA_VERSION)
        k = s.n_nodes
        s.add_node(k, np.zeros(4), 0, np.zeros(3), np.zeros(2), 99.0)  # writable as the new schema
    # Bearings from the definition "clockwise from north" = argument of north + i*east.
    ref = [float(np.angle(complex(dx, dy))) % (2 * np.pi) for dx, dy in V1_EDGES]
    np.testing.assert_allclose(m["edge_bearing"], ref, rtol=0, atol=1e-15)
    assert np.isnan(m["created_t"]).all()
    np.testing.assert_array_equal(m["pos"][:, 0], np.arange(len(V1_EDGES) + 1))
    np.testing.assert_array_equal(m["data"], [[1, 2, 3, 4]])
    np.testing.assert_array_equal(m["edge_delta"][:, :2], V1_EDGES)
    fresh = tmp_path / "fresh.db"
    MapStore.open(fresh, vehicle=VEHICLE).close()
    with (
        contextlib.closing(sqlite3.connect(path)) as a,
        contextlib.closing(sqlite3.connect(fresh)) as b,
    ):
        assert a.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
        for table in ("meta", "templates", "nodes", "edges", "quarantine"):  # as a new map
            cols = [r[1:3] for r in a.execute(f"PRAGMA table_info({table})")]
            assert cols == [r[1:3] for r in b.execute(f"PRAGMA table_info({table})")], table


V2_DDL = [  # the first released layout, written by hand: no checksums, no quarantine table
    "CREATE TABLE meta (key TEXT PRIMARY KEY NOT NULL, value TEXT NOT NULL)",
    "CREATE TABLE templates (idx INTEGER PRIMARY KEY, data BLOB NOT NULL, heading REAL,"
    " tag INTEGER NOT NULL)",
    "CREATE TABLE nodes (idx INTEGER PRIMARY KEY, x REAL, y REAL, z REAL, heading REAL,"
    " template_id INTEGER NOT NULL, gc_centre BLOB NOT NULL, hd_centre BLOB NOT NULL,"
    " created_t REAL)",
    "CREATE TABLE edges (idx INTEGER PRIMARY KEY, src INTEGER NOT NULL, dst INTEGER NOT NULL,"
    " dx REAL, dy REAL, dz REAL, bearing REAL)",
]


def make_v2_file(path: Path, n: int = 5, bad_x: str | None = None, gap: bool = False) -> None:
    """A version-2 map: one template, ``n`` nodes in a chain. ``bad_x``: node 1's x as TEXT (a
    value of the wrong type); ``gap``: node indices skip 2."""
    with contextlib.closing(sqlite3.connect(path)) as c:
        c.execute("PRAGMA journal_mode = WAL")
        c.execute(f"PRAGMA application_id = {APPLICATION_ID}")
        c.execute("PRAGMA user_version = 2")
        for stmt in V2_DDL:
            c.execute(stmt)
        c.executemany("INSERT INTO meta VALUES (?, ?)", [
            ("format", "skynav-map"), ("schema_version", "2"), ("vehicle", VEHICLE),
            ("created_utc", "2025-01-01T00:00:00+00:00"), ("template_kind", "scanline"),
            ("template_shape", "4"), ("session_count", "2"),
        ])
        c.execute("INSERT INTO templates VALUES (0, ?, NULL, 3)", (struct.pack("<4f", 1, 2, 3, 4),))
        ids = [i + (1 if gap and i >= 2 else 0) for i in range(n)]
        for i in ids:
            x = bad_x if (bad_x is not None and i == 1) else float(i)
            c.execute("INSERT INTO nodes VALUES (?, ?, 0.5, -0.0, 1.0, 0, ?, ?, ?)",
                      (i, x, struct.pack("<3f", i, 1, 2), struct.pack("<2f", 3, i), 10.0 * i))
        for e in range(n - 1):
            c.execute("INSERT INTO edges VALUES (?, ?, ?, 1.0, 0.0, 0.0, 0.0)",
                      (e, ids[e], ids[e + 1]))
        c.commit()


def test_migration_from_version_2_adds_checksums(tmp_path: Path) -> None:
    path = tmp_path / "v2.db"
    make_v2_file(path)
    with MapStore.open(path, vehicle=VEHICLE) as s:
        m = s.load()
        assert not s.damage and m["node_ok"].all() and m["edge_ok"].all()
        assert s.meta()["session_count"] == "2"
    for table in ("templates", "nodes", "edges", "meta"):
        for *values, crc in raw_rows(path, table):
            assert crc == ref_crc(table, tuple(values)), (table, values)
    meta = {r[0]: r[1] for r in raw_rows(path, "meta")}
    assert (meta["count_templates"], meta["count_nodes"], meta["count_edges"]) == ("1", "5", "4")
    assert meta["schema_version"] == "3" and len(meta["map_id"]) == 16
    np.testing.assert_array_equal(m["pos"][:, 0], np.arange(5.0))
    assert np.isnan(m["headings"]).all() and m["tags"].tolist() == [3]


def test_migration_quarantines_values_of_the_wrong_type(tmp_path: Path) -> None:
    """Damage from before the migration that changed a value's type is still caught (the row gets
    a NULL checksum); the node's two edges go with it."""
    path = tmp_path / "v2.db"
    make_v2_file(path, bad_x="north")  # REAL affinity keeps non-numeric text
    with MapStore.open(path, vehicle=VEHICLE) as s:
        m = s.load()
        assert s.damage.nodes == (1,) and s.damage.edges_cut == (0, 1)
        assert m["node_ok"].tolist() == [True, False, True, True, True]
        assert m["edge_ok"].tolist() == [False, False, True, True]
    (q,) = raw_rows(path, "quarantine")
    assert q[1:3] == ("nodes", 1) and "x is str, not REAL" in q[3]


def test_migration_refuses_indices_with_gaps(tmp_path: Path) -> None:
    path = tmp_path / "v2.db"
    make_v2_file(path, gap=True)
    digest = sha256(path)
    with pytest.raises(MapStoreError, match="nodes indices are not 0..4.*unchanged"):
        MapStore.open(path, vehicle=VEHICLE)
    assert sha256(path) == digest


def test_failed_migration_leaves_the_file_unchanged(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "old.db"
    make_v1_file(path)
    digest = sha256(path)

    def broken(conn: sqlite3.Connection) -> None:
        conn.execute("ALTER TABLE nodes ADD COLUMN created_t REAL")
        conn.execute("DELETE FROM edges")
        raise RuntimeError("simulated failure half-way")

    monkeypatch.setattr(map_store, "MIGRATIONS", [broken])
    with pytest.raises(MapStoreError, match="migration from schema v1 to v3 failed.*unchanged"):
        MapStore.open(path, vehicle=VEHICLE)
    assert sha256(path) == digest
    with contextlib.closing(sqlite3.connect(path)) as c:
        assert c.execute("PRAGMA user_version").fetchone()[0] == 1
        assert c.execute("SELECT COUNT(*) FROM edges").fetchone()[0] == len(V1_EDGES)
    monkeypatch.undo()
    with MapStore.open(path, vehicle=VEHICLE) as s:
        assert s.n_edges == len(V1_EDGES)


# ------------------------------------------------------------------------------------ degraded


def test_disk_full_emulated_with_max_page_count(tmp_path: Path) -> None:
    path = tmp_path / "map.db"
    with MapStore.open(path, vehicle=VEHICLE) as s:
        s.add_template(0, np.zeros(64), 0.0, 0)
        conn = s._conn  # test hook: cap the database size the way a full disk would
        assert conn is not None
        pages = conn.execute("PRAGMA page_count").fetchone()[0]
        conn.execute(f"PRAGMA max_page_count = {pages}")
        i = 0
        with pytest.raises(MapStoreWriteError, match="SQLITE_FULL"):
            while i < 10_000:
                add_test_node(s, i)
                i += 1
        committed = i
        assert s.degraded and s.pending == 1 and s.n_nodes == committed + 1
        for j in range(committed + 1, committed + 4):  # still full: rows queue up
            with pytest.raises(MapStoreWriteError):
                add_test_node(s, j)
        s_pending = s.pending
        assert s_pending == 4
        assert len(s.load(committed_only=True)["pos"]) == committed  # the committed prefix
        assert len(s.load()["pos"]) == committed + 4  # the store's map includes the queue
        conn.execute(f"PRAGMA max_page_count = {pages + 1000}")  # space freed
        add_test_node(s, committed + 4)  # this write carries the queued ones
        assert s.pending == 0 and not s.degraded
    check_nodes(path, committed + 5)


def test_disk_full_on_a_real_tiny_filesystem(tmp_path: Path) -> None:
    with tiny_tmpfs(tmp_path / "fs", "512k") as fs:
        path = fs / "map.db"
        s = MapStore.open(path, vehicle=VEHICLE)
        try:
            s.add_template(0, np.zeros(64), 0.0, 0)
            with (fs / "filler").open("wb", buffering=0) as f, contextlib.suppress(OSError):
                while True:  # eat all free space
                    f.write(b"\0" * 4096)
            i = 0
            with pytest.raises(MapStoreWriteError):
                while i < 10_000:
                    add_test_node(s, i)
                    i += 1
            assert s.pending >= 1 and s.degraded
            (fs / "filler").unlink()
            s.flush()
            assert s.pending == 0 and not s.degraded
            add_test_node(s, s.n_nodes)
            n = s.n_nodes
        finally:
            s.close()
        check_nodes(path, n)


def _read_only_scenario(
    path: Path, make_ro: Callable[[], object], make_rw: Callable[[], object]
) -> None:
    with MapStore.open(path, vehicle=VEHICLE) as s:
        s.add_template(0, np.zeros(16), 0.0, 0)
        for i in range(3):
            add_test_node(s, i)
    digest = sha256(path)
    make_ro()
    try:
        s = MapStore.open(path, vehicle=VEHICLE)
        assert len(s.load()["pos"]) == 3  # the map still loads
        with pytest.raises(MapStoreWriteError, match="READONLY|CANTOPEN"):
            add_test_node(s, 3)
        with pytest.raises(MapStoreWriteError):
            add_test_node(s, 4)
        assert s.pending == 2 and s.degraded and s.n_nodes == 5
        assert sha256(path) == digest
    finally:
        make_rw()
    add_test_node(s, 5)  # writable again: the queued rows go out first
    assert s.pending == 0
    s.close()
    check_nodes(path, 6)


def test_read_only_file_chmod(tmp_path: Path) -> None:
    probe = tmp_path / "probe"
    probe.write_bytes(b"")
    probe.chmod(0o444)
    try:
        probe.open("ab").close()
        pytest.skip("file permissions are not enforced here (root); see the read-only fs test")
    except PermissionError:
        pass
    finally:
        probe.unlink()
    path = tmp_path / "map.db"

    def make_rw() -> None:
        # Side files created while the map was read-only inherit its mode; an operator fixes
        # them all (chmod 644 map.sqlite*), as docs/map-store.md says.
        for f in tmp_path.glob("map.db*"):
            f.chmod(0o644)

    _read_only_scenario(path, lambda: path.chmod(0o444), make_rw)


def test_read_only_filesystem(tmp_path: Path) -> None:
    with tiny_tmpfs(tmp_path / "fs", "1m") as fs:

        def remount(mode: str) -> None:
            subprocess.run(["mount", "-o", f"remount,{mode}", str(fs)], check=True)

        _read_only_scenario(fs / "map.db", lambda: remount("ro"), lambda: remount("rw"))


# ------------------------------------------------------------------------------------ throughput


def test_write_throughput(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "map.db"
    n = 200
    with MapStore.open(path, vehicle=VEHICLE) as s:
        s.add_template(0, np.zeros(48), 0.0, 0)
        t0 = time.perf_counter()
        for i in range(n):  # one commit (one fsync of the WAL) per node, as the daemon does
            add_test_node(s, i)
        single = n / (time.perf_counter() - t0)
        t0 = time.perf_counter()
        with s.batch():
            for i in range(n, 11 * n):
                add_test_node(s, i)
        batched = 10 * n / (time.perf_counter() - t0)
    with capsys.disabled():
        print(
            f"\nmap store: {single:.0f} nodes/s committed one by one (synchronous=FULL), "
            f"{batched:.0f} nodes/s in one batch"
        )
    check_nodes(path, 11 * n)
    # A node can be created at most once per camera frame; 30 frames/s is the fastest camera rate
    # the design plans for, so one-by-one commits must at least keep up with that.
    assert single > 30.0


# ------------------------------------------------------------------------------------ links


@pytest.mark.parametrize("link", ["map", "wal", "shm", "dangling", "hardlink"])
def test_links_are_refused_and_nothing_is_written_through(tmp_path: Path, link: str) -> None:
    """A map of the same vehicle elsewhere, reached through a link in the state directory, is
    refused: SQLite would follow the link and write the other file and its -wal/-shm."""
    state, elsewhere = tmp_path / "state", tmp_path / "elsewhere"
    state.mkdir()
    elsewhere.mkdir()
    target = elsewhere / "map.db"
    make_valid_map(target, n_nodes=20)
    path = state / "map.db"
    if link == "map":
        path.symlink_to(target)
    elif link == "dangling":
        path.symlink_to(elsewhere / "missing.db")
    elif link == "hardlink":
        os.link(target, path)
    else:
        path.write_bytes(target.read_bytes())
        Path(f"{path}-{link}").symlink_to(elsewhere / f"victim-{link}")
    before = {p.name: sha256(p) for p in elsewhere.iterdir()}
    listing = sorted(os.listdir(state))
    message = "has 2 hard links" if link == "hardlink" else "is a symbolic link"
    for create in (True, False):
        with pytest.raises(MapStoreError, match=message) as err:
            MapStore.open(path, vehicle=VEHICLE, create=create)
        assert "map.db" in str(err.value)
    assert {p.name: sha256(p) for p in elsewhere.iterdir()} == before  # nothing written there
    assert sorted(os.listdir(state)) == listing


def test_a_linked_state_directory_is_fine(tmp_path: Path) -> None:
    """Only the map's own name must not be a link; a state directory that is one is common."""
    real = tmp_path / "data"
    real.mkdir()
    (tmp_path / "state").symlink_to(real)
    path = tmp_path / "state" / "map.db"
    with MapStore.open(path, vehicle=VEHICLE) as s:
        s.add_template(0, np.zeros(4), 0.0, 0)
        add_test_node(s, 0)
    check_nodes(path, 1)
    assert (real / "map.db").is_file()


@pytest.mark.parametrize("side", ["wal", "shm"])
def test_a_fifo_in_place_of_a_side_file_is_refused_without_blocking(tmp_path: Path,
                                                                     side: str) -> None:
    """A FIFO named like the map's -wal or -shm: SQLite would open it (and then block on it or
    fall back to a read-only map without a word). The open refuses it with one line naming it,
    at once, and leaves the map byte-identical."""
    path = tmp_path / "map.db"
    make_valid_map(path, n_nodes=10)
    before = sha256(path)
    os.mkfifo(f"{path}-{side}")
    t0 = time.monotonic()
    for create in (True, False):
        with pytest.raises(MapStoreError, match=rf"map.db-{side} is a FIFO, not a regular file"):
            MapStore.open(path, vehicle=VEHICLE, create=create)
    assert time.monotonic() - t0 < 2.0
    assert sha256(path) == before
    Path(f"{path}-{side}").unlink()
    with MapStore.open(path, vehicle=VEHICLE) as store:  # once removed, the map opens as it was
        assert store.n_nodes == 10 and not store.degraded


def test_the_shutdown_journal_goes_to_ram_outside_systemd(tmp_path: Path) -> None:
    """Without $RUNTIME_DIRECTORY the journal goes to $XDG_RUNTIME_DIR/skynav, else to a private
    directory in /dev/shm; a directory someone else could enter or that is a link is not used."""
    map_dir = tmp_path / "state"
    map_dir.mkdir()
    unit = {"RUNTIME_DIRECTORY": "/run/skynav"}
    assert map_store.default_spill_dirs(map_dir, unit) == [Path("/run/skynav"), map_dir]
    xdg = tmp_path / "xdg"
    xdg.mkdir(mode=0o700)
    shm = tmp_path / "shm"
    shm.mkdir()
    got = map_store.default_spill_dirs(map_dir, {"XDG_RUNTIME_DIR": str(xdg)}, shm_dir=shm)
    assert got == [xdg / "skynav", map_dir]
    assert (xdg / "skynav").stat().st_mode & 0o777 == 0o700
    got = map_store.default_spill_dirs(map_dir, {}, shm_dir=shm)
    private = shm / f"skynav-{os.geteuid()}"
    assert got == [private, map_dir] and private.stat().st_mode & 0o777 == 0o700
    private.rmdir()
    private.mkdir(mode=0o777)  # made by someone else, or too open: not used
    private.chmod(0o777)
    assert map_store.default_spill_dirs(map_dir, {}, shm_dir=shm) == [map_dir]
    private.rmdir()
    private.symlink_to(tmp_path)
    assert map_store.default_spill_dirs(map_dir, {}, shm_dir=shm) == [map_dir]
