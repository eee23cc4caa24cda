"""Tests of the MAVLink output: a pymavlink peer decodes the daemon's real UDP stream for both
autopilot profiles. Yaw is recovered from the quaternion with pymavlink's own quaternion class (a
second implementation), covariance indices against a brute-force enumeration."""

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
from skynav.drivers.mavlink_link import MavlinkLink  # noqa: E402
from skynav.drivers.samples import AttitudeSample  # noqa: E402
from skynav.estimates import Degraded, NavEstimate  # noqa: E402
from skynav.outputs.mavlink_output import (  # noqa: E402
    MavlinkOutput,
    covariance_index,
    quality_from_variance,
    quaternion_from_euler,
    system_status_for,
)

mavlink = mavutil.mavlink
TAU = 2 * math.pi


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def estimate(t: float, heading: float, var: float, valid: bool = True, reset: int = 0,
             degraded: Degraded = Degraded.NONE, pos_valid: bool = False) -> NavEstimate:
    return NavEstimate(
        t_mono=t, heading_rad=heading, heading_var_rad2=var, heading_valid=valid,
        x_m=12.5, y_m=-3.25, z_m=0.5, position_var_m2=4.0, position_valid=pos_valid,
        speed_mps=1.0, yaw_rate_rps=0.0, reset_counter=reset, degraded=degraded,
    )


async def collect(peer, seconds: float, into: list, on_msg=None) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        while (m := peer.recv_msg()) is not None:
            if m.get_type() != "BAD_DATA":
                into.append((time.monotonic(), m))
                if on_msg is not None:
                    on_msg(m)
        await asyncio.sleep(0.001)


def yaw_of(q) -> float:
    return Quaternion(list(q)).euler[2]


def angle_diff(a: float, b: float) -> float:
    return abs(math.remainder(a - b, TAU))


def by_type(received, mtype):
    return [(t, m) for t, m in received if m.get_type() == mtype]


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


@pytest.mark.parametrize("roll,pitch,yaw", [(0, 0, 0), (0.1, -0.2, 2.5), (-0.4, 0.3, -3.0),
                                            (0.0, 0.0, 6.2), (1.0, 0.5, 0.25)])
def test_quaternion_from_euler_agrees_with_pymavlink(roll, pitch, yaw):
    ours = quaternion_from_euler(roll, pitch, yaw)
    ref = Quaternion([roll, pitch, yaw]).q
    # q and -q are the same rotation.
    sign = 1.0 if sum(a * b for a, b in zip(ours, ref, strict=True)) >= 0 else -1.0
    assert ours == pytest.approx([sign * v for v in ref], abs=1e-12)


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
    for lost in (Degraded.NO_SKY, Degraded.NO_SENSOR, Degraded.NO_FIX, Degraded.AMBIGUOUS):
        assert system_status_for(lost | Degraded.NO_CAMERA) == mavlink.MAV_STATE_CRITICAL
    assert system_status_for(Degraded.NONE, heading_valid=False) == mavlink.MAV_STATE_CRITICAL


def test_rejects_unknown_profile_and_message():
    link = MavlinkLink("udpout:127.0.0.1:9", 1)
    with pytest.raises(ValueError, match="profile"):
        MavlinkOutput(link, "inav")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="message"):
        MavlinkOutput(link, "px4", "att_pos_mocap")  # type: ignore[arg-type]


# --------------------------------------------------------------------------- the stream


FRAMES = {
    "px4": (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD),
    "ardupilot": (mavlink.MAV_FRAME_LOCAL_FRD, mavlink.MAV_FRAME_BODY_FRD),
}


