"""Tests of the MAVLink link: real bytes over loopback UDP (and a pseudo-terminal) against pymavlink
peers, and the real telemetry log replayed into it. Expected values are decoded independently by
pymavlink from the peer's side or from the log file."""

from __future__ import annotations

import asyncio
import logging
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
from skynav.drivers.device import DeviceState  # noqa: E402
from skynav.drivers.mavlink import (  # noqa: E402
    LinkConfigError,
    MavlinkLink,
    MavlinkLinkConfig,
    TimesyncEstimator,
    load_signing_key,
    parse_url,
    scan_headers,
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


class Peer:
    """One UDP socket (one address) speaking as several MAVLink senders: the autopilot, a second
    system, a gimbal, a signed or wrongly signed autopilot. Sends to the link's port and decodes
    what comes back with pymavlink."""

    def __init__(self, link_port: int | None = None, bind_port: int = 0) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", bind_port))
        self.sock.setblocking(False)
        self.port = self.sock.getsockname()[1]
        self.dest = ("127.0.0.1", link_port) if link_port else None
        self.parser = mavlink.MAVLink(None, 1, 1)
        self.parser.robust_parsing = True
        self.got: list = []
        self.responder = None  # called with every message received, as soon as it is decoded

    def encoder(self, system: int = 1, component: int = 1, key: bytes | None = None,
                link_id: int = 3):
        enc = mavlink.MAVLink(None, srcSystem=system, srcComponent=component)
        if key is not None:
            enc.signing.secret_key = key
            enc.signing.link_id = link_id
            enc.signing.sign_outgoing = True
            enc.signing.timestamp = int((time.time() - 1_420_070_400) * 100_000)
        return enc

    def send(self, msg, enc=None) -> None:
        enc = enc or self.encoder()
        data = msg.pack(enc)
        enc.seq = (enc.seq + 1) % 256
        self.sock.sendto(data, self.dest)

    def raw(self, data: bytes) -> None:
        self.sock.sendto(data, self.dest)

    def drain(self) -> list:
        out = []
        while True:
            try:
                data, addr = self.sock.recvfrom(4096)
            except BlockingIOError:
                break
            if self.dest is None:
                self.dest = addr  # udpin-style peer: answer whoever spoke
            for m in self.parser.parse_buffer(data) or []:
                if m.get_type() != "BAD_DATA":
                    out.append(m)
                    if self.responder is not None:
                        self.responder(m)
        self.got += out
        return out

    def close(self) -> None:
        self.sock.close()


def heartbeat(autopilot=mavlink.MAV_AUTOPILOT_PX4, mtype=mavlink.MAV_TYPE_GROUND_ROVER):
    return mavlink.MAVLink_heartbeat_message(mtype, autopilot, 0, 0, mavlink.MAV_STATE_ACTIVE, 3)


async def pump(peers, seconds: float) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        for p in peers:
            p.drain()
        await asyncio.sleep(0.002)


async def wait_for(predicate, timeout: float = 2.0, peers=()) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        await pump(peers, 0.005)
    return predicate()


async def started(link: MavlinkLink) -> MavlinkLink:
    await link.start()
    assert await link.wait_connected(2.0)
    return link


def run(coro):
    return asyncio.run(coro)


def angle_diff(a: float, b: float) -> float:
    return abs(math.remainder(a - b, 2 * math.pi))


# --------------------------------------------------------------------------- configuration


def test_url_parsing_and_typed_config_errors():
    assert to_mavutil_device("udpin:127.0.0.1:14550") == ("udpin:127.0.0.1:14550", {})
    assert to_mavutil_device("serial:/dev/ttyAMA0:921600") == ("/dev/ttyAMA0", {"baud": 921600})
    ep = parse_url("udpout:10.0.0.2:14555")
    assert (ep.kind, ep.host, ep.port, str(ep)) == ("udpout", "10.0.0.2", 14555,
                                                     "udpout:10.0.0.2:14555")
    for bad in ("tcp:1.2.3.4:5", "udpin:14550", "udpin:host:port", "serial:/dev/ttyS0", "udpout",
                "udpin:h:0", "udpin:h:70000"):
        with pytest.raises(LinkConfigError):
            parse_url(bad)
    for kwargs, name in (({"source_system": 0}, "source_system"),
                         ({"source_system": 1, "link_timeout_s": math.nan}, "link_timeout_s"),
                         ({"source_system": 1, "signing_link_id": 256}, "signing_link_id"),
                         ({"source_system": 1, "stream_rates_hz": {30: -1.0}}, "stream rate")):
        with pytest.raises(LinkConfigError, match=name):
            MavlinkLinkConfig(url="udpin:127.0.0.1:1", **kwargs)
    # the daemon's [mavlink] section maps to the typed settings; a key means signed-only
    cfg = MavlinkLinkConfig.from_section({"url": "udpout:127.0.0.1:9", "system_id": 3,
                                          "signing_key": "", "allow_unsigned": False,
                                          "link_timeout_s": 2.0, "attitude_rate_hz": 10.0})
    assert (cfg.source_system, cfg.autopilot_system, cfg.signing_key_path) == (3, 3, None)
    assert cfg.stream_rates_hz[mavlink.MAVLINK_MSG_ID_ATTITUDE] == 10.0
    assert MavlinkLinkConfig(url="udpin:127.0.0.1:1", source_system=1).allow_unsigned is False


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



@pytest.mark.parametrize("content", [
    KEY, KEY.hex().encode(), b"  " + KEY.hex().upper().encode() + b"\r\n", KEY[:31], KEY + b"\x00",
    b"zz" * 32, KEY.hex().encode()[:63], b"\xff" * 64, b" ".join([KEY.hex()[:32].encode(),
                                                                  KEY.hex()[32:].encode()]),
])
def test_the_mavlink_and_zenoh_key_loaders_accept_the_same_files(tmp_path, content):
    # One key file format for both (skynav.secret_keys): a key that one part takes and the other
    # refuses would make a fleet's key setup depend on where the key is used.
    from skynav.outputs.zenoh_session import ZenohConfigError
    from skynav.outputs.zenoh_session import load_signing_key as load_zenoh_key

    path = tmp_path / "k.key"
    path.write_bytes(content)
    path.chmod(0o600)
    try:
        mav = load_signing_key(path)
    except LinkConfigError:
        mav = None
    try:
        zen = load_zenoh_key(str(path))
    except ZenohConfigError:
        zen = None
    assert mav == zen
    assert (mav is not None) == (content.strip().lower() == KEY.hex().encode() or content == KEY)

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


def test_header_scan_agrees_with_pymavlink_decoding():
    """The cheap header scan must name the same (id, system, component) as a full decode, for v1,
    v2, signed and several packets in one datagram, and refuse truncated or foreign bytes."""
    rng = random.Random(7)
    v2 = mavlink.MAVLink(None, 42, 7)
    signed = mavlink.MAVLink(None, 3, 1)
    signed.signing.secret_key, signed.signing.sign_outgoing = KEY, True
    v1 = mavlink.MAVLink(None, 9, 1)
    msgs = [mavlink.MAVLink_attitude_message(1, 0.1, 0.2, 0.3, 0, 0, 0),
            mavlink.MAVLink_gps_raw_int_message(0, 3, 1, 2, 3, 0, 0, 0, 0, 5),
            mavlink.MAVLink_odometry_message(0, 1, 12, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0,
                                             [0] * 21, [0] * 21, 0, 0, 0),
            heartbeat()]
    datagram = b""
    for i in range(40):
        enc = (v2, signed)[i % 2]
        datagram += msgs[rng.randrange(len(msgs))].pack(enc)
    datagram += mavlink.MAVLink_attitude_message(1, 0, 0, 0, 0, 0, 0).pack(v1, force_mavlink1=True)
    parser = mavlink.MAVLink(None, 1, 1)
    parser.signing.secret_key = KEY  # so that signed packets decode
    parser.signing.allow_unsigned_callback = lambda *_: True
    ref = [(m.get_msgId(), m.get_srcSystem(), m.get_srcComponent())
           for m in parser.parse_buffer(datagram)]
    got = [(h.msgid, h.system, h.component) for h in scan_headers(datagram)]
    assert got == ref and len(got) == 41
    assert scan_headers(datagram[:-3]) is None
    assert scan_headers(b"\x00\x01garbage") is None


# --------------------------------------------------------------------------- heartbeat, link, peer


def test_udpin_learns_the_autopilot_locks_its_address_and_relearns_after_loss():
    async def main():
        port = free_port()
        changes: list[bool] = []
        link = await started(MavlinkLink(
            f"udpin:127.0.0.1:{port}", 1, heartbeat_timeout_s=0.3, timesync_interval_s=0,
            stream_rates_hz={}, on_link_change=changes.append))
        gcs = Peer(port)
        ap = Peer(port)
        stranger = Peer(port)
        try:
            gcs.send(heartbeat(mavlink.MAV_AUTOPILOT_INVALID, mavlink.MAV_TYPE_GCS),
                     gcs.encoder(255, 190))
            # before the autopilot is known, nothing but an autopilot HEARTBEAT is decoded
            stranger.send(mavlink.MAVLink_attitude_message(1, 0, 0, 0, 0, 0, 0))
            await pump([ap], 0.05)
            assert link.autopilot_system is None and not link.link_ok
            assert link.stats()["before_autopilot"] == 2
            for _ in range(5):
                ap.send(heartbeat(), ap.encoder(7, 1))
                t_last = time.monotonic()
                await pump([ap], 0.05)
            assert link.link_ok and link.state == DeviceState.OK
            assert link.autopilot_system == 7
            assert link.autopilot_info == (mavlink.MAV_TYPE_GROUND_ROVER, mavlink.MAV_AUTOPILOT_PX4)
            before = link.stats()
            # Another port, even with the autopilot's ids: the locked socket never delivers it.
            stranger.send(heartbeat(), stranger.encoder(7, 1))
            stranger.send(mavlink.MAVLink_attitude_message(2, 1, 1, 1, 0, 0, 0),
                          stranger.encoder(7, 1))
            # the autopilot's own address, another system: delivered and counted as foreign
            ap.send(heartbeat(mavlink.MAV_AUTOPILOT_INVALID, mavlink.MAV_TYPE_GCS),
                    ap.encoder(255, 190))
            await pump([ap], 0.05)
            after = link.stats()
            assert after["received"] - before["received"] == 1
            assert after["foreign_system"] - before["foreign_system"] == 1
            assert await wait_for(lambda: not link.link_ok, timeout=2.0)
            assert time.monotonic() - t_last >= 0.3  # never before the timeout
            assert link.state == DeviceState.LOST
            # Lost: the socket listens to anyone again; a restarted autopilot on a new port is
            # heard.
            stranger.send(heartbeat(), stranger.encoder(7, 1))
            assert await wait_for(lambda: link.link_ok, timeout=1.0)
            assert changes == [True, False, True]
            assert link.stats()["link_losses"] == 1
        finally:
            await link.stop()
            for p in (gcs, ap, stranger):
                p.close()

    run(main())


def test_udpout_hears_only_its_peer_and_a_spoofed_heartbeat_from_elsewhere_does_nothing():
    async def main():
        ap = Peer()
        link = await started(MavlinkLink(
            f"udpout:127.0.0.1:{ap.port}", 1, heartbeat_timeout_s=0.4, timesync_interval_s=0,
            stream_rates_hz={}))
        link.send(link.mav.heartbeat_encode(18, 8, 0, 0, 4))  # tells the peer where we are
        assert await wait_for(lambda: ap.drain() or ap.got, peers=[ap])
        spoofer = Peer(ap.dest[1])
        try:
            for _ in range(20):  # real UDP from a foreign port, with the autopilot's ids
                spoofer.send(heartbeat(), spoofer.encoder(1, 1))
                await asyncio.sleep(0.01)
            assert not link.link_ok and link.stats()["received"] == 0
            ap.send(heartbeat())
            assert await wait_for(lambda: link.link_ok)
            # the autopilot falls silent; the spoofer keeps "heartbeating" from its own port
            t0 = time.monotonic()
            while time.monotonic() - t0 < 0.8:
                spoofer.send(heartbeat(), spoofer.encoder(1, 1))
                await asyncio.sleep(0.02)
            assert not link.link_ok
            assert link.stats()["received"] == 1
        finally:
            await link.stop()
            ap.close()
            spoofer.close()

    run(main())


# --------------------------------------------------------------------------- samples


def test_gnss_time_attitude_decoding_and_bad_values(caplog):
    async def main():
        port = free_port()
        fixes, times, atts = [], [], []

        def bad_consumer(_):
            raise RuntimeError("consumer bug")

        link = await started(MavlinkLink(
            f"udpin:127.0.0.1:{port}", 1, timesync_interval_s=0, stream_rates_hz={},
            on_gnss=fixes.append, on_time=times.append, on_attitude=atts.append))
        ap = Peer(port)
        m = mavlink
        try:
            ap.send(heartbeat())
            t0 = time.monotonic()
            ap.send(m.MAVLink_gps_raw_int_message(1, 3, 473977418, 85455940, 488123, 80, 120, 250,
                                                  9000, 12))
            ap.send(m.MAVLink_gps_raw_int_message(2, 2, 473977000, 85455000, 500000, 80, 120,
                                                  0xFFFF, 0xFFFF, 5))
            ap.send(m.MAVLink_gps_raw_int_message(3, 1, 0, 0, 0, 0xFFFF, 0xFFFF, 0, 0, 0))
            # GLOBAL_POSITION_INT after a 1D "fix" from the receiver: no position is reported.
            ap.send(m.MAVLink_global_position_int_message(10, 473977418, 85455940, 488123, 1000,
                                                          300, -400, 0, 0))
            ap.send(m.MAVLink_gps_raw_int_message(4, 3, 473977418, 85455940, 488123, 80, 120, 250,
                                                  9000, 12))
            ap.send(m.MAVLink_global_position_int_message(11, 473977418, 85455940, 488123, 1000,
                                                          300, -400, 0, 0))
            ap.send(m.MAVLink_global_position_int_message(12, 473977418, 85455940, 488123, 1000,
                                                          10, 10, 0, 0))
            ap.send(m.MAVLink_system_time_message(0, 12))
            ap.send(m.MAVLink_system_time_message(1_700_000_000_123_456, 13_500))
            ap.send(m.MAVLink_attitude_message(14, 0.1, -0.2, -0.5, 0.01, 0.02, -0.03))
            # out of range: counted as bad with a reason, never handed on
            ap.send(m.MAVLink_gps_raw_int_message(5, 3, 950000000, 85455940, 488123, 80, 120, 0,
                                                  0, 9))  # latitude 95 deg
            ap.send(m.MAVLink_gps_raw_int_message(6, 42, 473977418, 85455940, 488123, 80, 120, 0,
                                                  0, 9))  # fix type 42
            for _ in range(50):  # an all-NaN attitude, many times: one warning line
                ap.send(m.MAVLink_attitude_message(15, *[math.nan] * 6))
            ap.send(m.MAVLink_attitude_message(15, 0.1, 0.2, 0.3, 0, 0, 99.0))  # 99 rad/s
            await pump([ap], 0.2)
            link.on_attitude = bad_consumer  # a failing consumer must not stop reception
            ap.send(m.MAVLink_attitude_message(16, 0.1, -0.2, -0.5, 0.01, 0.02, -0.03))
            await pump([ap], 0.1)
            link.on_attitude = atts.append
            ap.send(m.MAVLink_attitude_message(17, 0.0, 0.0, math.pi, 0.0, 0.0, 0.0))
            await pump([ap], 0.1)
            t1 = time.monotonic()
        finally:
            await link.stop()
            ap.close()
        return fixes, times, atts, link.stats(), t0, t1

    with caplog.at_level(logging.WARNING, logger="skynav.drivers.mavlink"):
        fixes, times, atts, stats, t0, t1 = run(main())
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
    assert fixes[2].fix_type == 1 and math.isnan(fixes[2].lat_deg)
    assert fixes[3].source == "autopilot_ekf" and math.isnan(fixes[3].lat_deg)
    e = fixes[5]
    assert e.source == "autopilot_ekf" and e.fix_type == 3
    assert e.ground_speed_mps == pytest.approx(5.0)  # |(3, -4)| m/s
    assert e.course_rad == pytest.approx(2 * math.pi + math.atan2(-4.0, 3.0))
    assert math.isnan(fixes[6].course_rad)  # 0.14 m/s: too slow for a course
    assert len(times) == 1 and times[0].unix_time_s == pytest.approx(1_700_000_000.123456)
    assert times[0].t_boot_s == pytest.approx(13.5)  # the autopilot's own clock travels along
    assert len(atts) == 2
    a = atts[0]
    assert (a.roll, a.pitch, a.source) == (pytest.approx(0.1), pytest.approx(-0.2), "autopilot")
    assert a.yaw == pytest.approx(2 * math.pi - 0.5)
    assert a.yaw_rate == pytest.approx(-0.03)
    assert 0.0 <= atts[1].yaw < 2 * math.pi and angle_diff(atts[1].yaw, math.pi) < 1e-6
    assert stats["utc_unknown"] == 1 and stats["callback_errors"] == 1
    assert stats["bad_value"] == 53 and stats["bad"] == 53
    assert stats["bad_bad_position"] == 1 and stats["bad_bad_fix_type"] == 1
    assert stats["bad_attitude_not_finite"] == 50 and stats["bad_attitude_out_of_range"] == 1
    nan_lines = [r for r in caplog.records if "non-finite" in r.getMessage()]
    assert len(nan_lines) == 1  # rate-limited: one line, not fifty


# --------------------------------------------------------------------------- TIMESYNC


def test_timesync_request_is_answered_with_our_clock():
    async def main():
        port = free_port()
        link = await started(MavlinkLink(f"udpin:127.0.0.1:{port}", 1, timesync_interval_s=0,
                                         stream_rates_hz={}))
        ap = Peer(port)
        try:
            ap.send(heartbeat())
            await pump([ap], 0.05)
            before = time.monotonic_ns()
            ap.send(mavlink.MAVLink_timesync_message(0, 987_654_321))
            assert await wait_for(lambda: any(m.get_type() == "TIMESYNC" for m in ap.got),
                                  peers=[ap])
            after = time.monotonic_ns()
        finally:
            await link.stop()
            ap.close()
        return [m for m in ap.got if m.get_type() == "TIMESYNC"], before, after

    answers, before, after = run(main())
    assert len(answers) == 1
    ans = answers[0]
    assert ans.ts1 == 987_654_321
    assert before <= ans.tc1 <= after  # the link's monotonic clock, ns
    assert (ans.get_srcSystem(), ans.get_srcComponent()) == (1, 197)
    buf = ans.get_msgbuf()
    payload = bytes(buf[10 : 10 + buf[1]]).ljust(18, b"\0")
    assert struct.unpack("<qqBB", payload[:18])[2:] == (1, 1)  # addressed to the requester


def test_timesync_estimates_the_autopilot_clock_offset():
    offset_ns = 123_456_789_000  # the peer's clock runs 123.456789 s ahead of ours

    async def main():
        port = free_port()
        link = await started(MavlinkLink(f"udpin:127.0.0.1:{port}", 1, timesync_interval_s=0,
                                         stream_rates_hz={}))
        ap = Peer(port)
        try:
            ap.send(heartbeat())
            await pump([ap], 0.05)
            assert link.autopilot_time_us(time.monotonic()) is None
            # An answer to a request the link never sent must not count.
            ap.send(mavlink.MAVLink_timesync_message(time.monotonic_ns() + offset_ns, 42))
            def answer(m):
                if m.get_type() == "TIMESYNC" and m.tc1 == 0:
                    ap.send(mavlink.MAVLink_timesync_message(time.monotonic_ns() + offset_ns,
                                                             m.ts1))

            ap.responder = answer
            for _ in range(6):
                link.request_timesync()
                await pump([ap], 0.03)
            assert link.timesync_synchronised
            t = time.monotonic()
            est_us = link.autopilot_time_us(t)
            truth_us = (round(t * 1e9) + offset_ns) // 1000
        finally:
            await link.stop()
            ap.close()
        return link, est_us, truth_us

    link, est_us, truth_us = run(main())
    assert link.stats()["timesync_responses"] == 6
    # Loopback round trips are well under a millisecond; the estimate must be that close.
    assert abs(est_us - truth_us) < 1000
    assert abs(link.timesync_offset_ns - offset_ns) < 1_000_000


# --------------------------------------------------------------------------- signing


@pytest.mark.parametrize("explicit", [True, False], ids=["allow_unsigned=False", "default"])
def test_signing_accepts_only_signed_packets_from_the_same_address(tmp_path, explicit):
    """Signed, unsigned, MAVLink 1, wrong-key and replayed packets, all from the autopilot's own
    address: only the signed ones count. With a key, refusing unsigned is the default."""
    key_file = tmp_path / "link.key"
    key_file.write_text(KEY.hex())

    async def main():
        port = free_port()
        fixes = []
        kwargs = {"allow_unsigned": False} if explicit else {}
        link = await started(MavlinkLink(
            f"udpin:127.0.0.1:{port}", 1, signing_key_path=str(key_file), timesync_interval_s=0,
            stream_rates_hz={}, on_gnss=fixes.append, **kwargs))
        ap = Peer(port)
        ap.parser.signing.secret_key = KEY  # so that it can check our answers
        signed = ap.encoder(key=KEY)
        plain = ap.encoder()
        # Same stream (link id, system, component) as the genuine sender but the wrong key, and a
        # later timestamp: its forged packet must neither pass nor block the genuine stream.
        wrong = ap.encoder(key=bytes(32))
        wrong.signing.timestamp += 10_000_000
        try:
            ap.send(heartbeat(), signed)
            gps = mavlink.MAVLink_gps_raw_int_message
            ap.send(gps(1, 3, 10_000_000, 20_000_000, 1000, 0, 0, 0, 0, 9), signed)
            ap.send(gps(2, 3, 30_000_000, 40_000_000, 1000, 0, 0, 0, 0, 9), plain)
            ap.raw(gps(3, 3, 30_000_000, 40_000_000, 1000, 0, 0, 0, 0, 9).pack(
                plain, force_mavlink1=True))
            ap.send(gps(4, 3, 50_000_000, 60_000_000, 1000, 0, 0, 0, 0, 9), wrong)
            replay = gps(5, 3, 70_000_000, 60_000_000, 1000, 0, 0, 0, 0, 9).pack(signed)
            ap.raw(replay)
            ap.raw(replay)  # the same signed bytes again: a replay
            ap.send(mavlink.MAVLink_timesync_message(0, 5), plain)
            await pump([ap], 0.1)
            # Our answer must verify under the shared key.
            ap.send(mavlink.MAVLink_timesync_message(0, 6), signed)
            assert await wait_for(lambda: any(m.get_type() == "TIMESYNC" for m in ap.got),
                                  peers=[ap])
        finally:
            await link.stop()
            ap.close()
        return fixes, link.stats(), [m for m in ap.got if m.get_type() == "TIMESYNC"]

    fixes, stats, answers = run(main())
    assert [f.lat_deg for f in fixes] == [pytest.approx(1.0), pytest.approx(7.0)]
    assert stats["signature_rejected"] == 5  # unsigned, MAVLink 1, wrong key, replay, TIMESYNC
    assert stats["timesync_answered"] == 1 and stats["unsigned_accepted"] == 0
    assert len(answers) == 1 and answers[0].get_signed() and answers[0].ts1 == 6


def test_signing_with_allow_unsigned_accepts_and_counts(tmp_path):
    key_file = tmp_path / "link.key"
    key_file.write_bytes(KEY)

    async def main():
        port = free_port()
        fixes = []
        link = await started(MavlinkLink(
            f"udpin:127.0.0.1:{port}", 1, signing_key_path=str(key_file), allow_unsigned=True,
            timesync_interval_s=0, stream_rates_hz={}, on_gnss=fixes.append))
        ap = Peer(port)
        try:
            ap.send(heartbeat())
            ap.send(mavlink.MAVLink_gps_raw_int_message(2, 3, 30_000_000, 40_000_000, 1000, 0, 0,
                                                        0, 0, 9))
            await pump([ap], 0.1)
        finally:
            await link.stop()
            ap.close()
        return fixes, link.stats()

    fixes, stats = run(main())
    assert [f.lat_deg for f in fixes] == [pytest.approx(3.0)]
    assert stats["signature_rejected"] == 0
    assert stats["unsigned_accepted"] == 2


# --------------------------------------------------------------------------- stream rates


def test_requests_the_streams_it_needs_with_set_message_interval():
    async def main():
        port = free_port()
        link = await started(MavlinkLink(
            f"udpin:127.0.0.1:{port}", 1, timesync_interval_s=0,
            stream_rates_hz={mavlink.MAVLINK_MSG_ID_ATTITUDE: 25.0,
                             mavlink.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0}))
        ap = Peer(port)
        try:
            ap.send(heartbeat(mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA))
            cmds = lambda: [m for m in ap.got if m.get_type() == "COMMAND_LONG"]  # noqa: E731
            assert await wait_for(lambda: len(cmds()) >= 2, timeout=2.0, peers=[ap])
            for c in cmds():
                ap.send(mavlink.MAVLink_command_ack_message(c.command, mavlink.MAV_RESULT_ACCEPTED,
                                                            0, 0, 1, 197))
            await pump([ap], 0.1)
            got = {(c.target_system, c.target_component, c.command, c.param1, c.param2)
                   for c in cmds()}
        finally:
            await link.stop()
            ap.close()
        return got, link.stats()

    got, stats = run(main())
    cmd = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
    assert got == {(1, 1, cmd, float(mavlink.MAVLINK_MSG_ID_ATTITUDE), 40_000.0),
                   (1, 1, cmd, float(mavlink.MAVLINK_MSG_ID_SYSTEM_TIME), 1_000_000.0)}
    assert stats["interval_requests_sent"] == 2 and stats["interval_accepted"] == 2


# --------------------------------------------------------------------------- flood


def test_a_flood_from_the_peer_address_is_bounded_and_real_data_still_gets_through():
    """Unused traffic from the autopilot's own address (the case the address filter cannot stop)
    is dropped from its headers, reading pauses when the budget is spent, and the attitude the
    autopilot sends meanwhile is still decoded."""

    async def main():
        port = free_port()
        atts = []
        link = await started(MavlinkLink(f"udpin:127.0.0.1:{port}", 1, timesync_interval_s=0,
                                         stream_rates_hz={}, on_attitude=atts.append))
        ap = Peer(port)
        ap.sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
        junk = mavlink.MAVLink_vfr_hud_message(1, 2, 3, 4, 5, 6).pack(ap.encoder())
        try:
            ap.send(heartbeat())
            await pump([ap], 0.05)
            t0 = time.monotonic()
            sent_att = 0
            ticks = []
            while time.monotonic() - t0 < 1.0:
                for _ in range(200):
                    try:
                        ap.raw(junk)
                    except BlockingIOError:  # our own send buffer is full
                        break
                ap.send(mavlink.MAVLink_attitude_message(1, 0.1, 0.1, 0.1, 0, 0, 0))
                sent_att += 1
                ticks.append(time.monotonic())
                await asyncio.sleep(0.005)
            await pump([ap], 0.1)
        finally:
            await link.stop()
            ap.close()
        return atts, sent_att, link.stats(), ticks

    atts, sent_att, stats, ticks = run(main())
    gaps = [b - a for a, b in zip(ticks, ticks[1:], strict=False)]
    # the loop (this test's own task) kept turning: an unbounded reader would hold it for the
    # whole flood; the bounds are loose because a loaded machine also takes the CPU away
    assert len(ticks) >= 20 and max(gaps) < 0.5, (len(ticks), max(gaps))
    assert stats["ignored_type"] > 10_000  # dropped from the header, never parsed
    # the kernel drops a share of everything under the flood, so not every attitude arrives
    assert len(atts) >= 0.2 * sent_att


def test_reading_pauses_when_its_budget_is_spent():
    """A backlog far larger than one wake-up's budget is read in slices with pauses between them
    (the loop keeps its other work), and everything queued is still read in the end."""
    from skynav.drivers.mavlink import MavlinkLinkConfig

    async def main():
        port = free_port()
        atts = []
        cfg = MavlinkLinkConfig(f"udpin:127.0.0.1:{port}", 1, timesync_interval_s=0,
                                stream_rates_hz={}, read_budget_s=0.0002, read_pause_s=0.002)
        link = await started(MavlinkLink(cfg, on_attitude=atts.append))
        ap = Peer(port)
        junk = mavlink.MAVLink_vfr_hud_message(1, 2, 3, 4, 5, 6).pack(ap.encoder())
        try:
            ap.send(heartbeat())
            await pump([ap], 0.05)
            # a backlog queued while the loop is busy elsewhere (blocked here on purpose); the
            # link's small receive buffer keeps what fits, the kernel drops the rest
            ap.send(mavlink.MAVLink_attitude_message(1, 0.1, 0.1, 0.1, 0, 0, 0))
            for _ in range(2000):
                ap.raw(junk)
            time.sleep(0.05)
            await pump([ap], 0.5)
        finally:
            await link.stop()
            ap.close()
        return atts, link.stats()

    atts, stats = run(main())
    assert stats["read_pauses"] > 0
    assert stats["ignored_type"] > 100 and len(atts) == 1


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
    autopilot_enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    rng = random.Random(20240611)
    foreign = [
        mavlink.MAVLink_gps_raw_int_message(0, 3, 1, 2, 3, 0, 0, 0, 0, 5).pack(foreign_enc),
        mavlink.MAVLink_attitude_message(0, 1.0, 1.0, 1.0, 0, 0, 0).pack(foreign_enc),
    ]
    gimbal = mavlink.MAVLink_attitude_message(0, 0.5, 0.5, 0.5, 0, 0, 0).pack(gimbal_enc)
    good = bytearray(mavlink.MAVLink_attitude_message(0, 0.3, 0.3, 0.3, 0, 0, 0).pack(
        autopilot_enc))
    good[12] ^= 0x5A  # corrupt the payload of an autopilot ATTITUDE: the CRC no longer matches
    bad_crc = bytes(good)

    async def main():
        port = free_port()
        fixes, times, atts = [], [], []
        link = await started(MavlinkLink(
            f"udpin:127.0.0.1:{port}", 1, timesync_interval_s=0, stream_rates_hz={},
            on_gnss=fixes.append, on_time=times.append, on_attitude=atts.append))
        sender = Peer(port)
        counts = {"garbage": 0, "foreign": 0, "gimbal": 0, "bad_crc": 0}
        sent = 0

        def send(data: bytes) -> None:
            nonlocal sent
            sender.raw(data)
            sent += 1

        try:
            for i, pkt in enumerate(packets):
                send(pkt)
                if i < 200:  # the autopilot's first HEARTBEAT is packet 109 of the log
                    continue
                if i % 97 == 0:
                    junk = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 60)))
                    send(junk)
                    counts["garbage"] += 1
                if i % 89 == 0:
                    send(foreign[i % 2])
                    counts["foreign"] += 1
                if i % 83 == 0:
                    send(gimbal)
                    counts["gimbal"] += 1
                if i % 79 == 0:
                    send(bad_crc)
                    counts["bad_crc"] += 1
                if i % 50 == 0:
                    # Paced by what the link has read rather than by a sleep: on a loaded machine
                    # a blind replay becomes a flood, which the read budget rightly drops.
                    assert await wait_for(lambda: link.traffic["datagrams"] >= sent, timeout=10.0)
            await wait_for(lambda: len(atts) >= len(att_ref), timeout=5.0)
            await asyncio.sleep(0.05)
        finally:
            await link.stop()
            sender.close()
        return fixes, times, atts, counts, link.stats()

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
    assert stats["bad_crc"] == counts["bad_crc"]
    # Random junk is malformed (or, rarely, parses as a packet of an unknown message id);
    # every junk datagram lands in one of the "bad" counters.
    assert stats["bad"] >= counts["garbage"] + counts["bad_crc"]
    assert stats["timesync_answered"] > 0  # the log's own TIMESYNC requests
    assert stats["ignored_type"] > 10 * stats["used"] / 4  # most of the log is dropped unparsed


