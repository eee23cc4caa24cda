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
from .rover_sim import SimConfig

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


# A square route whose lap (48 m at 1.5 m/s) takes 32 s: the default 60 s run drives most places of
# the first lap a second time, so the summary shows loop closures.
ROUTE_SIDE_M = 12.0


async def run_simulated(
    base: Config, work_dir: Path, duration_s: float, seed: int, on_status=None
) -> dict[str, Any]:
    work_dir.mkdir(parents=True, exist_ok=True)
    map_file = work_dir / "map.sqlite"
    if map_file.exists():  # a simulated run starts a fresh map each time
        for suffix in ("", "-wal", "-shm"):
            Path(str(map_file) + suffix).unlink(missing_ok=True)
    sim_cfg = SimConfig(seed=seed, side_m=ROUTE_SIDE_M)
    lap_s = 4 * ROUTE_SIDE_M / sim_cfg.speed_mps
    sim_cfg.laps = max(1, math.ceil(duration_s * 1.5 / lap_s))
    rig = SimRig(sim_cfg, work_dir, speed_factor=base.simulation.speed_factor)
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
    summary = score(rig, sup, steps)
    summary["exit_code"] = exit_code
    summary["map_png"] = str(plot_run(rig, sup, steps, work_dir / "map.png"))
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
    n_km = max(sum(np.hypot(*np.diff(np.array(truth_path(rig, steps)), axis=0).T)) / 1000.0, 1e-9)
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
        "core_steps": sup.core.steps,
        "core_step_ms_median": float(np.median(sup.core.step_ms)) if sup.core.step_ms else math.nan,
        "dropped_frames": sup.core.dropped_frames,
        "degraded_at_end": sup.degraded.describe(),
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