@pytest.mark.parametrize("profile", ["px4", "ardupilot"])
def test_odometry_stream_decoded_by_peer(profile):
    n = 50
    # Headings sweep the whole circle, including just below 2*pi and exactly 0.
    headings = [(k * 0.7) % TAU for k in range(n - 2)] + [TAU - 1e-4, 0.0]
    variances = [(0.002 * (k + 1)) ** 2 for k in range(n)]

    async def main():
        port = free_port()
        peer = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=1,
                                          source_component=1)
        link = MavlinkLink(f"udpout:127.0.0.1:{port}", 1, timesync_interval_s=0)
        await link.start()
        out = MavlinkOutput(link, profile, "odometry")
        received: list = []
        sent_t: list[float] = []
        try:
            out.send_heartbeat(Degraded.NONE)
            t_start = time.monotonic()
            for k in range(n):
                # 50 Hz from an absolute schedule, so the rate does not drift with the loop.
                await collect(peer, max(0.0, t_start + k / 50 - time.monotonic()), received)
                t = time.monotonic()
                sent_t.append(t)
                assert out.send_estimate(estimate(t, headings[k], variances[k], reset=k // 10))
            await collect(peer, 0.1, received)
        finally:
            await link.close()
            peer.close()
        return out, received, sent_t

    out, received, sent_t = asyncio.run(main())
    hb = by_type(received, "HEARTBEAT")
    assert len(hb) == 1
    m = hb[0][1]
    assert (m.get_srcSystem(), m.get_srcComponent()) == (1, 197)
    assert m.type == mavlink.MAV_TYPE_ONBOARD_CONTROLLER
    assert m.autopilot == mavlink.MAV_AUTOPILOT_INVALID
    assert m.system_status == mavlink.MAV_STATE_ACTIVE and m.custom_mode == 0

    odo = by_type(received, "ODOMETRY")
    assert len(odo) == n and out.counts["ODOMETRY"] == n
    arrivals = [t for t, _ in odo]
    assert 0.9 <= arrivals[-1] - arrivals[0] <= 1.15  # 49 periods of 20 ms
    frame_id, child = FRAMES[profile]
    for k, (_, msg) in enumerate(odo):
        assert (msg.frame_id, msg.child_frame_id) == (frame_id, child)
        assert angle_diff(yaw_of(msg.q), headings[k]) < 1e-6
        assert msg.pose_covariance[20] == pytest.approx(variances[k], rel=1e-6)
        assert msg.pose_covariance[0] == pytest.approx(1e6)  # position not valid: no weight
        assert math.isfinite(msg.x) and msg.x == pytest.approx(12.5)
        assert (msg.y, msg.z) == (pytest.approx(-3.25), pytest.approx(0.5))
        assert math.isnan(msg.vx) and math.isnan(msg.velocity_covariance[0])
        assert msg.reset_counter == k // 10
        assert 1 <= msg.quality <= 100
        assert msg.estimator_type == mavlink.MAV_ESTIMATOR_TYPE_VISION
        if profile == "px4":  # our monotonic clock, in us
            assert msg.time_usec == round(sent_t[k] * 1e6)
    qualities = [msg.quality for _, msg in odo]
    assert qualities == sorted(qualities, reverse=True)  # variances grow


def test_nothing_fusable_while_heading_invalid():
    async def main():
        port = free_port()
        peer = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}")
        link = MavlinkLink(f"udpout:127.0.0.1:{port}", 3, timesync_interval_s=0)
        await link.start()
        outs = [MavlinkOutput(link, "px4", "odometry"),
                MavlinkOutput(link, "ardupilot", "vision_position_estimate")]
        received: list = []
        try:
            for k in range(20):
                for out in outs:
                    out.send_heartbeat(Degraded.NO_SKY)
                    est = estimate(time.monotonic(), 1.0, 0.01, valid=False,
                                   degraded=Degraded.NO_SKY)
                    assert not out.send_estimate(est)
                    nan_est = estimate(time.monotonic(), math.nan, 0.01)  # "valid" but NaN
                    assert not out.send_estimate(nan_est)
                await collect(peer, 0.01 if k % 5 else 0.0, received)
            await collect(peer, 0.1, received)
        finally:
            await link.close()
            peer.close()
        return outs, received

    outs, received = asyncio.run(main())
    types = {m.get_type() for _, m in received}
    assert types == {"HEARTBEAT"}
    hbs = by_type(received, "HEARTBEAT")
    assert len(hbs) == 40
    assert all(m.system_status == mavlink.MAV_STATE_CRITICAL for _, m in hbs)
    assert all(m.custom_mode == int(Degraded.NO_SKY) for _, m in hbs)
    for out in outs:
        assert out.counts["suppressed"] == 40
        assert out.counts["ODOMETRY"] == out.counts["VISION_POSITION_ESTIMATE"] == 0


def test_vision_position_estimate_with_attitude():
    async def main():
        port = free_port()
        peer = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}")
        link = MavlinkLink(f"udpout:127.0.0.1:{port}", 1, timesync_interval_s=0)
        await link.start()
        vpe = MavlinkOutput(link, "ardupilot", "vision_position_estimate")
        odo = MavlinkOutput(link, "px4", "odometry")
        att = AttitudeSample(time.monotonic(), 0.1, -0.2, 0.0, 0.0, 0.0, 0.0, source="imu")
        received: list = []
        try:
            est = estimate(time.monotonic(), 5.5, 0.003, reset=300, pos_valid=True)
            assert vpe.send_estimate(est, att)
            assert odo.send_estimate(est, att)
            await collect(peer, 0.15, received)
        finally:
            await link.close()
            peer.close()
        return received

    received = asyncio.run(main())
    (_, v), = by_type(received, "VISION_POSITION_ESTIMATE")
    assert (v.roll, v.pitch) == (pytest.approx(0.1), pytest.approx(-0.2))
    assert angle_diff(v.yaw, 5.5) < 1e-6
    assert v.covariance[20] == pytest.approx(0.003) and v.covariance[0] == pytest.approx(4.0)
    assert v.reset_counter == 300 % 256
    (_, o), = by_type(received, "ODOMETRY")
    roll, pitch, yaw = Quaternion(list(o.q)).euler
    assert (roll, pitch) == (pytest.approx(0.1, abs=1e-6), pytest.approx(-0.2, abs=1e-6))
    assert angle_diff(yaw, 5.5) < 1e-6
    assert o.pose_covariance[0] == pytest.approx(4.0)  # position valid: its own variance


