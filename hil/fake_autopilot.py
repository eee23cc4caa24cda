"""A fake autopilot on UDP (pymavlink): the daemon's MAVLink peer in HIL runs and tests.

It listens where an autopilot would (``udpin``), learns the daemon's address from the daemon's first
packet, and then sends what a flight controller sends a companion computer: HEARTBEAT at 1 Hz
(with a configurable autopilot and vehicle type), GPS_RAW_INT, GLOBAL_POSITION_INT and SYSTEM_TIME
at ``rate_hz``, ATTITUDE at ``attitude_rate_hz``, all from a truth provider. It answers TIMESYNC and
MAV_CMD_SET_MESSAGE_INTERVAL (changing its ATTITUDE rate, or refusing). Everything the daemon sends
is decoded and recorded with its arrival time (``received``), so that a scenario judges the daemon
by its real output bytes.

Faults it can play, for the tests of other parts:

* ``yaw_rate_bias``: added to ATTITUDE ``yawspeed`` (rad/s); a number, or a function of the time
  since start (s) for a schedule (a spoof from t = 10 s: ``lambda t: 3.0 if t > 10 else 0.0``);
* ``attitude_rate_hz`` and ``attitude_gaps`` ([(start_s, end_s), ...] since start, no ATTITUDE);
* ``autopilot`` / ``vehicle_type``: what its HEARTBEAT claims (a profile mismatch);
* :func:`udp_flood`: datagrams at a target from another process.

``yaw_model`` (:func:`YawFusionModel`: hil/ekf_models) judges every ODOMETRY /
VISION_POSITION_ESTIMATE it receives by the rules of the profile's EKF, as their sources have them
(start conditions, timeout, reset handling, innovation gate, ground clamp, EKF3's rate limit).
With a model, ATTITUDE reports the model's yaw once it is aligned, as a real autopilot reports its
EKF's: what skynav reads back is what the EKF believes. It can also replay a real telemetry log
(``.tlog``).
"""

from __future__ import annotations

import contextlib
import math
import os
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402
from skynav.rotations import yaw_of_quaternion  # noqa: E402

from .ekf_models import Ekf2YawModel, Ekf3YawModel  # noqa: E402
from .ekf_models.common import YawState  # noqa: E402

mavlink = mavutil.mavlink
TAU = 2.0 * math.pi

# the only ODOMETRY frames ArduPilot accepts (frame_id, child_frame_id)
ARDUPILOT_ODOMETRY_FRAMES = (mavlink.MAV_FRAME_LOCAL_FRD, mavlink.MAV_FRAME_BODY_FRD)

AUTOPILOT_TYPES = {"px4": mavlink.MAV_AUTOPILOT_PX4,
                   "ardupilot": mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA}


@dataclass(frozen=True)
class AutopilotTruth:
    """What the fake autopilot reports: WGS84 position (deg, m), UTC (Unix s), attitude (rad),
    body rates (rad/s), ground speed (m/s) and course (rad clockwise from north)."""

    lat_deg: float
    lon_deg: float
    alt_m: float
    unix_time_s: float
    roll: float
    pitch: float
    yaw: float
    roll_rate: float
    pitch_rate: float
    yaw_rate: float
    ground_speed_mps: float
    course_rad: float


@dataclass(frozen=True)
class Received:
    """A message the fake autopilot decoded, with its arrival time (host monotonic clock, s)."""

    t_mono: float
    msg: object

    def valid_at_mono(self, time_base: str = "local") -> float:
        """The host monotonic time (s) an ODOMETRY or VISION_POSITION_ESTIMATE says its heading
        is valid at: its ``time_usec`` / ``usec`` in the daemon's ``"local"`` time base (our
        monotonic clock, as the autopilot's EKF reads it with a zero delay parameter); the arrival
        time otherwise (the autopilot base would need the daemon's TIMESYNC estimate)."""
        usec = getattr(self.msg, "time_usec", None)
        if usec is None:
            usec = getattr(self.msg, "usec", None)
        if time_base != "local" or not usec:
            return self.t_mono
        return usec * 1e-6


YawModel = Ekf2YawModel | Ekf3YawModel


