"""A simulated rover: a route with loops through the textured world under a Rayleigh sky.

Two routes: ``"square"``, laps of one square in one direction (the fault scenarios and the
unit tests use it), and ``"network"``, the tour of a street grid (:mod:`.road_network`:
junctions, loops, passes to the side and return trips the other way), which ``skynav run
--simulate`` drives. :func:`network_config` builds the network's configuration for a session
(a time of day, a season). The rover's own speed sensor is a wheel odometer
(:class:`OdometerModel`), not the true speed.

Everything is seeded and reproducible. Each step gives the ground truth (pose, speed, UTC time), the
camera image rendered for the true pose, and the raw four-channel readings of every polarization
unit
computed from the real sun position for the simulated time and place, with a noise model
(per-channel
gain, dark offset and Gaussian noise, cloud episodes that lower the degree of polarization).

Frames: x north, y east (metres); heading clockwise from true north (radians); body FRD.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np
from skynav.core.angles import body_to_nav
from skynav.core.skylight import rayleigh_channels, ring_mount, zenith_mount
from skynav.core.sun import sun_position, sun_vector_ned

from .road_network import RoadNetwork
from .world import Camera, Lighting, World, render, sun_lighting

# 2022-05-12 00:00 UTC: the simulated day (the site is in Sardinia, UTC+0:34 in solar time)
SIM_DAY_UNIX_S = 1_652_313_600.0


@dataclass(frozen=True)
class SkyNoise:
    """Sensor noise matched in magnitude to the public four-analyser recordings: counts of a few
    thousand, photodiode gains within about +-10 %, dark offsets of a few hundred counts, and a
    per-sample noise of about 0.5 % of the signal."""

    intensity_counts: float = 4000.0
    gain_spread: float = 0.10
    offset_counts: float = 300.0
    noise_fraction: float = 0.005
    dop_max: float = 0.7


@dataclass(frozen=True)
class CloudEpisode:
    """Between ``t0_s`` and ``t1_s`` the sky's DoP is scaled by ``dop_factor`` (canopy, cloud)."""

    t0_s: float
    t1_s: float
    dop_factor: float = 0.05


@dataclass(frozen=True)
class OdometerModel:
    """A wheel odometer: it reads the true ground speed times (1 + ``scale_error``) (a wheel
    radius a few per cent off, tyre pressure) plus white noise of ``noise_fraction`` of the true
    speed per ``step_s`` interval (slip, encoder quantisation), drawn from ``seed``. The reading
    is a pure function of the simulated time, so every consumer (the autopilot's GNSS speed, a
    test) sees the same value for the same instant. The defaults: +3.5 % scale, 5 % noise at
    10 Hz, the rover-like inputs of the replays."""

    scale_error: float = 0.035
    noise_fraction: float = 0.05
    step_s: float = 0.1
    seed: int = 17


