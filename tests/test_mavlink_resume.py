"""A valid heading after an outage, through the estimator models of PX4 and ArduPilot
(hil/ekf_models), in the air and on the ground: the output must get vision yaw fused again.

The case of the issue: the sky gave the wrong ambiguity (truth + 60 deg) and the EKF followed it;
then nothing for 2 s (a cloud); then the right heading with a new reset_counter. PX4 has stopped
vision-yaw fusion (0.4 s without data) and would read the new reset_counter only once fusion is
running again, which in the air it never is: every restart goes through the gate, 60 deg out.
ArduPilot has no timeout and no yaw reset, and gates every sample in flight.

The long runs use simulated time (tests/ekf_sim.py: real MAVLink bytes, decoded by pymavlink); the
UDP runs (real time, the fake autopilot) check the same against the whole link.
"""

from __future__ import annotations

import asyncio
import math
import time

import pytest
from ekf_sim import SimLink, outcomes_after, run_scenario
from pymavlink.dialects.v20 import common as mavlink
from pymavlink.quaternion import Quaternion
from skynav.drivers.samples import AttitudeSample
from skynav.hil.ekf_models import YawOutcome
from skynav.hil.fake_autopilot import YawFusionModel
from skynav.outputs.mavlink_output import MavlinkOutput
from test_mavlink_output import Rig, angle_diff, estimate, run, still_truth

DEG = math.radians(1.0)
TRUTH = 1.0
WRONG = TRUTH + 60 * DEG
BIAS = 0.5 * DEG  # the autopilot gyro's unlearned z bias (rad/s): its yaw drifts in the outage


def ambiguity_resolved_in_a_cloud(t: float) -> tuple[bool, float, int]:
    if t < 2.0:
        return True, WRONG, 0
    if t < 4.0:
        return False, math.nan, 0
    return True, TRUTH, 1


def model_for(profile: str, airborne: bool):
    flag = {"in_air": airborne} if profile == "px4" else {"in_flight": airborne}
    return YawFusionModel(profile, gyro_bias_rps=BIAS, **flag)


def errors(trace, after: float) -> list[tuple[float, float]]:
    return [(t, angle_diff(yaw, TRUTH) / DEG) for t, yaw in trace if t >= after]


def settled_at(errs: list[tuple[float, float]], within_deg: float) -> float:
    """The first time from which the error stays within ``within_deg``; inf if never."""
    for i, (t, _e) in enumerate(errs):
        if all(e < within_deg for _, e in errs[i:]):
            return t
    return math.inf


# --------------------------------------------------------------------------- the naive resume


@pytest.mark.parametrize("profile", ["px4", "ardupilot"])
def test_the_naive_resume_is_rejected_in_flight_by_both(profile):
    """The control, straight into the model: the right heading at once with a stepped
    reset_counter (what the output sent before). In the air neither EKF takes it, ever."""
    m = model_for(profile, airborne=True)
    for k in range(100):  # 2 s at 50 Hz (EKF3's 20 ms limit: exactly 20 ms apart)
        t = 100 + k / 50
        m.receive(t, round(t * 1e6), WRONG, _cov(profile), 0)
    for k in range(250):  # resume after 2 s, for 5 s
        t = 104 + k / 50
        m.receive(t, round(t * 1e6), TRUTH, _cov(profile), 1)
    assert angle_diff(m.yaw, TRUTH) / DEG > 55.0
    assert YawOutcome.RESET not in outcomes_after(m, 104.0)
    assert m.rejected >= 240


def test_the_naive_resume_on_the_ground_crawls_through_px4s_clamp():
    """On the ground EKF2 does take it, clamped to its gate once a second: 60 deg take long."""
    m = model_for("px4", airborne=False)
    for k in range(100):
        t = 100 + k / 50
        m.receive(t, round(t * 1e6), WRONG, _cov("px4"), 0)
    for k in range(250):
        t = 104 + k / 50
        m.receive(t, round(t * 1e6), TRUTH, _cov("px4"), 1)
    assert angle_diff(m.yaw, TRUTH) / DEG > 30.0 and m.record.clamped >= 3