def YawFusionModel(profile: str, **kw: Any) -> YawModel:  # noqa: N802 (the name tests know)
    """The estimator model of ``profile`` (hil/ekf_models: each rule with its source): PX4 EKF2
    (:class:`Ekf2YawModel`) or ArduPilot EKF3 (:class:`Ekf3YawModel`). Keywords the other model
    has are dropped, so one call can configure either; ``gyro_noise_rps`` and ``gyro_bias_rps``
    go to the yaw state."""
    cls: type[Ekf2YawModel] | type[Ekf3YawModel]
    cls = {"px4": Ekf2YawModel, "ardupilot": Ekf3YawModel}[profile]
    state_kw = {k: kw.pop(k) for k in ("gyro_noise_rps", "gyro_bias_rps") if k in kw}
    names = {f.name for f in fields(cls) if not f.name.startswith("_")}
    return cls(state=YawState(**state_kw), **{k: v for k, v in kw.items() if k in names})


class FakeAutopilot:
    """A PX4/ArduPilot stand-in on ``udpin:host:port``; :meth:`start`, :meth:`stop`."""

    def __init__(
        self,
        port: int,
        truth: Callable[[], AutopilotTruth | None],
        *,
        host: str = "127.0.0.1",
        system_id: int = 1,
        rate_hz: float = 20.0,
        autopilot: str | int = "px4",
        vehicle_type: int = mavlink.MAV_TYPE_GROUND_ROVER,
        attitude_rate_hz: float | None = None,
        attitude_gaps: list[tuple[float, float]] | None = None,
        yaw_rate_bias: float | Callable[[float], float] = 0.0,
        honour_interval_requests: bool = True,
        yaw_model: YawModel | None = None,
        signing_key: bytes | None = None,
        boot_clock_rate: float = 1.0,
    ) -> None:
        self.port = port
        # time_boot_ms runs this many times faster than the host clock: an autopilot living in a
        # simulated world run faster than real time has its boot clock on the simulated time, as
        # its UTC is; otherwise every late send would read as a UTC step of rate x the delay
        self.boot_clock_rate = boot_clock_rate
        self.truth = truth
        self.rate_hz = rate_hz
        self.attitude_rate_hz = rate_hz if attitude_rate_hz is None else attitude_rate_hz
        self.attitude_gaps = list(attitude_gaps or [])
        self.yaw_rate_bias = yaw_rate_bias
        self.honour_interval_requests = honour_interval_requests
        self.system_id = system_id
        self.autopilot_type = (AUTOPILOT_TYPES[autopilot] if isinstance(autopilot, str)
                               else int(autopilot))
        self.vehicle_type = vehicle_type
        self.yaw_model = yaw_model
        self.conn = mavutil.mavlink_connection(
            f"udpin:{host}:{port}",
            source_system=system_id,
            source_component=mavlink.MAV_COMP_ID_AUTOPILOT1,
        )
        if signing_key is not None:
            self.conn.setup_signing(signing_key, sign_outgoing=True, allow_unsigned_callback=None)
        self.received: list[Received] = []
        self.interval_requests: list[tuple[int, float]] = []  # (message id, interval us)
        self.silent = threading.Event()  # set: send nothing (autopilot lost), keep receiving
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._threads: list[threading.Thread] = []
        self._boot = time.monotonic()
        self._peer_seen = threading.Event()

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> FakeAutopilot:
        for target in (self._rx_loop, self._tx_loop):
            th = threading.Thread(
                target=target, daemon=True, name=f"fake-autopilot-{target.__name__}"
            )
            th.start()
            self._threads.append(th)
        return self

    def stop(self) -> None:
        self._stop.set()
        for th in self._threads:
            th.join(timeout=2.0)
        self.conn.close()

    def messages(self, mtype: str) -> list[Received]:
        with self._lock:
            return [r for r in self.received if r.msg.get_type() == mtype]  # type: ignore[attr-defined]

    def elapsed(self) -> float:
        return time.monotonic() - self._boot

    # ------------------------------------------------------------------ threads
    def _rx_loop(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.conn.recv_match(blocking=True, timeout=0.1)
            except (OSError, ValueError):
                continue
            if msg is None or msg.get_type() == "BAD_DATA":
                continue
            self._peer_seen.set()
            now = time.monotonic()
            with self._lock:
                self.received.append(Received(now, msg))
            mtype = msg.get_type()
            if mtype == "TIMESYNC" and msg.tc1 == 0:
                if not self.silent.is_set():  # a lost autopilot answers nothing
                    self._send(self.conn.mav.timesync_encode(self._now_ns(), msg.ts1))
            elif mtype == "COMMAND_LONG" and msg.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
                self._on_set_interval(msg)
            elif mtype in ("ODOMETRY", "VISION_POSITION_ESTIMATE") and self.yaw_model is not None:
                self._fuse(now, msg)

    def _on_set_interval(self, msg: object) -> None:
        msgid, interval_us = int(msg.param1), float(msg.param2)  # type: ignore[attr-defined]
        self.interval_requests.append((msgid, interval_us))
        ok = self.honour_interval_requests
        if ok and msgid == mavlink.MAVLINK_MSG_ID_ATTITUDE and interval_us > 0:
            self.attitude_rate_hz = 1e6 / interval_us
        result = mavlink.MAV_RESULT_ACCEPTED if ok else mavlink.MAV_RESULT_DENIED
        self._send(self.conn.mav.command_ack_encode(
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, result, 0, 0,
            msg.get_srcSystem(), msg.get_srcComponent()))  # type: ignore[attr-defined]

    def _fuse(self, now: float, msg: object) -> None:
        tr = self.truth()
        rate = tr.yaw_rate if tr is not None else 0.0
        model = self.yaw_model
        assert model is not None
        if msg.get_type() == "ODOMETRY":  # type: ignore[attr-defined]
            frames = (msg.frame_id, msg.child_frame_id)  # type: ignore[attr-defined]
            if model.profile == "ardupilot" and frames != ARDUPILOT_ODOMETRY_FRAMES:
                # GCS_Common.cpp GCS_MAVLINK::handle_odometry returns unless LOCAL_FRD/BODY_FRD
                with self._lock:
                    model.record.dropped += 1
                return
            obs = yaw_of_quaternion(msg.q)  # type: ignore[attr-defined]
            cov = list(msg.pose_covariance)  # type: ignore[attr-defined]
            stamp, quality = msg.time_usec, msg.quality  # type: ignore[attr-defined]
        else:  # VISION_POSITION_ESTIMATE: no quality field (PX4 reads 0)
            obs, cov = msg.yaw, list(msg.covariance)  # type: ignore[attr-defined]
            stamp, quality = msg.usec, 0  # type: ignore[attr-defined]
        with self._lock:
            model.receive(now, int(stamp), obs, cov, msg.reset_counter,  # type: ignore[attr-defined]
                          quality, rate)

    def reported_yaw(self, tr: AutopilotTruth, now: float) -> float:
        """The yaw ATTITUDE reports: the model's estimate once aligned, else the truth."""
        model = self.yaw_model
        if model is not None:
            with self._lock:
                yaw = model.yaw_at(now, tr.yaw_rate)
            if math.isfinite(yaw):
                return yaw
        return tr.yaw

    def _tx_loop(self) -> None:
        next_data = next_att = time.monotonic()
        last_hb = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if self._peer_seen.is_set() and not self.silent.is_set():
                if now - last_hb >= 1.0:
                    last_hb = now
                    self._send(self.conn.mav.heartbeat_encode(
                        self.vehicle_type, self.autopilot_type, 0, 0, mavlink.MAV_STATE_ACTIVE))
                tr = self.truth()
                boot_ms = self._boot_ms()  # the same instant as the truth's UTC
                if tr is not None and now >= next_data:
                    self._send_position_and_time(tr, boot_ms)
                if (tr is not None and now >= next_att and self.attitude_rate_hz > 0
                        and not self._in_attitude_gap(now - self._boot)):
                    self._send_attitude(tr, now - self._boot, self.reported_yaw(tr, now))
            if now >= next_data:
                next_data += 1.0 / self.rate_hz
            if self.attitude_rate_hz > 0 and now >= next_att:
                next_att += 1.0 / self.attitude_rate_hz
                next_att = max(next_att, now - 1.0)  # a rate change must not burst catch-up
            wake = min(next_data, next_att if self.attitude_rate_hz > 0 else next_data)
            time.sleep(max(0.0, min(0.05, wake - time.monotonic())))

    def _in_attitude_gap(self, t: float) -> bool:
        return any(a <= t < b for a, b in self.attitude_gaps)

    def _boot_ms(self) -> int:
        return int((time.monotonic() - self._boot) * self.boot_clock_rate * 1000) & 0xFFFFFFFF

    def _send_position_and_time(self, tr: AutopilotTruth, boot_ms: int) -> None:
        m = self.conn.mav
        self._send(m.system_time_encode(int(tr.unix_time_s * 1e6), boot_ms))
        self._send(
            m.gps_raw_int_encode(
                int(tr.unix_time_s * 1e6), 3, int(tr.lat_deg * 1e7), int(tr.lon_deg * 1e7),
                int(tr.alt_m * 1000), 80, 120, int(tr.ground_speed_mps * 100),
                int(math.degrees(tr.course_rad) % 360.0 * 100), 12,
            )
        )
        vn = tr.ground_speed_mps * math.cos(tr.course_rad)
        ve = tr.ground_speed_mps * math.sin(tr.course_rad)
        self._send(
            m.global_position_int_encode(
                boot_ms, int(tr.lat_deg * 1e7), int(tr.lon_deg * 1e7), int(tr.alt_m * 1000), 0,
                int(vn * 100), int(ve * 100), 0, int(math.degrees(tr.yaw) % 360.0 * 100),
            )
        )

    def _send_attitude(self, tr: AutopilotTruth, t_since_start: float, yaw: float) -> None:
        bias = self.yaw_rate_bias
        bias_now = bias(t_since_start) if callable(bias) else float(bias)
        self._send(
            self.conn.mav.attitude_encode(
                self._boot_ms(), tr.roll, tr.pitch, math.remainder(yaw, 2 * math.pi),
                tr.roll_rate, tr.pitch_rate, tr.yaw_rate + bias_now,
            )
        )

    def replay_tlog(self, path: str, speed: float = 1.0, until_s: float = math.inf) -> int:
        """Send a telemetry log's packets (raw bytes, original system ids), paced by their times,
        up to ``until_s`` seconds of log time."""
        log = mavutil.mavlink_connection(path, robust_parsing=True)
        sent = 0
        t0_log: float | None = None
        t0 = time.monotonic()
        while not self._stop.is_set():
            msg = log.recv_match()
            if msg is None:
                break
            if msg.get_type() == "BAD_DATA":
                continue
            ts = getattr(msg, "_timestamp", None)
            if ts is not None:
                t0_log = ts if t0_log is None else t0_log
                if ts - t0_log > until_s:
                    break
                due = t0 + (ts - t0_log) / speed
                # wait the whole gap (the log's silences are part of its rates), waking to stop
                while (delay := due - time.monotonic()) > 0 and not self._stop.is_set():
                    time.sleep(min(delay, 0.5))
            self._send_raw(msg.get_msgbuf())
            sent += 1
        return sent

    # ------------------------------------------------------------------ sending
    def _now_ns(self) -> int:
        return int((time.monotonic() - self._boot) * 1e9)

    def _send(self, msg: object) -> None:
        # no peer address yet, or the daemon went away: an autopilot just keeps going
        with contextlib.suppress(OSError):
            self.conn.mav.send(msg)

    def _send_raw(self, buf: bytes) -> None:
        with contextlib.suppress(OSError):
            self.conn.write(buf)


def udp_flood(host: str, port: int, seconds: float, *, payload: bytes | None = None,
              bind: tuple[str, int] = ("127.0.0.1", 0), reuse_port: bool = False) -> int:
    """Send datagrams at ``host:port`` as fast as possible for ``seconds`` (run it in another
    process). ``payload`` defaults to a valid MAVLink VFR_HUD from system 1, component 1 (traffic
    the daemon does not use). ``bind`` with ``reuse_port`` sends from another socket's own address
    (the case no address filter can stop). Returns the number of datagrams sent."""
    if payload is None:
        enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        payload = mavlink.MAVLink_vfr_hud_message(1, 2, 3, 4, 5, 6).pack(enc)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    if reuse_port:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
    sock.bind(bind)
    sent = 0
    end = time.monotonic() + seconds
    dest = (host, port)
    while time.monotonic() < end:
        for _ in range(256):
            with contextlib.suppress(OSError):
                sock.sendto(payload, dest)
                sent += 1
    sock.close()
    return sent
