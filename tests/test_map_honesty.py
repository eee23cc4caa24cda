"""A map that never lies: constructed cases of aliasing, junctions, unmapped and reversed drives.

Each case is built so that the wrong answer is the easy one: places that look exactly alike, a
junction where the map's creation order leads the wrong way, a stretch the map never saw, the
same views with the rover facing the other way. Judged against the constructed truth.
"""

from __future__ import annotations

import math

import numpy as np
from skynav.core.navigator import FrameInput, HeadingInput, Navigator
from skynav.core.params import NavParams
from skynav.core.sequence import SequenceMatcher, SequenceParams
from skynav.replay.image_replay import map_arrays


def _textures(n: int, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (32, 64), dtype=np.uint8) for _ in range(n)]


def _noisy(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    return np.clip(img.astype(np.float64) + rng.normal(0, 8, img.shape), 0, 255).astype(np.uint8)


def _drive(nav: Navigator, views: list[np.ndarray], heading: float, rng: np.random.Generator,
           step_m: float = 1.0, dt: float = 0.5) -> list:
    """Drive in a straight line at ``heading``, one view per ``step_m``, with a 1 deg compass."""
    outs = []
    for k, img in enumerate(views):
        h = HeadingInput(heading + math.radians(1) * rng.standard_normal(), math.radians(1) ** 2,
                         True)
        outs.append(nav.step(FrameInput(_noisy(img, rng), dt, h,
                                        speed_mps=0.0 if k == 0 else step_m / dt)))
    return outs


# --------------------------------------------------------------------------------------------------
# no false loop on a drive that never comes back
# --------------------------------------------------------------------------------------------------


def test_two_identical_stretches_far_apart_on_one_drive_close_no_loop() -> None:
    """A drive north: 60 m of places, 700 m of others, then the same 60 m of places again (the
    worst aliasing: identical views, a perfect sequence). The rover's position gate has long
    grown past its limit (it searches its whole map), so only its odometry can say that it is
    700 m from the first stretch: no loop may be closed. (Without the geometry check of the
    candidates, the second stretch closes a loop into the first.)"""
    rng = np.random.default_rng(3)
    stretch = _textures(60, seed=21)
    middle = _textures(700, seed=22)
    nav = Navigator(NavParams())
    nav.reset(0.0, 0.0, 0.0, 0.0)
    outs = _drive(nav, stretch + middle + stretch, 0.0, rng)
    first_stretch_nodes = {o.node_id for o in outs[:60] if o.node_event == "created"}
    second = outs[760:]
    assert math.isinf(second[0].position_sigma_m)  # the gate is off: the whole map is searched
    assert not any(o.node_event in ("closed_loop", "relocalized", "revisited")
                   and o.node_id in first_stretch_nodes for o in second)
    # the matcher did see the alike stretch: it would have been the best place without the check
    assert all(o.node_event == "created" or o.node_event == "stayed" for o in second)


def test_a_loop_really_driven_is_still_closed() -> None:
    """The geometry check keeps a true loop: a square of 4 x 30 m driven twice closes loops into
    the first lap within a few metres of the truth."""
    rng = np.random.default_rng(4)
    side = 30
    lap_views = [_textures(side, seed=40 + s) for s in range(4)]
    nav = Navigator(NavParams())
    nav.reset(0.0, 0.0, 0.0, 0.0)
    truth: list[tuple[float, float]] = []
    outs = []
    for _ in range(2):
        for s, heading in enumerate((0.0, math.pi / 2, math.pi, 1.5 * math.pi)):
            start = [(0.0, 0.0), (side, 0.0), (side, side), (0.0, side)][s]
            for k in range(side):
                truth.append((start[0] + k * math.cos(heading), start[1] + k * math.sin(heading)))
            outs += _drive(nav, lap_views[s], heading, rng)
    made = {}
    for o, xy in zip(outs, truth, strict=True):
        if o.node_event == "created":
            made[o.node_id] = xy
    closed = [(o, xy) for o, xy in zip(outs, truth, strict=True)
              if o.node_event in ("closed_loop", "revisited") and o.node_id in made]
    assert len(closed) > 20
    assert all(math.dist(made[o.node_id], xy) < 3.0 for o, xy in closed)


# --------------------------------------------------------------------------------------------------
# unmapped and reversed drives into a stored map
# --------------------------------------------------------------------------------------------------


def _stored(views: list[np.ndarray], heading: float, seed: int) -> tuple[Navigator, dict]:
    nav = Navigator(NavParams())
    nav.reset(0.0, 0.0, 0.0, heading)
    _drive(nav, views, heading, np.random.default_rng(seed))
    return nav, map_arrays(nav)


def test_a_drive_through_places_the_map_never_saw_stays_lost() -> None:
    mapped = _textures(150, seed=5)
    _, arrays = _stored(mapped, 0.0, 1)
    stored = int(arrays["pos"].shape[0])
    lost = Navigator(NavParams())
    lost.load_map(arrays, "hog")
    outs = _drive(lost, _textures(400, seed=6), 0.0, np.random.default_rng(2))
    assert not any(o.localized for o in outs)
    assert not any(o.recognised and o.node_id < stored for o in outs)


def test_the_route_driven_back_makes_its_own_nodes_and_a_later_pass_merges() -> None:
    """The same views with the rover facing the other way (the route driven back with the views
    it recorded: the worst case for a forward camera) never merge into the stored route; the
    route driven again the way it was mapped relocalizes and merges."""
    mapped = _textures(120, seed=7)
    _, arrays = _stored(mapped, 0.0, 1)
    stored = int(arrays["pos"].shape[0])
    back = Navigator(NavParams())
    back.load_map(arrays, "hog")
    outs = _drive(back, mapped[::-1], math.pi, np.random.default_rng(3))
    assert not any(o.recognised and o.node_id < stored for o in outs)
    assert sum(o.node_event == "created" for o in outs) > 100

    again = Navigator(NavParams())
    again.load_map(arrays, "hog")
    outs = _drive(again, mapped[20:], 0.0, np.random.default_rng(4))
    assert any(o.node_event == "relocalized" for o in outs)
    merged = [o for o in outs if o.recognised]
    assert len(merged) > 0.7 * len(outs)
    assert all(o.node_id < stored for o in merged)


# --------------------------------------------------------------------------------------------------
# sequence evidence through a junction
# --------------------------------------------------------------------------------------------------


def test_the_sequence_follows_the_road_the_rover_came_in_on_through_a_junction() -> None:
    """A crossroads J at the origin. The map was made driving west to east (W0..W9, J, E0..E9),
    then south to north (S0..S9, J, N0..N4). Now the rover comes up the south road and turns
    east. The evidence for a place on the east road must be read from the south road behind
    the junction (the way the rover came), not from the west road, which is the east road's
    creation order."""
    w = list(range(0, 10))
    j = 10
    e = list(range(11, 21))
    s = list(range(21, 31))
    nn = list(range(31, 36))
    n = 36
    sm = SequenceMatcher(SequenceParams(length_m=14.0, step_m=1.0, contrast_window=6))
    east, north = math.pi / 2, 0.0
    chain_we = w + [j] + e
    for a, b in zip(chain_we[:-1], chain_we[1:], strict=True):
        sm.link(a, b, 1.0, east)
    chain_sn = s + [j] + nn
    for a, b in zip(chain_sn[:-1], chain_sn[1:], strict=True):
        sm.link(a, b, 1.0, north)
    # the drive: S0 .. S9, J, E0 .. E4 one metre apart; each frame's row matches strongly the
    # node the rover is at; the west road (never driven now) looks clearly unlike the views
    path = s + [j] + e[:5]
    headings = [north] * (len(s) + 1) + [east] * 5
    rng = np.random.default_rng(9)
    scores = None
    for k, (node, psi) in enumerate(zip(path, headings, strict=True)):
        row = rng.normal(0.0, 0.3, n).astype(np.float32)
        row[w] = 2.0
        row[node] = -3.0
        scores = sm.scores(row, float(k), np.arange(n, dtype=np.int64), psi)
    assert scores is not None
    best = int(np.argmin(scores))
    assert best == e[4]
    # every sample of the 14 m sequence was read at the right node: E4..E0, J, S9..S2
    assert scores[best] < -2.9
    # the creation-order walk (back along the east road into the west road) would score the
    # same place at best (5 + 1) * -3 + 8 * 2 over 15 samples
    assert scores[best] < ((5 + 1) * -3.0 + 8 * 2.0) / 15 - 2.0
