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
from pathlib import Path
from typing import Any

import numpy as np
from skynav.hil.rig import SimRig
from skynav.hil.rover_sim import SimConfig

from .config import Config, from_dict
from .supervisor import Supervisor

log = logging.getLogger("skynav.simulate")


def simulated_config(base: Config, rig: SimRig, work_dir: Path) -> Config:
    """The configuration with every device pointed at the simulators."""
    data: dict[str, Any] = {s: dict(v) for s, v in base.sections.items()}
    data["vehicle"]["state_dir"] = str(work_dir)
    data["skylight"].update(source="serial", port=str(rig.sensor_path), units=rig.unit_mounts())
    data["camera"].update(source="simulated")
    data["attitude"].update(source="autopilot")
    data["mavlink"].update(enabled=True, url=f"udpout:127.0.0.1:{rig.mavlink_port}")
    data["zenoh"].update(
        enabled=True,
        mode="peer",
        connect=[],
        listen=[f"tcp/127.0.0.1:{rig.zenoh_port}"],
        multicast_scouting=False,
    )
    data["site"].update(latitude_deg=rig.cfg.latitude_deg, longitude_deg=rig.cfg.longitude_deg)
    model = {f: getattr(base.model, f) for f in base.model.__dataclass_fields__}
    if base.model == type(base.model)():
        # The built-in world's scan-line profiles are too alike to recognise revisits safely; the
        # 2D patch-normalised templates recognise them (see docs/model.md).
        model.update(template_kind="patch2d", vt_threshold=0.3)
    data["model"] = model
    return from_dict(data, source=f"{base.source} (simulated)")


async def run_simulated(
    base: Config, work_dir: Path, duration_s: float, seed: int, on_status=None
) -> dict[str, Any]:
    work_dir.mkdir(parents=True, exist_ok=True)
    map_file = work_dir / "map.sqlite"
    if map_file.exists():  # a simulated run starts a fresh map each time
        for suffix in ("", "-wal", "-shm"):
            Path(str(map_file) + suffix).unlink(missing_ok=True)
    laps = max(1, math.ceil(duration_s * 1.5 / (4 * 20.0)))
    rig = SimRig(
        SimConfig(seed=seed, laps=laps, side_m=20.0),
        work_dir,
        speed_factor=float(base["simulation"]["speed_factor"]),
    )
    cfg = simulated_config(base, rig, work_dir)
    rig.start()
    try:
        sup = Supervisor(
            cfg,
            camera_factory=lambda: rig.camera(float(cfg["camera"]["fps"])),
            duration_s=duration_s,
            on_status=on_status,
        )
        await sup.run()
    finally:
        rig.stop()
    summary = score(rig, sup)
    summary["map_png"] = str(plot_map(rig, sup, work_dir / "map.png"))
    (work_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def score(rig: SimRig, sup: Supervisor) -> dict[str, Any]:
    """Heading error of the ODOMETRY messages the fake autopilot decoded, against the truth at their
    arrival time; message rate; map size."""
    odo = rig.fake_autopilot.messages("ODOMETRY")
    hb = rig.fake_autopilot.messages("HEARTBEAT")
    errs = []
    for r in odo:
        q = r.msg.q  # type: ignore[attr-defined]
        yaw = math.atan2(2 * (q[0] * q[3] + q[1] * q[2]), 1 - 2 * (q[2] ** 2 + q[3] ** 2))
        truth = rig.truth_at_mono(r.t_mono)
        errs.append(abs(math.degrees(math.remainder(yaw - truth.heading_rad, 2 * math.pi))))
    span = (odo[-1].t_mono - odo[0].t_mono) if len(odo) > 1 else 0.0
    ate = node_errors(rig, sup)
    e = np.array(errs) if errs else np.array([math.nan])
    return {
        "odometry_messages": len(odo),
        "odometry_rate_hz": (len(odo) - 1) / span if span > 0 else 0.0,
        "heartbeats_received": len(hb),
        "heading_error_deg_median": float(np.median(e)),
        "heading_error_deg_p95": float(np.percentile(e, 95)),
        "heading_error_deg_max": float(np.max(e)),
        "node_position_error_m_rms": float(np.sqrt(np.mean(ate**2))) if ate.size else math.nan,
        "node_position_error_m_max": float(np.max(ate)) if ate.size else math.nan,
        "nodes": sup.nav.map.n_nodes,
        "edges": sup.nav.map.n_edges,
        "templates": len(sup.nav.templates),
        "loop_closures": sup.core.loops,
        "core_steps": sup.core.steps,
        "core_step_ms_median": float(np.median(sup.core.step_ms)) if sup.core.step_ms else math.nan,
        "dropped_frames": sup.core.dropped_frames,
        "degraded_at_end": sup.degraded.describe(),
    }


def node_errors(rig: SimRig, sup: Supervisor) -> np.ndarray:
    """Distance (m) of every node from the true position at its creation time. The map's origin is
    the rover's start, so the truth is taken relative to the start position."""
    pos = sup.nav.map.positions()
    created = sup.nav.map.to_arrays()["created_t"]
    ok = np.isfinite(created)
    if not ok.any():
        return np.zeros(0)
    # the map's origin is the rover's pose at its first frame, which is where node 0 stands
    first = int(np.argmax(ok))
    t0 = rig.sim.truth(float(created[first]) - rig.cfg.start_unix_s)
    p0 = pos[first]
    out = []
    for p, unix in zip(pos[ok], created[ok], strict=True):
        tr = rig.sim.truth(float(unix) - rig.cfg.start_unix_s)
        out.append(math.hypot(p[0] - p0[0] - (tr.x_m - t0.x_m), p[1] - p0[1] - (tr.y_m - t0.y_m)))
    return np.array(out)


def plot_map(rig: SimRig, sup: Supervisor, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    created = sup.nav.map.to_arrays()["created_t"]
    t_end = (float(np.nanmax(created)) - rig.cfg.start_unix_s if np.isfinite(created).any()
             else rig.sim.duration_s)
    t = np.linspace(0.0, max(t_end, 1.0), 2000)
    ok = np.isfinite(created)
    t_first = float(created[ok][0]) - rig.cfg.start_unix_s if ok.any() else 0.0
    t0 = rig.sim.truth(t_first)
    truth = np.array([(tr.x_m - t0.x_m, tr.y_m - t0.y_m)
                      for tr in (rig.sim.truth(x) for x in t if x >= t_first)])
    pos = sup.nav.map.positions()
    edges = sup.nav.map.edges()
    fig, ax = plt.subplots(figsize=(6, 6), dpi=100)
    ax.plot(truth[:, 1], truth[:, 0], color="0.7", lw=3, label="true path")
    for s, d in zip(edges.src, edges.dst, strict=True):
        ax.plot(pos[[s, d], 1], pos[[s, d], 0], color="tab:blue", lw=0.6)
    ax.scatter(pos[:, 1], pos[:, 0], s=6, color="tab:blue", label=f"{len(pos)} nodes", zorder=3)
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_aspect("equal")
    ax.legend(loc="upper right")
    ax.set_title("skynav simulated rover: topological map")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
