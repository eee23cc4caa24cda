"""Typed records that leave the navigation daemon: the estimate the fixed-rate publisher sends, the
health state, and map nodes. Outputs (MAVLink, Zenoh) read only these, never the core.

Frames: positions are local NED metres (x north, y east, z down) from the map origin; heading is
radians clockwise from true north in [0, 2*pi); variances in rad^2 and m^2.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field


class Degraded(enum.IntFlag):
    """Degraded conditions; several can hold at once. NONE means fully operational."""

    NONE = 0
    NO_SKY = 1 << 0  # low DoP: clouds, canopy, night
    NO_CAMERA = 1 << 1
    NO_ATTITUDE = 1 << 2
    NO_FIX = 1 << 3  # no UTC time or position: the sun is unknown
    AMBIGUOUS = 1 << 4  # polarization ambiguity not resolved yet
    AUTOPILOT_LOST = 1 << 5
    NO_SENSOR = 1 << 6  # the skylight sensor itself is absent or silent
    MAP_STORE = 1 << 7  # the map cannot be written (disk full, read-only)
    STARTING = 1 << 8  # devices are still coming up (the first seconds after start)
    GYRO_DISTRUSTED = 1 << 9  # the yaw rate disagrees with the sky: not used to propagate
    PROFILE_MISMATCH = 1 << 10  # the MAVLink profile does not match the autopilot's type
    SENSOR_FAULT = 1 << 11  # the skylight sensor reports a fault in its status field
    TIME_UNTRUSTED = 1 << 12  # UTC stepped: no sun (and so no heading) until it is steady again
    RELOCALIZING = 1 << 13  # on a stored map, the rover has not yet recognised where it is
    ZENOH_DOWN = 1 << 14  # the Zenoh session could not be opened (a port taken): being retried
    SENSOR_CLOCK = 1 << 15  # the skylight sensor's t_ms stopped: samples timed by their arrival

    def describe(self) -> str:
        """Short, stable, space-separated names for logs and status lines ("ok" when NONE)."""
        if self == Degraded.NONE:
            return "ok"
        return " ".join(m.name.lower() for m in Degraded if m and m in self and m.name)


@dataclass(frozen=True, slots=True)
class NavEstimate:
    """The latest navigation estimate, as published at the fixed rate.

    ``heading_valid`` is False whenever the heading is not backed by a resolved, recent skylight fix
    (or its gyro propagation within the allowed age); consumers must not fuse an invalid heading.
    ``reset_counter`` steps on every discontinuity (ambiguity resolved, relocalization).
    """

    t_mono: float
    heading_rad: float
    heading_var_rad2: float
    heading_valid: bool
    x_m: float
    y_m: float
    z_m: float
    position_var_m2: float
    position_valid: bool
    speed_mps: float
    yaw_rate_rps: float
    reset_counter: int
    degraded: Degraded
    unix_time_s: float = float("nan")
    # The vehicle's roll and pitch (rad, Z-Y-X Euler, body FRD to NED) at t_mono, NaN when unknown:
    # outputs that carry a full attitude (MAVLink ODOMETRY) need them with the heading.
    roll_rad: float = float("nan")
    pitch_rad: float = float("nan")


@dataclass(frozen=True, slots=True)
class MapNode:
    """One cognitive node of the topological map (local NED metres, heading radians)."""

    node_id: int
    x_m: float
    y_m: float
    z_m: float
    heading_rad: float
    template_id: int
    created_t: float


@dataclass(frozen=True, slots=True)
class MapEdge:
    """A link between two nodes: displacement (NED metres) and absolute bearing from ``src`` to
    ``dst``
    (radians clockwise from north)."""

    src: int
    dst: int
    dx_m: float
    dy_m: float
    dz_m: float
    bearing_rad: float


@dataclass(frozen=True, slots=True)
class NodeUpdate:
    """A node was ``"created"`` or ``"moved"`` (by map relaxation), after its commit to the map
    file: a consumer never hears of a node that a power cut would lose."""

    node: MapNode
    event: str


@dataclass(frozen=True, slots=True)
class StatusReport:
    """The daemon's state once a second and on change: degraded flags, the mode line, counters."""

    t_mono: float
    degraded: Degraded
    mode: str
    counters: dict[str, int] = field(default_factory=dict)
