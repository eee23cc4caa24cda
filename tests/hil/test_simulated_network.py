"""``skynav run --simulate`` on the street network: the summary judges every loop closure and
relocalization against the simulator's truth, and several sessions build one map.

The runs are in-process (``run_simulated``, what the command runs) with the real daemon against
the rig: the sensor on a pty, the autopilot on UDP, Zenoh on loopback, the simulated camera.
"""

from __future__ import annotations

import asyncio
import math
from pathlib import Path

import pytest
from skynav import config
from skynav.hil.rig import SimRig
from skynav.hil.rover_sim import network_config
from skynav.hil.simulate import (
    FALSE_LOOP_RADIUS_M,
    StepLog,
    judge_events,
    run_simulated,
)

pytestmark = pytest.mark.hil

NEW_KEYS = ("false_loops", "false_loop_closures", "false_relocalizations",
            "junction_loop_closures", "loop_closures", "relocalizations", "events_unjudged")


def test_loop_closures_are_judged_against_where_the_rover_truly_was(tmp_path: Path) -> None:
    """A constructed log: node 0 made at the start (the centre junction, heading north), node 1
    made 4 s later (6 m north). A closure to node 0 back at the start is true and at a junction;
    a closure to node 0 from 6 m north is false; so is a relocalization to node 1 from the start;
    a closure to a node nobody recorded is unjudged. All three closures are within 3 m of a
    junction (the centre, N at 2 m, the centre at 1.5 m), whatever their verdict."""
    rig = SimRig(network_config(seed=2), tmp_path)
    t0 = rig.clock.t0  # simulated time 0 at this host time (speed factor 1)
    steps = StepLog()
    steps.node_created_t = {0: t0, 1: t0 + 4.0}
    tour_s = rig.sim.duration_s
    steps.loop_closures = [(t0 + tour_s, 0, 0.0, 0.0), (t0 + 4.0, 0, 0.0, 0.0),
                           (t0 + 1.0, 7, 0.0, 0.0)]
    steps.relocalizations = [(t0 + tour_s, 1, 0.0, 0.0)]
    truth = {n: (rig.truth_at_mono(t).x_m, rig.truth_at_mono(t).y_m)
             for n, t in steps.node_created_t.items()}
    assert math.hypot(*truth[1]) == pytest.approx(6.0, abs=0.01)
    assert FALSE_LOOP_RADIUS_M < 6.0
    got = judge_events(rig, steps, truth)
    assert got == {"false_loops": 2, "false_loop_closures": 1, "false_relocalizations": 1,
                   "junction_loop_closures": 3, "events_unjudged": 1}


@pytest.mark.slow
def test_the_simulated_run_drives_the_network_and_reports_its_loops(tmp_path: Path) -> None:
    summary = asyncio.run(run_simulated(config.from_dict({}), tmp_path, 60.0, seed=1))
    print({k: summary[k] for k in NEW_KEYS}, summary["nodes"], summary["heading_error_deg_p95"])
    assert summary["route"] == "network"
    assert summary["odometer_scale_error"] == pytest.approx(0.035)
    assert all(isinstance(summary[k], int) for k in NEW_KEYS)
    assert summary["events_unjudged"] == 0  # every recognised node has a recorded truth
    assert summary["false_loops"] == summary["false_loop_closures"] + \
        summary["false_relocalizations"]
    assert summary["junction_loop_closures"] <= summary["loop_closures"]
    # what the CI checks of the README's first command (.ci/run)
    assert summary["loop_closures"] >= 1
    assert summary["false_loops"] == 0
    assert summary["node_position_error_m_max"] <= 3.0
    assert summary["exit_code"] == 0


SESSION_SPEED = 2.0  # simulated seconds per wall second: the first session's tour in 106 s
LATER_SESSION_S = 40.0  # wall seconds of each later session: 120 m of the tour


@pytest.fixture(scope="module")
def three_sessions(tmp_path_factory) -> dict:
    """Morning maps a whole tour; noon and evening restart the daemon on the stored map with the
    rover kidnapped a third and two thirds of the way round (run_simulated(sessions=3))."""
    base = config.from_dict({"simulation": {"speed_factor": SESSION_SPEED}})
    out = tmp_path_factory.mktemp("sessions")
    summary = asyncio.run(run_simulated(base, out, LATER_SESSION_S, seed=1, sessions=3))
    for s in summary["sessions"]:
        print(f"\n[{s['session']}] {s['driven_m']:.0f} m, relocalized after "
              f"{s['relocalized_after_m']:.1f} m, {s['nodes_added']} nodes added "
              f"({s['nodes_per_km']:.0f} per km, {s['nodes_per_km_vs_first']:.2f} of the first "
              f"session's), {s['loop_closures']} loop closures ({s['junction_loop_closures']} at "
              f"junctions), {s['false_loops']} false; node error max "
              f"{s['node_position_error_m_max']:.2f} m; heading p95 "
              f"{s['heading_error_deg_p95']:.2f} deg")
    return summary


@pytest.mark.slow
def test_three_sessions_build_one_map_and_relocalize_without_false_loops(three_sessions) -> None:
    s = three_sessions
    assert [x["session"] for x in s["sessions"]] == ["morning", "noon", "evening"]
    assert s["exit_code"] == 0 and all(x["exit_code"] == 0 for x in s["sessions"])
    first, *later = s["sessions"]
    assert first["relocalized_after_m"] == 0.0 and first["driven_m"] > 290.0  # a whole tour
    for x in later:
        # kidnapped, told nothing: it recognises a stored place in another light, and from then
        # on its new nodes lie in the stored map's frame
        assert math.isfinite(x["relocalized_after_m"]) and x["relocalizations"] >= 1
        assert x["node_position_error_m_max"] <= 3.0
    assert s["false_loops_all_sessions"] == 0


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="not met yet: in another light the later sessions add "
                   "0.6-1.2 of the first session's nodes per km (the views of the evening town "
                   "match the morning's too weakly); strict, so it says when it is met")
def test_later_sessions_add_at_most_a_fifth_of_the_first_sessions_nodes(three_sessions) -> None:
    assert all(x["nodes_per_km_vs_first"] <= 0.2 for x in three_sessions["sessions"][1:])
