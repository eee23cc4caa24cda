"""Keeps the SQLite map store in step with the navigator's in-memory map.

Called in the core thread right after each step, so the arrays it reads are never being changed
under it. Appends what is new (templates, nodes, edges: the store's rows are append-only, so the
k-th
row is object k) and rewrites the positions that relaxation moved by more than ``move_tolerance_m``.
A failed write (disk full, read-only) leaves the rows queued in the store for retry and is reported
as
a degraded map store; the navigator's map stays valid in memory.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from .core.navigator import Navigator
from .map_store import MapStore, MapStoreWriteError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SyncResult:
    """What one sync wrote: new node ids, moved node ids, and whether the store is healthy."""

    new_nodes: tuple[int, ...]
    moved_nodes: tuple[int, ...]
    ok: bool


class MapSync:
    def __init__(self, store: MapStore, move_tolerance_m: float = 0.01) -> None:
        self.store = store
        self.move_tolerance_m = move_tolerance_m
        self._persisted_pos = np.zeros((0, 3))
        self._failed = False

    def attach(self, nav: Navigator) -> None:
        """Remember the positions of a map just loaded from the store (nothing to write)."""
        self._persisted_pos = nav.map.to_arrays()["pos"][:, :3].copy()

    def sync(self, nav: Navigator) -> SyncResult:
        st = self.store
        m = nav.map
        tm = nav.templates
        n_new_t = len(tm) - st.n_templates
        n_nodes = m.n_nodes
        n_new_n = n_nodes - st.n_nodes
        n_new_e = m.n_edges - st.n_edges
        new_nodes = tuple(range(st.n_nodes, n_nodes))
        moved: tuple[int, ...] = ()
        if (
            n_new_t <= 0
            and n_new_n <= 0
            and n_new_e <= 0
            and n_nodes == len(self._persisted_pos)
            and not self._failed
            and not self._maybe_moved(nav)
        ):
            return SyncResult((), (), True)
        arrays = m.to_arrays()
        pos = arrays["pos"]
        try:
            with st.batch():
                data, headings, tags = tm.templates, tm.headings, tm.tags
                for i in range(st.n_templates, len(tm)):
                    st.add_template(i, data[i], float(headings[i]), int(tags[i]))
                for i in range(st.n_nodes, n_nodes):
                    st.add_node(
                        i,
                        pos[i],
                        int(arrays["template_id"][i]),
                        arrays["gc_centre"][i],
                        arrays["hd_centre"][i],
                        float(arrays["created_t"][i]),
                    )
                for j in range(st.n_edges, m.n_edges):
                    st.add_edge(
                        j,
                        int(arrays["edge_src"][j]),
                        int(arrays["edge_dst"][j]),
                        arrays["edge_delta"][j],
                        float(arrays["edge_bearing"][j]),
                    )
                old = self._persisted_pos
                k = len(old)
                if k:
                    shift = np.linalg.norm(pos[:k, :3] - old, axis=1)
                    ids = np.flatnonzero(shift > self.move_tolerance_m)
                    if ids.size:
                        st.update_positions(ids, pos[ids])
                        moved = tuple(int(i) for i in ids)
        except MapStoreWriteError as exc:
            if not self._failed:
                log.error("map store: %s; the map is kept in memory and writes are retried", exc)
            self._failed = True
            self._persisted_pos = pos[:, :3].copy()
            return SyncResult(new_nodes, moved, False)
        if self._failed:
            log.info("map store: writes succeed again")
        self._failed = False
        self._persisted_pos = pos[:, :3].copy()
        return SyncResult(new_nodes, moved, True)

    def _maybe_moved(self, nav: Navigator) -> bool:
        pos = nav.map.positions()
        if len(pos) != len(self._persisted_pos):
            return True
        return bool(len(pos)) and bool(
            np.max(np.abs(pos[:, :3] - self._persisted_pos)) > self.move_tolerance_m
        )
