"""``skynav replay DATASET --out DIR --mcap``: the replay's outputs as ``DIR/replay.mcap``, the
ROS 2 messages the daemon would have sent (:mod:`skynav.recording`), for Foxglove or
``ros2 bag play``.

Read from what the image replay wrote (``frames.csv``, ``map.sqlite``), so that the replay itself
is unchanged: per frame the estimate as ``nav_msgs/Odometry`` on ``/skynav/odom``, the pose and
``/tf``, the absolute heading as ``sensor_msgs/Imu`` where it was valid, the ground truth (where
the dataset has it) as ``nav_msgs/Odometry`` on ``/skynav/ground_truth``, and the final map as
``visualization_msgs/MarkerArray`` on ``/skynav/map``. Stamps are the dataset's times (``t_s``,
seconds from the start of the recording). The replay logs no heading variance, so the yaw
variance says unknown.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

from ..estimates import Degraded, MapEdge, MapNode, NavEstimate
from ..map_store import MapStore
from ..map_sync import node_record
from ..outputs.ros2_graph import fully_qualified
from ..outputs.ros2_messages import ODOMETRY, UNKNOWN_VARIANCE, Ros2Messages
from ..outputs.ros2_output import TOPICS
from ..recording import McapRecording

GROUND_TRUTH_TOPIC = "/skynav/ground_truth"
FILE_NAME = "replay.mcap"


def _topic(leaf: str) -> str:
    """The topic's name as the daemon with no namespace publishes it."""
    return fully_qualified("", TOPICS[leaf].name)


def _float(row: dict[str, str], key: str) -> float:
    text = row.get(key, "")
    return float(text) if text not in ("", None) else math.nan


def _estimate(row: dict[str, str], truth: bool = False) -> NavEstimate | None:
    if truth:
        north, east, down = _float(row, "gt_north_m"), _float(row, "gt_east_m"), 0.0
        heading = _float(row, "gt_heading_deg")
        heading_ok, var = math.isfinite(heading), 0.0
    else:
        north, east, down = (_float(row, "est_north_m"), _float(row, "est_east_m"),
                             _float(row, "est_down_m"))
        heading = _float(row, "heading_deg")
        heading_ok = row.get("heading_valid") == "1" and math.isfinite(heading)
        sigma = _float(row, "position_sigma_m")
        var = sigma * sigma if math.isfinite(sigma) else UNKNOWN_VARIANCE
    if not (math.isfinite(north) and math.isfinite(east)):
        return None
    return NavEstimate(
        t_mono=_float(row, "t_s"), heading_rad=math.radians(heading) if heading_ok else 0.0,
        heading_var_rad2=0.0 if truth else UNKNOWN_VARIANCE, heading_valid=heading_ok,
        x_m=north, y_m=east, z_m=down if math.isfinite(down) else 0.0, position_var_m2=var,
        position_valid=True, speed_mps=_float(row, "speed_mps") if not truth else 0.0,
        yaw_rate_rps=0.0, reset_counter=0, degraded=Degraded.NONE)


def _map(path: Path) -> tuple[list[MapNode], list[MapEdge]]:
    with MapStore.open(path, vehicle="replay") as store:
        a = store.load(committed_only=True)
    nodes = [node_record(i, a["pos"][i], a["template_id"][i], a["created_t"][i])
             for i in range(len(a["pos"])) if a["node_ok"][i]]
    edges = [MapEdge(int(s), int(d), float(dl[0]), float(dl[1]), float(dl[2]), float(b))
             for s, d, dl, b, ok in zip(a["edge_src"], a["edge_dst"], a["edge_delta"],
                                         a["edge_bearing"], a["edge_ok"], strict=True) if ok]
    return nodes, edges


def write_replay_mcap(out_dir: str | Path) -> Path:
    """Write ``out_dir/replay.mcap`` from the replay's ``frames.csv`` and ``map.sqlite``;
    returns its path. Raises OSError (a missing or unreadable output) or ValueError (a bad
    row)."""
    out = Path(out_dir)
    messages = Ros2Messages()
    path = out / FILE_NAME
    recording = McapRecording(path, messages)
    last_stamp = 0.0
    try:
        with (out / "frames.csv").open(encoding="utf-8", newline="") as fh:
            for row in csv.DictReader(fh):
                est = _estimate(row)
                t = _float(row, "t_s")
                if not math.isfinite(t):
                    continue
                last_stamp = max(last_stamp, t)
                stamp_ns = int(t * 1e9)
                if est is not None:
                    for leaf, build in (("odom", messages.odometry), ("pose", messages.pose),
                                        ("tf", messages.tf)):
                        spec = TOPICS[leaf]
                        recording.write(_topic(leaf), spec.ros_type,
                                        build(est, t), stamp_ns, qos=spec.qos)
                    if est.heading_valid:
                        spec = TOPICS["imu"]
                        recording.write(_topic("imu"), spec.ros_type, messages.imu(est, t),
                                        stamp_ns, qos=spec.qos)
                truth = _estimate(row, truth=True)
                if truth is not None:
                    recording.write(GROUND_TRUTH_TOPIC, ODOMETRY, messages.odometry(truth, t),
                                    stamp_ns)
        if (out / "map.sqlite").is_file():
            nodes, edges = _map(out / "map.sqlite")
            spec = TOPICS["map"]
            recording.write(_topic("map"), spec.ros_type,
                            messages.markers(nodes, edges, last_stamp),
                            int(last_stamp * 1e9), qos=spec.qos)
    finally:
        recording.close()
    return path
