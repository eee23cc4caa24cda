"""Tests of the MAVLink link: real bytes over loopback UDP against pymavlink peers, and the real
telemetry log replayed into it. Expected values are decoded independently by pymavlink from the
peer's side or from the log file."""

from __future__ import annotations

import asyncio
import math
import os
import random
import socket
import struct
import time
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402
from skynav.drivers.mavlink_link import (  # noqa: E402
    LinkConfigError,
    MavlinkLink,
    TimesyncEstimator,
    load_signing_key,
    to_mavutil_device,
)

mavlink = mavutil.mavlink
DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
TLOG = DATA / "mavlink" / "vtol.tlog"
KEY = bytes(range(32))


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def autopilot_peer(port: int, system: int = 1, component: int = 1):
    """A pymavlink connection playing the autopilot, sending to the link's udpin port."""
    return mavutil.mavlink_connection(
        f"udpout:127.0.0.1:{port}", source_system=system, source_component=component
    )


def send_autopilot_heartbeat(peer) -> None:
    peer.mav.heartbeat_send(
        mavlink.MAV_TYPE_GROUND_ROVER, mavlink.MAV_AUTOPILOT_PX4, 0, 0, mavlink.MAV_STATE_ACTIVE
    )


async def pump(peer, seconds: float, on_msg=None) -> list:
    """Let the loop run (the link reads on it) while collecting what the peer receives."""
    got = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        while (m := peer.recv_msg()) is not None:
            if m.get_type() != "BAD_DATA":
                got.append(m)
                if on_msg is not None:
                    on_msg(m)
        await asyncio.sleep(0.002)
    return got


async def wait_for(predicate, timeout: float = 2.0, peer=None, on_msg=None) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        if peer is not None:
            await pump(peer, 0.005, on_msg)
        else:
            await asyncio.sleep(0.005)
    return predicate()


def run(coro):
    return asyncio.run(coro)


def angle_diff(a: float, b: float) -> float:
    return abs(math.remainder(a - b, 2 * math.pi))


# --------------------------------------------------------------------------- configuration


def test_url_mapping():
    assert to_mavutil_device("udpin:127.0.0.1:14550") == ("udpin:127.0.0.1:14550", {})
    assert to_mavutil_device("udpout:10.0.0.2:14555") == ("udpout:10.0.0.2:14555", {})
    assert to_mavutil_device("serial:/dev/ttyAMA0:921600") == ("/dev/ttyAMA0", {"baud": 921600})
    for bad in ("tcp:1.2.3.4:5", "udpin:14550", "udpin:host:port", "serial:/dev/ttyS0", "udpout"):
        with pytest.raises(LinkConfigError):
            to_mavutil_device(bad)


def test_signing_key_formats(tmp_path):
    raw = tmp_path / "raw.key"
    raw.write_bytes(KEY)
    hexed = tmp_path / "hex.key"
    hexed.write_text(KEY.hex().upper() + "\n")
    assert load_signing_key(raw) == KEY
    assert load_signing_key(hexed) == KEY
    for content in (KEY[:31], b"zz" * 32, KEY + b"\x00"):
        bad = tmp_path / "bad.key"
        bad.write_bytes(content)
        with pytest.raises(LinkConfigError):
            load_signing_key(bad)


def test_timesync_estimator_picks_the_least_delayed_round_trip():
    # Remote clock = local + 7.5 s. Queueing delay on either leg biases the single-sample offset by
    # half the asymmetry; the symmetric round trip (shortest) gives the offset exactly.
    offset = 7_500_000_000
    est = TimesyncEstimator(window=8, min_samples=3, max_rtt_ns=100_000_000)
    t = 1_000_000_000_000
    legs = [(3_000_000, 1_000_000), (1_000_000, 1_000_000), (500_000, 4_000_000), (2_000_000, 0)]
    for up, down in legs:
        ts1 = t
        tc1 = ts1 + up + offset
        assert est.add(ts1, tc1, ts1 + up + down)
        t += 10_000_000
    assert est.synchronised
    assert est.offset_ns == offset
    assert est.rtt_ns == 2_000_000
    assert not est.add(t, t + offset, t + 200_000_000)  # round trip too long
    assert not est.add(t, t + offset, t - 1)  # answer before the request: impossible
    assert est.rejected == 2
    assert TimesyncEstimator(min_samples=3).offset_ns is None