def _cov(profile: str) -> list[float]:
    """The pose covariance the output sends for a 2 deg heading, decoded from its bytes."""
    link = SimLink(profile)
    MavlinkOutput(link, profile).publish_estimate(estimate(1.0, TRUTH, (2 * DEG) ** 2))
    return list(mavlink.MAVLink(None).parse_buffer(link.wire[-1])[0].pose_covariance)


# --------------------------------------------------------------------------- the output's resume


@pytest.mark.parametrize("airborne", [True, False], ids=["in_flight", "on_ground"])
def test_px4_restarts_vision_yaw_and_resets_to_the_heading_after_an_outage(airborne):
    """The output holds the new reset_counter until EKF2's restart is certain (1 s after the
    last fusion), sends the heading with a variance inside EKF2's gate around its yaw (ATTITUDE),
    and then steps the counter: EKF2 restarts vision yaw, then resets to the heading."""
    m = model_for("px4", airborne)
    out = MavlinkOutput(SimLink("px4"), "px4")
    trace = run_scenario(out, m, ambiguity_resolved_in_a_cloud, 8.0)
    errs = errors(trace, 4.0)
    assert settled_at(errs, 1.0) < 4.0 + 0.2  # restart due 1.2 s after 1.98 s: at the resume
    after = outcomes_after(m, 4.0)
    assert YawOutcome.STARTED in after and YawOutcome.RESET in after
    assert after.index(YawOutcome.STARTED) < after.index(YawOutcome.RESET)
    assert m.rejected == 0 and out.counts["px4_restarts"] == 1


@pytest.mark.parametrize("airborne", [True, False], ids=["in_flight", "on_ground"])
def test_ardupilot_takes_the_resumed_heading_through_its_gate(airborne):
    """EKF3 has no yaw reset: the heading goes in with a variance that keeps its innovation
    inside the gate around EKF3's yaw (read back), shrinking as EKF3 comes over."""
    m = model_for("ardupilot", airborne)
    out = MavlinkOutput(SimLink("ardupilot"), "ardupilot")
    trace = run_scenario(out, m, ambiguity_resolved_in_a_cloud, 20.0)
    errs = errors(trace, 4.0)
    assert m.rejected == 0 and m.record.dropped == 0 and m.record.clamped == 0
    assert settled_at(errs, 3.0) < 4.0 + 10.0
    # honest all the way: the heading sent is the sky's, only its variance is wider
    assert out.counts["gate_widened"] > 50 and out.counts["slewed"] == 0


def test_ardupilot_turning_through_an_outage_keeps_the_right_yaw():
    """The rover turns 60 deg during a 3 s outage and the heading resumes right. EKF3 followed
    with its gyro; a slew from our last heading (propagated 1 s at most) would drag it 40 deg
    away. Read back, there is no jump: the heading is sent as it is and EKF3 stays on it."""
    def rate(t: float) -> float:
        return 20 * DEG if 2.0 <= t < 5.0 else 0.0

    def truth(t: float) -> float:
        return TRUTH + 20 * DEG * min(max(t - 2.0, 0.0), 3.0)

    def sky(t: float) -> tuple[bool, float, int]:
        return (not 2.0 <= t < 5.0), truth(t), 0

    m = model_for("ardupilot", airborne=True)
    m.state.gyro_bias_rps = 0.0
    out = MavlinkOutput(SimLink("ardupilot"), "ardupilot")
    trace = run_scenario(out, m, sky, 9.0, truth_rate=rate)
    worst = max(angle_diff(yaw, truth(t)) for t, yaw in trace if t >= 5.0) / DEG
    assert worst < 3.0 and out.counts["slewed"] == 0 and m.rejected == 0


# --------------------------------------------------------------------------- over UDP