# --------------------------------------------------------------------------- serial transport


def test_serial_link_over_a_pty_and_device_loss():
    master, slave = os.openpty()
    device = os.ttyname(slave)
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    hb = heartbeat(mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA).pack(enc)
    att = mavlink.MAVLink_attitude_message(5, 0.05, 0.1, 1.5, 0.0, 0.0, 0.0).pack(enc)

    async def main():
        atts = []
        link = await started(MavlinkLink(f"serial:{device}:115200", 1, timesync_interval_s=0,
                                         stream_rates_hz={}, on_attitude=atts.append))
        try:
            assert link.connected
            # A serial line delivers a byte stream: split packets across writes, with noise.
            os.write(master, b"\x00\x13noise" + hb + att[:7])
            await asyncio.sleep(0.05)
            os.write(master, att[7:] + att)
            assert await wait_for(lambda: len(atts) == 2, timeout=2.0)
            assert link.link_ok and atts[0].roll == pytest.approx(0.05)
            os.close(master)  # the adapter is unplugged
            assert await wait_for(lambda: not link.connected, timeout=2.0)
            await asyncio.sleep(0.3)  # reopen attempts fail and back off; nothing spins
            assert link.state in (DeviceState.LOST, DeviceState.UNAVAILABLE,
                                  DeviceState.CONNECTING)
            assert not link.send(link.mav.heartbeat_encode(18, 8, 0, 0, 4))
        finally:
            await link.stop()
            os.close(slave)
        return link.stats()

    stats = asyncio.run(main())
    assert stats["transport_errors"] >= 1 and stats["losses"] >= 1
    assert stats["malformed"] >= 1  # the noise bytes