# --------------------------------------------------------------------------- heartbeat, link loss


def test_heartbeat_learns_autopilot_and_detects_link_loss():
    async def main():
        port = free_port()
        changes: list[bool] = []
        link = MavlinkLink(
            f"udpin:127.0.0.1:{port}", 1, heartbeat_timeout_s=0.3, timesync_interval_s=0,
            on_link_change=changes.append,
        )
        await link.start()
        gcs = autopilot_peer(port, system=255, component=190)
        peer = autopilot_peer(port, system=7)
        try:
            gcs.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            await pump(peer, 0.05)
            assert link.autopilot_system is None and not link.link_ok
            for _ in range(5):
                send_autopilot_heartbeat(peer)
                t_last = time.monotonic()
                await pump(peer, 0.05)
            assert link.link_ok
            assert link.autopilot_system == 7
            assert link.autopilot_info == (mavlink.MAV_TYPE_GROUND_ROVER, mavlink.MAV_AUTOPILOT_PX4)
            gcs.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            await pump(peer, 0.05)
            assert link.stats["foreign_system"] == 1
            assert await wait_for(lambda: not link.link_ok, timeout=2.0)
            # Lost no earlier than the timeout after the last heartbeat, and not much later.
            assert time.monotonic() - t_last >= 0.3  # never before the timeout
            send_autopilot_heartbeat(peer)
            assert await wait_for(lambda: link.link_ok, timeout=1.0)
            assert changes == [True, False, True]
            assert link.stats["link_losses"] == 1
        finally:
            await link.close()
            gcs.close()
            peer.close()

    run(main())


# --------------------------------------------------------------------------- samples


