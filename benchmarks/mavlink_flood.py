"""The fixed-rate MAVLink output under a UDP flood from a second process.

The daemon side (this process) is the real chain: :class:`MavlinkLink` (``udpout``) +
:class:`MavlinkOutput` (px4) + :class:`FixedRatePublisher` at 50 Hz, fed by the real
:class:`HeadingFilter` (a 100 Hz gyro task and 10 Hz sky fixes of a vehicle turning at 0.2 rad/s),
all on one event loop. The autopilot (a second process) sends HEARTBEAT at 1 Hz and ATTITUDE at
20 Hz, decodes every ODOMETRY and compares its yaw with the truth at arrival. A third process
floods the link's port for ``--seconds``, in one of these ways:

* ``foreign``: from another port (the connected socket's kernel filter drops it all);
* ``peer-unused``: from the autopilot's own socket (a forked child: what a stranger forging the
  autopilot's source address looks like), a valid MAVLink message the daemon does not use;
* ``peer-attitude``: the same, ATTITUDE from another system id;
* ``packed``: the same, each datagram packed with ``PACK`` ATTITUDE messages of the autopilot's
  own ids (every one a message the daemon uses, so the header scan cannot drop it);
* ``packed-bad-signature``: signing on (daemon and autopilot share a key), the packed ATTITUDE
  signed with another key;
* ``packed-replay``: signing on, the packed ATTITUDE one genuine signed packet of the autopilot's,
  captured and repeated (a replay: its timestamp is not newer than the stream's);
* ``none``: no flood (the reference, measured in the same run).

Printed for each (nothing is asserted): ODOMETRY rate at the autopilot (Hz), the fraction of
messages whose yaw is within 1 and 3 sigma of the truth, datagrams sent by the flooder and what
became of them (kernel drops from /proc/net/snmp ``RcvbufErrors``, link counters), read pauses,
process CPU and RSS growth.

Usage::

    python benchmarks/mavlink_flood.py [--seconds 10] [--modes none,foreign,peer-unused,...]
"""

from __future__ import annotations

import argparse
import asyncio
import math
import multiprocessing as mp
import os
import resource
import socket
import tempfile
import time

os.environ.setdefault("MAVLINK20", "1")

TAU = 2.0 * math.pi
YAW_RATE_RPS = 0.2
SKY_VAR_RAD2 = math.radians(1.0) ** 2
MODES = ("none", "foreign", "peer-unused", "peer-attitude", "packed", "packed-bad-signature",
         "packed-replay")
SIGNED_MODES = ("packed-bad-signature", "packed-replay")
# Packed flood datagrams hold as many ATTITUDE packets as fit in the link's largest datagram
# (2048 bytes): 51 unsigned, 39 signed.
PACK_BYTES = 2048
KEY = bytes(range(32))  # the shared signing key of the signed modes (a benchmark's, not a secret)