def test_a_send_refused_by_a_packet_filter_says_where_to_look(caplog):
    """EPERM on a UDP send (systemd's IPAddressDeny= refusing the peer) is named once, with the
    fix, rather than lost among generic send errors."""
    import errno

    async def main():
        port = free_port()
        link = await started(MavlinkLink(f"udpin:127.0.0.1:{port}", 1, timesync_interval_s=0,
                                         stream_rates_hz={}))
        ap = Peer(port)
        try:
            ap.send(heartbeat())
            await pump([ap], 0.05)

            def refused(msg):
                raise PermissionError(errno.EPERM, "Operation not permitted")

            link._mav.send = refused  # noqa: SLF001 - where the socket's sendto is called
            with caplog.at_level(logging.WARNING):
                ok = [link.send(link.mav.heartbeat_encode(18, 8, 0, 0, 4)) for _ in range(5)]
        finally:
            await link.stop()
            ap.close()
        return ok, link.stats()

    ok, stats = run(main())
    assert ok == [False] * 5 and stats["send_errors"] == 5
    lines = [r.getMessage() for r in caplog.records if "IPAddressAllow" in r.getMessage()]
    assert len(lines) == 1 and "unit-dropin" in lines[0]


def test_a_link_change_is_logged_once(caplog):
    """First contact, loss (with its reason) and recovery: one line each, and none at the stop.
    (The link's own "autopilot link up/lost" line used to come on top of the lifecycle's.)"""

    async def main():
        port = free_port()
        link = await started(MavlinkLink(
            f"udpin:127.0.0.1:{port}", 1, heartbeat_timeout_s=0.3, timesync_interval_s=0,
            stream_rates_hz={}))
        ap = Peer(port)
        try:
            ap.send(heartbeat(), ap.encoder(7, 1))
            assert await wait_for(lambda: link.link_ok, peers=[ap])
            assert await wait_for(lambda: not link.link_ok, timeout=2.0, peers=[ap])
            ap.send(heartbeat(), ap.encoder(7, 1))
            assert await wait_for(lambda: link.link_ok, peers=[ap])
        finally:
            await link.stop()
            ap.close()

    with caplog.at_level(logging.INFO, logger="skynav"):
        run(main())
    state_words = ("link up", "link lost", "no autopilot traffic", "working again")
    lines = [r.getMessage() for r in caplog.records
             if r.levelno >= logging.INFO and r.name.startswith("skynav")
             and any(w in r.getMessage() for w in state_words)]
    assert len(lines) == 3, lines
    assert lines[0] == "autopilot link up"
    assert "no autopilot traffic for 0.3 s" in lines[1]
    assert lines[2] == "mavlink: working again"


