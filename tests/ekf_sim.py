"""A simulated-time loop of the MAVLink output against an estimator model (hil/ekf_models): each
message is packed to MAVLink 2 bytes and decoded by a separate pymavlink parser before the model
sees it, and the model's yaw comes back to the output as ATTITUDE, as over a real link. Used where
a scenario needs tens of seconds (tests over UDP run in real time)."""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import dataclass, field

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402
from skynav.drivers.samples import AttitudeSample  # noqa: E402
from skynav.estimates import Degraded, NavEstimate  # noqa: E402
from skynav.hil.ekf_models.common import YawOutcome  # noqa: E402
from skynav.outputs.mavlink_output import MavlinkOutput  # noqa: E402
from skynav.rotations import yaw_of_quaternion  # noqa: E402

AUTOPILOT = {"px4": mavlink.MAV_AUTOPILOT_PX4, "ardupilot": mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA}


@dataclass
class SimLink:
    """The link as the output sees it; ``send`` packs the message to bytes and ``wire`` keeps
    them for the autopilot's parser."""

    profile: str
    mav: object = field(default_factory=lambda: mavlink.MAVLink(None, 1, 197))
    wire: list[bytes] = field(default_factory=list)

    @property
    def autopilot_info(self) -> tuple[int, int]:
        return (mavlink.MAV_TYPE_GROUND_ROVER, AUTOPILOT[self.profile])

    def send(self, msg) -> bool:
        self.wire.append(msg.pack(self.mav))
        return True

    def autopilot_time_us(self, t_mono: float) -> int | None:
        return None


def run_scenario(out: MavlinkOutput, model, heading: Callable[[float], tuple[bool, float, int]],
                 seconds: float, *, rate_hz: float = 50.0, attitude_hz: float = 20.0,
                 sigma_rad: float = math.radians(2.0),
                 truth_rate: Callable[[float], float] = lambda t: 0.0,
                 t0: float = 100.0, transport_s: float = 0.001,
                 jitter: Callable[[int], float] | None = None) -> list[tuple[float, float]]:
    """Publish ``heading(t - t0) -> (valid, heading rad, reset_counter)`` at ``rate_hz`` for
    ``seconds``; returns the model's yaw (rad) at every tick as (t - t0, yaw)."""
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    link: SimLink = out.link  # type: ignore[assignment]
    trace = []
    next_att = t0
    observe = getattr(out, "observe_autopilot_attitude", None)  # absent before the read-back
    for k in range(round(seconds * rate_hz)):
        t = t0 + k / rate_hz + (jitter(k) if jitter else 0.0)
        rate = truth_rate(t - t0)
        model.state.predict(t, rate)
        if t >= next_att and math.isfinite(model.yaw) and observe is not None:
            observe(AttitudeSample(t, 0.0, 0.0, model.yaw, 0.0, 0.0, rate, source="autopilot"))
            next_att += 1.0 / attitude_hz
        valid, h, reset = heading(t - t0)
        est = NavEstimate(t_mono=t, heading_rad=h, heading_var_rad2=sigma_rad ** 2,
                          heading_valid=valid, x_m=0.0, y_m=0.0, z_m=0.0,
                          position_var_m2=1.0, position_valid=False, speed_mps=0.0,
                          yaw_rate_rps=rate, reset_counter=reset,
                          degraded=Degraded.NONE if valid else Degraded.NO_SKY)
        out.publish_estimate(est)
        for raw in link.wire:
            for msg in parser.parse_buffer(raw) or []:
                model.receive(t + transport_s, int(msg.time_usec), yaw_of_quaternion(msg.q),
                              list(msg.pose_covariance), msg.reset_counter, msg.quality,
                              rate)
        link.wire.clear()
        trace.append((t - t0, model.yaw))
    return trace


def outcomes_after(model, t: float) -> list[YawOutcome]:
    return [o for tt, o in model.record.outcomes if tt >= t]