def test_gnss_time_attitude_decoding_and_edge_values():
    async def main():
        port = free_port()
        fixes, times, atts = [], [], []

        def bad_consumer(_):
            raise RuntimeError("consumer bug")

        link = MavlinkLink(
            f"udpin:127.0.0.1:{port}", 1, timesync_interval_s=0,
            on_gnss=fixes.append, on_time=times.append, on_attitude=atts.append,
        )
        await link.start()
        peer = autopilot_peer(port)
        try:
            send_autopilot_heartbeat(peer)
            t0 = time.monotonic()
            mav = peer.mav
            mav.gps_raw_int_send(1, 3, 473977418, 85455940, 488123, 80, 120, 250, 9000, 12)
            mav.gps_raw_int_send(2, 2, 473977000, 85455000, 500000, 80, 120, 0xFFFF, 0xFFFF, 5)
            mav.gps_raw_int_send(3, 1, 0, 0, 0, 0xFFFF, 0xFFFF, 0, 0, 0)
            # GLOBAL_POSITION_INT after a 1D "fix" from the receiver: no position is reported.
            mav.global_position_int_send(10, 473977418, 85455940, 488123, 1000, 300, -400, 0, 0)
            mav.gps_raw_int_send(4, 3, 473977418, 85455940, 488123, 80, 120, 250, 9000, 12)
            mav.global_position_int_send(11, 473977418, 85455940, 488123, 1000, 300, -400, 0, 0)
            mav.global_position_int_send(12, 473977418, 85455940, 488123, 1000, 10, 10, 0, 0)
            mav.system_time_send(0, 12)
            mav.system_time_send(1_700_000_000_123_456, 13)
            mav.attitude_send(14, 0.1, -0.2, -0.5, 0.01, 0.02, -0.03)
            await pump(peer, 0.15)
            link.on_attitude = bad_consumer  # a failing consumer must not stop reception
            mav.attitude_send(15, 0.1, -0.2, -0.5, 0.01, 0.02, -0.03)
            await pump(peer, 0.1)
            link.on_attitude = atts.append
            mav.attitude_send(16, 0.0, 0.0, math.pi, 0.0, 0.0, 0.0)
            await pump(peer, 0.1)
            t1 = time.monotonic()
        finally:
            await link.close()
            peer.close()
        assert len(fixes) == 7
        f = fixes[0]
        assert f.source == "autopilot" and f.fix_type == 3
        assert f.lat_deg == pytest.approx(47.3977418, abs=1e-9)
        assert f.lon_deg == pytest.approx(8.5455940, abs=1e-9)
        assert f.alt_m == pytest.approx(488.123, abs=1e-9)
        assert f.ground_speed_mps == pytest.approx(2.5)
        assert f.course_rad == pytest.approx(math.pi / 2)
        assert t0 <= f.t_mono <= t1
        f2 = fixes[1]  # 2D fix: horizontal position only, unknown speed and course
        assert f2.fix_type == 2 and math.isfinite(f2.lat_deg) and math.isnan(f2.alt_m)
        assert math.isnan(f2.ground_speed_mps) and math.isnan(f2.course_rad)
        f3 = fixes[2]
        assert f3.fix_type == 1 and math.isnan(f3.lat_deg) and math.isnan(f3.lon_deg)
        assert fixes[3].source == "autopilot_ekf" and math.isnan(fixes[3].lat_deg)
        e = fixes[5]
        assert e.source == "autopilot_ekf" and e.fix_type == 3
        assert e.lat_deg == pytest.approx(47.3977418, abs=1e-9)
        assert e.ground_speed_mps == pytest.approx(5.0)  # |(3, -4)| m/s
        assert e.course_rad == pytest.approx(2 * math.pi + math.atan2(-4.0, 3.0))
        assert math.isnan(fixes[6].course_rad)  # 0.14 m/s: too slow for a course
        assert len(times) == 1 and times[0].unix_time_s == pytest.approx(1_700_000_000.123456)
        assert len(atts) == 2
        a = atts[0]
        assert (a.roll, a.pitch, a.source) == (pytest.approx(0.1), pytest.approx(-0.2), "autopilot")
        assert a.yaw == pytest.approx(2 * math.pi - 0.5)
        assert (a.roll_rate, a.pitch_rate, a.yaw_rate) == (
            pytest.approx(0.01), pytest.approx(0.02), pytest.approx(-0.03))
        assert 0.0 <= atts[1].yaw < 2 * math.pi and angle_diff(atts[1].yaw, math.pi) < 1e-6
        stats = link.stats
        assert stats["utc_unknown"] == 1
        assert stats["callback_errors"] == 1

    run(main())


# --------------------------------------------------------------------------- TIMESYNC


def test_timesync_request_is_answered_with_our_clock():
    async def main():
        port = free_port()
        link = MavlinkLink(f"udpin:127.0.0.1:{port}", 1, timesync_interval_s=0)
        await link.start()
        peer = autopilot_peer(port, system=1, component=1)
        try:
            send_autopilot_heartbeat(peer)
            before = time.monotonic_ns()
            peer.mav.timesync_send(0, 987_654_321)
            answers = []
            await wait_for(lambda: answers, peer=peer,
                           on_msg=lambda m: answers.append(m) if m.get_type() == "TIMESYNC" else 0)
            after = time.monotonic_ns()
        finally:
            await link.close()
            peer.close()
        assert len(answers) == 1
        ans = answers[0]
        assert ans.ts1 == 987_654_321
        assert before <= ans.tc1 <= after  # the link's monotonic clock, ns
        assert (ans.get_srcSystem(), ans.get_srcComponent()) == (1, 197)
        buf = ans.get_msgbuf()
        payload = bytes(buf[10 : 10 + buf[1]]).ljust(18, b"\0")
        assert struct.unpack("<qqBB", payload[:18])[2:] == (1, 1)  # addressed to the requester

    run(main())


