"""The simulated rover's road network: a 3 x 3 street grid and a tour through it.

The grid has nodes at (i * spacing, j * spacing) for i, j in {-1, 0, 1} (x north, y east, metres)
and the 12 streets between neighbours. The tour is a closed sequence of nodes that drives, in
order (``TOUR_LEGS``):

1. ``figure8``: centre -> N -> NE -> E -> centre -> W -> SW -> S -> centre (the centre is
   crossed northbound and westbound: a junction reached from two directions);
2. ``figure8_again``: the same, the same line (a later pass in the same direction);
3. ``figure8_offset``: the same, ``offset_m`` to the left of the first pass (ramped in and out);
4. ``to_reverse``: centre -> N -> NW -> W -> centre (arrives heading east);
5. ``figure8_reversed``: centre -> E -> NE -> N -> centre -> S -> SW -> W -> centre: every street
   of the figure-8 driven the other way (return trips);
6. ``back_to_start``: centre -> E -> SE -> S -> centre (heading north again, as at the start).

Corners are circular arcs of radius ``corner_radius_m`` (a rover cannot turn on the spot); the
heading is the direction of motion of the true path, so that dead reckoning along the true heading
at the true speed reproduces the true path. Frames: x north, y east; heading clockwise from north.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# Grid nodes by name, in units of the spacing: (north index, east index).
NODES: dict[str, tuple[int, int]] = {
    "C": (0, 0), "N": (1, 0), "S": (-1, 0), "E": (0, 1), "W": (0, -1),
    "NE": (1, 1), "NW": (1, -1), "SE": (-1, 1), "SW": (-1, -1),
}
STREETS: tuple[tuple[str, str], ...] = (
    ("NW", "N"), ("N", "NE"), ("W", "C"), ("C", "E"), ("SW", "S"), ("S", "SE"),
    ("NW", "W"), ("W", "SW"), ("N", "C"), ("C", "S"), ("NE", "E"), ("E", "SE"),
)
# (name, nodes from the leg's start to its end, lateral offset of the leg in metres: 1 = offset_m)
TOUR_LEGS: tuple[tuple[str, tuple[str, ...], float], ...] = (
    ("figure8", ("C", "N", "NE", "E", "C", "W", "SW", "S", "C"), 0.0),
    ("figure8_again", ("C", "N", "NE", "E", "C", "W", "SW", "S", "C"), 0.0),
    ("figure8_offset", ("C", "N", "NE", "E", "C", "W", "SW", "S", "C"), 1.0),
    ("to_reverse", ("C", "N", "NW", "W", "C"), 0.0),
    ("figure8_reversed", ("C", "E", "NE", "N", "C", "S", "SW", "W", "C"), 0.0),
    ("back_to_start", ("C", "E", "SE", "S", "C"), 0.0),
)
OFFSET_RAMP_M = 5.0  # an offset leg changes lanes over this distance at its start and its end


@dataclass(frozen=True)
class _Piece:
    """A line (``radius`` 0) or an arc of the path, from arc length ``s0`` over ``length`` m."""

    s0: float
    length: float
    x0: float
    y0: float
    psi0: float  # heading at the start (rad)
    dpsi: float  # heading change over the piece (rad, clockwise positive); 0 for a line
    radius: float


class RoadNetwork:
    """The grid, its junctions and the closed tour as a smooth path parameterised by arc length."""

    def __init__(self, spacing_m: float = 8.0, corner_radius_m: float = 2.0,
                 offset_m: float = 1.5) -> None:
        if not 0.0 < corner_radius_m < spacing_m / 2.0:
            raise ValueError("corner_radius_m must be positive and below half the spacing")
        self.spacing_m = spacing_m
        self.corner_radius_m = corner_radius_m
        self.offset_m = offset_m
        self.node_xy = {k: (i * spacing_m, j * spacing_m) for k, (i, j) in NODES.items()}
        nodes = [n for _, leg, _ in TOUR_LEGS for n in leg[:-1]] + [TOUR_LEGS[-1][1][-1]]
        self.tour_nodes: tuple[str, ...] = tuple(nodes)
        self._pieces = self._build_pieces(np.array([self.node_xy[n] for n in nodes]))
        self.length_m = self._pieces[-1].s0 + self._pieces[-1].length
        self._leg_bounds = self._leg_arc_bounds()

    # ------------------------------------------------------------------ the graph
    def degree(self, name: str) -> int:
        return sum(name in st for st in STREETS)

    @property
    def junctions(self) -> dict[str, tuple[float, float]]:
        """Nodes where three or four streets meet (x, y metres)."""
        return {k: xy for k, xy in self.node_xy.items() if self.degree(k) >= 3}

    # ------------------------------------------------------------------ the path
    def _build_pieces(self, pts: np.ndarray) -> list[_Piece]:
        """Lines between the nodes, with a fillet arc at every turn (none where it goes straight);
        the tour is closed, so the last node is the first one."""
        r = self.corner_radius_m
        n = len(pts) - 1  # pts[-1] == pts[0]
        heads = [math.atan2(*(pts[k + 1] - pts[k])[::-1]) for k in range(n)]

        def turn(k: int) -> float:  # heading change at node k (between leg k-1 and leg k)
            return math.remainder(heads[k % n] - heads[(k - 1) % n], 2 * math.pi)

        pieces: list[_Piece] = []
        node_s = [0.0]  # arc length at each node: the middle of its corner (node 0 is straight)
        s = 0.0
        for k in range(n):
            a, b = pts[k], pts[k + 1]
            length = float(np.hypot(*(b - a)))
            cut_in = r * math.tan(abs(turn(k)) / 2.0)
            cut_out = r * math.tan(abs(turn(k + 1)) / 2.0)
            d = (b - a) / length
            start = a + d * cut_in
            line = length - cut_in - cut_out
            if line < 0:
                raise ValueError("corners overlap: spacing too small for the corner radius")
            pieces.append(_Piece(s, line, float(start[0]), float(start[1]), heads[k], 0.0, 0.0))
            s += line
            dpsi = turn(k + 1)
            if abs(dpsi) > 1e-9:
                end = b - d * cut_out
                pieces.append(_Piece(s, r * abs(dpsi), float(end[0]), float(end[1]), heads[k],
                                     dpsi, r))
                node_s.append(s + r * abs(dpsi) / 2.0)
                s += r * abs(dpsi)
            else:
                node_s.append(s)
        node_s[-1] = s  # the last node is the first one again: the tour's end
        self._node_s = node_s
        return pieces

    def _leg_arc_bounds(self) -> list[tuple[float, float]]:
        """(start, end) arc length of every leg: where the path passes its first and last node."""
        bounds, k = [], 0
        for _, leg, _ in TOUR_LEGS:
            bounds.append((self._node_s[k], self._node_s[k + len(leg) - 1]))
            k += len(leg) - 1
        return bounds

    def leg_at(self, s: float) -> tuple[int, str]:
        """(index, name) of the tour leg at arc length s (m, wrapped to the tour)."""
        s = s % self.length_m
        for i, (a, b) in enumerate(self._leg_bounds):
            if a <= s < b:
                return i, TOUR_LEGS[i][0]
        return len(TOUR_LEGS) - 1, TOUR_LEGS[-1][0]

    def lateral_offset(self, s: float) -> float:
        """Offset (m, positive to the left of travel) of the path at arc length s: the offset leg's
        value, ramped in and out over ``OFFSET_RAMP_M`` with a raised cosine."""
        i, _ = self.leg_at(s)
        frac = TOUR_LEGS[i][2]
        if frac == 0.0:
            return 0.0
        a, b = self._leg_bounds[i]
        u = s % self.length_m
        w = min((u - a) / OFFSET_RAMP_M, (b - u) / OFFSET_RAMP_M, 1.0)
        return frac * self.offset_m * 0.5 * (1.0 - math.cos(math.pi * max(w, 0.0)))

    def centre_line(self, s: float) -> tuple[float, float, float]:
        """(x, y, heading) of the lane's centre line at arc length s (wrapped to the tour)."""
        s = s % self.length_m
        lo, hi = 0, len(self._pieces) - 1
        while lo < hi:  # the last piece starting at or before s
            mid = (lo + hi + 1) // 2
            if self._pieces[mid].s0 <= s:
                lo = mid
            else:
                hi = mid - 1
        p = self._pieces[lo]
        u = min(s - p.s0, p.length)
        if p.radius == 0.0:
            return (p.x0 + u * math.cos(p.psi0), p.y0 + u * math.sin(p.psi0), p.psi0)
        sign = 1.0 if p.dpsi > 0 else -1.0
        psi = p.psi0 + sign * u / p.radius
        # the centre lies to the right of the heading for a clockwise (right) turn
        cx = p.x0 + sign * p.radius * -math.sin(p.psi0)
        cy = p.y0 + sign * p.radius * math.cos(p.psi0)
        return (cx - sign * p.radius * -math.sin(psi), cy - sign * p.radius * math.cos(psi), psi)

    def position(self, s: float) -> tuple[float, float]:
        """True position (x, y metres) at arc length s of the tour, with the lateral offset."""
        x, y, psi = self.centre_line(s)
        off = self.lateral_offset(s)
        return x + off * math.sin(psi), y - off * math.cos(psi)

    def pose(self, s: float, ds: float = 0.02) -> tuple[float, float, float, float]:
        """(x, y, heading, ground distance per unit of arc length) at arc length s: the heading is
        the direction of motion of the offset path (central difference over ``ds`` m)."""
        x, y = self.position(s)
        xa, ya = self.position(s - ds)
        xb, yb = self.position(s + ds)
        dx, dy = xb - xa, yb - ya
        return x, y, math.atan2(dy, dx) % (2 * math.pi), math.hypot(dx, dy) / (2 * ds)

    def street_boxes(self, half_width_m: float) -> list[tuple[float, float, float, float]]:
        """Axis-aligned boxes (x0, y0, x1, y1) covering every street and ``half_width_m`` to either
        side: where no building may stand."""
        out = []
        for a, b in STREETS:
            (xa, ya), (xb, yb) = self.node_xy[a], self.node_xy[b]
            out.append((min(xa, xb) - half_width_m, min(ya, yb) - half_width_m,
                        max(xa, xb) + half_width_m, max(ya, yb) + half_width_m))
        return out

    def block_boxes(self, half_width_m: float) -> list[tuple[float, float, float, float]]:
        """One building per grid cell, filling it up to ``half_width_m`` from each street."""
        g = self.spacing_m
        return [(i * g + half_width_m, j * g + half_width_m,
                 (i + 1) * g - half_width_m, (j + 1) * g - half_width_m)
                for i in (-1, 0) for j in (-1, 0)]
