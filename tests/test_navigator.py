"""The whole model in closed loop on the simulated rover, judged against the ground truth."""

from __future__ import annotations

import math

import numpy as np
import pytest
from skynav.core.errors import ParameterError
from skynav.core.navigator import FrameInput, HeadingInput, Navigator
from skynav.core.params import NavParams
from skynav.hil.rover_sim import RoverSim, SimConfig

# Two laps of a 16 m square at 5 frames per second (0.3 m per frame): long enough for 8 m
# sequences and a revisit, short enough for the run without the JIT (every frame there costs
# about 0.2 s, most of it in the attractor networks).
RATE_HZ = 5.0


@pytest.fixture(scope="module")
def two_laps():
    sim = RoverSim(SimConfig(seed=5, laps=2, side_m=16.0, rate_hz=RATE_HZ))
    return list(sim.steps())


def _drive(steps, params: NavParams, heading_sigma_deg: float = 1.0, seed: int = 0):
    nav = Navigator(params)
    nav.reset(steps[0].x_m, steps[0].y_m, 0.0, steps[0].heading_rad)
    rng = np.random.default_rng(seed)
    outs = []
    for st in steps:
        noisy = st.heading_rad + math.radians(heading_sigma_deg) * rng.standard_normal()
        h = HeadingInput(noisy, math.radians(heading_sigma_deg) ** 2, True)
        outs.append(nav.step(FrameInput(st.image, 1.0 / RATE_HZ, h, speed_mps=st.speed_mps,
                                        t_s=st.t_s)))
    return nav, outs


def _heading_err_deg(a: float, b: float) -> float:
    return abs(math.degrees(math.remainder(a - b, 2 * math.pi)))


# the defaults: gradient-orientation histograms, nodes every metre, 8 m sequences
REVISIT_PARAMS = NavParams(mode="absolute")


def test_absolute_mode_tracks_truth_and_reuses_the_map(two_laps) -> None:
    nav, outs = _drive(two_laps, REVISIT_PARAMS)
    pos_err = [
        math.hypot(o.x_m - s.x_m, o.y_m - s.y_m) for o, s in zip(outs, two_laps, strict=True)
    ]
    # 128 m driven with exact speed and a 1-degree compass: odometry alone would drift ~1 m at most
    assert np.median(pos_err) < 1.0
    assert max(pos_err) < 4.0
    # the second lap revisits: most of its frames land on existing nodes instead of creating new
    # ones
    # the second lap revisits: it lands on first-lap nodes, and only on nodes of the right place
    created_at = {}
    revisit_dist = []
    for o, s in zip(outs, two_laps, strict=True):
        if o.node_event == "created":
            created_at[o.node_id] = (s.x_m, s.y_m)
        elif o.node_event in ("closed_loop", "revisited"):
            cx, cy = created_at[o.node_id]
            revisit_dist.append(math.hypot(cx - s.x_m, cy - s.y_m))
    assert len(revisit_dist) >= 10
    assert max(revisit_dist) < 3.0  # no false loop closure
    # nodes by distance: about one per metre of the first lap, few new ones on the second
    lap_m = 4 * 16.0
    assert 0.8 * lap_m < nav.map.n_nodes < 1.3 * lap_m
    first_recognition = next(s.t_s for o, s in zip(outs, two_laps, strict=True)
                             if o.recognised and o.node_event != "stayed")
    assert first_recognition < lap_m / two_laps[1].speed_mps + 8.0  # within 8 s of the revisit
    # the reported heading is the skylight heading; the head-direction packet agrees within a cell
    assert all(o.heading_valid and o.heading_source == "skylight" for o in outs)
    assert _heading_err_deg(nav.hd.heading_rad(), two_laps[-1].heading_rad) < 10.0
    assert {o.match_mode for o in outs[1:]} == {"absolute"}  # frame 0: an empty map