def test_timesync_estimates_the_autopilot_clock_offset():
    offset_ns = 123_456_789_000  # the peer's clock runs 123.456789 s ahead of ours

    async def main():
        port = free_port()
        link = MavlinkLink(f"udpin:127.0.0.1:{port}", 1, timesync_interval_s=0)
        await link.start()
        peer = autopilot_peer(port)

        def answer(m):
            if m.get_type() == "TIMESYNC" and m.tc1 == 0:
                peer.mav.timesync_send(time.monotonic_ns() + offset_ns, m.ts1)

        try:
            send_autopilot_heartbeat(peer)
            await pump(peer, 0.05)
            assert link.autopilot_time_us(time.monotonic()) is None
            # An answer to a request the link never sent must not count.
            peer.mav.timesync_send(time.monotonic_ns() + offset_ns, 42)
            for _ in range(6):
                link.request_timesync()
                await pump(peer, 0.03, answer)
            assert link.timesync_synchronised
            t = time.monotonic()
            est_us = link.autopilot_time_us(t)
            truth_us = (round(t * 1e9) + offset_ns) // 1000
        finally:
            await link.close()
            peer.close()
        assert link.stats["timesync_responses"] == 6
        # Loopback round trips are well under a millisecond; the estimate must be that close.
        assert abs(est_us - truth_us) < 1000
        assert abs(link.timesync_offset_ns - offset_ns) < 1_000_000

    run(main())


# --------------------------------------------------------------------------- signing


def _signed_peer(port: int, key: bytes, system: int = 1):
    peer = autopilot_peer(port, system=system)
    peer.setup_signing(key, sign_outgoing=True, allow_unsigned_callback=None, link_id=3)
    return peer


def test_signing_accepts_signed_and_rejects_unsigned(tmp_path):
    key_file = tmp_path / "link.key"
    key_file.write_text(KEY.hex())

    async def main():
        port = free_port()
        fixes = []
        link = MavlinkLink(
            f"udpin:127.0.0.1:{port}", 1, signing_key_path=str(key_file), allow_unsigned=False,
            timesync_interval_s=0, on_gnss=fixes.append,
        )
        await link.start()
        signed = _signed_peer(port, KEY)
        unsigned = autopilot_peer(port)
        # Same stream (link id, system, component) as the genuine peer but the wrong key, and a
        # later timestamp: its forged packet must neither pass nor block the genuine stream.
        wrong = _signed_peer(port, bytes(32))
        answers = []
        try:
            send_autopilot_heartbeat(signed)
            signed.mav.gps_raw_int_send(1, 3, 10_000_000, 20_000_000, 1000, 0, 0, 0, 0, 9)
            unsigned.mav.gps_raw_int_send(2, 3, 30_000_000, 40_000_000, 1000, 0, 0, 0, 0, 9)
            wrong.mav.gps_raw_int_send(3, 3, 50_000_000, 60_000_000, 1000, 0, 0, 0, 0, 9)
            unsigned.mav.timesync_send(0, 5)
            await pump(unsigned, 0.1)
            # Our answer must verify under the shared key: the signed peer rejects anything else.
            signed.mav.timesync_send(0, 6)
            await wait_for(lambda: answers, peer=signed,
                           on_msg=lambda m: answers.append(m) if m.get_type() == "TIMESYNC" else 0)
        finally:
            await link.close()
            for p in (signed, unsigned, wrong):
                p.close()
        assert [f.lat_deg for f in fixes] == [pytest.approx(1.0)]
        assert link.stats["signature_rejected"] == 3
        assert link.stats["timesync_answered"] == 1
        assert len(answers) == 1 and answers[0].get_signed() and answers[0].ts1 == 6
        assert signed.mav.signing.goodsig_count >= 1

    run(main())


def test_signing_with_allow_unsigned_accepts_and_counts(tmp_path):
    key_file = tmp_path / "link.key"
    key_file.write_bytes(KEY)

    async def main():
        port = free_port()
        fixes = []
        link = MavlinkLink(
            f"udpin:127.0.0.1:{port}", 1, signing_key_path=str(key_file), allow_unsigned=True,
            timesync_interval_s=0, on_gnss=fixes.append,
        )
        await link.start()
        unsigned = autopilot_peer(port)
        try:
            send_autopilot_heartbeat(unsigned)
            unsigned.mav.gps_raw_int_send(2, 3, 30_000_000, 40_000_000, 1000, 0, 0, 0, 0, 9)
            await pump(unsigned, 0.1)
        finally:
            await link.close()
            unsigned.close()
        assert [f.lat_deg for f in fixes] == [pytest.approx(3.0)]
        assert link.stats["signature_rejected"] == 0
        assert link.stats["unsigned_accepted"] == 2

    run(main())


