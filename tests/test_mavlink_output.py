"""Tests of the MAVLink output: the real UDP stream decoded by a pymavlink peer (the fake autopilot
of each profile), for both profiles. Yaw is recovered from the quaternion with pymavlink's own
quaternion class (a second implementation), covariance indices against a brute-force enumeration,
and the autopilots' noise and reset rules are written out again from their sources in the fake
autopilot's :class:`YawFusionModel` (and, for the angle error, in plain formulas here)."""

from __future__ import annotations

import asyncio
import math
import os
import socket
import time

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402
from pymavlink.quaternion import Quaternion  # noqa: E402
from skynav.drivers.mavlink import MavlinkLink  # noqa: E402
from skynav.estimates import Degraded, NavEstimate  # noqa: E402
from skynav.hil.fake_autopilot import AutopilotTruth, FakeAutopilot, YawFusionModel  # noqa: E402
from skynav.outputs.mavlink_output import (  # noqa: E402
    MavlinkOutput,
    MavlinkOutputConfig,
    covariance_index,
    quality_from_variance,
    system_status_for,
)

mavlink = mavutil.mavlink
TAU = 2 * math.pi
DEG = math.radians(1.0)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def estimate(t: float, heading: float, var: float, valid: bool = True, reset: int = 0,
             degraded: Degraded = Degraded.NONE, pos_valid: bool = False, yaw_rate: float = 0.0,
             roll: float = math.nan, pitch: float = math.nan) -> NavEstimate:
    return NavEstimate(
        t_mono=t, heading_rad=heading, heading_var_rad2=var, heading_valid=valid,
        x_m=12.5, y_m=-3.25, z_m=0.5, position_var_m2=4.0, position_valid=pos_valid,
        speed_mps=1.0, yaw_rate_rps=yaw_rate, reset_counter=reset, degraded=degraded,
        roll_rad=roll, pitch_rad=pitch,
    )


def still_truth(yaw: float = 1.0):
    tr = AutopilotTruth(47.4, 8.5, 500.0, 1.7e9, 0.0, 0.0, yaw, 0.0, 0.0, 0.0, 0.0, 0.0)
    return lambda: tr


def yaw_of(q) -> float:
    return Quaternion(list(q)).euler[2]


def angle_diff(a: float, b: float) -> float:
    return abs(math.remainder(a - b, TAU))


class Rig:
    """A link (udpout) and output towards a fake autopilot of one profile."""

    def __init__(self, profile: str, autopilot: str | None = None, **fake_kw) -> None:
        self.port = free_port()
        self.fake = FakeAutopilot(self.port, fake_kw.pop("truth", lambda: None),
                                  autopilot=autopilot or profile, **fake_kw)
        self.profile = profile
        self.outputs: list[MavlinkOutput] = []

    def _attitude(self, sample) -> None:
        # as the daemon's MAVLink component does: every ATTITUDE to every output
        for out in self.outputs:
            out.observe_autopilot_attitude(sample)

    async def __aenter__(self) -> Rig:
        self.fake.start()
        self.link = MavlinkLink(f"udpout:127.0.0.1:{self.port}", 1, timesync_interval_s=0,
                                stream_rates_hz={}, on_attitude=self._attitude)
        await self.link.start()
        assert await self.link.wait_connected()
        return self

    async def meet(self, out: MavlinkOutput) -> None:
        """Heartbeats until the fake autopilot has answered with its own."""
        self.outputs.append(out)
        for _ in range(200):
            out.publish_status(Degraded.NONE, True)
            await asyncio.sleep(0.02)
            if self.link.autopilot_info is not None:
                return
        raise AssertionError("the fake autopilot never answered")

    async def __aexit__(self, *exc) -> None:
        await self.link.stop()
        self.fake.stop()


def run(coro):
    return asyncio.run(coro)


# --------------------------------------------------------------------------- pure functions


