"""The simulated world's street network, its sessions' appearance and the rover's odometer.

The route is judged as geometry, against figures worked out by hand from the grid (not from the
code's own output): the tour's length, that a junction is crossed from several directions, that
every street of the figure-8 is driven again the other way, that the offset pass runs 1-2 m to the
side of the first one and that dead reckoning along the true heading at the true speed retraces
the true path. The sessions must look different (image statistics) and be the same geometry
(the rays hit the same walls at the same depths).
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from pymavlink import mavutil
from skynav.hil.rig import SimRig
from skynav.hil.road_network import TOUR_LEGS, RoadNetwork
from skynav.hil.rover_sim import OdometerModel, RoverSim, network_config
from skynav.hil.world import cast_columns

pytestmark = pytest.mark.hil

SPACING_M = 8.0
RADIUS_M = 2.0


@pytest.fixture(scope="module")
def tour() -> tuple[RoadNetwork, np.ndarray]:
    """The network and its tour sampled every 0.1 m: (x, y, heading, leg index) rows."""
    net = RoadNetwork(SPACING_M, RADIUS_M, offset_m=1.5)
    s = np.arange(0.0, net.length_m, 0.1)
    rows = [(*net.pose(v)[:3], net.leg_at(v)[0]) for v in s]
    return net, np.array(rows)


def test_tour_length_matches_the_grid_worked_by_hand(tour) -> None:
    net, _ = tour
    # The legs' node counts give 40 streets of 8 m (figure-8: 8, three times; to_reverse 4;
    # reversed 8; back_to_start 4). Counting the turns node by node: 6 in each figure-8 (the centre
    # is crossed straight), 3 in each connector, 6 in the reversed figure-8 = 30 quarter turns, each
    # cutting 2 r of the corner and driving a quarter circle (pi r / 2) instead.
    streets = sum(len(nodes) - 1 for _, nodes, _ in TOUR_LEGS)
    assert streets == 40
    expected = streets * SPACING_M - 30 * (2 * RADIUS_M - math.pi * RADIUS_M / 2)
    assert net.length_m == pytest.approx(expected, abs=1e-9)


def test_the_centre_junction_is_crossed_from_all_four_directions(tour) -> None:
    net, path = tour
    assert set(net.junctions) == {"C", "N", "S", "E", "W"}
    near_c = path[np.hypot(path[:, 0], path[:, 1]) < 0.3]
    directions = {round(math.degrees(h) / 90.0) % 4 for h in near_c[:, 2]}
    assert directions == {0, 1, 2, 3}  # north, east, south and west through the centre
    # the T-junction N is passed heading east (figure-8), west (reversed) and in its corners
    near_n = path[np.hypot(path[:, 0] - SPACING_M, path[:, 1]) < 2.2]
    assert len({round(math.degrees(h) / 90.0) % 4 for h in near_n[:, 2]}) >= 3


def _nearest(points: np.ndarray, to: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance from every row of ``points`` to the nearest row of ``to`` (x, y columns), and the
    index of that row."""
    d = np.hypot(points[:, None, 0] - to[None, :, 0], points[:, None, 1] - to[None, :, 1])
    j = np.argmin(d, axis=1)
    return d[np.arange(len(points)), j], j


def test_return_trips_the_other_way_and_a_pass_to_the_side(tour) -> None:
    _, path = tour
    first = path[path[:, 3] == 0]
    again = path[path[:, 3] == 1]
    offset = path[path[:, 3] == 2]
    reverse = path[path[:, 3] == 4]
    # the later pass in the same direction runs on the same line, with the same heading
    d, j = _nearest(again, first)
    assert np.percentile(d, 99) < 0.06
    assert np.percentile(np.abs(np.remainder(again[:, 2] - first[j, 2] + np.pi, 2 * np.pi)
                                - np.pi), 99) < math.radians(3.0)
    # the offset pass: 1-2 m to the side of the first one once its lane change is done
    d, _ = _nearest(offset, first)
    middle = d[60:-60]  # beyond the 5 m ramps at either end (0.1 m samples)
    assert np.percentile(middle, 5) >= 1.0 and np.percentile(middle, 95) <= 2.0
    # the reversed figure-8 drives every place of the first one, heading the other way
    d, j = _nearest(first[::5], reverse)
    dpsi = np.abs(np.remainder(first[::5, 2] - reverse[j, 2], 2 * np.pi) - np.pi)
    straight = d < 0.1  # on the streets (corners are driven on the other side of the arc)
    assert straight.mean() > 0.6
    assert np.percentile(dpsi[straight], 95) < math.radians(5.0)


def test_dead_reckoning_along_the_true_heading_retraces_the_true_path(tour) -> None:
    net, _ = tour
    # integrate the true heading at the true speed (midpoint rule, 5 cm of tour per step)
    ds = 0.05
    x, y = net.position(0.0)
    worst = 0.0
    for k in range(int(net.length_m / ds)):
        _, _, psi, stretch = net.pose((k + 0.5) * ds)
        x += stretch * ds * math.cos(psi)
        y += stretch * ds * math.sin(psi)
        tx, ty = net.position((k + 1) * ds)
        worst = max(worst, math.hypot(x - tx, y - ty))
    assert worst < 0.1