# --------------------------------------------------------------------------- the real log


def _read_log_reference(path: Path, limit: int | None):
    """The first ``limit`` raw packets of the log (all if None), and their GNSS / time / attitude
    values after the autopilot's first HEARTBEAT (before it the link does not yet know whose data
    it is), read with mavutil."""
    log = mavutil.mavlink_connection(str(path))
    packets, gps, gpi, sys_time, att = [], [], [], [], []
    seen_heartbeat = False
    last_fix = 0
    while (limit is None or len(packets) < limit) and (m := log.recv_msg()) is not None:
        if m.get_type() == "BAD_DATA":
            continue
        packets.append(bytes(m.get_msgbuf()))
        mtype = m.get_type()
        if mtype == "HEARTBEAT" and m.autopilot != mavlink.MAV_AUTOPILOT_INVALID:
            seen_heartbeat = True
        if mtype == "GPS_RAW_INT":
            last_fix = m.fix_type
        if not seen_heartbeat:
            continue
        if mtype == "GPS_RAW_INT":
            gps.append((m.lat / 1e7, m.lon / 1e7, m.alt / 1000.0, m.fix_type))
        elif mtype == "GLOBAL_POSITION_INT":
            gpi.append((m.lat / 1e7, m.lon / 1e7, m.alt / 1000.0, last_fix))
        elif mtype == "SYSTEM_TIME" and m.time_unix_usec:
            sys_time.append(m.time_unix_usec / 1e6)
        elif mtype == "ATTITUDE":
            att.append((m.roll, m.pitch, m.yaw))
    log.close()
    return packets, gps, gpi, sys_time, att