class _Odometer:
    """The noise sequence of an :class:`OdometerModel`, extended on demand from one generator
    (the same value for a step whatever order the steps are asked in). Thread-safe."""

    def __init__(self, model: OdometerModel, seed: int) -> None:
        self.model = model
        self._rng = np.random.default_rng([model.seed, seed])
        self._noise = np.zeros(0)
        self._lock = threading.Lock()

    def reading(self, t_s: float, true_speed_mps: float) -> float:
        n = max(int(t_s // self.model.step_s), 0)
        with self._lock:
            while n >= self._noise.size:
                self._noise = np.concatenate([self._noise, self._rng.normal(size=8192)])
            z = float(self._noise[n])
        m = self.model
        return max(true_speed_mps * (1.0 + m.scale_error + m.noise_fraction * z), 0.0)


@dataclass(frozen=True)
class Session:
    """Appearance of one mapping session: the UTC hour of its start (the sun, hence the sky's
    polarization, the lighting and the shadows) and the season (a seed of the textures'
    perturbation; 0 = the world as built)."""

    name: str
    utc_hour: float
    season: int


# Morning, noon and evening of the simulated day at the simulated site: the sun 13 degrees up in
# the east-north-east, 62 degrees up in the south-east, 10 degrees up in the west-north-west.
SESSIONS: dict[str, Session] = {
    "morning": Session("morning", 5.5, 1),
    "noon": Session("noon", 10.0, 0),
    "evening": Session("evening", 17.5, 2),
}


@dataclass
class SimConfig:
    seed: int = 1
    laps: int = 2
    side_m: float = 30.0  # square route, side length
    speed_mps: float = 1.5
    rate_hz: float = 10.0
    start_unix_s: float = 1_652_349_600.0  # 2022-05-12 10:00 UTC
    latitude_deg: float = 39.258648
    longitude_deg: float = 8.440184
    tilt_amplitude_deg: float = 4.0  # terrain roll/pitch amplitude
    lap_offset_m: float = 0.3  # lateral offset of each lap from the previous one
    camera: Camera = field(default_factory=lambda: Camera(width=64, height=32))
    noise: SkyNoise = field(default_factory=SkyNoise)
    clouds: tuple[CloudEpisode, ...] = ()
    lighting_per_lap: tuple[Lighting, ...] = (Lighting(),)
    # the sensor: a zenith unit plus a ring of units at 45 deg elevation (body azimuths, degrees)
    ring_azimuths_deg: tuple[float, ...] = (0.0, 90.0, 180.0, 270.0)
    ring_elevation_deg: float = 45.0
    zenith_unit: bool = True
    route: str = "square"  # "square" or "network" (.road_network)
    network_spacing_m: float = 8.0  # street grid spacing of the network
    network_offset_m: float = 1.5  # how far the offset pass runs to the side of the first one
    season: int = 0  # seed of the textures' seasonal change; 0 = the world as built
    sun_shading: bool = False  # light the world from the sun of the simulated time (world.py)
    # the rover's speed sensor; None = the true speed (ideal)
    odometer: OdometerModel | None = field(default_factory=OdometerModel)


def network_config(seed: int = 1, session: str | Session = "noon", **kw: object) -> SimConfig:
    """The street network's configuration for a session (``SESSIONS`` by name, or a Session):
    its start time sets the sun (sky and lighting), its season the textures. ``kw`` overrides
    any other field (``laps`` counts tours of the network)."""
    s = SESSIONS[session] if isinstance(session, str) else session
    base: dict[str, object] = dict(seed=seed, route="network", laps=1, lap_offset_m=0.0,
                                   start_unix_s=SIM_DAY_UNIX_S + 3600.0 * s.utc_hour,
                                   season=s.season, sun_shading=True)
    base.update(kw)
    return SimConfig(**base)  # type: ignore[arg-type]


@dataclass(frozen=True)
class Truth:
    """The true state: simulated time (s), UTC (Unix s), position (m), attitude (rad), yaw rate
    (rad/s, positive clockwise seen from above), forward speed (m/s)."""

    t_s: float
    unix_time_s: float
    x_m: float
    y_m: float
    heading_rad: float
    roll_rad: float
    pitch_rad: float
    yaw_rate_rps: float
    speed_mps: float
    odometer_mps: float = math.nan  # what the rover's speed sensor reads (= speed if ideal)


@dataclass(frozen=True)
class SimStep:
    t_s: float
    unix_time_s: float
    x_m: float
    y_m: float
    heading_rad: float
    roll_rad: float
    pitch_rad: float
    yaw_rate_rps: float
    speed_mps: float
    image: np.ndarray
    channels: np.ndarray  # (K, 4): I0, I45, I90, I135 counts per unit
    sun_azimuth_rad: float
    sun_altitude_rad: float
    odometer_mps: float = math.nan


class RoverSim:
    """Drives the route; ``steps()`` yields one :class:`SimStep` per camera frame."""

    def __init__(self, cfg: SimConfig) -> None:
        self.cfg = cfg
        half = cfg.side_m / 2.0
        lane = 3.0
        self.network: RoadNetwork | None = None
        if cfg.route == "network":
            self.network = RoadNetwork(cfg.network_spacing_m, offset_m=cfg.network_offset_m)
            self.world = World.road_network(
                cfg.seed, self.network.street_boxes(2.5), self.network.block_boxes(2.5),
                extent_m=cfg.network_spacing_m + 25.0, n_blocks=40,
            ).with_season(cfg.season)
        elif cfg.route == "square":
            clear = [
                (-half - lane, -half - lane, half + lane, -half + lane),
                (-half - lane, half - lane, half + lane, half + lane),
                (-half - lane, -half - lane, -half + lane, half + lane),
                (half - lane, -half - lane, half + lane, half + lane),
            ]
            self.world = World.random_city(
                cfg.seed, extent_m=half + 25.0, n_blocks=40, keep_clear=clear
            ).with_season(cfg.season)
        else:
            raise ValueError(f"route must be 'square' or 'network', not {cfg.route!r}")
        self._odometer = None if cfg.odometer is None else _Odometer(cfg.odometer, cfg.seed)
        rng = np.random.default_rng(cfg.seed + 1000)
        mounts = []
        if cfg.zenith_unit:
            mounts.append(zenith_mount(0.0))
        for az in cfg.ring_azimuths_deg:
            mounts.append(ring_mount(math.radians(az), math.radians(cfg.ring_elevation_deg)))
        self.mount_d = np.array([m[0] for m in mounts])
        self.mount_r1 = np.array([m[1] for m in mounts])
        self.mount_r2 = np.array([m[2] for m in mounts])
        k = len(mounts)
        self.gains = 1.0 + cfg.noise.gain_spread * rng.uniform(-1.0, 1.0, (k, 4))
        self.offsets = cfg.noise.offset_counts * rng.uniform(0.5, 1.5, (k, 4))
        self._rng = np.random.default_rng(cfg.seed + 2000)
        self._waypoints = np.array([[-half, -half], [-half, half], [half, half], [half, -half]])

    @property
    def n_units(self) -> int:
        return int(self.mount_d.shape[0])

    def _pose_at(self, s: float) -> tuple[float, float, float]:
        """Position and heading at arc length s along the closed square route (corners cut by an
        arc of radius 2 m so the heading changes smoothly)."""
        side = self.cfg.side_m
        perimeter = 4 * side
        lap = int(s // perimeter)
        s = s % perimeter
        i = int(s // side)
        u = s - i * side
        a, b = self._waypoints[i], self._waypoints[(i + 1) % 4]
        psi = math.atan2(b[1] - a[1], b[0] - a[0])
        p = a + (b - a) * (u / side)
        r = 2.0
        if u > side - r:  # blend towards the next side's heading
            nxt = self._waypoints[(i + 2) % 4]
            psi2 = math.atan2(nxt[1] - b[1], nxt[0] - b[0])
            w = (u - (side - r)) / (2 * r)
            dpsi = math.remainder(psi2 - psi, 2 * math.pi)
            psi = psi + w * dpsi
        elif u < r:
            prv = self._waypoints[(i - 1) % 4]
            psi0 = math.atan2(a[1] - prv[1], a[0] - prv[0])
            w = 0.5 + u / (2 * r)
            dpsi = math.remainder(psi - psi0, 2 * math.pi)
            psi = psi0 + w * dpsi
        # each lap runs a little to the side of the last, so revisits are similar, not identical
        off = self.cfg.lap_offset_m * lap
        p = p + off * np.array([-math.sin(psi), math.cos(psi)])
        return float(p[0]), float(p[1]), psi % (2 * math.pi)

    @property
    def lap_length_m(self) -> float:
        """Length of one lap (m): the square's perimeter, or one tour of the network."""
        return self.network.length_m if self.network is not None else 4 * self.cfg.side_m

    def n_steps(self) -> int:
        c = self.cfg
        return int(c.laps * self.lap_length_m / c.speed_mps * c.rate_hz)

    @property
    def duration_s(self) -> float:
        return self.cfg.laps * self.lap_length_m / self.cfg.speed_mps

    def _pose_and_speed(self, s: float) -> tuple[float, float, float, float]:
        """(x, y, heading, speed m/s) at arc length s: on the network the rover keeps its lane's
        centre-line pace, so it drives faster on an outer lane of a corner."""
        if self.network is None:
            x, y, psi = self._pose_at(s)
            return x, y, psi, self.cfg.speed_mps
        x, y, psi, stretch = self.network.pose(s)
        return x, y, psi, self.cfg.speed_mps * stretch

    def truth(self, t: float) -> Truth:
        """The true vehicle state at simulated time t (s from the start)."""
        c = self.cfg
        s = c.speed_mps * t
        x, y, psi, speed = self._pose_and_speed(s)
        _, _, psi_next, _ = self._pose_and_speed(s + c.speed_mps * 0.01)
        yaw_rate = math.remainder(psi_next - psi, 2 * math.pi) / 0.01
        roll = math.radians(c.tilt_amplitude_deg) * math.sin(0.31 * s)
        pitch = math.radians(c.tilt_amplitude_deg) * math.sin(0.23 * s + 1.0)
        odo = speed if self._odometer is None else self._odometer.reading(t, speed)
        return Truth(t, c.start_unix_s + t, x, y, psi, roll, pitch, yaw_rate, speed, odo)

    def lighting(self, truth: Truth) -> Lighting:
        """The lighting of a true state: from the sun of its time (``sun_shading``), else the
        lap's entry of ``lighting_per_lap``."""
        c = self.cfg
        if c.sun_shading:
            az, alt = sun_position(truth.unix_time_s, c.latitude_deg, c.longitude_deg)
            return sun_lighting(az, alt)
        lap = int(c.speed_mps * truth.t_s // self.lap_length_m)
        return c.lighting_per_lap[min(lap, len(c.lighting_per_lap) - 1)]

    def image(self, truth: Truth) -> np.ndarray:
        """The camera image for a true state."""
        c = self.cfg
        return render(self.world, c.camera, truth.x_m, truth.y_m, truth.heading_rad,
                      self.lighting(truth))

    def sky(self, truth: Truth) -> tuple[np.ndarray, float, float]:
        """Raw channels (K, 4) of every unit for a true state, and the sun (azimuth, altitude)."""
        c = self.cfg
        az, alt = sun_position(truth.unix_time_s, c.latitude_deg, c.longitude_deg)
        ch = self._sky_channels(
            az, alt, truth.roll_rad, truth.pitch_rad, truth.heading_rad, truth.t_s
        )
        return ch, az, alt

    def steps(self) -> Iterator[SimStep]:
        dt = 1.0 / self.cfg.rate_hz
        for n in range(self.n_steps()):
            tr = self.truth(n * dt)
            channels, az, alt = self.sky(tr)
            yield SimStep(
                tr.t_s,
                tr.unix_time_s,
                tr.x_m,
                tr.y_m,
                tr.heading_rad,
                tr.roll_rad,
                tr.pitch_rad,
                tr.yaw_rate_rps,
                tr.speed_mps,
                self.image(tr),
                channels,
                az,
                alt,
                tr.odometer_mps,
            )

    def _sky_channels(
        self, az: float, alt: float, roll: float, pitch: float, psi: float, t: float
    ) -> np.ndarray:
        nz = self.cfg.noise
        dop_max = nz.dop_max
        for ep in self.cfg.clouds:
            if ep.t0_s <= t < ep.t1_s:
                dop_max *= ep.dop_factor
        sun_n = sun_vector_ned(az, alt)
        c_bn = body_to_nav(roll, pitch, psi)
        out = np.empty((self.n_units, 4))
        for k in range(self.n_units):
            ideal = rayleigh_channels(
                sun_n,
                c_bn,
                self.mount_d[k],
                self.mount_r1[k],
                self.mount_r2[k],
                nz.intensity_counts,
                dop_max,
            )
            if alt < 0.0:  # sun set: only the dark offsets and noise remain
                ideal = np.zeros(4)
            noisy = ideal * self.gains[k] + self.offsets[k]
            noisy += self._rng.normal(0.0, nz.noise_fraction * nz.intensity_counts, 4)
            out[k] = np.maximum(noisy, 0.0)
        return out
