"""``skynav run --simulate``: the daemon's main job on a built-in simulated rover.

Every device is replaced by the HIL simulators behind the real interfaces (a pseudo-terminal
speaking
the sensor's serial protocol, a fake autopilot on UDP, a loopback Zenoh endpoint, a rendered
camera),
the real daemon runs against them, and at the end the heading that the autopilot actually received
over MAVLink is scored against the simulator's truth and the map is drawn over the true path.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from skynav.config import Config, defaults, from_dict
from skynav.rotations import yaw_of_quaternion
from skynav.supervisor import Supervisor
from skynav.topics import CoreStep

from .rig import SimRig
from .rover_sim import RoverSim, SimConfig, network_config

log = logging.getLogger("skynav.simulate")


def simulated_config(base: Config, rig: SimRig, work_dir: Path) -> Config:
    """The configuration with every device pointed at the simulators."""
    data: dict[str, Any] = {s: dict(v) for s, v in base.sections.items()}
    # absolute, as the configuration asks (the work folder may be given relative: `--out`)
    data["vehicle"]["state_dir"] = str(Path(work_dir).resolve())
    data["skylight"].update(source="serial", port=str(Path(rig.sensor_path).resolve()),
                            units=rig.unit_mounts())
    data["camera"].update(source="simulated")
    data["attitude"].update(source="autopilot")
    data["mavlink"].update(enabled=True, url=f"udpout:127.0.0.1:{rig.mavlink_port}")
    if data["zenoh"] == defaults()["zenoh"]:  # no [zenoh] of the user's: a free loopback port
        data["zenoh"].update(
            enabled=True,
            mode="peer",
            connect=[],
            listen=[f"tcp/127.0.0.1:{rig.zenoh_port}"],
            multicast_scouting=False,
        )
    # else the file's [zenoh] as written (e.g. a client of a router); [ros2] is always the file's
    data["site"].update(latitude_deg=rig.cfg.latitude_deg, longitude_deg=rig.cfg.longitude_deg)
    data["model"] = {f: getattr(base.model, f) for f in base.model.__dataclass_fields__}
    return from_dict(data, source=f"{base.source} (simulated)")


def zenoh_line(cfg: Config) -> str:
    """Where a reader finds the simulated daemon: its Zenoh endpoints, key prefix and key id."""
    z = cfg["zenoh"]
    if not z["enabled"]:
        return "zenoh: disabled"
    where = ", ".join([*(f"listening on {e}" for e in z["listen"]),
                       *(f"connecting to {e}" for e in z["connect"])]) or "no endpoints"
    key_id = z["signing_key_id"] or cfg.vehicle.name
    signing = f"signed, key id {key_id}" if z["signing_key"] else "unsigned (no signing_key)"
    ros2 = (f"; ROS 2 domain {cfg['ros2']['domain_id']}" if cfg["ros2"]["enabled"] else "")
    return (f"zenoh: {z['mode']} {where}; keys skynav/{cfg.vehicle.name}/...; {signing}{ros2}")


@dataclass
class StepLog:
    """What the simulated run records of the core's steps, on the host monotonic clock (s)."""

    first_frame_t: float = math.nan
    last_frame_t: float = math.nan
    node_created_t: dict[int, float] = field(default_factory=dict)
    # (t_mono, node id, x_m, y_m) of every recognised place, by kind
    loop_closures: list[tuple[float, int, float, float]] = field(default_factory=list)
    relocalizations: list[tuple[float, int, float, float]] = field(default_factory=list)

    def __call__(self, step: CoreStep) -> None:
        out, t_mono = step.out, step.t_mono
        if math.isnan(self.first_frame_t):
            self.first_frame_t = t_mono
        self.last_frame_t = t_mono
        if out.node_event == "created":
            self.node_created_t.setdefault(out.node_id, t_mono)
        elif out.node_event == "closed_loop":
            self.loop_closures.append((t_mono, out.node_id, out.x_m, out.y_m))
        elif out.node_event == "relocalized":
            self.relocalizations.append((t_mono, out.node_id, out.x_m, out.y_m))