# The first 6000 packets (~4 min of flight, a quarter of the log) keep the default run fast;
# the whole log is replayed by the test marked slow.
@pytest.mark.data
@pytest.mark.parametrize(
    "limit", [6000, pytest.param(None, marks=pytest.mark.slow, id="whole-log")]
)
def test_replay_real_tlog_with_garbage_and_foreign_traffic(limit):
    if not TLOG.exists():
        pytest.skip(f"telemetry log not available at {TLOG} (../shared/data/mavlink/vtol.tlog)")
    packets, gps_ref, gpi_ref, time_ref, att_ref = _read_log_reference(TLOG, limit)
    assert len(gps_ref) > 100 and len(att_ref) > 100 and len(time_ref) > 100

    foreign_enc = mavlink.MAVLink(None, srcSystem=42, srcComponent=1)
    gimbal_enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=154)
    rng = random.Random(20240611)
    foreign = [
        mavlink.MAVLink_gps_raw_int_message(0, 3, 1, 2, 3, 0, 0, 0, 0, 5).pack(foreign_enc),
        mavlink.MAVLink_attitude_message(0, 1.0, 1.0, 1.0, 0, 0, 0).pack(foreign_enc),
    ]
    gimbal = mavlink.MAVLink_attitude_message(0, 0.5, 0.5, 0.5, 0, 0, 0).pack(gimbal_enc)
    good = bytearray(mavlink.MAVLink_attitude_message(0, 0.3, 0.3, 0.3, 0, 0, 0).pack(gimbal_enc))
    good[12] ^= 0x5A  # corrupt the payload: the CRC no longer matches
    bad_crc = bytes(good)

    async def main():
        port = free_port()
        fixes, times, atts = [], [], []
        link = MavlinkLink(
            f"udpin:127.0.0.1:{port}", 1, timesync_interval_s=0,
            on_gnss=fixes.append, on_time=times.append, on_attitude=atts.append,
        )
        await link.start()
        sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        counts = {"garbage": 0, "foreign": 0, "gimbal": 0, "bad_crc": 0}
        try:
            for i, pkt in enumerate(packets):
                sender.sendto(pkt, ("127.0.0.1", port))
                if i < 200:  # the autopilot's first HEARTBEAT is packet 109 of the log
                    continue
                if i % 97 == 0:
                    junk = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 60)))
                    sender.sendto(junk, ("127.0.0.1", port))
                    counts["garbage"] += 1
                if i % 89 == 0:
                    sender.sendto(foreign[i % 2], ("127.0.0.1", port))
                    counts["foreign"] += 1
                if i % 83 == 0:
                    sender.sendto(gimbal, ("127.0.0.1", port))
                    counts["gimbal"] += 1
                if i % 79 == 0:
                    sender.sendto(bad_crc, ("127.0.0.1", port))
                    counts["bad_crc"] += 1
                if i % 50 == 0:
                    await asyncio.sleep(0)  # let the link drain its socket
            await wait_for(lambda: len(atts) >= len(att_ref), timeout=5.0)
            await asyncio.sleep(0.05)
        finally:
            await link.close()
            sender.close()
        return fixes, times, atts, counts, link.stats

    fixes, times, atts, counts, stats = run(main())
    raw = [f for f in fixes if f.source == "autopilot"]
    fused = [f for f in fixes if f.source == "autopilot_ekf"]
    assert len(raw) == len(gps_ref) and len(fused) == len(gpi_ref)
    for got, (lat, lon, alt, fix) in zip(raw, gps_ref, strict=True):
        assert got.fix_type == fix
        assert got.lat_deg == pytest.approx(lat, abs=1e-9)
        assert got.lon_deg == pytest.approx(lon, abs=1e-9)
        assert got.alt_m == pytest.approx(alt, abs=1e-6)
    for got, (lat, _lon, alt, fix) in zip(fused, gpi_ref, strict=True):
        assert got.fix_type == fix
        assert got.lat_deg == pytest.approx(lat, abs=1e-9)
        assert got.alt_m == pytest.approx(alt, abs=1e-6)
    assert [t.unix_time_s for t in times] == pytest.approx(time_ref, abs=1e-6)
    assert len(atts) == len(att_ref)
    for got, (roll, pitch, yaw) in zip(atts, att_ref, strict=True):
        assert got.roll == pytest.approx(roll, abs=1e-7)
        assert got.pitch == pytest.approx(pitch, abs=1e-7)
        assert 0.0 <= got.yaw < 2 * math.pi and angle_diff(got.yaw, yaw) < 1e-6
    assert stats["foreign_system"] == counts["foreign"]
    assert stats["foreign_component"] == counts["gimbal"]
    assert stats["bad_crc"] >= counts["bad_crc"]
    # Random junk may also parse as a packet of an unknown message id (those carry no checkable
    # CRC); every junk datagram must land in one of the drop counters.
    dropped = stats["malformed"] + stats["bad_crc"] + stats["unknown_message"]
    assert dropped >= counts["garbage"] + counts["bad_crc"]
    assert stats["timesync_answered"] > 0  # the log's own TIMESYNC requests


# --------------------------------------------------------------------------- serial transport


def test_serial_link_over_a_pty_and_device_loss():
    master, slave = os.openpty()
    device = os.ttyname(slave)
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    hb = mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_GROUND_ROVER, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4, 3
    ).pack(enc)
    att = mavlink.MAVLink_attitude_message(5, 0.05, 0.1, 1.5, 0.0, 0.0, 0.0).pack(enc)

    async def main():
        atts = []
        link = MavlinkLink(f"serial:{device}:115200", 1, timesync_interval_s=0,
                           on_attitude=atts.append)
        await link.start()
        try:
            assert link.connected
            # A serial line delivers a byte stream: split packets across writes, with noise.
            stream = b"\x00\x13noise" + hb + att[:7]
            os.write(master, stream)
            await asyncio.sleep(0.05)
            os.write(master, att[7:] + att)
            assert await wait_for(lambda: len(atts) == 2, timeout=2.0)
            assert link.link_ok and atts[0].roll == pytest.approx(0.05)
            os.close(master)  # the adapter is unplugged
            assert await wait_for(lambda: not link.connected, timeout=2.0)
            await asyncio.sleep(0.3)  # reopen attempts fail and back off; nothing spins
            assert link.stats["transport_errors"] >= 1
            assert not link.send(link.mav.heartbeat_encode(18, 8, 0, 0, 4))
        finally:
            await link.close()
            os.close(slave)
        return link.stats

    stats = asyncio.run(main())
    assert stats["malformed"] >= 1  # the noise bytes
