"""The degraded-mode policy: which conditions hold, what the daemon still provides, and the mode
line for logs, ``STATUS=`` and the status topic.

Each component says which conditions it causes (``Component.degraded(now)``); the health monitor
ORs them once a second and :class:`Health` turns them into the state, with a start-up grace: a
change is logged once, at WARNING when something is lost and INFO when it recovers. The rules for
the heading's own conditions are the pure function :func:`heading_conditions`, over the sky
pipeline's and heading filter's typed states:

* SENSOR_FAULT: the sensor keeps flagging its samples (the pipeline's ``sensor_fault``).
* AMBIGUOUS: the last reading's polarization ambiguity is unresolved.
* NO_FIX: no UTC time or no position, so the sun is unknown.
* NO_SKY: the sensor delivers but the sky gives no heading: the last reading failed for a sky
  reason (low DoP, sun below the horizon or near the zenith, a singular geometry, a high residual,
  no usable unit, or any status not named above), or no *valid* fix for ``sky_timeout_s``. A
  failure already explained by AMBIGUOUS, NO_FIX or SENSOR_FAULT is not also NO_SKY.
* NO_ATTITUDE: no usable attitude (finite roll and pitch) for ``attitude_timeout_s``.
* GYRO_DISTRUSTED: the heading filter does not trust the yaw rate.

The devices' flags (NO_SENSOR, NO_CAMERA, AUTOPILOT_LOST, MAP_STORE), TIME_UNTRUSTED (the time
source) and RELOCALIZING (the core runner) come from their own components. During the first
``startup_grace_s`` seconds, conditions still coming up are reported as STARTING (MAP_STORE stays
visible) instead of being logged as faults.
"""

from __future__ import annotations

import logging
import math

from .estimates import Degraded
from .heading_filter import HeadingFilterState
from .sky_pipeline import SkyPipelineState

log = logging.getLogger("skynav.health")

# what the daemon still provides in each condition (for the log and the docs)
PROVIDES = {
    Degraded.NO_SKY: "heading propagated by the gyro until it times out, then invalid",
    Degraded.NO_SENSOR: "heading propagated by the gyro until it times out, then invalid",
    Degraded.AMBIGUOUS: "no valid heading until the polarization ambiguity is resolved",
    Degraded.NO_FIX: "no valid heading (the sun position needs UTC time and a position)",
    Degraded.NO_CAMERA: "heading; no new map nodes, pose by dead reckoning only",
    Degraded.NO_ATTITUDE: "heading taken as level, with the variance of an unknown 5-degree tilt; "
    "no gyro propagation",
    Degraded.AUTOPILOT_LOST: "Zenoh outputs only; MAVLink resumes when the autopilot returns",
    Degraded.MAP_STORE: "the map is kept in memory; writes are retried",
    Degraded.STARTING: "nothing fusable yet",
    Degraded.GYRO_DISTRUSTED: "heading from the sky fixes only, with a variance that grows between "
    "them; the yaw rate is not used until it agrees with the sky again",
    Degraded.PROFILE_MISMATCH: "nothing the autopilot would fuse correctly: the heading is sent "
    "marked invalid until mavlink.profile matches the autopilot",
    Degraded.SENSOR_FAULT: "no heading from the readings the sensor flags as faulty",
    Degraded.TIME_UNTRUSTED: "no valid heading until the UTC time has been steady for a while",
    Degraded.RELOCALIZING: "heading; the position is unknown until a stored place is recognised",
    Degraded.ZENOH_DOWN: "MAVLink output only; the Zenoh session is retried with backoff",
    Degraded.SENSOR_CLOCK: "heading; the sensor's readings are timed by their arrival (late by "
    "the transport delay) until its clock runs again",
}

# Reading outcomes that another flag explains (SkyPipelineState.last_status).
_NOT_SKY = ("", "valid", "ambiguous", "no_time", "no_position", "sensor_fault")


def heading_conditions(
    sky: SkyPipelineState,
    heading: HeadingFilterState,
    sensor_ok: bool,
    sky_timeout_s: float = 2.0,
    attitude_timeout_s: float = 1.0,
) -> Degraded:
    """The heading's conditions (module docstring) from the sky pipeline's and the filter's
    states; ``sensor_ok``: the sensor is delivering readings (its absence is NO_SENSOR, which the
    sensor's own component reports); ``sky_timeout_s``: the longest time without a valid fix
    before NO_SKY (the daemon uses ``publisher.max_propagation_s``); ``attitude_timeout_s``: the
    longest time without a usable attitude."""
    d = Degraded.NONE
    status = sky.last_status
    if sensor_ok and sky.sensor_fault:
        d |= Degraded.SENSOR_FAULT
    if status == "ambiguous":
        d |= Degraded.AMBIGUOUS
    if not (sky.have_time and sky.have_position) or status in ("no_time", "no_position"):
        d |= Degraded.NO_FIX
    explained = d & (Degraded.AMBIGUOUS | Degraded.NO_FIX | Degraded.SENSOR_FAULT)
    stale = not sky.fix_age_s <= sky_timeout_s  # also inf / nan: no valid fix yet
    if sensor_ok and not explained and (status not in _NOT_SKY or stale):
        d |= Degraded.NO_SKY
    if not sky.attitude_age_s <= attitude_timeout_s or sky.tilt_untrusted:
        d |= Degraded.NO_ATTITUDE
    if not heading.gyro_trusted:
        d |= Degraded.GYRO_DISTRUSTED
    return d


class Health:
    """The daemon's degraded state from the conditions its parts report: a start-up grace, one
    log line per change. ``state`` is the last result, ``changes`` counts its changes."""

    def __init__(self, startup_grace_s: float = 3.0) -> None:
        self.startup_grace_s = startup_grace_s
        self.state = Degraded.STARTING
        self.changes = 0

    def evaluate(self, conditions: Degraded, uptime_s: float = math.inf) -> Degraded:
        """The state for ``conditions`` (the ORed flags of every part) at ``uptime_s`` seconds
        since start."""
        d = Degraded(conditions)
        if uptime_s < self.startup_grace_s and d != Degraded.NONE:
            d = Degraded.STARTING | (d & Degraded.MAP_STORE)
        self._log_change(d)
        return d

    def _log_change(self, new: Degraded) -> None:
        old = self.state
        if new == old:
            return
        self.changes += 1
        lost = new & ~old
        back = old & ~new
        for flag in Degraded:
            if flag and flag in lost and flag != Degraded.STARTING:
                log.warning(
                    "degraded: %s (still provided: %s)", flag.name.lower(), PROVIDES.get(flag, "-")
                )
            if flag and flag in back and flag != Degraded.STARTING:
                log.info("recovered: %s", flag.name.lower())
            elif flag == Degraded.STARTING and flag in back:
                log.info("started: %s", new.describe())
        self.state = new

    @staticmethod
    def mode_line(
        d: Degraded,
        heading_valid: bool,
        heading_deg: float,
        sigma_deg: float,
        nodes: int,
        loops: int,
    ) -> str:
        """One short line: what systemctl status shows as STATUS= and the status topic's mode."""
        head = (
            f"heading {heading_deg:6.1f} deg +-{sigma_deg:.1f}"
            if heading_valid
            else "heading invalid"
        )
        return f"{d.describe()} | {head} | nodes {nodes} loops {loops}"