def truth(t: float) -> float:
    return (YAW_RATE_RPS * t) % TAU


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _autopilot(port: int, seconds: float, ready: mp.synchronize.Event, result: mp.Queue,
               flood_mode: str, flood_go: mp.synchronize.Event, flood_result: mp.Queue) -> None:
    """The autopilot: answers the daemon, streams HEARTBEAT/ATTITUDE, judges each ODOMETRY. For
    the ``peer-*`` floods it forks a child that floods from this very socket (the autopilot's own
    address: what a stranger forging the source address looks like)."""
    from pymavlink import mavutil
    from skynav.hil.fake_autopilot import yaw_of_quaternion

    mavlink = mavutil.mavlink
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", port))
    sock.settimeout(0.005)
    enc = mavlink.MAVLink(None, 1, 1)
    if flood_mode in SIGNED_MODES:
        enc.signing.secret_key = KEY
        enc.signing.link_id = 0
        enc.signing.sign_outgoing = True
        enc.signing.timestamp = int((time.time() - 1_420_070_400) * 100_000)
    parser = mavlink.MAVLink(None, 1, 1)
    parser.robust_parsing = True
    ready.set()
    captured = b""  # packed-replay: the first genuine signed ATTITUDE, as sent
    peer = None
    arrivals, errs, sigmas = [], [], []
    end = time.monotonic() + seconds + 3.0
    next_att = next_hb = time.monotonic()
    child = None
    while time.monotonic() < end:
        if child is None and flood_mode.startswith(("peer", "packed")) and flood_go.is_set() \
                and peer:
            child = _fork_flood(sock, peer, flood_mode, seconds - 1.0, flood_result, captured)
        try:
            data, addr = sock.recvfrom(4096)
            peer = addr
            now = time.monotonic()
            for m in parser.parse_buffer(data) or []:
                if m.get_type() == "ODOMETRY":
                    arrivals.append(now)
                    errs.append(abs(math.remainder(yaw_of_quaternion(m.q) - truth(now), TAU)))
                    sigmas.append(math.sqrt(m.pose_covariance[20]))
        except TimeoutError:
            pass
        now = time.monotonic()
        if peer is not None and now >= next_hb:
            sock.sendto(mavlink.MAVLink_heartbeat_message(
                mavlink.MAV_TYPE_GROUND_ROVER, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 4, 3).pack(enc),
                peer)
            next_hb += 1.0
        if peer is not None and now >= next_att:
            att = mavlink.MAVLink_attitude_message(
                0, 0.0, 0.0, math.remainder(truth(now), TAU), 0, 0, YAW_RATE_RPS).pack(enc)
            captured = captured or att
            sock.sendto(att, peer)
            next_att += 0.05
    if child is not None:
        os.waitpid(child, 0)
    result.put((arrivals, errs, sigmas))


