"""The ROS 2 output's cost on the daemon's loop, beside the Zenoh output's, on loopback.

Prints the time of one ``publish_estimate`` call of each output (the ROS 2 one builds four
messages with rosbags, serializes them to CDR and puts them with rmw_zenoh's attachment; the
Zenoh one encodes JSON, signs and puts two samples), with a subscriber on every key, and the
build + CDR time of each message type alone. Figures compare runs on one machine (the ratio
matters), not absolute targets.

    .venv/bin/python benchmarks/ros2_output.py [--samples N]
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

from skynav.estimates import Degraded, NavEstimate  # noqa: E402
from skynav.outputs.ros2_messages import Ros2Messages  # noqa: E402
from skynav.outputs.ros2_output import Ros2Output  # noqa: E402
from skynav.outputs.zenoh_output import ZenohOutput  # noqa: E402
from skynav.outputs.zenoh_session import ZenohSessionConfig  # noqa: E402
from zenoh_testkit import client_session, free_port, vehicle_id  # noqa: E402


def _estimate(i: int) -> NavEstimate:
    return NavEstimate(t_mono=float(i), heading_rad=1.0 + 1e-3 * i, heading_var_rad2=1e-4,
                       heading_valid=True, x_m=0.1 * i, y_m=2.0, z_m=0.0, position_var_m2=1.0,
                       position_valid=True, speed_mps=1.2, yaw_rate_rps=0.01, reset_counter=0,
                       degraded=Degraded.NONE, unix_time_s=1.767e9 + 0.02 * i)


def _timed(fn, n: int) -> list[float]:
    out = []
    for i in range(n):
        t0 = time.perf_counter()
        fn(i)
        out.append((time.perf_counter() - t0) * 1e6)
    return out


def _line(name: str, us: list[float]) -> str:
    us = sorted(us)
    p99 = us[min(len(us) - 1, math.ceil(0.99 * len(us)) - 1)]
    return f"{name:<34} median {statistics.median(us):7.1f} us   p99 {p99:7.1f} us"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=2000, help="calls per figure")
    n = ap.parse_args().samples
    port = free_port()
    zenoh_out = ZenohOutput(vehicle_id(), ZenohSessionConfig(listen=(f"tcp/127.0.0.1:{port}",)))
    zenoh_out.open()
    ros = Ros2Output()
    ros.open(zenoh_out.session)
    reader = client_session([f"tcp/127.0.0.1:{port}"])
    received = [0]
    subs = [reader.declare_subscriber(k, lambda s: received.__setitem__(0, received[0] + 1))
            for k in ("skynav/**", "0/**")]
    time.sleep(1.0)
    try:
        zen = _timed(lambda i: zenoh_out.publish_estimate(_estimate(i)), n)
        r2 = _timed(lambda i: ros.publish_estimate(_estimate(i)), n)
        print(_line("zenoh publish_estimate (2 puts)", zen))
        print(_line("ros2 publish_estimate (4 puts)", r2))
        print(f"ratio ros2 / zenoh (medians): {statistics.median(r2) / statistics.median(zen):.1f}")
        m = Ros2Messages()
        est = _estimate(1)
        for name, build, typ in (("odometry", m.odometry, "nav_msgs/msg/Odometry"),
                                 ("pose", m.pose, "geometry_msgs/msg/PoseWithCovarianceStamped"),
                                 ("imu", m.imu, "sensor_msgs/msg/Imu"),
                                 ("tf", m.tf, "tf2_msgs/msg/TFMessage")):
            print(_line(f"  build + CDR {name}",
                        _timed(lambda i, b=build, t=typ: m.serialize(b(est, 1.767e9), t), n)))
        print(f"samples received by the reader: {received[0]}")
    finally:
        for s in subs:
            s.undeclare()
        reader.close()
        ros.close()
        zenoh_out.close()


if __name__ == "__main__":
    main()
