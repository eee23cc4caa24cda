"""PX4 EKF2's external-vision yaw, as its sources have it (PX4-Autopilot ``main``,
``src/modules/ekf2/EKF/``). Each rule is a method or a block below with the file and function it
comes from. Times: ``t`` is the EKF's clock (the message's arrival, s; EKF2's fusion-horizon delay
is left out), ``time_us`` the sample's own stamp mapped to PX4's clock (its differences are
``time_usec``'s: PX4 adds one TIMESYNC offset to every stamp).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from .common import YawModelViews, YawOutcome, YawRecord, YawState, innovation

# ekf.h: EV_MAX_INTERVAL, the longest gap between two samples that still counts as a stream (us)
EV_MAX_INTERVAL_US = 200_000
# ev_yaw_control.cpp controlEvYawFusion: isTimedOut(aid_src.time_last_fuse, (uint32_t)1e6)
START_AFTER_LAST_FUSE_S = 1.0
# common.h: no_aid_timeout_max{1000000}, "fusion failing" in controlEvYawFusion (s)
NO_AID_TIMEOUT_S = 1.0
# yaw_fusion.cpp fuseYaw: the ground clamp waits isTimedOut(_time_last_in_air, 5e6) ...
GROUND_CLAMP_AFTER_AIR_S = 5.0
# ... and isTimedOut(aid_src_status.time_last_fuse, 1e6)
GROUND_CLAMP_AFTER_FUSE_S = 1.0
# ev_yaw_control.cpp: _nb_ev_yaw_reset_available = 5 when fusion starts
RESETS_PER_START = 5


@dataclass
class Ekf2YawModel(YawModelViews):
    """EKF2's vision-yaw control (``EKF2_EV_CTRL`` bit 3 set, ``EKF2_EV_NOISE_MD = 0``, an NED
    frame, tilt aligned).

    eva_noise : EKF2_EVA_NOISE as set (rad per its metadata).
    eva_squared : True for firmware with PX4 PR 27342 (the parameter squared in
        ``controlEvYawFusion``), False for the releases before it.
    hdg_gate : EKF2_HDG_GATE (sigma).
    qmin : EKF2_EV_QMIN.
    mag_yaw : None with ``EKF2_MAG_TYPE = 5`` (no magnetometer: the first vision sample aligns
        the yaw); else the heading (rad) the magnetometer aligned the yaw to at start, so that
        ``yaw_align`` is already set and vision yaw must start through the gated ``fuseYaw``.
    in_air : the land detector's state; change it with :meth:`set_in_air`.
    """

    eva_noise: float = 0.0012
    eva_squared: bool = False
    hdg_gate: float = 2.6
    qmin: int = 0
    mag_yaw: float | None = None
    in_air: bool = True
    state: YawState = field(default_factory=YawState)
    record: YawRecord = field(default_factory=YawRecord)
    ev_yaw: bool = False  # _control_status.flags.ev_yaw
    yaw_align: bool = False  # _control_status.flags.yaw_align
    profile: str = "px4"
    _prev_time_us: int = 0  # _ev_sample_prev, zero-initialised as in the EKF
    _prev_reset: int = 0
    _prev_quality: int = 0
    _last_arrival: float = math.nan
    _time_last_fuse: float = -math.inf  # aid_src.time_last_fuse
    _time_last_in_air: float = -math.inf
    _resets_available: int = 0

    def __post_init__(self) -> None:
        if self.mag_yaw is not None:  # mag_control.cpp: the magnetometer aligned the yaw
            self.state.reset_to(self.mag_yaw, math.radians(10.0) ** 2)
            self.yaw_align = True
        if self.in_air:
            self._time_last_in_air = math.inf

    # ------------------------------------------------------------------ inputs
    def set_in_air(self, in_air: bool, t: float) -> None:
        """The land detector's verdict at ``t``; ``_time_last_in_air`` follows it (EKF2 updates it
        every cycle while in air)."""
        if self.in_air and not in_air:
            self._time_last_in_air = t
        self.in_air = in_air

    def observation_variance(self, cov: list[float]) -> float:
        """R (rad^2) for a message with pose covariance ``cov``.

        EKF2.cpp ``EKF2::UpdateExtVisionSample``: orientation variance = max(cov[20],
        EKF2_EVA_NOISE^2) with EKF2_EV_NOISE_MD = 0. ev_yaw_control.cpp ``controlEvYawFusion``:
        ``obs_var = max(orientation_var(2), ekf2_eva_noise, sq(0.01f))`` (the parameter itself
        before PR 27342, its square after)."""
        var20 = max(cov[20], self.eva_noise ** 2)
        term = self.eva_noise ** 2 if self.eva_squared else self.eva_noise
        return max(var20, term, 0.01 ** 2)

    def yaw_at(self, t: float, yaw_rate: float) -> float:
        return self.state.yaw_at(t, yaw_rate)

    # ------------------------------------------------------------------ one message
    def receive(self, t: float, time_us: int, obs: float, cov: list[float], reset_counter: int,
                quality: int = 0, yaw_rate: float = 0.0) -> YawOutcome:
        """One ODOMETRY / VISION_POSITION_ESTIMATE yaw; what EKF2 did with it."""
        self.state.predict(t, yaw_rate)
        self._vision_stopped_check(t)
        # ev_control.cpp controlExternalVisionFusion: reset flag, quality and start conditions
        ev_reset = reset_counter != self._prev_reset
        quality_ok = self.qmin <= 0 or quality >= self.qmin
        starting = (quality_ok and (time_us - self._prev_time_us) < EV_MAX_INTERVAL_US
                    and (self.qmin <= 0 or self._prev_quality >= self.qmin))
        outcome = self._control_ev_yaw(t, obs, self.observation_variance(cov), ev_reset,
                                       quality_ok, starting)
        if quality_ok:  # controlExternalVisionFusion: _ev_sample_prev = ev_sample
            self._prev_time_us, self._prev_reset, self._prev_quality = (time_us, reset_counter,
                                                                        quality)
        self._last_arrival = t
        self.record.outcomes.append((t, outcome))
        return outcome

    def _vision_stopped_check(self, t: float) -> None:
        """ev_control.cpp ``controlExternalVisionFusion`` (else branch): with no new sample for
        2 x EV_MAX_INTERVAL every EV fusion stops ("vision data stopped"). EKF2 checks it every
        cycle; nothing fuses in between, so checking at the next arrival is the same."""
        gap = t - self._last_arrival
        if self.ev_yaw and math.isfinite(gap) and gap > 2 * EV_MAX_INTERVAL_US * 1e-6:
            self._stop()

    def _control_ev_yaw(self, t: float, obs: float, obs_var: float, ev_reset: bool,
                        quality_ok: bool, common_starting: bool) -> YawOutcome:
        """ev_yaw_control.cpp ``Ekf::controlEvYawFusion``."""
        starting = common_starting and t - self._time_last_fuse > START_AFTER_LAST_FUSE_S
        if self.ev_yaw:
            outcome = YawOutcome.REJECTED
            if ev_reset:  # the only place ev_reset is read: inside the active branch
                if not quality_ok:
                    self._stop()
                    return YawOutcome.REJECTED
                outcome = self._reset(t, obs, obs_var)
            elif quality_ok:
                outcome = self._fuse_yaw(t, obs, obs_var)
            if t - self._time_last_fuse > NO_AID_TIMEOUT_S:  # is_fusion_failing
                if self._resets_available > 0 and quality_ok:
                    outcome = self._reset(t, obs, obs_var)
                    if self.in_air:  # the budget is spent only in the air
                        self._resets_available -= 1
                else:
                    self._stop()
            return outcome
        if not starting:
            return YawOutcome.NOT_STARTED
        if self.yaw_align:  # aligned (by the magnetometer or earlier vision): gated start only
            if self._fuse_yaw(t, obs, obs_var) is YawOutcome.REJECTED:
                return YawOutcome.NOT_STARTED
        else:  # "starting EV yaw fusion, resetting state" (an alignment, not counted a reset)
            self._reset(t, obs, obs_var, count=False)
            self.yaw_align = True
        self.ev_yaw = True
        self._resets_available = RESETS_PER_START
        self.record.starts += 1
        return YawOutcome.STARTED

    def _fuse_yaw(self, t: float, obs: float, obs_var: float) -> YawOutcome:
        """yaw_fusion.cpp ``Ekf::fuseYaw``: gate ``max(EKF2_HDG_GATE, 1)`` sigma of the innovation
        variance; a rejected innovation is still fused, clamped to the gate, when on the ground
        for 5 s and not fused for 1 s (a large initial gyro bias or interference); else not."""
        innov = innovation(self.state.yaw, obs)
        s = self.state.var + obs_var
        gate = max(self.hdg_gate, 1.0)
        outcome = YawOutcome.FUSED
        if innov * innov > gate * gate * s:
            ground = (not self.in_air and t - self._time_last_in_air > GROUND_CLAMP_AFTER_AIR_S
                      and t - self._time_last_fuse > GROUND_CLAMP_AFTER_FUSE_S)
            if not ground:
                self.record.rejected += 1
                self.record.history.append((t, self.state.yaw, obs_var, False))
                return YawOutcome.REJECTED
            limit = gate * math.sqrt(s)
            innov = max(-limit, min(limit, innov))
            self.record.clamped += 1
            outcome = YawOutcome.CLAMPED
        self.state.update(innov, obs_var)
        self._time_last_fuse = t
        self.record.accepted += 1
        self.record.history.append((t, self.state.yaw, obs_var, True))
        return outcome

    def _reset(self, t: float, obs: float, obs_var: float, count: bool = True) -> YawOutcome:
        """ekf_helper.cpp ``resetQuatStateYaw``: the yaw and its variance to the observation's."""
        self.state.reset_to(obs, obs_var)
        self._time_last_fuse = t
        self.record.resets += int(count)
        self.record.history.append((t, self.state.yaw, obs_var, True))
        return YawOutcome.RESET

    def _stop(self) -> None:
        """ev_yaw_control.cpp ``stopEvYawFusion``; ``yaw_align`` stays set."""
        if self.ev_yaw:
            self.ev_yaw = False
            self.record.stops += 1