def test_absolute_heading_beats_baseline_on_the_same_run(two_laps) -> None:
    lap = two_laps[: len(two_laps) // 2]  # one lap: the baseline's relative heading drifts already
    _, abs_out = _drive(lap, NavParams(mode="absolute"))
    _, base_out = _drive(lap, NavParams(mode="baseline"))
    e_abs = [
        _heading_err_deg(o.heading_rad, s.heading_rad)
        for o, s in zip(abs_out, lap, strict=True)
    ]
    e_base = [
        _heading_err_deg(o.heading_rad, s.heading_rad)
        for o, s in zip(base_out, lap, strict=True)
    ]
    assert np.median(e_abs) < 2.0
    assert np.median(e_base) > np.median(e_abs)
    assert not any(o.heading_valid for o in base_out)  # baseline never claims an absolute heading
    # baseline compares every template at every shift; absolute only the heading candidates
    n_abs = sum(o.match_comparisons for o in abs_out)
    n_base = sum(o.match_comparisons for o in base_out)
    assert n_base > 5 * n_abs


def test_invalid_heading_falls_back_and_is_never_reported_valid(two_laps) -> None:
    nav = Navigator(NavParams(mode="absolute"))
    s0 = two_laps[0]
    nav.reset(s0.x_m, s0.y_m, 0.0, s0.heading_rad)
    outs = [
        nav.step(FrameInput(s.image, 0.1, HeadingInput(), speed_mps=s.speed_mps))
        for s in two_laps[:30]
    ]
    assert not any(o.heading_valid for o in outs)
    assert all(o.heading_source == "network" for o in outs)
    assert {o.match_mode for o in outs[1:]} == {"fallback"}  # baseline search, absolute mode
    # a sample whose sigma exceeds the gate is not fused either
    wide = HeadingInput(s0.heading_rad, math.radians(30.0) ** 2, True)
    assert not nav.step(FrameInput(s0.image, 0.1, wide, speed_mps=0.0)).heading_valid


def test_external_speed_is_used_and_reported(two_laps) -> None:
    nav = Navigator()
    s0 = two_laps[0]
    nav.reset(0.0, 0.0, 0.0, 0.0)
    h = HeadingInput(0.0, 1e-4, True)
    out = nav.step(FrameInput(s0.image, 0.5, h, speed_mps=2.0))
    assert out.speed_source == "external"
    out = nav.step(FrameInput(s0.image, 0.5, h, speed_mps=2.0))
    assert out.x_m == pytest.approx(2.0, abs=1e-9)  # 2 m/s for 2 x 0.5 s north, first step included
    out = nav.step(FrameInput(two_laps[5].image, 0.1, h))
    assert out.speed_source == "visual"


def test_timer_gives_stage_times_and_core_reads_no_clock(two_laps) -> None:
    ticks = iter(range(1000))
    nav = Navigator()
    out = nav.step(
        FrameInput(two_laps[0].image, 0.1, HeadingInput(0.0, 1e-4, True)),
        timer=lambda: float(next(ticks)),
    )
    assert set(out.stage_s) == {
        "templates",
        "odometry",
        "head_direction",
        "grid_cells",
        "sequence",
        "topomap",
        "total",
    }
    assert out.stage_s["total"] == 7.0  # eight clock reads, one per stage boundary
    assert nav.step(FrameInput(two_laps[1].image, 0.1)).stage_s == {}


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("mode", "relative"),
        ("gc_n", 1),
        ("patch_size", 4),
        ("vt_threshold", -1.0),
        ("camera_fov_deg", math.nan),
    ],
)
def test_bad_parameters_name_the_field(field: str, value: object) -> None:
    with pytest.raises(ParameterError) as e:
        NavParams(**{field: value})
    assert e.value.name == field


def test_bad_dt_is_rejected() -> None:
    with pytest.raises(ValueError, match="dt_s"):
        Navigator().step(FrameInput(None, -0.1))


# ------------------------------------------------------------------ hand-made worlds


def _world(n_places: int, seed: int = 11) -> list[np.ndarray]:
    """One random texture per metre of a route (the view at each place)."""
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (32, 64), dtype=np.uint8) for _ in range(n_places)]


def _view(world: list[np.ndarray], x: float, rng: np.random.Generator) -> np.ndarray:
    """The view at x metres along the route: the nearest place, with sensor noise."""
    img = world[int(round(x))].astype(np.float64) + rng.normal(0, 8, (32, 64))
    return np.clip(img, 0, 255).astype(np.uint8)


def _map_of(nav: Navigator) -> dict:
    from skynav.replay.image_replay import map_arrays

    return map_arrays(nav)


