"""MAVLink output: the skylight heading as an external-vision yaw for PX4 or ArduPilot, and our
heartbeat. docs/autopilot.md explains every choice against the autopilots' own sources; in short:

Timing. The estimate is the heading *propagated to the publish tick* (``est.t_mono``), and
``time_usec`` is that tick. PX4 maps it to its clock with the TIMESYNC offset it measures
(``Timesync::sync_stamp`` in ``handle_message_odometry``); ArduPilot maps it with its jitter
correction (``correct_offboard_timestamp_usec_to_ms``). Both then subtract their delay parameter,
which must therefore be the transport delay only: ``EKF2_EV_DELAY = 0``, ``VISO_DELAY_MS = 0``.
``time_usec`` is our monotonic clock by default (``time_base = "local"``) and never goes back;
``"autopilot"`` (ardupilot only: PX4 would map it a second time) sends the autopilot's clock from
our TIMESYNC estimate, nothing fusable before it has converged, and a new time epoch (with a
reset) if the autopilot's clock restarts.

Frames. ``px4``: ``frame_id = MAV_FRAME_LOCAL_NED`` (a north-aligned frame, so EKF2 fuses an
absolute yaw), ``child_frame_id = MAV_FRAME_BODY_FRD``. ``ardupilot``: ``MAV_FRAME_LOCAL_FRD`` /
``MAV_FRAME_BODY_FRD``; ``GCS_MAVLINK::handle_odometry`` drops any other pair.
``message = "vision_position_estimate"`` sends VISION_POSITION_ESTIMATE (Euler angles, the same
covariance, ``reset_counter``, no quality field).

Covariance (21-element upper triangle, states x, y, z, roll, pitch, yaw). Yaw variance at [20].
Position variance at [0], [6], [11] (``POSITION_VAR_UNUSED_M2`` unless the position is valid; the
position must not be fused). Roll and pitch ([15], [18]) per profile: ``px4`` sends an
uninformative ``TILT_VAR_UNUSED_RAD2`` (EKF2 fuses only the yaw and reads [20] for it);
``ardupilot`` sends 0 there because ArduPilot folds [15], [18] and [20] into one angle error. How
it folds them depends on the firmware (``ardupilot_angle_error``): ``"sqrt"`` (sqrt of the sum, the
stored master branch) gets the yaw variance itself; ``"cbrt"`` (cbrt of the sum of squares,
ArduPilot 4.6 and earlier) gets sigma^1.5 at [20], so that cbrt(c20^2) = sigma.

Resets, outages, the gate (docs/autopilot.md has the sources). Both EKFs gate our heading against
their own yaw and, in flight, reject it outside the gate message after message. The output reads
the autopilot's yaw back from ATTITUDE (:meth:`MavlinkOutput.observe_autopilot_attitude`) and
sends a heading outside 0.8 of the gate as it is, with its variance widened to fit inside the gate.
A heading jump (the estimate's ``reset_counter`` steps, or a valid heading resumes far from the
last one) is answered per profile (``heading_jump``): ``"reset"`` (PX4 default) sends a new
``reset_counter``, which EKF2 answers with a yaw reset while vision yaw is running. After an outage
(> 0.2 s) EKF2 has stopped vision yaw and reads no ``reset_counter`` until it restarts it through
its gate, 1 s after its last fusion at the earliest: the output holds the counter, fits the gate,
and steps the counter 1.2 s after its last message before the outage. ``"slew"`` (ArduPilot
default, whose EKF3 treats ``reset_counter`` as a position reset only) relies on the gate fitting;
without ATTITUDE it falls back to moving the sent heading at ``slew_rate_deg_s`` with the remaining
gap added to the variance.

Rate. EKF3 drops a sample less than 20 ms after the last one it took (``writeExtNavData``); with
the ticks' jitter, the ardupilot profile sends no two messages closer than
``ardupilot_min_spacing_s`` (30 ms: 25 Hz from the 50 Hz publisher).

Nothing fusable is sent while the heading is invalid or not finite, while the profile does not
match the autopilot's HEARTBEAT (``Degraded.PROFILE_MISMATCH``), or (``time_base = "autopilot"``)
before TIMESYNC has converged: only the heartbeat continues, so the autopilot times the source out
instead of fusing a guessed heading.

Heartbeat: ``type`` MAV_TYPE_ONBOARD_CONTROLLER, ``autopilot`` MAV_AUTOPILOT_INVALID, ``base_mode``
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, ``custom_mode`` the :class:`Degraded` bit set, ``system_status``
MAV_STATE_ACTIVE while a heading is being sent, else MAV_STATE_CRITICAL.

This module knows no driver: it talks to anything with the :class:`MavlinkTransmitter` interface
(the link provides it).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal, Protocol

from pymavlink.dialects.v20 import common as mavlink
from skynav.drivers.samples import AttitudeSample
from skynav.estimates import Degraded, NavEstimate
from skynav.rotations import quaternion_from_euler, wrap_2pi, wrap_pi

log = logging.getLogger("skynav.outputs.mavlink")

Profile = Literal["px4", "ardupilot"]
MessageKind = Literal["odometry", "vision_position_estimate"]
TimeBase = Literal["local", "autopilot"]
HeadingJump = Literal["auto", "reset", "slew"]
AngleError = Literal["cbrt", "sqrt"]

# Position variance sent when the position must not carry weight (m^2): ~1 km standard deviation.
POSITION_VAR_UNUSED_M2 = 1.0e6
# Roll/pitch variance for PX4 (rad^2): skynav measures neither; EKF2 fuses only the yaw.
TILT_VAR_UNUSED_RAD2 = 1.0
# Heading standard deviation at which the quality reaches its floor of 1 (rad).
QUALITY_FLOOR_SIGMA_RAD = math.radians(30.0)
# A change of heading counts as a jump when it exceeds both this and 3 sigma (rad).
JUMP_MIN_RAD = math.radians(5.0)
# A valid heading after this long without one is checked for a jump (s).
RESUME_GAP_S = 1.0
# PX4 stops vision-yaw fusion after 2 x EV_MAX_INTERVAL (0.2 s, ekf.h) without a sample
# (ev_control.cpp); a gap longer than EV_MAX_INTERVAL already fails its start conditions, so a
# heading after this long is a restart (s).
PX4_OUTAGE_S = 0.2
# ... which needs the last fusion 1 s old (ev_yaw_control.cpp) and two samples < 0.2 s apart: the
# reset_counter step that resets PX4's yaw is held until this long after the last message before
# the outage, and at least PX4_RESTART_MIN_S after the resume (s).
PX4_RESTART_AFTER_LAST_S = 1.2
PX4_RESTART_MIN_S = 0.1
# The innovation gates of the defaults: EKF2_HDG_GATE = 2.6, EK3_YAW_I_GATE = 300 (sigma).
GATE_SIGMA = {"px4": 2.6, "ardupilot": 3.0}
# A heading is sent with a variance that puts its innovation against the autopilot's own yaw at no
# more than this fraction of the gate (covers the read-back's lag and the EKF's own variance).
GATE_MARGIN = 0.8
# The autopilot's yaw (ATTITUDE) is used while no older than this (s).
READBACK_MAX_AGE_S = 0.5
# EKF3 drops an external-nav sample less than 20 ms after the last one it took
# (writeExtNavData, extNavIntervalMin_ms), on stamps in whole ms with the tick's jitter: the
# ardupilot profile sends no two messages closer than this (s), 25 Hz from a 50 Hz publisher.
EKF3_MIN_SPACING_S = 0.030
# Within one time epoch time_usec only increases; a step back larger than this starts a new epoch.
EPOCH_BACKSTEP_US = 100_000

# Conditions that leave no valid heading to give the autopilot.
HEADING_LOST = (Degraded.NO_SKY | Degraded.NO_SENSOR | Degraded.NO_FIX | Degraded.AMBIGUOUS
                | Degraded.PROFILE_MISMATCH)

_FRAMES: dict[str, tuple[int, int]] = {
    "px4": (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD),
    "ardupilot": (mavlink.MAV_FRAME_LOCAL_FRD, mavlink.MAV_FRAME_BODY_FRD),
}
# The HEARTBEAT autopilot type each profile is written for.
_AUTOPILOT_OF: dict[str, int] = {
    "px4": mavlink.MAV_AUTOPILOT_PX4,
    "ardupilot": mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
}
_NAN21 = [math.nan] + [0.0] * 20


class MavlinkTransmitter(Protocol):
    """What the output needs of the link."""

    @property
    def mav(self) -> Any: ...  # the pymavlink encoder (``*_encode``)

    @property
    def autopilot_info(self) -> tuple[int, int] | None: ...  # (MAV_TYPE, MAV_AUTOPILOT)

    def send(self, msg: Any) -> bool: ...

    def autopilot_time_us(self, t_mono: float) -> int | None: ...


def covariance_index(row: int, col: int) -> int:
    """Index of element (row, col) of a symmetric 6x6 matrix in MAVLink's 21-element row-major upper
    triangle (states x, y, z, roll, pitch, yaw)."""
    if row > col:
        row, col = col, row
    return row * 6 - row * (row - 1) // 2 + (col - row)


def quality_from_variance(var_rad2: float) -> int:
    """ODOMETRY quality (1 worst .. 100 best) from a heading variance (rad^2); linear in the
    standard deviation. 0 ("unknown") and -1 ("failed") are never produced for a valid heading."""
    sigma = math.sqrt(max(var_rad2, 0.0))
    return max(1, min(100, round(100.0 * (1.0 - sigma / QUALITY_FLOOR_SIGMA_RAD))))


def system_status_for(degraded: Degraded, heading_valid: bool | None = None) -> int:
    """MAV_STATE for the heartbeat: CRITICAL when the heading is unavailable, else ACTIVE.

    With ``heading_valid`` given, it decides together with a profile mismatch, so that the
    heartbeat and the ODOMETRY stream (sent exactly while the heading is valid and the profile
    right) never disagree; without it, the degraded flags do.
    """
    if heading_valid is not None:
        ok = heading_valid and not degraded & Degraded.PROFILE_MISMATCH
        return mavlink.MAV_STATE_ACTIVE if ok else mavlink.MAV_STATE_CRITICAL
    if degraded & HEADING_LOST:
        return mavlink.MAV_STATE_CRITICAL
    return mavlink.MAV_STATE_ACTIVE


@dataclass(frozen=True)
class MavlinkOutputConfig:
    """Settings of :class:`MavlinkOutput` (docs/autopilot.md says which to choose).

    profile : "px4" or "ardupilot".
    message : "odometry" or "vision_position_estimate".
    time_base : "local" (our monotonic clock; both autopilots map it) or "autopilot".
    heading_jump : "reset", "slew", or "auto" (px4: reset, ardupilot: slew).
    slew_rate_deg_s : how fast a slewed heading moves towards a new one (deg/s).
    ardupilot_angle_error : the firmware's angle-error formula, "cbrt" (ArduPilot <= 4.6; the safe
        default: exact there, conservative on newer firmware) or "sqrt".
    ardupilot_min_spacing_s : the ardupilot profile sends no two messages closer than this (s;
        EKF3's 20 ms minimum interval plus the tick's jitter; 0 sends every tick).
    """

    profile: Profile = "px4"
    message: MessageKind = "odometry"
    time_base: TimeBase = "local"
    heading_jump: HeadingJump = "auto"
    slew_rate_deg_s: float = 10.0
    ardupilot_angle_error: AngleError = "cbrt"
    ardupilot_min_spacing_s: float = EKF3_MIN_SPACING_S

    def __post_init__(self) -> None:
        checks = (("profile", ("px4", "ardupilot")),
                  ("message", ("odometry", "vision_position_estimate")),
                  ("time_base", ("local", "autopilot")),
                  ("heading_jump", ("auto", "reset", "slew")),
                  ("ardupilot_angle_error", ("cbrt", "sqrt")))
        for name, options in checks:
            value = getattr(self, name)
            if value not in options:
                raise ValueError(f"mavlink {name} {value!r}: expected "
                                 + " or ".join(repr(o) for o in options))
        if self.time_base == "autopilot" and self.profile == "px4":
            raise ValueError('mavlink time_base "autopilot" with profile "px4": PX4 maps '
                             "time_usec with its own TIMESYNC offset, the time would be mapped "
                             'twice; use "local"')
        rate = self.slew_rate_deg_s
        if not (isinstance(rate, (int, float)) and math.isfinite(rate) and 0 < rate <= 360):
            raise ValueError(f"mavlink slew_rate_deg_s {rate!r}: expected a number in (0, 360]")
        spacing = self.ardupilot_min_spacing_s
        if not (isinstance(spacing, (int, float)) and math.isfinite(spacing)
                and 0 <= spacing <= 1):
            raise ValueError(f"mavlink ardupilot_min_spacing_s {spacing!r}: expected a number "
                             "in [0, 1] (s)")

    @property
    def jump_policy(self) -> Literal["reset", "slew"]:
        if self.heading_jump != "auto":
            return self.heading_jump
        return "reset" if self.profile == "px4" else "slew"

    @classmethod
    def from_section(cls, mc: Mapping[str, Any]) -> MavlinkOutputConfig:
        """From the validated ``[mavlink]`` configuration section."""
        keys = ("profile", "message", "time_base", "heading_jump", "slew_rate_deg_s",
                "ardupilot_angle_error")
        return cls(**{k: mc[k] for k in keys if k in mc})


class MavlinkOutput:
    """The heading to the autopilot over a :class:`MavlinkTransmitter` (see the module docstring).

    ``publish_estimate`` is called by the fixed-rate publisher on the event loop and never blocks;
    ``publish_status`` sends the heartbeat (1 Hz); ``stats`` and ``degraded`` report.
    """

    def __init__(
        self,
        link: MavlinkTransmitter,
        profile: Profile | MavlinkOutputConfig = "px4",
        message: MessageKind = "odometry",
        *,
        time_base: str = "local",
        heading_jump: HeadingJump = "auto",
        slew_rate_deg_s: float = 10.0,
        ardupilot_angle_error: AngleError = "cbrt",
        ardupilot_min_spacing_s: float = EKF3_MIN_SPACING_S,
    ) -> None:
        if isinstance(profile, MavlinkOutputConfig):
            config = profile
        else:
            if profile not in _FRAMES:
                raise ValueError(f"mavlink profile {profile!r}: expected 'px4' or 'ardupilot'")
            config = MavlinkOutputConfig(
                profile=profile, message=message,
                time_base="local" if time_base == "auto" else time_base,  # type: ignore[arg-type]
                heading_jump=heading_jump, slew_rate_deg_s=slew_rate_deg_s,
                ardupilot_angle_error=ardupilot_angle_error,
                ardupilot_min_spacing_s=ardupilot_min_spacing_s)
        self.config = config
        self.link = link
        self.profile = config.profile
        self.message = config.message
        self.time_base = config.time_base
        self.frame_id, self.child_frame_id = _FRAMES[config.profile]
        self._policy = config.jump_policy
        self._slew_rate = math.radians(config.slew_rate_deg_s)
        self.counts: dict[str, int] = {
            "HEARTBEAT": 0, "ODOMETRY": 0, "VISION_POSITION_ESTIMATE": 0, "suppressed": 0,
            "suppressed_invalid": 0, "suppressed_profile_mismatch": 0,
            "suppressed_no_time_base": 0, "send_failed": 0, "jumps": 0, "slewed": 0,
            "time_epochs": 0, "held_ekf3_interval": 0, "gate_widened": 0,
            "px4_restarts": 0,
        }
        self._closed = False
        self._mismatch_logged: bool | None = None
        self._extra_resets = 0  # resets the output adds (jumps without a reset, time epochs)
        self._last_reset: int | None = None
        self._last_reset_sent: int | None = None  # the reset_counter field of the last message
        self._last_sent_t = math.nan
        self._last_sent_h = math.nan
        self._slewing = False
        self._last_time_us: int | None = None
        # the autopilot's own yaw (ATTITUDE): (t_mono, yaw rad, yaw rate rad/s)
        self._autopilot_att: tuple[float, float, float] | None = None
        # PX4 after an outage: the reset_counter value held until the restart is due, and when
        self._held_reset: int | None = None
        self._restart_due = math.nan
        self._restart_jump = False
        if self.profile == "px4" and self.message == "vision_position_estimate":
            log.info("mavlink: PX4 reads no quality from VISION_POSITION_ESTIMATE; EKF2_EV_QMIN "
                     "must be 0 or every message is dropped")

    # ------------------------------------------------------------------ state
    @property
    def degraded(self) -> Degraded:
        """``PROFILE_MISMATCH`` while the autopilot's HEARTBEAT says another autopilot than the
        profile is written for (nothing fusable is sent then); else NONE."""
        return Degraded.PROFILE_MISMATCH if self._profile_mismatch() else Degraded.NONE

    def _profile_mismatch(self) -> bool:
        info = self.link.autopilot_info
        mismatch = info is not None and info[1] != _AUTOPILOT_OF[self.profile]
        if mismatch != bool(self._mismatch_logged) and info is not None:
            if mismatch:
                log.error("mavlink.profile = %r but the autopilot reports MAV_AUTOPILOT %d, whose "
                          "EKF would not fuse this heading correctly: nothing fusable is sent "
                          "until mavlink.profile matches (%s)", self.profile, info[1],
                          Degraded.PROFILE_MISMATCH.name.lower())
            elif self._mismatch_logged is not None:
                log.info("mavlink: the autopilot now matches profile %r", self.profile)
            self._mismatch_logged = mismatch
        return mismatch

    def stats(self) -> dict[str, int]:
        return dict(self.counts)

    def close(self) -> None:
        """Stop sending (the link is closed by its owner)."""
        self._closed = True

    # ------------------------------------------------------------------ heartbeat
    def publish_status(self, degraded: Degraded, heading_valid: bool | None = None) -> bool:
        """Send our HEARTBEAT: ``custom_mode`` = the degraded bits (with this output's own),
        ``system_status`` per :func:`system_status_for`."""
        if self._closed:
            return False
        degraded = Degraded(degraded) | self.degraded
        msg = self.link.mav.heartbeat_encode(
            mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
            mavlink.MAV_AUTOPILOT_INVALID,
            mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            int(degraded),
            system_status_for(degraded, heading_valid),
        )
        return self._send(msg, "HEARTBEAT")

    send_heartbeat = publish_status  # the name older callers use

    # ------------------------------------------------------------------ the autopilot's yaw
    def observe_autopilot_attitude(self, sample: AttitudeSample) -> None:
        """The autopilot's ATTITUDE (its EKF's attitude): the yaw it would compare our next
        heading with. Feed it every decoded ATTITUDE; non-finite samples are ignored."""
        if math.isfinite(sample.yaw) and math.isfinite(sample.t_mono):
            rate = sample.yaw_rate if math.isfinite(sample.yaw_rate) else 0.0
            self._autopilot_att = (sample.t_mono, sample.yaw, rate)

    def autopilot_yaw(self, t_mono: float) -> float:
        """The autopilot's yaw (rad) propagated to ``t_mono`` with its own yaw rate; NaN without
        an ATTITUDE of the last ``READBACK_MAX_AGE_S``."""
        att = self._autopilot_att
        if att is None or not 0.0 <= t_mono - att[0] <= READBACK_MAX_AGE_S:
            return math.nan
        return wrap_2pi(att[1] + att[2] * (t_mono - att[0]))

    # ------------------------------------------------------------------ time
    def time_usec(self, t_mono: float) -> int | None:
        """``time_usec`` for a heading valid at our monotonic time ``t_mono`` (s); None when the
        chosen time base is not available yet. Never smaller than the last one sent, except across
        a new time epoch (which also counts as a reset)."""
        if self.time_base == "autopilot":
            t = self.link.autopilot_time_us(t_mono)
            if t is None or t <= 0:
                return None
        else:
            t = max(0, round(t_mono * 1e6))
        last = self._last_time_us
        if last is not None and t <= last:
            if last - t > EPOCH_BACKSTEP_US and self.time_base == "autopilot":
                # the autopilot's clock restarted (it rebooted): a new epoch, announced as a reset
                self.counts["time_epochs"] += 1
                self._extra_resets += 1
                log.info("mavlink: the autopilot's clock went back %.3f s; new time epoch",
                         (last - t) * 1e-6)
            else:
                t = last + 1
        return t

    # ------------------------------------------------------------------ the estimate
    def publish_estimate(self, est: NavEstimate) -> bool:
        """Send the estimate as ODOMETRY or VISION_POSITION_ESTIMATE (never blocks). False, sending
        nothing, when there is nothing fusable to send (see the module docstring)."""
        return self.send_estimate(est)

    def send_estimate(self, est: NavEstimate, attitude: Any = None) -> bool:
        """As :meth:`publish_estimate`; ``attitude`` (anything with ``roll`` and ``pitch``, rad) is
        used for the quaternion's tilt when the estimate carries none."""
        if self._closed:
            return False
        if not (est.heading_valid and math.isfinite(est.heading_rad)
                and math.isfinite(est.heading_var_rad2) and est.heading_var_rad2 >= 0.0):
            return self._suppress("invalid")
        if self._profile_mismatch():
            return self._suppress("profile_mismatch")
        spacing = self.config.ardupilot_min_spacing_s
        if (self.profile == "ardupilot" and spacing > 0
                and est.t_mono - self._last_sent_t < spacing):
            self.counts["held_ekf3_interval"] += 1  # EKF3 would drop it (writeExtNavData)
            return False
        t_usec = self.time_usec(est.t_mono)
        if t_usec is None:
            return self._suppress("no_time_base")
        resumed = est.t_mono - self._last_sent_t > PX4_OUTAGE_S  # False before the first
        if resumed and self.profile == "px4":
            self._begin_px4_restart(est)
        heading, var = self._heading_to_send(est)
        var, reset = self._fit_the_gate(est, heading, var)
        roll, pitch = est.roll_rad, est.pitch_rad
        if not (math.isfinite(roll) and math.isfinite(pitch)):
            roll = pitch = 0.0
            if attitude is not None and math.isfinite(attitude.roll) and \
                    math.isfinite(attitude.pitch):
                roll, pitch = attitude.roll, attitude.pitch
        x, y, z = (v if math.isfinite(v) else 0.0 for v in (est.x_m, est.y_m, est.z_m))
        cov = self._covariance(est, var)
        if self.message == "odometry":
            nan = math.nan
            msg = self.link.mav.odometry_encode(
                t_usec, self.frame_id, self.child_frame_id, x, y, z,
                quaternion_from_euler(roll, pitch, heading),
                nan, nan, nan, nan, nan, nan, cov, _NAN21,
                reset, mavlink.MAV_ESTIMATOR_TYPE_VISION, quality_from_variance(var),
            )
            kind = "ODOMETRY"
        else:
            msg = self.link.mav.vision_position_estimate_encode(
                t_usec, x, y, z, roll, pitch, wrap_pi(heading), cov, reset)
            kind = "VISION_POSITION_ESTIMATE"
        if not self._send(msg, kind):
            return False
        self._last_time_us = t_usec
        self._last_sent_t = est.t_mono
        self._last_sent_h = heading
        self._last_reset = est.reset_counter
        self._last_reset_sent = reset
        return True

    def _suppress(self, reason: str) -> bool:
        self.counts["suppressed"] += 1
        self.counts[f"suppressed_{reason}"] += 1
        return False

    def _covariance(self, est: NavEstimate, yaw_var: float) -> list[float]:
        pos_var = est.position_var_m2
        if not (est.position_valid and math.isfinite(pos_var) and pos_var >= 0.0):
            pos_var = POSITION_VAR_UNUSED_M2
        cov = [0.0] * 21
        for axis in range(3):
            cov[covariance_index(axis, axis)] = pos_var
        if self.profile == "px4":
            cov[covariance_index(3, 3)] = cov[covariance_index(4, 4)] = TILT_VAR_UNUSED_RAD2
            cov[covariance_index(5, 5)] = yaw_var
        elif self.config.ardupilot_angle_error == "sqrt":
            cov[covariance_index(5, 5)] = yaw_var  # sqrt(0 + 0 + var) = sigma
        else:
            cov[covariance_index(5, 5)] = yaw_var ** 0.75  # cbrt((sigma^1.5)^2) = sigma
        return cov

    def _begin_px4_restart(self, est: NavEstimate) -> None:
        """A valid heading after an outage, for PX4: EKF2 has stopped vision-yaw fusion and will
        read no reset_counter until it has started it again through its gated ``fuseYaw``
        (ev_yaw_control.cpp). Hold the counter, send the heading with a variance that passes the
        gate (:meth:`_fit_the_gate`), and step the counter once the restart is certain."""
        self._held_reset = self._last_reset_sent
        self._restart_due = max(est.t_mono + PX4_RESTART_MIN_S,
                                self._last_sent_t + PX4_RESTART_AFTER_LAST_S)
        self._restart_jump = False
        self.counts["px4_restarts"] += 1

    def _fit_the_gate(self, est: NavEstimate, heading: float,
                      var: float) -> tuple[float, int]:
        """The variance and reset_counter to send with ``heading``.

        A heading outside the autopilot's innovation gate around its own yaw is rejected in
        flight by both EKFs, message after message. Where the autopilot's yaw is known (ATTITUDE),
        the variance is widened just enough to put the heading inside the gate: the heading itself
        is never altered, only its stated uncertainty, which shrinks back as the EKF comes over.
        While a PX4 restart is pending (no ATTITUDE: a variance that passes any gap), the counter
        is held; when it is due, it steps if the heading is still outside the gate (or its own
        counter stepped), and EKF2 resets its yaw to the heading."""
        reset = (est.reset_counter + self._extra_resets) & 0xFF
        gate = GATE_SIGMA[self.profile] * GATE_MARGIN
        ekf_yaw = self.autopilot_yaw(est.t_mono)
        known = math.isfinite(ekf_yaw)
        # without the autopilot's yaw only a pending PX4 restart assumes the worst gap
        gap = abs(wrap_pi(heading - ekf_yaw)) if known else math.pi
        outside = (known or self._held_reset is not None) and gap > gate * math.sqrt(var)
        if self._held_reset is not None:
            self._restart_jump |= outside or reset != self._held_reset
            if est.t_mono < self._restart_due:
                reset = self._held_reset
            else:
                if self._restart_jump and reset == self._held_reset:
                    self._extra_resets += 1
                    reset = (reset + 1) & 0xFF
                self._held_reset = None
                if reset != self._last_reset_sent:
                    return var, reset  # PX4 resets to this heading: no gate to fit
        elif reset != self._last_reset_sent and self.profile == "px4":
            return var, reset
        if outside:
            self.counts["gate_widened"] += 1
            var = max(var, (gap / gate) ** 2)
        return var, reset

    def _heading_to_send(self, est: NavEstimate) -> tuple[float, float]:
        """The heading and variance to send now, after the profile's handling of jumps."""
        h, var = wrap_2pi(est.heading_rad), est.heading_var_rad2
        if not math.isfinite(self._last_sent_h):
            return h, var
        dt = max(0.0, est.t_mono - self._last_sent_t)
        rate = est.yaw_rate_rps if math.isfinite(est.yaw_rate_rps) else 0.0
        ekf_yaw = self.autopilot_yaw(est.t_mono)
        known = math.isfinite(ekf_yaw)
        # where the autopilot's own yaw is: read back, or where its gyro turned our last heading
        predicted = ekf_yaw if known else self._last_sent_h + rate * min(dt, RESUME_GAP_S)
        jump = wrap_pi(h - predicted)
        big = abs(jump) > max(JUMP_MIN_RAD, 3.0 * math.sqrt(var))
        reset_stepped = self._last_reset is not None and est.reset_counter != self._last_reset
        resumed = dt > RESUME_GAP_S
        if big and (reset_stepped or resumed):
            self.counts["jumps"] += 1
            if self._policy == "slew" and not known:
                self._slewing = True
            elif not reset_stepped and self._held_reset is None and self._policy == "reset":
                self._extra_resets += 1  # tell EKF2 to reset its yaw instead of gating it
        if known:
            self._slewing = False  # the gate is fitted around the autopilot's yaw instead
        if not self._slewing:
            return h, var
        step = self._slew_rate * min(dt, 0.1)
        if abs(jump) <= step:
            self._slewing = False
            return h, var
        self.counts["slewed"] += 1
        sent = wrap_2pi(predicted + math.copysign(step, jump))
        gap = abs(wrap_pi(h - sent))
        return sent, var + gap * gap  # the remaining gap is an error of what we send

    def _send(self, msg: object, kind: str) -> bool:
        if self.link.send(msg):
            self.counts[kind] += 1
            return True
        self.counts["send_failed"] += 1
        return False