def test_no_wall_stands_on_the_route(tour) -> None:
    _, path = tour
    sim = RoverSim(network_config(seed=4))
    seg = sim.world.segments
    p = path[::4, :2]
    a, b = seg[:, :2], seg[:, 2:]
    ab = b - a
    t = np.clip(((p[:, None, :] - a[None]) * ab[None]).sum(-1) / (ab**2).sum(-1)[None], 0, 1)
    nearest = a[None] + t[..., None] * ab[None]
    clearance = np.hypot(*(p[:, None, :] - nearest).transpose(2, 0, 1)).min(axis=1)
    assert clearance.min() > 0.9  # 2.5 m half-width of the streets, minus the 1.5 m offset pass
    # and the town has shared facades (repeated texture: a test of aliasing), not only unique ones
    textures = {t.tobytes()[:400] for t in sim.world.textures}
    assert len(textures) < len(sim.world.textures)


def test_sessions_change_the_appearance_not_the_geometry() -> None:
    sims = {name: RoverSim(network_config(seed=4, session=name))
            for name in ("noon", "morning", "evening")}
    noon = sims["noon"]
    cam = noon.cfg.camera
    times = np.arange(0.0, 60.0, 3.0)
    means = {}
    for name, sim in sims.items():
        # the same geometry: the same walls, hit at the same depths from the same poses
        np.testing.assert_array_equal(sim.world.segments, noon.world.segments)
        imgs = []
        for t in times:
            tr = noon.truth(t)
            _, j, _, depth = cast_columns(sim.world, cam, tr.x_m, tr.y_m, tr.heading_rad)
            _, j0, _, depth0 = cast_columns(noon.world, cam, tr.x_m, tr.y_m, tr.heading_rad)
            np.testing.assert_array_equal(j, j0)
            np.testing.assert_array_equal(depth, depth0)
            # rendered for the same pose, in the session's light (its own clock's sun)
            imgs.append(sim.image(sim.truth(t)).astype(float))
        means[name] = float(np.mean(imgs))
        if name != "noon":
            ref = [noon.image(noon.truth(t)).astype(float) for t in times]
            diff = np.mean([np.abs(a - b).mean() for a, b in zip(imgs, ref, strict=True)])
            corr = np.mean([np.corrcoef(a.ravel(), b.ravel())[0, 1]
                            for a, b in zip(imgs, ref, strict=True)])
            print(f"\n{name}: mean grey {means[name]:.1f} (noon {means.get('noon', math.nan):.1f}),"
                  f" mean |difference| {diff:.1f}, correlation with noon {corr:.2f}")
            assert diff > 10.0  # another time of day and season: visibly different images
            assert corr > 0.5  # ... of the same place: still correlated
    assert means["evening"] < 0.8 * means["noon"] and means["morning"] < 0.9 * means["noon"]
    # the seasons really changed the textures (not only the light)
    changed = [np.abs(a - b).mean() for a, b in zip(sims["evening"].world.textures,
                                                    noon.world.textures, strict=True)]
    assert np.median(changed) > 5.0


def test_the_odometer_reads_the_modelled_speed_and_the_daemon_is_sent_it(tmp_path) -> None:
    model = OdometerModel(scale_error=0.035, noise_fraction=0.05, step_s=0.1, seed=17)
    sim = RoverSim(network_config(seed=4, odometer=model))
    # straight stretches (constant true speed): the reading's scale and noise are the model's
    ts = np.arange(0.0, 400.0, 0.1) + 0.05
    truths = [sim.truth(t) for t in ts]
    ratio = np.array([tr.odometer_mps / tr.speed_mps for tr in truths])
    assert ratio.mean() == pytest.approx(1.035, abs=0.005)  # 4000 samples: 0.08 % standard error
    assert ratio.std() == pytest.approx(0.05, rel=0.1)
    # deterministic for a seed, whatever order the instants are asked in
    again = RoverSim(network_config(seed=4, odometer=model))
    assert [again.truth(t).odometer_mps for t in ts[::-1][:50]] == \
        [tr.odometer_mps for tr in truths[::-1][:50]]
    ideal = RoverSim(network_config(seed=4, odometer=None))
    assert all(ideal.truth(t).odometer_mps == ideal.truth(t).speed_mps for t in ts[:50])
    # what the daemon receives: GPS_RAW_INT over real UDP, decoded by pymavlink
    rig = SimRig(network_config(seed=4, odometer=model), tmp_path).start()
    conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{rig.mavlink_port}",
                                      source_system=1, source_component=197)
    got = []
    try:
        deadline = time.monotonic() + 10.0
        while len(got) < 15 and time.monotonic() < deadline:
            conn.mav.heartbeat_send(18, 8, 0, 0, 0)
            msg = conn.recv_match(type="GPS_RAW_INT", blocking=True, timeout=0.5)
            if msg is not None:
                got.append(msg)
    finally:
        rig.stop()
        conn.close()
    assert len(got) >= 10
    off = []
    for m in got:
        t = m.time_usec * 1e-6 - rig.cfg.start_unix_s  # the instant it was sampled, to 1 us
        near = [rig.sim.truth(t + e) for e in (-2e-6, 0.0, 2e-6)]
        assert min(abs(m.vel * 1e-2 - tr.odometer_mps) for tr in near) <= 0.011
        off.append(abs(m.vel * 1e-2 - near[1].speed_mps))
    assert max(off) > 0.03  # the true speed is not what is sent