def _drive_route(nav, world, xs, heading, rng, origin=(0.0, 0.0), dt=0.5):
    outs = []
    prev = xs[0]
    for x in xs:
        speed = (x - prev) / dt
        prev = x
        h = HeadingInput(heading + math.radians(1) * rng.standard_normal(), math.radians(1) ** 2,
                         True)
        outs.append(nav.step(FrameInput(_view(world, x, rng), dt, h, speed_mps=speed)))
    return outs


def test_kidnapped_rover_relocalizes_on_a_route_driven_at_another_speed_with_a_stop() -> None:
    world = _world(140)
    rng = np.random.default_rng(0)
    nav = Navigator(NavParams())
    nav.reset(0.0, 0.0, 0.0, 0.0)
    _drive_route(nav, world, np.arange(0.0, 139.0, 1.0), 0.0, rng)  # the map: 2 m/s
    stored = nav.map.n_nodes
    created_x = {i: float(nav.map.node(i).x) for i in range(stored)}

    lost = Navigator(NavParams())
    lost.load_map(_map_of(nav), "hog")
    assert not lost.localized
    # again from 30 m (unknown to the rover) at 1.6 m/s, a 10 s stop at 60 m, then 0.7 m/s
    xs = list(np.arange(30.0, 60.0, 0.8)) + [60.0] * 20 + list(np.arange(60.0, 130.0, 0.35))
    outs = _drive_route(lost, world, np.array(xs), 0.0, rng)
    events = [o.node_event for o in outs]
    assert "relocalized" in events
    k = events.index("relocalized")
    assert xs[k] - xs[0] <= 1.5 * NavParams().seq_length_m  # after about one sequence
    assert not outs[k - 1].localized and outs[k].localized
    wrong = [abs(created_x[o.node_id] - x) for o, x in zip(outs, xs, strict=True)
             if o.recognised and o.node_id < stored and abs(created_x[o.node_id] - x) > 2.0]
    assert wrong == []
    after = [o for o in outs[k:] if o.recognised]
    assert len(after) > 0.8 * len(outs[k:])
    assert sum(o.node_event == "created" for o in outs[k:]) <= 3  # the map is reused
    # the position after relocalization is the map's (node 0 at the route's start)
    assert abs(outs[-1].x_m - xs[-1]) < 2.0


def test_a_corridor_of_look_alike_places_is_told_apart_by_the_heading_only() -> None:
    world = _world(50, seed=3)
    rng = np.random.default_rng(1)
    route = np.arange(0.0, 49.0, 1.0)
    for mode, expect_right in (("absolute", True), ("baseline", False)):
        params = NavParams(mode=mode)
        nav = Navigator(params)
        # the same-looking corridor driven north, then, far away, driven east
        nav.reset(0.0, 0.0, 0.0, 0.0)
        _drive_route(nav, world, route, 0.0, rng)
        north_nodes = nav.map.n_nodes
        nav.reset(0.0, 500.0, 0.0, math.pi / 2)
        _drive_route(nav, world, route, math.pi / 2, rng)
        lost = Navigator(params)
        lost.load_map(_map_of(nav), params.template_kind)
        if mode == "baseline":
            # NeuroSLAM is told its heading once; here it is told wrong (east): its relative
            # heading orients the sequence walk of (6.2) and it takes the wrong corridor, which a
            # measured heading cannot do
            lost.set_heading(math.pi / 2)
        outs = _drive_route(lost, world, np.arange(10.0, 46.0, 0.5), 0.0, rng)
        rec = [o for o in outs if o.recognised]
        if expect_right:
            # heading north: only the northbound corridor's nodes are candidates
            assert len(rec) > 0.5 * len(outs)
            assert all(o.node_id < north_nodes for o in rec)
        else:
            assert rec and not all(o.node_id < north_nodes for o in rec)


