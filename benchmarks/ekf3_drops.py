"""ArduPilot EKF3's 20 ms minimum interval against the publisher's real tick jitter.

``NavEKF3_core::writeExtNavData`` (AP_NavEKF3_Measurements.cpp) silently drops an external-nav
sample whose stamp, in whole milliseconds on the autopilot's clock, is less than
``extNavIntervalMin_ms`` (20) after the last one it accepted. The output stamps each message with
its publish tick, which carries the tick's jitter: at 50 Hz two ticks are often 19.x ms apart.

This runs the real :class:`FixedRatePublisher` at ``--rate`` Hz for ``--seconds`` (with
``--load`` threads competing for the GIL, as the navigator core does), with two real
:class:`MavlinkOutput` sinks of the ardupilot profile: one sending every tick
(``ardupilot_min_spacing_s = 0``, the behaviour before) and one with the default spacing. Each
message is packed to MAVLink bytes, decoded by pymavlink and written into the EKF3 model
(hil/ekf_models) under ``--offsets`` clock offsets spread over one millisecond (the phase of
``correct_offboard_timestamp_usec_to_ms``'s mapping is unknown, and the ms rounding depends on
it). Printed, nothing asserted: tick lateness, messages sent and EKF3 drops per setting.

Usage::

    python benchmarks/ekf3_drops.py [--seconds 20] [--rate 50] [--load 1] [--offsets 16]
"""

from __future__ import annotations

import argparse
import asyncio
import math
import os
import threading
import time

import numpy as np

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import common as mavlink  # noqa: E402
from skynav.estimates import Degraded, NavEstimate  # noqa: E402
from skynav.hil.ekf_models import Ekf3YawModel, YawOutcome  # noqa: E402
from skynav.outputs.mavlink_output import EKF3_MIN_SPACING_S, MavlinkOutput  # noqa: E402
from skynav.publisher import FixedRatePublisher  # noqa: E402


class CaptureLink:
    """The link as the output sees it: packs each message and keeps (arrival, bytes)."""

    def __init__(self) -> None:
        self.mav = mavlink.MAVLink(None, 1, 197)
        self.autopilot_info = (mavlink.MAV_TYPE_GROUND_ROVER, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA)
        self.wire: list[tuple[float, bytes]] = []

    def send(self, msg) -> bool:
        self.wire.append((time.monotonic(), msg.pack(self.mav)))
        return True

    def autopilot_time_us(self, t_mono: float) -> int | None:
        return None


def _load(stop: threading.Event) -> None:
    """Pure-Python work holding the GIL in slices, with short sleeps (a core step's shape)."""
    while not stop.is_set():
        x = 0
        for i in range(20_000):
            x += i * i
        time.sleep(0.001)


def drops_through_ekf3(wire: list[tuple[float, bytes]], offsets_us: list[int]) -> list[int]:
    parser = mavlink.MAVLink(None)
    msgs = [(t, m) for t, raw in wire for m in parser.parse_buffer(raw) or []]
    out = []
    for off in offsets_us:
        model = Ekf3YawModel(clock_offset_us=off)
        for t, m in msgs:
            model.receive(t, int(m.time_usec), 1.0, list(m.pose_covariance), m.reset_counter)
        out.append(sum(1 for _, o in model.record.outcomes if o is YawOutcome.DROPPED))
    return out


async def main(args: argparse.Namespace) -> None:
    every_tick, spaced = CaptureLink(), CaptureLink()
    outs = [MavlinkOutput(every_tick, "ardupilot", ardupilot_min_spacing_s=0.0),
            MavlinkOutput(spaced, "ardupilot")]

    def source(t: float) -> NavEstimate:
        return NavEstimate(t_mono=t, heading_rad=1.0, heading_var_rad2=math.radians(2) ** 2,
                           heading_valid=True, x_m=0.0, y_m=0.0, z_m=0.0, position_var_m2=1.0,
                           position_valid=False, speed_mps=0.0, yaw_rate_rps=0.0,
                           reset_counter=0, degraded=Degraded.NONE)

    stop = threading.Event()
    loads = [threading.Thread(target=_load, args=(stop,), daemon=True) for _ in range(args.load)]
    for th in loads:
        th.start()
    pub = FixedRatePublisher(args.rate, source, [o.publish_estimate for o in outs])
    pub.start()
    await asyncio.sleep(args.seconds)
    await pub.stop()
    stop.set()
    st = pub.stats()
    lateness = pub.lateness_samples() * 1e3
    print(f"publisher {args.rate:g} Hz for {args.seconds:g} s, {args.load} load thread(s): "
          f"{st.ticks} ticks, {st.missed_deadlines} missed; lateness p50 "
          f"{np.percentile(lateness, 50):.3f} ms, p99 {np.percentile(lateness, 99):.3f} ms, "
          f"max {lateness.max():.3f} ms")
    offsets = [round(k * 1000 / args.offsets) for k in range(args.offsets)]
    for name, link in (("every tick (before)", every_tick),
                       (f"spacing {EKF3_MIN_SPACING_S * 1e3:g} ms (default)", spaced)):
        stamps = np.diff([t for t, _ in link.wire]) * 1e3
        d = drops_through_ekf3(link.wire, offsets)
        print(f"{name:28s}: {len(link.wire)} sent ({len(link.wire) / args.seconds:.1f} Hz), "
              f"min spacing {stamps.min():.3f} ms; EKF3 drops over {len(offsets)} clock phases: "
              f"mean {np.mean(d):.1f} ({100 * np.mean(d) / max(1, len(link.wire)):.2f} %), "
              f"min {min(d)}, max {max(d)}")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--rate", type=float, default=50.0)
    ap.add_argument("--load", type=int, default=1)
    ap.add_argument("--offsets", type=int, default=16)
    asyncio.run(main(ap.parse_args()))