def _payload(mode: str, captured: bytes) -> bytes:
    from pymavlink import mavutil

    mavlink = mavutil.mavlink
    if mode == "packed":  # the autopilot's ids, a used type: every packet passes the header scan
        return _packed(mavlink.MAVLink_attitude_message(0, 0.0, 0.0, 1.0, 0, 0, 3.0).pack(
            mavlink.MAVLink(None, 1, 1)))
    if mode == "packed-bad-signature":
        forger = mavlink.MAVLink(None, 1, 1)
        forger.signing.secret_key = bytes(32)  # not the shared key
        forger.signing.sign_outgoing = True
        forger.signing.timestamp = int((time.time() - 1_420_070_400) * 100_000) + 10**9
        one = mavlink.MAVLink_attitude_message(0, 0.0, 0.0, 1.0, 0, 0, 3.0).pack(forger)
        return b"".join(mavlink.MAVLink_attitude_message(0, 0.0, 0.0, 1.0, 0, 0, 3.0).pack(forger)
                        for _ in range(PACK_BYTES // len(one)))
    if mode == "packed-replay":
        return _packed(captured)
    if mode == "peer-attitude":  # a used message type, another system: parsed to be refused
        return mavlink.MAVLink_attitude_message(0, 1.0, 1.0, 1.0, 0, 0, 3.0).pack(
            mavlink.MAVLink(None, 42, 1))
    return mavlink.MAVLink_vfr_hud_message(1, 2, 3, 4, 5, 6).pack(mavlink.MAVLink(None, 1, 1))


def _packed(packet: bytes) -> bytes:
    return packet * (PACK_BYTES // len(packet))


def _fork_flood(sock: socket.socket, dest: object, mode: str, seconds: float,
                result: mp.Queue, captured: bytes) -> int:
    """A child process sending from the inherited socket; the parent keeps reading it."""
    payload = _payload(mode, captured)
    pid = os.fork()
    if pid:
        return pid
    sent = 0
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        for _ in range(256):
            try:
                sock.sendto(payload, dest)
                sent += 1
            except OSError:
                pass
    result.put(sent)
    result.close()
    result.join_thread()
    os._exit(0)


def _foreign_flood(target: int, seconds: float, go: mp.synchronize.Event,
                   result: mp.Queue) -> None:
    from skynav.hil.fake_autopilot import udp_flood

    go.wait()
    result.put(udp_flood("127.0.0.1", target, seconds))


def _udp_drops() -> tuple[int, int]:
    """System-wide UDP drops: (no socket accepted the datagram, a receive buffer was full)."""
    with open("/proc/net/snmp") as f:
        rows = [line.split() for line in f if line.startswith("Udp:")]
    return int(rows[1][rows[0].index("NoPorts")]), int(rows[1][rows[0].index("RcvbufErrors")])


def _rss_kb() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    return 0


async def _daemon(peer_port: int, seconds: float, flood_start: mp.synchronize.Event,
                  key_path: str | None) -> dict:
    from skynav.drivers.mavlink import MavlinkLink
    from skynav.estimates import Degraded, NavEstimate
    from skynav.heading_filter import HeadingFilter
    from skynav.outputs.mavlink_output import MavlinkOutput
    from skynav.publisher import FixedRatePublisher

    link = MavlinkLink(f"udpout:127.0.0.1:{peer_port}", 1, stream_rates_hz={},
                       signing_key_path=key_path)
    await link.start()
    await link.wait_connected()
    out = MavlinkOutput(link, "px4")
    hf = HeadingFilter()

    async def gyro() -> None:
        while True:
            hf.propagate_rate(time.monotonic(), YAW_RATE_RPS)
            await asyncio.sleep(0.01)

    async def sky() -> None:
        while True:
            await asyncio.sleep(0.1)
            t = time.monotonic()
            hf.correct(t, truth(t), SKY_VAR_RAD2)

    async def heartbeat() -> None:
        while True:
            out.publish_status(Degraded.NONE, True)
            await asyncio.sleep(1.0)

    def source(t_now: float) -> NavEstimate:
        h, var, valid, reset = hf.estimate(t_now)
        return NavEstimate(t_now, h, var, valid, 0.0, 0.0, 0.0, 1.0, False, 0.0,
                           hf.yaw_rate(t_now), reset, Degraded.NONE)

    tasks = [asyncio.create_task(c()) for c in (gyro, sky, heartbeat)]
    pub = FixedRatePublisher(50.0, source, [out.publish_estimate], fine_wait="spin")
    await asyncio.sleep(1.0)  # first fixes in, the autopilot heard
    rss0, (noport0, kdrop0) = _rss_kb(), _udp_drops()
    cpu0 = resource.getrusage(resource.RUSAGE_SELF)
    pub.start()
    flood_start.set()
    t0 = time.monotonic()
    await asyncio.sleep(seconds)
    wall = time.monotonic() - t0
    await pub.stop()
    cpu1 = resource.getrusage(resource.RUSAGE_SELF)
    for t in tasks:
        t.cancel()
    stats = link.stats()
    await link.stop()
    st = pub.stats()
    return {
        "ticks": st.ticks, "missed": st.missed_deadlines, "sent": out.counts["ODOMETRY"],
        "cpu": (cpu1.ru_utime + cpu1.ru_stime - cpu0.ru_utime - cpu0.ru_stime) / wall,
        "rss_growth_kb": _rss_kb() - rss0, "kernel_drops": _udp_drops()[1] - kdrop0,
        "no_socket": _udp_drops()[0] - noport0,
        "link": stats, "wall": wall, "t0": t0,
    }


def run_mode(mode: str, seconds: float) -> None:
    key_path = None
    if mode in SIGNED_MODES:
        fd, key_path = tempfile.mkstemp(prefix="mavlink-flood-", suffix=".key")
        os.write(fd, KEY)
        os.close(fd)
    try:
        _run_mode(mode, seconds, key_path)
    finally:
        if key_path is not None:
            os.unlink(key_path)


def _run_mode(mode: str, seconds: float, key_path: str | None) -> None:
    ctx = mp.get_context("spawn")
    peer_port = _free_port()
    ready, publishing, flood_go = ctx.Event(), ctx.Event(), ctx.Event()
    ap_result, flood_result = ctx.Queue(), ctx.Queue()
    ap = ctx.Process(target=_autopilot, args=(peer_port, seconds + 1.0, ready, ap_result, mode,
                                              flood_go, flood_result))
    ap.start()
    ready.wait(10.0)

    async def orchestrate() -> dict:
        task = asyncio.create_task(_daemon(peer_port, seconds, publishing, key_path))
        while not publishing.is_set():
            await asyncio.sleep(0.01)
        proc = None
        if mode == "foreign":  # aim at the daemon's ephemeral port, known once its socket is open
            proc = ctx.Process(target=_foreign_flood, args=(_link_port(peer_port), seconds,
                                                            flood_go, flood_result), daemon=True)
            proc.start()
        flood_go.set()
        res = await task
        res["flood_sent"] = flood_result.get(timeout=30.0) if mode != "none" else 0
        if proc is not None:
            proc.join(5.0)
        return res

    result = asyncio.run(orchestrate())
    arrivals, errs, sigmas = ap_result.get(timeout=30.0)
    ap.join(5.0)
    t0, t1 = result["t0"], result["t0"] + result["wall"]
    sel = [(a, e, s) for a, e, s in zip(arrivals, errs, sigmas, strict=True) if t0 + 0.5 <= a <= t1]
    rate = (len(sel) / (sel[-1][0] - sel[0][0])) if len(sel) > 1 else 0.0
    w1 = sum(e <= s for _, e, s in sel) / max(1, len(sel))
    w3 = sum(e <= 3 * s for _, e, s in sel) / max(1, len(sel))
    outside = [e for _, e, s in sel if math.isfinite(s) and e > 3 * s]
    gap_ms = 1000 * max((b[0] - a[0] for a, b in zip(sel, sel[1:], strict=False)), default=0.0)
    lk = result["link"]
    print(f"--- flood: {mode}")
    print(f"ODOMETRY at the autopilot {rate:.1f} Hz ({len(sel)} msgs; publisher ticks "
          f"{result['ticks']}, missed deadlines {result['missed']}); yaw within 1 sigma "
          f"{w1:.3f}, within 3 sigma {w3:.3f}; outside 3 sigma {len(outside)} (max "
          f"{math.degrees(max(outside, default=0.0)):.1f} deg); largest gap {gap_ms:.0f} ms")
    print(f"flooder sent {result['flood_sent']} datagrams in {seconds:g} s; kernel drops: no "
          f"matching socket {result['no_socket']}, receive buffer full {result['kernel_drops']}; "
          f"link read {lk['datagrams']} datagrams: "
          f"ignored unparsed {lk['ignored_type']}, foreign {lk['foreign']}, bad {lk['bad']}, "
          f"used {lk['used']}, superseded in a packed datagram {lk.get('superseded', 0)}, over "
          f"the read budget {lk.get('over_budget', 0)}, bad signature {lk['signature_rejected']}; "
          f"read pauses "
          f"{lk['read_pauses']}")
    print(f"process CPU {result['cpu']:.2f} cores; RSS growth {result['rss_growth_kb']} kB")


def _link_port(peer_port: int) -> int:
    """The daemon's (ephemeral) local UDP port: the socket connected to ``peer_port``."""
    with open("/proc/net/udp") as f:
        next(f)
        for line in f:
            parts = line.split()
            local, remote = parts[1], parts[2]
            if int(remote.split(":")[1], 16) == peer_port and remote.split(":")[0] == "0100007F":
                return int(local.split(":")[1], 16)
    raise RuntimeError("link socket not found")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--modes", default=",".join(MODES))
    args = ap.parse_args()
    print(f"{args.seconds:g} s per mode, {os.cpu_count()} cores")
    for mode in args.modes.split(","):
        if mode not in MODES:
            raise SystemExit(f"unknown mode {mode!r}; one of {', '.join(MODES)}")
        run_mode(mode, args.seconds)


if __name__ == "__main__":
    main()