def test_load_map_checks_the_descriptor_kind_and_shape() -> None:
    world = _world(30)
    rng = np.random.default_rng(4)
    nav = Navigator(NavParams())
    nav.reset(0.0, 0.0, 0.0, 0.0)
    _drive_route(nav, world, np.arange(0.0, 29.0, 0.5), 0.0, rng)
    arrays = _map_of(nav)
    # the map store labels 2D rows "patch2d": hog rows have a shape only hog has, so they load
    Navigator(NavParams()).load_map(arrays, "patch2d")
    with pytest.raises(ValueError, match="seqslam"):
        Navigator(NavParams()).load_map(arrays, "patch2d", descriptor_kind="seqslam")
    # seqslam and patch2d rows have the same shape: a rank label is not enough
    seq = Navigator(NavParams(template_kind="seqslam"))
    seq.reset(0.0, 0.0, 0.0, 0.0)
    _drive_route(seq, world, np.arange(0.0, 29.0, 0.5), 0.0, rng)
    with pytest.raises(ValueError, match="patch2d"):
        Navigator(NavParams(template_kind="seqslam")).load_map(_map_of(seq), "patch2d")
    Navigator(NavParams(template_kind="seqslam")).load_map(_map_of(seq), "patch2d", "seqslam")
    with pytest.raises(ValueError, match="shape"):
        Navigator(NavParams(hog_bins=12)).load_map(arrays, "hog")


def test_the_gated_candidates_are_those_of_the_model_whatever_the_map_size(two_laps) -> None:
    """Tracked on a stored map of 3 000 nodes, every frame's sequence candidates are exactly the
    nodes the model names (docs/model.md, (6.2) and the position gate), counted here from the
    map's positions by brute force: within max(4 sigma, 8 m) of the pose, heading within 60 deg
    forward or reversed, not the rover's own nodes of the last L + place radius metres."""
    rng = np.random.default_rng(3)
    n = 3000
    params = NavParams()
    shape = Navigator(params).descriptor.shape
    turn = np.cumsum(rng.normal(0.0, 0.6, n))  # a tangled route: many nodes near the rover
    step = np.column_stack([np.cos(turn), np.sin(turn), np.zeros(n)])
    xyz = np.cumsum(step, axis=0)
    delta = np.diff(xyz, axis=0)
    arrays = {
        "pos": np.column_stack([xyz, np.mod(turn, 2 * math.pi)]),
        "template_id": np.arange(n, dtype=np.int32),
        "gc_centre": np.zeros((n, 3), np.float32), "hd_centre": np.zeros((n, 2), np.float32),
        "created_t": np.zeros(n), "edge_src": np.arange(n - 1, dtype=np.int32),
        "edge_dst": np.arange(1, n, dtype=np.int32), "edge_delta": delta,
        "edge_bearing": np.mod(np.arctan2(delta[:, 1], delta[:, 0]), 2 * math.pi),
        "data": np.abs(rng.normal(0.0, 0.1, (n, *shape))).astype(np.float32),
        "headings": np.mod(turn, 2 * math.pi), "tags": np.arange(n, dtype=np.int64),
    }
    nav = Navigator(params)
    nav.load_map(arrays, "hog")
    start = arrays["pos"][n // 2]
    nav.reset(float(start[0]), float(start[1]), 0.0, two_laps[0].heading_rad)
    odo, made_at, checked, total = 0.0, {}, 0, 0
    for st in two_laps[:80]:
        psi = st.heading_rad
        o = nav.step(FrameInput(st.image, 1.0 / RATE_HZ, HeadingInput(psi, 1e-6, True),
                                speed_mps=st.speed_mps))
        odo += st.speed_mps / RATE_HZ
        if o.node_event == "created":
            made_at[o.node_id] = odo
        if o.node_event not in ("stayed", "created"):
            continue  # the pose moved with a recognition
        pos = nav.map.positions()
        gate = max(params.pos_gate_sigmas * o.position_sigma_m, params.pos_gate_min_m)
        near = np.sum((pos[:, :3] - np.array(nav.position())) ** 2, axis=1) < gate * gate
        off = np.abs(np.angle(np.exp(1j * (psi - pos[:, 3]))))
        heading_ok = (off < math.radians(60)) | (math.pi - off < math.radians(60))
        recent = np.zeros(len(pos), bool)
        for i, at in made_at.items():
            recent[i] = odo - at < params.seq_length_m + params.place_radius_m
        want = int(np.sum(near & heading_ok & ~recent))
        assert o.n_candidates == want, (st.t_s, o.n_candidates, want)
        checked += 1
        total += want
    assert checked > 60 and len(made_at) > 10 and total > 5 * checked
