"""A fake autopilot on UDP (pymavlink): the daemon's MAVLink peer in HIL runs.

It listens where an autopilot would (``udpin``), learns the daemon's address from the daemon's first
packet, and then sends what a flight controller sends a companion computer: HEARTBEAT at 1 Hz,
GPS_RAW_INT and GLOBAL_POSITION_INT, SYSTEM_TIME and ATTITUDE at a configurable rate, all from a
truth
provider; it answers TIMESYNC. Everything the daemon sends is decoded and recorded with its arrival
time
(``received``), so that a scenario judges the daemon by its real output bytes.

It can also replay a real telemetry log (``.tlog``) as its traffic instead of the truth provider.
"""

from __future__ import annotations

import math
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

os.environ.setdefault("MAVLINK20", "1")

import contextlib

from pymavlink import mavutil  # noqa: E402

mavlink = mavutil.mavlink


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
    t_mono: float
    msg: object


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
        autopilot: str = "px4",
    ) -> None:
        self.port = port
        self.truth = truth
        self.rate_hz = rate_hz
        self.system_id = system_id
        self.autopilot_type = (
            mavlink.MAV_AUTOPILOT_PX4 if autopilot == "px4" else mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
        )
        self.conn = mavutil.mavlink_connection(
            f"udpin:{host}:{port}",
            source_system=system_id,
            source_component=mavlink.MAV_COMP_ID_AUTOPILOT1,
        )
        self.received: list[Received] = []
        self.silent = threading.Event()  # set: stop sending (autopilot lost), keep receiving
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
            with self._lock:
                self.received.append(Received(time.monotonic(), msg))
            if msg.get_type() == "TIMESYNC" and msg.tc1 == 0:
                self._send(self.conn.mav.timesync_encode(self._now_ns(), msg.ts1))

    def _tx_loop(self) -> None:
        period = 1.0 / self.rate_hz
        next_t = time.monotonic()
        last_hb = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if self._peer_seen.is_set() and not self.silent.is_set():
                if now - last_hb >= 1.0:
                    last_hb = now
                    self._send(
                        self.conn.mav.heartbeat_encode(
                            mavlink.MAV_TYPE_GROUND_ROVER,
                            self.autopilot_type,
                            0,
                            0,
                            mavlink.MAV_STATE_ACTIVE,
                        )
                    )
                tr = self.truth()
                if tr is not None:
                    self._send_truth(tr)
            next_t += period
            time.sleep(max(0.0, next_t - time.monotonic()))

    def _send_truth(self, tr: AutopilotTruth) -> None:
        boot_ms = int((time.monotonic() - self._boot) * 1000) & 0xFFFFFFFF
        m = self.conn.mav
        self._send(m.system_time_encode(int(tr.unix_time_s * 1e6), boot_ms))
        self._send(
            m.gps_raw_int_encode(
                int(tr.unix_time_s * 1e6),
                3,
                int(tr.lat_deg * 1e7),
                int(tr.lon_deg * 1e7),
                int(tr.alt_m * 1000),
                80,
                120,
                int(tr.ground_speed_mps * 100),
                int(math.degrees(tr.course_rad) % 360.0 * 100),
                12,
            )
        )
        vn = tr.ground_speed_mps * math.cos(tr.course_rad)
        ve = tr.ground_speed_mps * math.sin(tr.course_rad)
        self._send(
            m.global_position_int_encode(
                boot_ms,
                int(tr.lat_deg * 1e7),
                int(tr.lon_deg * 1e7),
                int(tr.alt_m * 1000),
                0,
                int(vn * 100),
                int(ve * 100),
                0,
                int(math.degrees(tr.yaw) % 360.0 * 100),
            )
        )
        self._send(
            m.attitude_encode(
                boot_ms,
                tr.roll,
                tr.pitch,
                math.remainder(tr.yaw, 2 * math.pi),
                tr.roll_rate,
                tr.pitch_rate,
                tr.yaw_rate,
            )
        )

    def replay_tlog(self, path: str, speed: float = 1.0) -> int:
        """Send a telemetry log's packets (raw bytes, original system ids), paced by their times."""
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
                delay = (ts - t0_log) / speed - (time.monotonic() - t0)
                if delay > 0:
                    time.sleep(min(delay, 1.0))
            self._send_raw(msg.get_msgbuf())
            sent += 1
        return sent

    # ------------------------------------------------------------------ helpers
    def _now_ns(self) -> int:
        return int((time.monotonic() - self._boot) * 1e9)

    def _send(self, msg: object) -> None:
        # no peer address yet, or the daemon went away: an autopilot just keeps going
        with contextlib.suppress(OSError):
            self.conn.mav.send(msg)

    def _send_raw(self, buf: bytes) -> None:
        with contextlib.suppress(OSError):
            self.conn.write(buf)
