"""ArduPilot EKF3's external-navigation yaw (``EK3_SRC1_YAW = 6``), as its sources have it
(ArduPilot ``master``): the MAVLink handler and VisualOdom in front of it
(``libraries/GCS_MAVLink/GCS_Common.cpp``, ``libraries/AP_VisualOdom/``) and EKF3
(``libraries/AP_NavEKF3/``). Each rule is a method or a block below with its file and function.
``t`` is the autopilot's clock (the arrival, s); ``time_us`` the message's stamp as
``correct_offboard_timestamp_usec_to_ms`` maps it, modelled as the stamp plus a constant offset.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from .common import YawModelViews, YawOutcome, YawRecord, YawState, innovation

# AP_NavEKF3.h: extNavIntervalMin_ms, the minimum interval writeExtNavData accepts (ms)
EXT_NAV_INTERVAL_MIN_MS = 20
# AP_NavEKF3_Measurements.cpp writeExtNavData: "ensure yaw accuracy is no better than 5 degrees"
YAW_ERR_FLOOR_RAD = math.radians(5.0)
# AP_NavEKF3_MagFusion.cpp fuseEulerYaw: R_YAW = sq(MAX(yawAngErr, 0.05f))
R_YAW_FLOOR_RAD = 0.05
# fuseEulerYaw: statesArray[i] -= Kfusion[i] * constrain_ftype(innovYaw, -0.5f, 0.5f)
INNOVATION_CLAMP_RAD = 0.5
# AP_VisualOdom.h: AP_VISUALODOM_TIMEOUT_MS, VisualOdom is unhealthy after this without data (s)
VISUALODOM_TIMEOUT_S = 0.3
# AP_VisualOdom_MAV::handle_pose_estimate clips the angle error to [VISO_YAW_M_NSE, 1.5] rad
ANGLE_ERROR_MAX_RAD = 1.5


@dataclass
class Ekf3YawModel(YawModelViews):
    """EKF3 with VisualOdom type 1 (MAVLink) as its yaw source.

    yaw_m_nse : VISO_YAW_M_NSE (rad).
    angle_error : "cbrt" (ArduPilot 4.6 and earlier) or "sqrt" (later), the formula
        ``GCS_MAVLINK::handle_odometry`` folds the three angle variances with.
    yaw_i_gate : EK3_YAW_I_GATE (percent of a sigma; 300 = 3 sigma).
    in_flight : EKF3's ``inFlight`` (false on the ground and whenever disarmed).
    clock_offset_us : what ``correct_offboard_timestamp_usec_to_ms`` adds to ``time_usec``.
    """

    yaw_m_nse: float = 0.05
    angle_error: str = "cbrt"
    yaw_i_gate: float = 300.0
    in_flight: bool = True
    clock_offset_us: int = 0
    state: YawState = field(default_factory=YawState)
    record: YawRecord = field(default_factory=YawRecord)
    yaw_align_complete: bool = False  # yawAlignComplete
    pos_resets: int = 0  # what reset_counter does: posReset, a position reset
    profile: str = "ardupilot"
    _ext_nav_meas_time_ms: int | None = None  # extNavMeasTime_ms
    _last_reset_counter: int | None = None
    _reset_time_ms: int = 0
    _ext_nav_last_pos_reset_ms: int = 0  # extNavLastPosResetTime_ms
    _visualodom_last_update: float = -math.inf

    # ------------------------------------------------------------------ noise
    def angle_error_rad(self, cov: list[float]) -> float:
        """GCS_Common.cpp ``GCS_MAVLINK::handle_odometry``: ``cbrtf(sq(c15)+sq(c18)+sq(c20))``
        (<= 4.6) or ``sqrtf(c15+c18+c20)``; AP_VisualOdom_MAV.cpp ``handle_pose_estimate``:
        clipped to [VISO_YAW_M_NSE, 1.5]; AP_NavEKF3_Measurements.cpp ``writeExtNavData``: at
        least 5 deg."""
        if self.angle_error == "sqrt":
            err = math.sqrt(cov[15] + cov[18] + cov[20])
        else:
            err = (cov[15] ** 2 + cov[18] ** 2 + cov[20] ** 2) ** (1.0 / 3.0)
        err = min(max(err, self.yaw_m_nse), ANGLE_ERROR_MAX_RAD)
        return max(err, YAW_ERR_FLOOR_RAD)

    def observation_variance(self, cov: list[float]) -> float:
        """AP_NavEKF3_MagFusion.cpp ``fuseEulerYaw`` (EXTNAV): R = max(yawAngErr, 0.05)^2."""
        return max(self.angle_error_rad(cov), R_YAW_FLOOR_RAD) ** 2

    def yaw_at(self, t: float, yaw_rate: float) -> float:
        return self.state.yaw_at(t, yaw_rate)

    # ------------------------------------------------------------------ arming
    def arming_failure(self, t: float) -> str | None:
        """AP_VisualOdom.cpp ``AP_VisualOdom::pre_arm_check``: "VisualOdom not healthy" while the
        backend's last update is older than AP_VISUALODOM_TIMEOUT_MS (``healthy()``); None when
        arming may go ahead. The update time is VisualOdom's, before EKF3's rate limit."""
        if t - self._visualodom_last_update >= VISUALODOM_TIMEOUT_S:
            return "VisualOdom not healthy"
        return None

    # ------------------------------------------------------------------ one message
    def receive(self, t: float, time_us: int, obs: float, cov: list[float], reset_counter: int,
                quality: int = 0, yaw_rate: float = 0.0) -> YawOutcome:
        """One ODOMETRY / VISION_POSITION_ESTIMATE (in LOCAL_FRD / BODY_FRD); what EKF3 did."""
        self.state.predict(t, yaw_rate)
        self._visualodom_last_update = t  # AP_VisualOdom_MAV::handle_pose_estimate
        # AP_VisualOdom_Backend::get_reset_timestamp_ms: the time of the last reset_counter change
        if self._last_reset_counter is not None and reset_counter != self._last_reset_counter:
            self._reset_time_ms = int(t * 1000)
        self._last_reset_counter = reset_counter
        outcome = self._write_ext_nav(t, time_us, obs, cov)
        self.record.outcomes.append((t, outcome))
        return outcome

    def _write_ext_nav(self, t: float, time_us: int, obs: float, cov: list[float]) -> YawOutcome:
        """AP_NavEKF3_Measurements.cpp ``NavEKF3_core::writeExtNavData``: a message less than
        extNavIntervalMin_ms after the last accepted one is dropped without a word; a changed
        reset time sets ``posReset`` (a position reset, nothing for the yaw)."""
        stamp_ms = (time_us + self.clock_offset_us) // 1000  # uint32 ms on the autopilot's clock
        last = self._ext_nav_meas_time_ms
        if last is not None and (stamp_ms - last) < EXT_NAV_INTERVAL_MIN_MS:
            self.record.dropped += 1
            return YawOutcome.DROPPED
        self._ext_nav_meas_time_ms = stamp_ms
        if self._reset_time_ms != self._ext_nav_last_pos_reset_ms:
            self.pos_resets += 1
            self._ext_nav_last_pos_reset_ms = self._reset_time_ms
        return self._select_mag_fusion(t, obs, self.observation_variance(cov))

    def _select_mag_fusion(self, t: float, obs: float, obs_var: float) -> YawOutcome:
        """AP_NavEKF3_MagFusion.cpp ``NavEKF3_core::SelectMagFusion`` (EXTNAV): the first sample
        aligns the yaw (``alignYawAngle``), every later one goes through ``fuseEulerYaw``. There
        is no timeout: after an outage the next sample is gated like any other."""
        if not self.yaw_align_complete:
            # alignYawAngle -> resetQuatStateYawOnly(yawAng, sq(MAX(yawAngErr, 1.0e-2)))
            self.state.reset_to(obs, max(math.sqrt(obs_var), 1.0e-2) ** 2)
            self.yaw_align_complete = True
            self.record.starts += 1
            self.record.history.append((t, self.state.yaw, obs_var, True))
            return YawOutcome.STARTED
        return self._fuse_euler_yaw(t, obs, obs_var)

    def _fuse_euler_yaw(self, t: float, obs: float, obs_var: float) -> YawOutcome:
        """AP_NavEKF3_MagFusion.cpp ``NavEKF3_core::fuseEulerYaw``: test ratio innov^2 /
        (max(0.01 EK3_YAW_I_GATE, 1)^2 varInnov); above 1 the sample is not fused in flight; on the
        ground it is fused, with the innovation clamped to +-0.5 rad in the state correction."""
        innov = innovation(self.state.yaw, obs)
        s = self.state.var + obs_var
        gate = max(0.01 * self.yaw_i_gate, 1.0)
        outcome = YawOutcome.FUSED
        if innov * innov > gate * gate * s:
            if self.in_flight:
                self.record.rejected += 1
                self.record.history.append((t, self.state.yaw, obs_var, False))
                return YawOutcome.REJECTED
            outcome = YawOutcome.CLAMPED
            self.record.clamped += 1
        k = self.state.var / s
        self.state.yaw = (self.state.yaw
                          - k * max(-INNOVATION_CLAMP_RAD, min(INNOVATION_CLAMP_RAD, innov)))
        self.state.yaw %= 2.0 * math.pi
        self.state.var *= 1.0 - k
        self.record.accepted += 1
        self.record.history.append((t, self.state.yaw, obs_var, True))
        return outcome