def test_covariance_index_matches_upper_triangle_enumeration():
    expected = {}
    k = 0
    for row in range(6):
        for col in range(row, 6):
            expected[(row, col)] = k
            k += 1
    assert k == 21
    for (row, col), idx in expected.items():
        assert covariance_index(row, col) == idx
        assert covariance_index(col, row) == idx
    assert covariance_index(5, 5) == 20  # yaw-yaw, as PX4 and ArduPilot read it


def test_quality_is_bounded_and_monotone():
    assert quality_from_variance(0.0) == 100
    assert quality_from_variance(math.radians(45.0) ** 2) == 1
    sigmas = [math.radians(d) for d in (0.1, 0.5, 1, 2, 5, 10, 20, 29, 31, 90)]
    qs = [quality_from_variance(s * s) for s in sigmas]
    assert all(1 <= q <= 100 for q in qs)
    assert qs == sorted(qs, reverse=True)


def test_heartbeat_status_mapping():
    assert system_status_for(Degraded.NONE) == mavlink.MAV_STATE_ACTIVE
    assert system_status_for(Degraded.NO_CAMERA | Degraded.MAP_STORE) == mavlink.MAV_STATE_ACTIVE
    for lost in (Degraded.NO_SKY, Degraded.NO_SENSOR, Degraded.NO_FIX, Degraded.AMBIGUOUS,
                 Degraded.PROFILE_MISMATCH):
        assert system_status_for(lost | Degraded.NO_CAMERA) == mavlink.MAV_STATE_CRITICAL
    assert system_status_for(Degraded.NONE, heading_valid=False) == mavlink.MAV_STATE_CRITICAL
    assert system_status_for(Degraded.PROFILE_MISMATCH, True) == mavlink.MAV_STATE_CRITICAL


def test_rejects_unknown_settings():
    link = MavlinkLink("udpout:127.0.0.1:9", 1)
    with pytest.raises(ValueError, match="profile"):
        MavlinkOutput(link, "inav")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="message"):
        MavlinkOutput(link, "px4", "att_pos_mocap")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="slew_rate_deg_s"):
        MavlinkOutputConfig(slew_rate_deg_s=0.0)
    assert MavlinkOutputConfig(profile="px4").jump_policy == "reset"
    assert MavlinkOutputConfig(profile="ardupilot").jump_policy == "slew"


# --------------------------------------------------------------------------- the stream


FRAMES = {
    "px4": (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD),
    "ardupilot": (mavlink.MAV_FRAME_LOCAL_FRD, mavlink.MAV_FRAME_BODY_FRD),
}


def ardupilot_angle_error(cov, formula: str) -> float:
    """GCS_MAVLINK::handle_odometry's angle error, written out from the two firmware versions."""
    if formula == "sqrt":
        return math.sqrt(cov[15] + cov[18] + cov[20])
    return (cov[15] ** 2 + cov[18] ** 2 + cov[20] ** 2) ** (1.0 / 3.0)


