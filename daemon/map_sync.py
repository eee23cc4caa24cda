"""Keeps the SQLite map store in step with the navigator's in-memory map.

Two halves, so that a slow disk never stalls the core step (one durable commit costs 20-40 ms on an
SD card or a VM disk, ten times the step itself):

* :meth:`MapSync.collect` runs in the core thread right after each step, while the arrays cannot
  change under it, and copies out what is new: templates, nodes, edges (the store's rows are
  append-only, so the k-th row is object k) and the positions that relaxation moved by more than
  ``move_tolerance_m``.
* :meth:`MapSync.write` runs in the map-writer thread and commits one batch in one transaction.
  Batches are written in order; a node is reported (Zenoh ``nodes``) only after its commit, so a
  reported node survives a SIGKILL or a power cut.

A failed write (disk full, read-only) leaves the rows queued in the store for retry and is reported
as
a degraded map store; the navigator's map stays valid in memory.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from .core.navigator import Navigator
from .map_store import MapStore, MapStoreWriteError

log = logging.getLogger(__name__)


@dataclass
class Batch:
    """Rows to append (with their indices) and positions to rewrite."""

    templates: list[tuple[int, np.ndarray, float, int]] = field(default_factory=list)
    nodes: list[tuple[int, np.ndarray, int, np.ndarray, np.ndarray, float]] = field(
        default_factory=list)
    edges: list[tuple[int, int, int, np.ndarray, float]] = field(default_factory=list)
    moved_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    moved_pos: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))

    def empty(self) -> bool:
        return not (self.templates or self.nodes or self.edges or len(self.moved_ids))


@dataclass(frozen=True)
class SyncResult:
    """What one write committed, as rows copied in the core thread (so they can be reported
    without touching the live map): new nodes (id, pose (4,), template id, created t), moved
    nodes (id, pose (4,)), and whether the store is healthy."""

    new_nodes: tuple[tuple[int, np.ndarray, int, float], ...]
    moved_nodes: tuple[tuple[int, np.ndarray], ...]
    ok: bool


class MapSync:
    def __init__(self, store: MapStore, move_tolerance_m: float = 0.01) -> None:
        self.store = store
        self.move_tolerance_m = move_tolerance_m
        self._n_t = store.n_templates
        self._n_n = store.n_nodes
        self._n_e = store.n_edges
        self._pos = np.zeros((0, 3))  # positions as last collected
        self._failed = False
        # nodes of failed batches, reported once a later write commits them
        self._unreported: list[tuple[int, np.ndarray, int, float]] = []

    def attach(self, nav: Navigator) -> None:
        """Start from a map just loaded from the store (nothing to write yet)."""
        self._pos = nav.map.positions()[:, :3].copy()
        self._n_t, self._n_n, self._n_e = len(nav.templates), nav.map.n_nodes, nav.map.n_edges

    def collect(self, nav: Navigator) -> Batch | None:
        """Copy out what changed since the last collect (core thread). None: nothing changed."""
        m, tm = nav.map, nav.templates
        n_t, n_n, n_e = len(tm), m.n_nodes, m.n_edges
        pos = m.positions()
        b = Batch()
        if n_t > self._n_t:
            data, headings, tags = tm.templates, tm.headings, tm.tags
            b.templates = [(i, np.array(data[i]), float(headings[i]), int(tags[i]))
                           for i in range(self._n_t, n_t)]
        if n_n > self._n_n or n_e > self._n_e:
            a = m.to_arrays()
            b.nodes = [(i, a["pos"][i], int(a["template_id"][i]), a["gc_centre"][i],
                        a["hd_centre"][i], float(a["created_t"][i])) for i in range(self._n_n, n_n)]
            b.edges = [(j, int(a["edge_src"][j]), int(a["edge_dst"][j]), a["edge_delta"][j],
                        float(a["edge_bearing"][j])) for j in range(self._n_e, n_e)]
        k = len(self._pos)
        if k:
            shift = np.max(np.abs(pos[:k, :3] - self._pos), axis=1)
            ids = np.flatnonzero(shift > self.move_tolerance_m)
            if ids.size:
                b.moved_ids, b.moved_pos = ids, pos[ids].copy()
                self._pos[ids] = pos[ids, :3]
        if n_n > k:
            self._pos = np.vstack([self._pos, pos[k:, :3]])
        self._n_t, self._n_n, self._n_e = n_t, n_n, n_e
        return None if b.empty() else b

    def write(self, b: Batch) -> SyncResult:
        """Commit one batch (map-writer thread)."""
        st = self.store
        try:
            with st.batch():
                for i, row, heading, tag in b.templates:
                    st.add_template(i, row, heading, tag)
                for i, pos, tid, gc, hd, t in b.nodes:
                    st.add_node(i, pos, tid, gc, hd, t)
                for j, src, dst, delta, bearing in b.edges:
                    st.add_edge(j, src, dst, delta, bearing)
                if len(b.moved_ids):
                    st.update_positions(b.moved_ids, b.moved_pos)
        except MapStoreWriteError as exc:
            if not self._failed:
                log.error("map store: %s; the map is kept in memory and writes are retried", exc)
            self._failed = True
            self._unreported += [(n[0], n[1], n[2], n[5]) for n in b.nodes]
            return SyncResult((), (), False)
        if self._failed:
            log.info("map store: writes succeed again")
        self._failed = False
        new = tuple(self._unreported + [(n[0], n[1], n[2], n[5]) for n in b.nodes])
        self._unreported = []
        moved = tuple((int(i), p) for i, p in zip(b.moved_ids, b.moved_pos, strict=True))
        return SyncResult(new, moved, True)

    @property
    def healthy(self) -> bool:
        return not self._failed