@pytest.mark.parametrize("profile", ["px4", "ardupilot"])
@pytest.mark.parametrize("airborne", [True, False], ids=["in_flight", "on_ground"])
def test_resume_after_an_outage_over_udp(profile, airborne):
    """The same case through the real link and the fake autopilot (its ATTITUDE is its model's
    yaw), 50 Hz ticks from an absolute schedule."""
    model = model_for(profile, airborne)

    async def main():
        async with Rig(profile, truth=still_truth(TRUTH), yaw_model=model,
                       attitude_rate_hz=20) as rig:
            out = MavlinkOutput(rig.link, profile)
            await rig.meet(out)
            t0 = time.monotonic()
            k = 0
            while time.monotonic() - t0 < 7.0:
                k += 1
                await asyncio.sleep(max(0.0, t0 + k / 50 - time.monotonic()))
                t = time.monotonic()
                valid, h, reset = ambiguity_resolved_in_a_cloud(t - t0)
                out.publish_estimate(estimate(t, h, (2 * DEG) ** 2, valid=valid, reset=reset))
            await asyncio.sleep(0.1)
            return out, t0

    out, t0 = run(main())
    after = [(t - t0, angle_diff(yaw, TRUTH) / DEG) for t, yaw, _r, _ok in model.history
             if t - t0 >= 4.0]
    assert model.rejected == 0 and model.record.dropped == 0
    if profile == "px4":
        assert settled_at(after, 1.0) < 4.5 and out.counts["px4_restarts"] == 1
    else:  # EKF3 comes over within its gate, slowly at first (the sim runs it to the end)
        assert after[0][1] > 50.0 and after[-1][1] < after[0][1] - 5.0


# --------------------------------------------------------------------------- the output's rules


def _att(t: float, yaw: float) -> AttitudeSample:
    return AttitudeSample(t, 0.0, 0.0, yaw, 0.0, 0.0, 0.0, source="autopilot")


def _sent(link: SimLink):
    return mavlink.MAVLink(None).parse_buffer(link.wire[-1])[0]


def test_the_variance_is_widened_to_fit_the_gate_and_only_with_the_autopilots_yaw():
    """A heading 30 deg from the autopilot's yaw: var = (gap / (0.8 x 2.6))^2 for PX4 at [20];
    ArduPilot's cbrt firmware gets sigma^1.5 of (gap / (0.8 x 3))^2. The heading is unchanged.
    Without ATTITUDE nothing is widened."""
    var = (2 * DEG) ** 2
    for profile, gate in (("px4", 2.6), ("ardupilot", 3.0)):
        link = SimLink(profile)
        out = MavlinkOutput(link, profile)
        assert out.publish_estimate(estimate(10.0, TRUTH, var))
        out.observe_autopilot_attitude(_att(10.05, TRUTH - 30 * DEG))
        assert out.publish_estimate(estimate(10.1, TRUTH, var))
        msg = _sent(link)
        want = (30 * DEG / (0.8 * gate)) ** 2
        got = msg.pose_covariance[20] if profile == "px4" else msg.pose_covariance[20] ** (4 / 3)
        assert got == pytest.approx(want, rel=1e-4)
        assert angle_diff(Quaternion(list(msg.q)).euler[2], TRUTH) < 1e-6
        assert out.counts["gate_widened"] == 1
    blind = SimLink("px4")
    out = MavlinkOutput(blind, "px4")
    for t in (10.0, 10.02):
        out.publish_estimate(estimate(t, TRUTH, var))
    assert _sent(blind).pose_covariance[20] == pytest.approx(var, rel=1e-6)


def test_px4_holds_the_reset_counter_until_the_restart_is_certain():
    """After 0.5 s without a heading the estimate's new reset_counter is held (EKF2 would
    swallow it) until 1.2 s after the last message before the outage, then sent once."""
    link = SimLink("px4")
    out = MavlinkOutput(link, "px4")
    var = (2 * DEG) ** 2
    out.publish_estimate(estimate(10.0, WRONG, var, reset=0))
    counters, variances = [], []
    for k in range(40):  # resume at 10.5 s, 50 Hz, the estimate's counter already stepped
        t = 10.5 + k / 50
        out.publish_estimate(estimate(t, TRUTH, var, reset=1))
        counters.append((round(t, 2), _sent(link).reset_counter))
        variances.append(_sent(link).pose_covariance[20])
    held = [t for t, c in counters if c == 0]
    assert held and max(held) < 11.2 and min(t for t, c in counters if c == 1) >= 11.2
    # while held, with no ATTITUDE, a variance that passes any gap
    assert variances[0] == pytest.approx((math.pi / (0.8 * 2.6)) ** 2, rel=1e-4)
    assert variances[-1] == pytest.approx(var, rel=1e-6)  # after the reset: its own sigma
