"""The simulated rover rig: one simulated truth behind every real interface.

``SimRig`` runs the rover simulator on a clock (simulated time = wall time x ``speed_factor``) and
serves
it through the interfaces the daemon uses on a real vehicle:

* the skylight sensor: a pseudo-terminal writing ``$PSKYR``
(:class:`~.fake_sensor.FakeSkylightSensor`);
* the autopilot: MAVLink over UDP (:class:`~.fake_autopilot.FakeAutopilot`), GNSS, UTC, attitude;
* the camera: :class:`SimulatedCamera`, a :class:`~skynav.drivers.camera.CameraSource` that renders
the
  world for the true pose (the one fake behind the real interface, since a camera device cannot be
  here).

It also keeps the ground truth, so that a run can be scored afterwards.
"""

from __future__ import annotations

import asyncio
import math
import socket
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from skynav.drivers.camera import CameraSource, RawFrame

from .fake_autopilot import AutopilotTruth, FakeAutopilot
from .fake_sensor import FakeSkylightSensor
from .rover_sim import RoverSim, SimConfig, Truth

EARTH_RADIUS_M = 6_371_000.0


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    """A free loopback port (UDP by default)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class SimClock:
    """Simulated seconds: ``offset_s`` plus the wall-clock monotonic time since the start times
    ``speed_factor`` (an offset starts the rover part-way along its route)."""

    def __init__(self, speed_factor: float = 1.0, offset_s: float = 0.0) -> None:
        self.speed_factor = speed_factor
        self.offset_s = offset_s
        self.t0 = time.monotonic()

    def now(self) -> float:
        return self.at_mono(time.monotonic())

    def at_mono(self, t_mono: float) -> float:
        """The simulated time at host monotonic time ``t_mono`` (s)."""
        return self.offset_s + (t_mono - self.t0) * self.speed_factor


class SimulatedCamera(CameraSource):
    """Renders the simulated world for the true pose at ``fps`` simulated frames per second."""

    def __init__(self, rig: SimRig, fps: float = 10.0) -> None:
        super().__init__("simulated")
        self.rig = rig
        self.fps = fps
        self._seq = 0
        self._next = 0.0
        self.lost = threading.Event()  # set by a scenario: the camera is unplugged

    def _open_blocking(self) -> None:
        from skynav.drivers.camera import CameraError

        if self.lost.is_set():
            raise CameraError("simulated camera: no device (unplugged by the scenario)")
        self._next = self.rig.clock.now()

    def _read_blocking(self) -> RawFrame | None:
        from skynav.drivers.camera import CameraLost

        if self.lost.is_set():
            raise CameraLost("simulated camera: device lost (unplugged by the scenario)")
        t_sim = self.rig.clock.now()
        truth = self.rig.truth(t_sim)
        image = self.rig.sim.image(truth)
        self._seq += 1
        return RawFrame(self._seq, time.monotonic(), image)

    def _close_blocking(self) -> None:
        pass

    async def _pace(self) -> None:
        period = 1.0 / self.fps
        self._next += period
        delay = (self._next - self.rig.clock.now()) / self.rig.clock.speed_factor
        if delay > 0:
            await asyncio.sleep(delay)
        else:
            self._next = self.rig.clock.now()  # behind: do not bunch frames


@dataclass
class SimRig:
    """All simulators of one simulated rover. ``start()`` opens the pty and the UDP peer."""

    cfg: SimConfig
    work_dir: Path
    speed_factor: float = 1.0
    sensor_rate_hz: float = 10.0
    autopilot: str = "px4"
    time_offset_s: float = 0.0  # simulated time at the start: where along its route the rover is
    sim: RoverSim = field(init=False)
    clock: SimClock = field(init=False)
    sensor: FakeSkylightSensor = field(init=False)
    fake_autopilot: FakeAutopilot = field(init=False)
    mavlink_port: int = field(init=False)
    zenoh_port: int = field(init=False)

    def __post_init__(self) -> None:
        self.sim = RoverSim(self.cfg)
        self.clock = SimClock(self.speed_factor, self.time_offset_s)
        self.work_dir.mkdir(parents=True, exist_ok=True)
        self.sensor_path = self.work_dir / "skylight"
        self.sensor = FakeSkylightSensor(
            self.sensor_path,
            self._channels,
            rate_hz=self.sensor_rate_hz * self.speed_factor,
            seed=self.cfg.seed,
        )
        self.mavlink_port = free_port()
        self.zenoh_port = free_port(socket.SOCK_STREAM)
        self.fake_autopilot = FakeAutopilot(
            self.mavlink_port, self._autopilot_truth, rate_hz=20.0, autopilot=self.autopilot,
            boot_clock_rate=self.speed_factor,
        )
        self._lock = threading.Lock()

    # ------------------------------------------------------------------ truth
    def truth(self, t_sim: float | None = None) -> Truth:
        return self.sim.truth(self.clock.now() if t_sim is None else t_sim)

    def truth_at_mono(self, t_mono: float) -> Truth:
        """The truth at a host monotonic time (for scoring received messages)."""
        return self.sim.truth(self.clock.at_mono(t_mono))

    def _channels(self) -> np.ndarray:
        ch, _, _ = self.sim.sky(self.truth())
        return ch

    def _autopilot_truth(self) -> AutopilotTruth:
        tr = self.truth()
        lat0, lon0 = self.cfg.latitude_deg, self.cfg.longitude_deg
        lat = lat0 + math.degrees(tr.x_m / EARTH_RADIUS_M)
        lon = lon0 + math.degrees(tr.y_m / (EARTH_RADIUS_M * math.cos(math.radians(lat0))))
        # the rates are simulated-time rates; a faster clock makes them proportionally faster
        k = self.speed_factor
        return AutopilotTruth(
            lat,
            lon,
            10.0,
            tr.unix_time_s,
            tr.roll_rad,
            tr.pitch_rad,
            tr.heading_rad,
            0.0,
            0.0,
            tr.yaw_rate_rps * k,
            # the rover's speed sensor (the wheel odometer of SimConfig.odometer), not the truth:
            # the daemon takes its speed from here (the GNSS ground speed of GPS_RAW_INT)
            tr.odometer_mps * k,
            tr.heading_rad,
        )

    def unit_mounts(self, calibrated: bool = True) -> list[dict[str, object]]:
        """The simulated sensor's units as configuration entries ([skylight] units).

        ``calibrated`` adds the sensor's factory calibration (per-channel dark offsets and gains,
        as a
        vendor would ship them), which the simulated photodiodes really have.
        """
        out: list[dict[str, object]] = []
        k = 0
        if self.cfg.zenith_unit:
            out.append({"unit": 0, "azimuth_deg": 0.0, "elevation_deg": 90.0})
            k = 1
        for i, az in enumerate(self.cfg.ring_azimuths_deg):
            out.append(
                {"unit": k + i, "azimuth_deg": az, "elevation_deg": self.cfg.ring_elevation_deg}
            )
        if calibrated:
            for j, u in enumerate(out):
                u["offsets"] = [float(x) for x in self.sim.offsets[j]]
                u["gains"] = [float(1.0 / g) for g in self.sim.gains[j]]
        return out

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> SimRig:
        self.clock = SimClock(self.speed_factor, self.time_offset_s)
        self.sensor.start()
        self.fake_autopilot.start()
        return self

    def stop(self) -> None:
        self.sensor.stop()
        self.fake_autopilot.stop()

    def camera(self, fps: float = 10.0) -> SimulatedCamera:
        return SimulatedCamera(self, fps)