# --------------------------------------------------------------------------- packed datagrams


def _packed_attitudes(enc, yaws) -> bytes:
    """One datagram holding an ATTITUDE packet per yaw (rad), in order."""
    out = b""
    for i, yaw in enumerate(yaws):
        out += mavlink.MAVLink_attitude_message(i, 0.0, 0.0, yaw, 0, 0, 0.1).pack(enc)
        enc.seq = (enc.seq + 1) % 256
    return out


def test_a_packed_datagram_is_parsed_for_its_newest_attitude_only():
    """51 ATTITUDE packets in one datagram from the autopilot's address: the link decodes the last
    one (the newest attitude) and counts the other 50 as superseded, unparsed. A datagram that also
    carries other used messages gives each of them (the newest of each state message)."""

    async def main():
        port = free_port()
        atts, fixes = [], []
        link = await started(MavlinkLink(f"udpin:127.0.0.1:{port}", 1, timesync_interval_s=0,
                                         stream_rates_hz={}, on_attitude=atts.append,
                                         on_gnss=fixes.append))
        ap = Peer(port)
        enc = ap.encoder()
        try:
            ap.send(heartbeat(), enc)
            await pump([ap], 0.05)
            yaws = [0.01 * i for i in range(51)]
            ap.raw(_packed_attitudes(enc, yaws))
            assert await wait_for(lambda: len(atts) >= 1, peers=[ap])
            await pump([ap], 0.05)
            gps = mavlink.MAVLink_gps_raw_int_message(1, 3, 10_000_000, 20_000_000, 1000,
                                                      0, 0, 0, 0, 9).pack(enc)
            ap.raw(_packed_attitudes(enc, [0.5, 0.6]) + gps + _packed_attitudes(enc, [0.7]))
            assert await wait_for(lambda: len(atts) >= 2 and fixes, peers=[ap])
            await pump([ap], 0.05)
        finally:
            await link.stop()
            ap.close()
        return atts, fixes, link.stats()

    atts, fixes, stats = run(main())
    assert len(atts) == 2 and len(fixes) == 1
    assert math.isclose(atts[0].yaw, 0.50, abs_tol=1e-6)
    assert math.isclose(atts[1].yaw, 0.70, abs_tol=1e-6)
    assert stats["superseded"] == 50 + 2
    assert stats["received"] == 1 + 51 + 4