# The route: the street network of hil/road_network.py (a 3 x 3 grid of 8 m blocks). Its first
# leg, a figure-8 of 59 m, takes 39 s at 1.5 m/s: the default 60 s run drives the figure-8's
# first half a second time (loop closures, at the centre junction too).
# A loop closure or relocalization to a node made farther than this from where the rover truly
# is counts as false (m): beyond the node spacing and the dead-reckoning error of a short run.
FALSE_LOOP_RADIUS_M = 3.0
# A loop closure within this distance of a junction of the network is a junction closure (m).
JUNCTION_RADIUS_M = 3.0
# Sessions of a multi-session run, in order: each is a time of day and a season (rover_sim).
SESSION_ORDER = ("morning", "noon", "evening")
# Wall seconds a session's daemon takes to start (kernels cached) before the first frame.
SESSION_START_UP_S = 8.0


def _fresh_map(work_dir: Path) -> None:
    map_file = work_dir / "map.sqlite"
    for suffix in ("", "-wal", "-shm"):
        Path(str(map_file) + suffix).unlink(missing_ok=True)


def route_config(seed: int, duration_s: float, session: str = "noon",
                 speed_factor: float = 1.0) -> SimConfig:
    """The simulated run's route: the street network in a session's light, with enough tours
    for ``duration_s`` wall seconds (and a margin for the start-up)."""
    cfg = network_config(seed, session)
    tour_s = RoverSim(cfg).duration_s
    cfg.laps = max(1, math.ceil(duration_s * speed_factor * 1.5 / tour_s))
    return cfg


async def _run_session(base: Config, rig: SimRig, work_dir: Path, duration_s: float,
                       on_status=None) -> tuple[Supervisor, StepLog, int]:
    cfg = simulated_config(base, rig, work_dir)
    log.info("%s", zenoh_line(cfg))
    steps = StepLog()
    rig.start()
    try:
        sup = Supervisor(cfg, duration_s=duration_s, on_status=on_status, on_step=steps,
                         simulator=rig)
        exit_code = await sup.run()
    finally:
        rig.stop()
    return sup, steps, exit_code