@pytest.mark.parametrize("profile", ["px4", "ardupilot"])
def test_odometry_stream_decoded_by_the_fake_autopilot(profile):
    n = 50
    # Headings sweep the whole circle, including just below 2*pi and exactly 0.
    headings = [(k * 0.7) % TAU for k in range(n - 2)] + [TAU - 1e-4, 0.0]
    variances = [(0.002 * (k + 1)) ** 2 for k in range(n)]

    async def main():
        async with Rig(profile) as rig:
            # every tick, for both: this test is about the encoding (EKF3's spacing: below)
            out = MavlinkOutput(rig.link, profile, "odometry", heading_jump="reset",
                                ardupilot_min_spacing_s=0.0)
            await rig.meet(out)
            sent_t: list[float] = []
            t_start = time.monotonic()
            for k in range(n):
                # 50 Hz from an absolute schedule, so the rate does not drift with the loop.
                await asyncio.sleep(max(0.0, t_start + k / 50 - time.monotonic()))
                t = time.monotonic()
                sent_t.append(t)
                assert out.publish_estimate(estimate(t, headings[k], variances[k], reset=k // 10))
            await asyncio.sleep(0.15)
            return out, rig.fake.messages("ODOMETRY"), rig.fake.messages("HEARTBEAT"), sent_t

    out, odo, hbs, sent_t = run(main())
    m = hbs[0].msg
    assert (m.get_srcSystem(), m.get_srcComponent()) == (1, 197)
    assert m.type == mavlink.MAV_TYPE_ONBOARD_CONTROLLER
    assert m.autopilot == mavlink.MAV_AUTOPILOT_INVALID
    assert m.system_status == mavlink.MAV_STATE_ACTIVE and m.custom_mode == 0
    assert len(odo) == n and out.counts["ODOMETRY"] == n
    arrivals = [r.t_mono for r in odo]
    assert 0.9 <= arrivals[-1] - arrivals[0] <= 1.15  # 49 periods of 20 ms
    frame_id, child = FRAMES[profile]
    for k, r in enumerate(odo):
        msg = r.msg
        assert (msg.frame_id, msg.child_frame_id) == (frame_id, child)
        assert angle_diff(yaw_of(msg.q), headings[k]) < 1e-6
        cov = msg.pose_covariance
        sigma = math.sqrt(variances[k])
        if profile == "px4":  # EKF2 reads the yaw variance at [20]
            assert cov[20] == pytest.approx(variances[k], rel=1e-6)
        else:  # ArduPilot <= 4.6 folds [15], [18], [20] with a cube root: it must get sigma back
            assert cov[15] == cov[18] == 0.0
            assert ardupilot_angle_error(cov, "cbrt") == pytest.approx(sigma, rel=1e-5)
        assert cov[0] == pytest.approx(1e6)  # position not valid: no weight
        assert math.isfinite(msg.x) and msg.x == pytest.approx(12.5)
        assert math.isnan(msg.vx) and math.isnan(msg.velocity_covariance[0])
        assert msg.reset_counter == k // 10
        assert msg.estimator_type == mavlink.MAV_ESTIMATOR_TYPE_VISION
        assert msg.time_usec == round(sent_t[k] * 1e6)  # the tick, our monotonic clock
    qualities = [r.msg.quality for r in odo]
    assert qualities == sorted(qualities, reverse=True)  # variances grow


def test_ardupilot_sqrt_firmware_gets_sigma_too():
    class Link:  # the encoder only: what the output builds, not how it travels
        mav = mavlink.MAVLink(None, 1, 197)
        autopilot_info = None
        sent: list = []

        def send(self, msg):
            self.sent.append(msg)
            return True

        def autopilot_time_us(self, t):
            return None

    link = Link()
    out = MavlinkOutput(link, MavlinkOutputConfig(profile="ardupilot",
                                                  ardupilot_angle_error="sqrt",
                                                  ardupilot_min_spacing_s=0.0))
    for sigma_deg in (0.5, 2.0, 7.0, 40.0):
        var = math.radians(sigma_deg) ** 2
        assert out.publish_estimate(estimate(time.monotonic(), 1.0, var))
        cov = link.sent[-1].pose_covariance
        assert ardupilot_angle_error(cov, "sqrt") == pytest.approx(math.sqrt(var), rel=1e-6)


def test_a_two_degree_heading_counts_as_two_degrees_with_the_recommended_parameters():
    """R that each EKF uses for a 2 deg heading, per the rules of its source (docs/autopilot.md),
    with the parameter values the docs recommend."""
    var = math.radians(2.0) ** 2
    link = type("L", (), {"mav": mavlink.MAVLink(None, 1, 197), "autopilot_info": None,
                          "send": lambda self, m: self.box.append(m) or True, "box": [],
                          "autopilot_time_us": lambda self, t: None})()
    px4 = MavlinkOutput(link, "px4")
    px4.publish_estimate(estimate(1.0, 1.0, var))
    cov = link.box[-1].pose_covariance
    for squared in (False, True):  # releases before and after PX4 PR 27342
        model = YawFusionModel("px4", eva_noise=0.0012, eva_squared=squared)
        assert math.sqrt(model.observation_variance(cov)) / DEG == pytest.approx(2.0, abs=0.02)
    # the documented minimum 0.05 rad of EKF2_EVA_NOISE, in a release that uses it as a variance
    bad = YawFusionModel("px4", eva_noise=0.05, eva_squared=False)
    assert math.sqrt(bad.observation_variance(cov)) / DEG == pytest.approx(12.8, abs=0.05)
    ardu = MavlinkOutput(link, "ardupilot")
    ardu.publish_estimate(estimate(1.0, 1.0, var))
    cov = link.box[-1].pose_covariance
    # EKF3 never trusts an external yaw better than 5 deg; above that it gets our sigma
    model = YawFusionModel("ardupilot", yaw_m_nse=0.05, angle_error="cbrt")
    assert math.sqrt(model.observation_variance(cov)) / DEG == pytest.approx(5.0, abs=1e-6)
    ardu.publish_estimate(estimate(1.1, 1.0, math.radians(12.0) ** 2))
    cov = link.box[-1].pose_covariance
    assert math.sqrt(model.observation_variance(cov)) / DEG == pytest.approx(12.0, rel=1e-4)


def test_nothing_fusable_while_heading_invalid():
    async def main():
        async with Rig("px4") as rig:
            outs = [MavlinkOutput(rig.link, "px4", "odometry"),
                    MavlinkOutput(rig.link, "px4", "vision_position_estimate")]
            await rig.meet(outs[0])
            for k in range(20):
                for out in outs:
                    out.publish_status(Degraded.NO_SKY, False)
                    est = estimate(time.monotonic(), 1.0, 0.01, valid=False,
                                   degraded=Degraded.NO_SKY)
                    assert not out.publish_estimate(est)
                    assert not out.publish_estimate(estimate(time.monotonic(), math.nan, 0.01))
                await asyncio.sleep(0.01 if k % 5 else 0.0)
            await asyncio.sleep(0.1)
            return outs, rig.fake

    outs, fake = run(main())
    assert not fake.messages("ODOMETRY") and not fake.messages("VISION_POSITION_ESTIMATE")
    hbs = [r.msg for r in fake.messages("HEARTBEAT")][-40:]
    assert all(m.system_status == mavlink.MAV_STATE_CRITICAL for m in hbs)
    assert all(m.custom_mode == int(Degraded.NO_SKY) for m in hbs)
    for out in outs:
        assert out.counts["suppressed_invalid"] == 40


def test_vision_position_estimate_with_attitude():
    async def main():
        async with Rig("ardupilot") as rig:
            vpe = MavlinkOutput(rig.link, "ardupilot", "vision_position_estimate",
                                ardupilot_angle_error="sqrt", ardupilot_min_spacing_s=0.0)
            await rig.meet(vpe)
            att = type("A", (), {"roll": 0.1, "pitch": -0.2})()
            assert vpe.send_estimate(estimate(time.monotonic(), 5.5, 0.003, reset=300,
                                              pos_valid=True), att)
            # the estimate's own roll and pitch win over a separately passed attitude
            assert vpe.send_estimate(estimate(time.monotonic(), 5.5, 0.003, reset=300,
                                              roll=0.05, pitch=0.02), att)
            await asyncio.sleep(0.15)
            return [r.msg for r in rig.fake.messages("VISION_POSITION_ESTIMATE")]

    v, w = run(main())
    assert (v.roll, v.pitch) == (pytest.approx(0.1), pytest.approx(-0.2))
    assert angle_diff(v.yaw, 5.5) < 1e-6 and -math.pi < v.yaw <= math.pi
    assert v.covariance[20] == pytest.approx(0.003) and v.covariance[0] == pytest.approx(4.0)
    assert v.reset_counter == 300 % 256
    assert (w.roll, w.pitch) == (pytest.approx(0.05), pytest.approx(0.02))


# --------------------------------------------------------------------------- profile mismatch


def test_profile_mismatch_sends_nothing_fusable_and_says_why():
    """px4 profile, ArduPilot autopilot (HEARTBEAT autopilot 3): ArduPilot would drop our
    LOCAL_NED frame; the output sends only its heartbeat, flagged, until the profile matches."""

    async def main():
        async with Rig("px4", autopilot="ardupilot") as rig:
            out = MavlinkOutput(rig.link, "px4")
            await rig.meet(out)
            for _ in range(30):
                assert not out.publish_estimate(estimate(time.monotonic(), 1.0, 1e-4))
                out.publish_status(Degraded.NONE, True)
                await asyncio.sleep(0.01)
            degraded = out.degraded
            rig.fake.autopilot_type = mavlink.MAV_AUTOPILOT_PX4  # reflashed with the right one
            for _ in range(100):
                await asyncio.sleep(0.02)
                if not out.degraded:
                    break
            assert out.publish_estimate(estimate(time.monotonic(), 1.0, 1e-4))
            await asyncio.sleep(0.1)
            return out, degraded, rig.fake

    out, degraded, fake = run(main())
    assert degraded == Degraded.PROFILE_MISMATCH and out.degraded == Degraded.NONE
    assert out.counts["suppressed_profile_mismatch"] == 30
    assert len(fake.messages("ODOMETRY")) == 1
    flagged = [r.msg for r in fake.messages("HEARTBEAT")
               if r.msg.custom_mode & int(Degraded.PROFILE_MISMATCH)]
    assert len(flagged) >= 30
    assert all(m.system_status == mavlink.MAV_STATE_CRITICAL for m in flagged)


# --------------------------------------------------------------------------- time base


def test_time_usec_never_goes_back_and_the_autopilot_base_waits_for_timesync():
    class Link:
        mav = mavlink.MAVLink(None, 1, 197)
        autopilot_info = (mavlink.MAV_TYPE_GROUND_ROVER, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA)
        offset_us: int | None = None
        sent: list = []

        def send(self, msg):
            self.sent.append(msg)
            return True

        def autopilot_time_us(self, t):
            return None if self.offset_us is None else round(t * 1e6) + self.offset_us

    link = Link()
    local = MavlinkOutput(link, "ardupilot", ardupilot_min_spacing_s=0.0)
    stamps = []
    for t in (874.0, 874.02, 874.02, 874.01, 874.04):  # a repeated and a late tick
        assert local.publish_estimate(estimate(t, 1.0, 1e-4))
        stamps.append(link.sent[-1].time_usec)
    assert stamps[0] == 874_000_000 and all(b > a for a, b in zip(stamps, stamps[1:],
                                                                    strict=False))
    remote = MavlinkOutput(link, "ardupilot", time_base="autopilot",
                           ardupilot_min_spacing_s=0.0)
    assert not remote.publish_estimate(estimate(875.0, 1.0, 1e-4))  # no TIMESYNC yet: nothing
    assert remote.counts["suppressed_no_time_base"] == 1
    link.offset_us = -874_000_000  # the autopilot booted 874 s after us
    assert remote.publish_estimate(estimate(875.0, 1.0, 1e-4))
    first = link.sent[-1]
    assert first.time_usec == 1_000_000 and first.reset_counter == 0
    link.offset_us = -874_000_000 - 50  # the estimate refined by 50 us backwards: clamped
    assert remote.publish_estimate(estimate(875.00001, 1.0, 1e-4))
    assert link.sent[-1].time_usec == 1_000_001
    link.offset_us = -875_000_000 + 1000  # the autopilot rebooted: its clock restarted
    assert remote.publish_estimate(estimate(875.02, 1.0, 1e-4))
    assert link.sent[-1].time_usec == 21_000 and link.sent[-1].reset_counter == 1
    assert remote.counts["time_epochs"] == 1


def test_timesync_from_the_fake_autopilot_gives_its_time_base():
    async def main():
        async with Rig("ardupilot") as rig:
            out = MavlinkOutput(rig.link, "ardupilot", time_base="autopilot")
            await rig.meet(out)
            assert not out.publish_estimate(estimate(time.monotonic(), 1.0, 1e-4))
            for _ in range(5):
                rig.link.request_timesync()
                await asyncio.sleep(0.03)
            t = time.monotonic()
            assert out.publish_estimate(estimate(t, 1.0, 1e-4))
            await asyncio.sleep(0.1)
            boot_us = (t - rig.fake._boot) * 1e6
            return rig.fake.messages("ODOMETRY")[-1].msg.time_usec, boot_us

    sent_us, boot_us = run(main())
    assert abs(sent_us - boot_us) < 2000  # the fake autopilot's own clock, within the RTT


# --------------------------------------------------------------------------- heading jumps


def _jump_run(profile: str, heading_jump: str, seconds_after: float, attitude_hz: float = 0):
    """2 s of a wrong heading (truth + 60 deg, 2 deg sigma), then the ambiguity resolves: the
    heading jumps to the truth and reset_counter steps. The fake autopilot fuses every message
    with its profile's rules; returns its yaw error (deg) over time after the jump."""
    truth_yaw = 1.0
    model = YawFusionModel(profile, eva_noise=0.0012)

    async def main():
        async with Rig(profile, truth=still_truth(truth_yaw), yaw_model=model,
                       attitude_rate_hz=attitude_hz) as rig:
            out = MavlinkOutput(rig.link, profile, heading_jump=heading_jump)
            await rig.meet(out)
            var = math.radians(2.0) ** 2
            t0 = time.monotonic()
            k = 0
            t_jump = math.nan
            while time.monotonic() - t0 < 2.0 + seconds_after:
                k += 1
                await asyncio.sleep(max(0.0, t0 + k / 50 - time.monotonic()))
                t = time.monotonic()
                wrong = t - t0 < 2.0
                if not wrong and math.isnan(t_jump):
                    t_jump = t
                h = truth_yaw + (math.radians(60) if wrong else 0.0)
                out.publish_estimate(estimate(t, h, var, reset=0 if wrong else 1))
            await asyncio.sleep(0.1)
            return out, t_jump

    out, t_jump = run(main())
    after = [(t - t_jump, angle_diff(yaw, truth_yaw) / DEG, ok)
             for t, yaw, _r, ok in model.history if t >= t_jump]
    return out, model, after


def test_px4_resets_its_yaw_at_once_on_the_reset_counter():
    out, model, after = _jump_run("px4", "auto", 1.0)
    assert model.resets >= 1 and out.counts["jumps"] == 1 and out.counts["slewed"] == 0
    early = [err for dt, err, _ in after if 0.05 < dt < 0.2]
    assert early and max(early) < 0.5  # reset to the new heading: no gating, no slow pull
    assert model.rejected == 0


def test_ardupilot_fuses_the_jump_through_its_gate_with_the_yaw_read_back():
    """With the autopilot's ATTITUDE (its EKF's yaw) the output sends the new heading itself with
    a variance that puts it inside EKF3's gate; as EKF3 comes over, the variance shrinks back."""
    out, model, after = _jump_run("ardupilot", "auto", 6.0, attitude_hz=20)
    assert out.counts["gate_widened"] > 10 and out.counts["slewed"] == 0
    assert model.resets == 0 and model.record.dropped == 0  # 25 Hz: nothing under 20 ms
    assert model.rejected == 0  # every message passes EKF3's innovation gate
    # slowly at first, faster as the variance shrinks (to the end: tests/test_mavlink_resume.py)
    mid = [err for dt, err, _ in after if 1.9 < dt < 2.0]
    final = [err for dt, err, _ in after if dt > 5.5]
    assert mid and final and max(final) < min(mid) - 10.0


def test_ardupilot_without_slewing_is_stuck_on_the_old_heading():
    """The negative control: sending the jump at once, as for PX4, and EKF3 (no yaw reset on
    reset_counter) rejects every message at its gate; its yaw stays 60 deg off."""
    out, model, after = _jump_run("ardupilot", "reset", 2.0)
    assert model.rejected > 40  # 2 s at 25 Hz
    late = [err for dt, err, _ in after if dt > 1.5]
    assert late and min(late) > 55.0