def test_parsing_is_bounded_per_datagram_and_per_wake_up():
    """Datagrams packed with used messages that cannot supersede each other (TIMESYNC answers)
    are parsed at most MAX_PARSED_PER_DATAGRAM packets each, and at most MAX_PARSED_PER_WAKE per
    wake-up of the reader; the rest is counted, never silently lost."""
    from skynav.drivers.mavlink import link as link_module

    parses_per_wake: list[int] = []

    async def main():
        port = free_port()
        link = await started(MavlinkLink(f"udpin:127.0.0.1:{port}", 1, timesync_interval_s=0,
                                         stream_rates_hz={}))
        parse = link._mav.parse_buffer
        calls = [0]

        def counting_parse(data):
            calls[0] += 1
            return parse(data)

        link._mav.parse_buffer = counting_parse
        on_readable = link._on_readable

        def counted_wake():
            calls[0] = 0
            on_readable()
            parses_per_wake.append(calls[0])

        link._detach_reader()
        link._on_readable = counted_wake
        link._attach_reader()
        ap = Peer(port)
        enc = ap.encoder()
        try:
            ap.send(heartbeat(), enc)
            await pump([ap], 0.05)
            one = mavlink.MAVLink_timesync_message(5, 7).pack(enc)  # an answer nobody asked for
            datagram = one * 40
            for _ in range(50):  # a backlog: 50 datagrams of 40 packets wait in the socket
                ap.raw(datagram)
            await pump([ap], 0.3)
        finally:
            await link.stop()
            ap.close()
        return link.stats()

    stats = run(main())
    assert max(parses_per_wake) <= link_module.MAX_PARSED_PER_WAKE
    parsed = stats["ignored_type"]  # every TIMESYNC that was parsed was an unasked answer
    assert stats["datagrams"] == 51
    assert parsed <= 50 * link_module.MAX_PARSED_PER_DATAGRAM
    assert parsed + stats["over_budget"] == 50 * 40
    assert stats["over_budget"] > 0 and stats["read_pauses"] > 0