def test_ardupilot_time_base_follows_timesync():
    offset_ns = 55_000_000_000  # the autopilot's clock is 55 s ahead of ours

    async def main():
        port = free_port()
        peer = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=1,
                                          source_component=1)
        link = MavlinkLink(f"udpout:127.0.0.1:{port}", 1, timesync_interval_s=0)
        await link.start()
        out = MavlinkOutput(link, "ardupilot")
        px4 = MavlinkOutput(link, "px4")
        received: list = []

        def autopilot(m):
            if m.get_type() == "TIMESYNC" and m.tc1 == 0:
                peer.mav.timesync_send(time.monotonic_ns() + offset_ns, m.ts1)

        try:
            out.send_heartbeat(Degraded.NONE)  # the udpin peer learns where we are
            await collect(peer, 0.05, received)
            peer.mav.heartbeat_send(mavlink.MAV_TYPE_GROUND_ROVER,
                                    mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4)
            await collect(peer, 0.05, received)
            t_before = time.monotonic()
            assert out.send_estimate(estimate(t_before, 1.0, 0.01))  # not yet synchronised
            for _ in range(5):
                link.request_timesync()
                await collect(peer, 0.02, received, autopilot)
            t_after = time.monotonic()
            assert link.timesync_synchronised
            assert out.send_estimate(estimate(t_after, 1.0, 0.01))
            assert px4.send_estimate(estimate(t_after, 1.0, 0.01))
            await collect(peer, 0.1, received)
        finally:
            await link.close()
            peer.close()
        return received, t_before, t_after

    received, t_before, t_after = asyncio.run(main())
    odo = [m for _, m in by_type(received, "ODOMETRY")]
    assert len(odo) == 3
    assert odo[0].time_usec == round(t_before * 1e6)
    assert abs(odo[1].time_usec - (t_after * 1e6 + offset_ns / 1000)) < 1000
    assert odo[2].time_usec == round(t_after * 1e6)  # PX4 maps our clock itself