async def run_simulated(
    base: Config, work_dir: Path, duration_s: float, seed: int, on_status=None,
    sessions: int = 1,
) -> dict[str, Any]:
    """The simulated run: one session on a fresh map, or ``sessions`` (2 or 3) sessions that
    build one map (:func:`run_sessions`). Writes ``summary.json`` and ``map.png``."""
    work_dir.mkdir(parents=True, exist_ok=True)
    _fresh_map(work_dir)  # a simulated run starts a fresh map each time
    if sessions > 1:
        return await run_sessions(base, work_dir, duration_s, seed, SESSION_ORDER[:sessions],
                                  on_status=on_status)
    sim_cfg = route_config(seed, duration_s, speed_factor=base.simulation.speed_factor)
    rig = SimRig(sim_cfg, work_dir, speed_factor=base.simulation.speed_factor)
    sup, steps, exit_code = await _run_session(base, rig, work_dir, duration_s, on_status)
    summary = score(rig, sup, steps)
    summary["exit_code"] = exit_code
    summary["map_png"] = str(plot_run(rig, sup, steps, work_dir / "map.png"))
    (work_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


async def run_sessions(
    base: Config, work_dir: Path, duration_s: float, seed: int,
    sessions: tuple[str, ...] = SESSION_ORDER, on_status=None,
) -> dict[str, Any]:
    """Several sessions build one map. The first (``sessions[0]``, a time of day and a season:
    ``SESSION_ORDER``) maps a whole tour of the network on a fresh map, so every later place is
    in it; session k restarts the daemon on the stored map with the rover kidnapped to k /
    len(sessions) of the way round the tour (the daemon is told nothing) and drives
    ``duration_s`` wall seconds in its own light. The summary has the first session's figures
    (as a single run's) and ``sessions``: per session relocalized after (m driven), nodes added
    per km and its ratio to the first session's, loop closures, false loops. Node truth carries
    over from session to session, so a relocalization to an earlier session's node is judged
    against where that node was really made."""
    speed = base.simulation.speed_factor
    node_truth: dict[int, tuple[float, float]] = {}
    per_session: list[dict[str, Any]] = []
    first: dict[str, Any] = {}
    origin = (0.0, 0.0)
    codes: list[int] = []
    for k, name in enumerate(sessions):
        sim_cfg = network_config(seed, name, laps=3)
        tour_s = RoverSim(sim_cfg).lap_length_m / sim_cfg.speed_mps
        # the first session: one tour and the start-up (the rig's clock runs from before it)
        wall_s = tour_s / speed + SESSION_START_UP_S if k == 0 else duration_s
        rig = SimRig(sim_cfg, work_dir / f"rig-{name}", speed_factor=speed,
                     time_offset_s=tour_s * k / len(sessions))
        sup, steps, code = await _run_session(base, rig, work_dir, wall_s, on_status)
        codes.append(code)
        if k == 0 and not math.isnan(steps.first_frame_t):
            t0 = rig.truth_at_mono(steps.first_frame_t)
            origin = (t0.x_m, t0.y_m)  # the map's origin in the world
        node_truth.update(node_truth_of(rig, steps))
        s = {"session": name, "exit_code": code,
             **session_figures(rig, sup, steps, node_truth, origin, fresh_map=k == 0)}
        _, errs, _ = heading_errors(rig, _time_base(sup))
        s["heading_error_deg_p95"] = float(np.percentile(errs, 95)) if errs.size else math.nan
        if k == 0:
            first = score(rig, sup, steps)
            first["map_png"] = str(plot_run(rig, sup, steps, work_dir / "map.png"))
        per_session.append(s)
    base_rate = per_session[0]["nodes_per_km"]
    for s in per_session:
        s["nodes_per_km_vs_first"] = s["nodes_per_km"] / base_rate if base_rate > 0 else math.nan
    summary = dict(first)
    summary["exit_code"] = next((c for c in codes if c != 0), 0)
    summary["sessions"] = per_session
    summary["false_loops_all_sessions"] = sum(s["false_loops"] for s in per_session)
    (work_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def heading_errors(rig: SimRig, time_base: str = "local"
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(arrival time s since the rig started, absolute error deg, declared sigma deg) of every
    ODOMETRY the fake autopilot decoded, against the simulator's truth at the time the message
    says it is valid (``time_usec`` in the ``"local"`` time base, which the autopilot fuses it at;
    the arrival in the other). The sigma is the yaw entry of the message's pose covariance
    (index 20, rad^2)."""
    t, err, sigma = [], [], []
    for r in rig.fake_autopilot.messages("ODOMETRY"):
        yaw = yaw_of_quaternion(r.msg.q)  # type: ignore[attr-defined]
        truth = rig.truth_at_mono(r.valid_at_mono(time_base))
        t.append(r.t_mono - rig.clock.t0)
        err.append(abs(math.degrees(math.remainder(yaw - truth.heading_rad, 2 * math.pi))))
        var = float(r.msg.pose_covariance[20])  # type: ignore[attr-defined]
        sigma.append(math.degrees(math.sqrt(var)) if var > 0 else math.nan)
    return np.array(t), np.array(err), np.array(sigma)


def _time_base(sup: Supervisor) -> str:
    return str(sup.cfg.sections["mavlink"].get("time_base", "local"))


def score(rig: SimRig, sup: Supervisor, steps: StepLog) -> dict[str, Any]:
    """Heading error of the ODOMETRY messages the fake autopilot decoded, against the truth at their
    valid time (``heading_errors``); message rate; every node's position error; map size and
    loop closures."""
    odo = rig.fake_autopilot.messages("ODOMETRY")
    hb = rig.fake_autopilot.messages("HEARTBEAT")
    base = _time_base(sup)
    _, errs, sigmas = heading_errors(rig, base)
    lat = np.array([1e3 * (r.t_mono - r.valid_at_mono()) for r in odo] if base == "local" else [])
    span = (odo[-1].t_mono - odo[0].t_mono) if len(odo) > 1 else 0.0
    err_m, unscored = node_errors(rig, sup, steps)
    e = errs if errs.size else np.array([math.nan])
    n_km = max(driven_m(rig, steps) / 1000.0, 1e-9)
    events = judge_events(rig, steps, node_truth_of(rig, steps))
    return {
        "odometry_messages": len(odo),
        "odometry_rate_hz": (len(odo) - 1) / span if span > 0 else 0.0,
        "heartbeats_received": len(hb),
        # arrival - time_usec: publishing and transport (the scoring above uses time_usec)
        "odometry_latency_ms_median": float(np.median(lat)) if lat.size else math.nan,
        "odometry_latency_ms_p99": float(np.percentile(lat, 99)) if lat.size else math.nan,
        "heading_error_deg_median": float(np.median(e)),
        "heading_error_deg_p95": float(np.percentile(e, 95)),
        "heading_error_deg_max": float(np.max(e)),
        # what an EKF needs: the share of messages whose error is within 3 declared sigma
        "heading_within_3sigma": float(np.mean(errs <= 3.0 * sigmas)) if errs.size else math.nan,
        "node_position_error_m_rms": float(np.sqrt(np.mean(err_m**2))) if err_m.size else math.nan,
        "node_position_error_m_max": float(np.max(err_m)) if err_m.size else math.nan,
        "nodes_scored": int(err_m.size),
        "nodes_unscored": unscored,
        "nodes": sup.core.nav.map.n_nodes,
        "edges": sup.core.nav.map.n_edges,
        "templates": len(sup.core.nav.templates),
        "nodes_per_km": sup.core.nav.map.n_nodes / n_km,
        "loop_closures": len(steps.loop_closures),
        "relocalizations": len(steps.relocalizations),
        **events,
        "route": rig.cfg.route,
        "odometer_scale_error": rig.cfg.odometer.scale_error if rig.cfg.odometer else 0.0,
        "core_steps": sup.core.steps,
        "core_step_ms_median": float(np.median(sup.core.step_ms)) if sup.core.step_ms else math.nan,
        "dropped_frames": sup.core.dropped_frames,
        "degraded_at_end": sup.degraded.describe(),
    }


def driven_m(rig: SimRig, steps: StepLog, until_mono: float = math.inf) -> float:
    """True distance driven (m) from the first frame to the last (or to ``until_mono``)."""
    if math.isnan(steps.first_frame_t):
        return 0.0
    t1 = min(steps.last_frame_t, until_mono)
    ts = np.linspace(steps.first_frame_t, t1, max(int((t1 - steps.first_frame_t) * 20), 2))
    xy = np.array([(tr.x_m, tr.y_m) for tr in (rig.truth_at_mono(t) for t in ts)])
    return float(np.sum(np.hypot(*np.diff(xy, axis=0).T)))


def node_truth_of(rig: SimRig, steps: StepLog) -> dict[int, tuple[float, float]]:
    """Where (world x, y metres) the rover truly was when it made each node of this run."""
    out = {}
    for node, t in steps.node_created_t.items():
        tr = rig.truth_at_mono(t)
        out[node] = (tr.x_m, tr.y_m)
    return out


def judge_events(rig: SimRig, steps: StepLog,
                 node_truth: dict[int, tuple[float, float]]) -> dict[str, int]:
    """Loop closures and relocalizations against the truth: false where the recognised node was
    made more than ``FALSE_LOOP_RADIUS_M`` from where the rover truly was (a node without a
    recorded truth counts as unjudged); loop closures within ``JUNCTION_RADIUS_M`` of a junction of
    the road network count as junction closures."""
    junctions = list(rig.sim.network.junctions.values()) if rig.sim.network else []
    out = {"false_loops": 0, "false_loop_closures": 0, "false_relocalizations": 0,
           "junction_loop_closures": 0, "events_unjudged": 0}
    for kind, events in (("loop", steps.loop_closures), ("reloc", steps.relocalizations)):
        for t, node, _, _ in events:
            tr = rig.truth_at_mono(t)
            if kind == "loop" and any(math.hypot(tr.x_m - jx, tr.y_m - jy) <= JUNCTION_RADIUS_M
                                      for jx, jy in junctions):
                out["junction_loop_closures"] += 1
            made = node_truth.get(node)
            if made is None:
                out["events_unjudged"] += 1
                continue
            if math.hypot(tr.x_m - made[0], tr.y_m - made[1]) > FALSE_LOOP_RADIUS_M:
                out["false_loops"] += 1
                out["false_loop_closures" if kind == "loop" else "false_relocalizations"] += 1
    return out


def session_figures(rig: SimRig, sup: Supervisor, steps: StepLog,
                    node_truth: dict[int, tuple[float, float]],
                    origin: tuple[float, float], fresh_map: bool) -> dict[str, Any]:
    """One session of a multi-session run: how far it drove before it relocalized on the stored
    map (m; NaN if it never did, 0 on a ``fresh_map``), the nodes it added per km, its loop
    closures and false loops, and the error of the nodes it made once relocalized, in the stored
    map's frame (``origin``: the world position of the map's origin)."""
    km = max(driven_m(rig, steps) / 1000.0, 1e-9)
    added = len(steps.node_created_t)
    if steps.relocalizations:
        t_reloc = steps.relocalizations[0][0]
        reloc_m = driven_m(rig, steps, until_mono=t_reloc)
    else:
        t_reloc, reloc_m = math.inf, (0.0 if added == sup.core.nav.map.n_nodes else math.nan)
    pos = sup.core.nav.map.positions()
    errs = [math.hypot(pos[n][0] - (node_truth[n][0] - origin[0]),
                       pos[n][1] - (node_truth[n][1] - origin[1]))
            for n, t in steps.node_created_t.items()
            if (t > t_reloc or not steps.relocalizations) and n < len(pos)]
    return {
        "driven_m": km * 1000.0,
        "relocalized_after_m": reloc_m,
        "nodes_added": added,
        "nodes_per_km": added / km,
        "loop_closures": len(steps.loop_closures),
        "relocalizations": len(steps.relocalizations),
        **judge_events(rig, steps, node_truth),
        "node_position_error_m_max": float(max(errs)) if errs else math.nan,
    }


def truth_path(rig: SimRig, steps: StepLog, n: int = 2000) -> list[tuple[float, float]]:
    """The true path from the first frame to now, in the map's frame (its origin is the rover's
    position at the first frame; the heading is absolute, so there is no rotation)."""
    if math.isnan(steps.first_frame_t):
        return [(0.0, 0.0)]
    t0 = rig.truth_at_mono(steps.first_frame_t)
    ts = np.linspace(steps.first_frame_t, steps.last_frame_t, n)
    return [(tr.x_m - t0.x_m, tr.y_m - t0.y_m) for tr in (rig.truth_at_mono(t) for t in ts)]


def node_errors(rig: SimRig, sup: Supervisor, steps: StepLog) -> tuple[np.ndarray, int]:
    """Distance (m) of every node from the true position at its creation, in the map's frame; and
    the number of nodes that could not be scored (no recorded creation: none in a fresh run)."""
    pos = sup.core.nav.map.positions()
    if math.isnan(steps.first_frame_t):
        return np.zeros(0), len(pos)
    t0 = rig.truth_at_mono(steps.first_frame_t)
    out = []
    for i, p in enumerate(pos):
        t = steps.node_created_t.get(i)
        if t is None:
            continue
        tr = rig.truth_at_mono(t)
        out.append(math.hypot(p[0] - (tr.x_m - t0.x_m), p[1] - (tr.y_m - t0.y_m)))
    return np.array(out), len(pos) - len(out)


def plot_run(rig: SimRig, sup: Supervisor, steps: StepLog, path: Path) -> Path:
    """The map over the true path (one origin), loop closures and relocalizations marked; and the
    heading error the autopilot received, over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    truth = np.array(truth_path(rig, steps))
    pos = sup.core.nav.map.positions()
    edges = sup.core.nav.map.edges()
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(12, 6), dpi=100,
                                  gridspec_kw={"width_ratios": [1, 1.2]})
    ax.plot(truth[:, 1], truth[:, 0], color="0.75", lw=4, label="true path", zorder=1)
    for s, d in zip(edges.src, edges.dst, strict=True):
        ax.plot(pos[[s, d], 1], pos[[s, d], 0], color="tab:blue", lw=0.6, zorder=2)
    ax.scatter(pos[:, 1], pos[:, 0], s=6, color="tab:blue", label=f"{len(pos)} nodes", zorder=3)
    for events, colour, marker, label in (
        (steps.loop_closures, "tab:green", "o", "loop closure"),
        (steps.relocalizations, "tab:red", "s", "relocalization"),
    ):
        if events:
            ev = np.array([(x, y) for _, _, x, y in events])
            ax.scatter(ev[:, 1], ev[:, 0], s=40, facecolors="none", edgecolors=colour,
                       marker=marker, label=f"{len(events)} {label}s", zorder=4)
    ax.plot([0], [0], marker="+", color="k", ms=12, label="start (map origin)", zorder=5)
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_aspect("equal")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title("topological map over the true path")
    t, err, _ = heading_errors(rig, _time_base(sup))
    if t.size:
        ax2.plot(t, err, lw=0.7, color="tab:blue")
        ax2.axhline(float(np.percentile(err, 95)), color="tab:orange", ls="--", lw=1,
                    label=f"p95 {np.percentile(err, 95):.2f} deg")
        ax2.legend(loc="upper right", fontsize=8)
    ax2.set_xlabel("time since start (s)")
    ax2.set_ylabel("heading error received by the autopilot (deg)")
    ax2.set_title("heading error over time (ODOMETRY vs truth)")
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
