"""The estimator models of the fake autopilot (hil/ekf_models), one test per rule, each against the
behaviour its source has (the file and function are named in the model beside the rule). The
expected numbers are worked out here from the rule itself (a scalar Kalman update, the clamp
limits), not taken from the model's output."""

from __future__ import annotations

import math

import pytest
from skynav.hil.ekf_models import Ekf2YawModel, Ekf3YawModel, YawOutcome
from skynav.hil.ekf_models.common import YawState

DEG = math.radians(1.0)
COV_2DEG = [0.0] * 21
COV_2DEG[20] = (2 * DEG) ** 2


def cov_with(var20: float) -> list[float]:
    c = [0.0] * 21
    c[20] = var20
    return c


def stream(model, t0: float, t1: float, yaw: float, reset: int = 0, hz: float = 50.0,
           cov: list[float] | None = None) -> list[YawOutcome]:
    """Messages at ``hz`` from t0 to t1 (s), stamped at their times, all with heading ``yaw``."""
    out = []
    n = round((t1 - t0) * hz)
    for k in range(n):
        t = t0 + k / hz
        out.append(model.receive(t, round(t * 1e6), yaw, cov or COV_2DEG, reset))
    return out


def quiet(**kw) -> YawState:
    return YawState(gyro_noise_rps=kw.get("noise", 0.0), gyro_bias_rps=kw.get("bias", 0.0))


# --------------------------------------------------------------------------- PX4 EKF2


def test_px4_obs_variance_floors():
    """EKF2::UpdateExtVisionSample floors at EVA_NOISE^2; controlEvYawFusion at max(EVA_NOISE or
    its square, 0.01^2)."""
    old, new = Ekf2YawModel(eva_noise=0.05), Ekf2YawModel(eva_noise=0.05, eva_squared=True)
    assert old.observation_variance(COV_2DEG) == pytest.approx(0.05)
    assert new.observation_variance(COV_2DEG) == pytest.approx(0.05 ** 2)
    tiny = Ekf2YawModel(eva_noise=0.0, eva_squared=True)
    assert tiny.observation_variance(cov_with(0.0)) == pytest.approx(1e-4)


def test_px4_start_needs_two_samples_then_aligns_to_the_first_good_one():
    """controlExternalVisionFusion: the previous sample is zero-initialised, so the first fails
    the EV_MAX_INTERVAL check; the second starts fusion and, yaw not aligned, resets to it."""
    m = Ekf2YawModel(state=quiet())
    assert m.receive(10.0, 10_000_000, 1.0, COV_2DEG, 0) is YawOutcome.NOT_STARTED
    assert m.receive(10.02, 10_020_000, 1.1, COV_2DEG, 0) is YawOutcome.STARTED
    assert m.ev_yaw and m.yaw_align and m.yaw == pytest.approx(1.1)
    assert m.state.var == pytest.approx(m.observation_variance(COV_2DEG))


def test_px4_samples_more_than_ev_max_interval_apart_do_not_start():
    m = Ekf2YawModel(state=quiet())
    outs = [m.receive(10.0 + 0.25 * k, round((10.0 + 0.25 * k) * 1e6), 1.0, COV_2DEG, 0)
            for k in range(6)]
    assert set(outs) == {YawOutcome.NOT_STARTED} and not m.ev_yaw


def test_px4_vision_data_stopped_after_twice_ev_max_interval():
    """ev_control.cpp: no sample for 2 x EV_MAX_INTERVAL (0.4 s) stops EV yaw fusion."""
    m = Ekf2YawModel(state=quiet())
    stream(m, 10.0, 11.0, 1.0)
    assert m.ev_yaw
    m.receive(11.33, 11_330_000, 1.0, COV_2DEG, 0)  # a 0.35 s gap: still running
    assert m.ev_yaw and m.record.stops == 0
    m.receive(11.78, 11_780_000, 1.0, COV_2DEG, 0)  # 0.45 s: stopped
    assert not m.ev_yaw and m.record.stops == 1


def test_px4_restart_waits_one_second_after_the_last_fusion():
    """controlEvYawFusion: starting needs isTimedOut(time_last_fuse, 1 s) (and a previous sample
    within EV_MAX_INTERVAL): after a 0.5 s outage the restart comes 1 s after the last fusion."""
    m = Ekf2YawModel(state=quiet())
    stream(m, 10.0, 11.0, 1.0)
    last_fuse = 10.98
    outs = stream(m, 11.5, 12.5, 1.0)
    started_at = 11.5 + outs.index(YawOutcome.STARTED) / 50
    assert set(outs[:outs.index(YawOutcome.STARTED)]) == {YawOutcome.NOT_STARTED}
    assert last_fuse + 1.0 < started_at < last_fuse + 1.05


def test_px4_reset_counter_is_read_only_while_fusion_is_active():
    """ev_reset is used only inside ``if (_control_status.flags.ev_yaw)``: a step sent on the
    first sample after an outage is swallowed (the sample becomes _ev_sample_prev), so the yaw is
    never reset to it; the same step while active resets the yaw at once."""
    active = Ekf2YawModel(state=quiet())
    stream(active, 10.0, 11.0, 1.0)
    assert active.receive(11.0, 11_000_000, 2.0, COV_2DEG, 1) is YawOutcome.RESET
    assert active.yaw == pytest.approx(2.0)

    stopped = Ekf2YawModel(state=quiet())
    stream(stopped, 10.0, 11.0, 1.0)
    outs = stream(stopped, 13.0, 15.0, 2.0, reset=1)  # far away, after an outage, in the air
    assert YawOutcome.RESET not in outs and not stopped.ev_yaw
    assert stopped.yaw == pytest.approx(1.0)
    assert stopped.rejected > 50  # every try rejected by the gate


def test_px4_in_flight_gate_rejects_and_fuses_within():
    """yaw_fusion.cpp fuseYaw: innovation^2 > gate^2 (P + R) is rejected in flight; within the
    gate a scalar update K = P / (P + R)."""
    m = Ekf2YawModel(state=quiet())
    stream(m, 10.0, 10.1, 1.0)
    p, r = m.state.var, m.observation_variance(COV_2DEG)
    gate = 2.6 * math.sqrt(p + r)
    assert m.receive(10.1, 10_100_000, 1.0 + 1.05 * gate, COV_2DEG, 0) is YawOutcome.REJECTED
    obs = 1.0 + 0.9 * gate
    assert m.receive(10.12, 10_120_000, obs, COV_2DEG, 0) is YawOutcome.FUSED
    assert m.yaw == pytest.approx(1.0 + p / (p + r) * 0.9 * gate, rel=1e-9)


def test_px4_ground_clamp_fuses_a_rejected_innovation_clamped_to_the_gate_once_a_second():
    """fuseYaw on the ground (5 s after in air, 1 s since the last fusion): the innovation is
    clamped to gate * sqrt(S) and fused."""
    m = Ekf2YawModel(state=quiet(), in_air=False)
    stream(m, 10.0, 11.0, 1.0)
    far = 1.0 + math.radians(60)
    outs = stream(m, 11.0, 13.5, far)
    clamped = [11.0 + k / 50 for k, o in enumerate(outs) if o is YawOutcome.CLAMPED]
    assert len(clamped) == 2 and clamped[1] - clamped[0] == pytest.approx(1.0, abs=0.03)
    assert clamped[0] == pytest.approx(10.98 + 1.0, abs=0.03)


def test_px4_ground_clamp_waits_five_seconds_after_landing():
    """A gated start (the magnetometer aligned the yaw 60 deg off): after landing at 11 s the
    clamped fusion that starts vision yaw waits for isTimedOut(_time_last_in_air, 5 s)."""
    m = Ekf2YawModel(state=quiet(), in_air=True, mag_yaw=1.0 + math.radians(60))
    m.set_in_air(False, 11.0)
    outs = stream(m, 11.0, 17.0, 1.0)
    started = [11.0 + k / 50 for k, o in enumerate(outs) if o is YawOutcome.STARTED]
    assert started and 16.0 < started[0] < 16.05 and m.record.clamped >= 1


def test_px4_fusion_failing_resets_up_to_five_times_in_the_air():
    """controlEvYawFusion: fusion failing for no_aid_timeout_max (1 s) resets to the observation,
    5 times per start in the air (the budget is not spent on the ground)."""
    m = Ekf2YawModel(state=quiet(noise=0.0))
    stream(m, 10.0, 10.5, 1.0)
    resets = 0
    t = 10.5
    far = 1.0
    for _ in range(7):  # each time 60 deg further than where the last reset left the yaw
        far += math.radians(60)
        outs = stream(m, t, t + 1.2, far)
        resets += outs.count(YawOutcome.RESET)
        t += 1.2
    assert resets == 5 and not m.ev_yaw


def test_px4_with_the_magnetometer_the_vision_start_is_gated():
    """With EKF2_MAG_TYPE not None the magnetometer has aligned the yaw: vision yaw can start
    only through the gated fuseYaw, so a disturbed magnetometer (60 deg off) blocks it in the
    air; with no magnetometer the first good sample aligns the yaw."""
    mag = Ekf2YawModel(state=quiet(), mag_yaw=1.0 + math.radians(60))
    outs = stream(mag, 10.0, 13.0, 1.0)
    assert YawOutcome.STARTED not in outs and not mag.ev_yaw
    none = Ekf2YawModel(state=quiet())
    assert YawOutcome.STARTED in stream(none, 10.0, 10.1, 1.0)


# --------------------------------------------------------------------------- ArduPilot EKF3


def test_ekf3_drops_a_sample_less_than_20_ms_after_the_last_accepted():
    """writeExtNavData: (timeStamp_ms - extNavMeasTime_ms) < extNavIntervalMin_ms (20) returns;
    the stamp is whole ms, so 19.9 ms apart is dropped and the next is measured from the last
    accepted one."""
    m = Ekf3YawModel(state=quiet())
    assert m.receive(1.0, 1_000_999, 1.0, COV_2DEG, 0) is YawOutcome.STARTED  # 1000 ms
    assert m.receive(1.02, 1_020_900, 1.0, COV_2DEG, 0) is YawOutcome.FUSED  # 1020 ms: 20
    assert m.receive(1.04, 1_040_000, 1.0, COV_2DEG, 0) is YawOutcome.FUSED  # 1040: 20
    assert m.receive(1.06, 1_059_999, 1.0, COV_2DEG, 0) is YawOutcome.DROPPED  # 1059: 19
    assert m.receive(1.08, 1_060_001, 1.0, COV_2DEG, 0) is YawOutcome.FUSED  # 1060: 20
    assert m.record.dropped == 1


def test_ekf3_reset_counter_is_a_position_reset_only():
    m = Ekf3YawModel(state=quiet())
    stream(m, 1.0, 2.0, 1.0, hz=25)
    yaw = m.yaw
    outs = stream(m, 2.0, 3.0, 1.0 + math.radians(60), reset=1, hz=25)
    assert m.pos_resets == 1 and YawOutcome.RESET not in outs
    assert set(outs) == {YawOutcome.REJECTED} and m.yaw == pytest.approx(yaw)


def test_ekf3_first_sample_aligns_the_yaw():
    """SelectMagFusion: not yawAlignComplete -> alignYawAngle (variance max(err, 0.01)^2)."""
    m = Ekf3YawModel(state=quiet())
    assert m.receive(1.0, 1_000_000, 2.5, COV_2DEG, 0) is YawOutcome.STARTED
    assert m.yaw == pytest.approx(2.5) and m.state.var == pytest.approx((5 * DEG) ** 2)


def test_ekf3_gate_in_flight_and_clamp_on_the_ground():
    """fuseEulerYaw: test ratio > 1 is not fused in flight; on the ground it is fused with the
    innovation clamped to +-0.5 rad."""
    fly = Ekf3YawModel(state=quiet())
    stream(fly, 1.0, 1.2, 1.0, hz=25)
    assert fly.receive(1.2, 1_200_000, 1.0 + math.radians(60), COV_2DEG, 0) is YawOutcome.REJECTED
    ground = Ekf3YawModel(state=quiet(), in_flight=False)
    stream(ground, 1.0, 1.2, 1.0, hz=25)
    p, r = ground.state.var, ground.observation_variance(COV_2DEG)
    assert ground.receive(1.2, 1_200_000, 1.0 + 1.0, COV_2DEG, 0) is YawOutcome.CLAMPED
    assert ground.yaw == pytest.approx(1.0 + p / (p + r) * 0.5, rel=1e-9)


def test_ekf3_has_no_timeout_an_outage_leaves_the_gate():
    """SelectMagFusion has no external-nav yaw timeout: after a 5 s outage the next sample goes
    to fuseEulerYaw like any other (rejected in flight when far), no re-alignment."""
    m = Ekf3YawModel(state=quiet())
    stream(m, 1.0, 2.0, 1.0, hz=25)
    outs = stream(m, 7.0, 8.0, 1.0 + math.radians(60), hz=25)
    assert set(outs) == {YawOutcome.REJECTED} and m.record.starts == 1


def test_ekf3_arming_check_needs_visualodom_data_within_300_ms():
    """AP_VisualOdom::pre_arm_check: "VisualOdom not healthy" unless the last update is younger
    than AP_VISUALODOM_TIMEOUT_MS (300 ms); updates count before EKF3's rate limit."""
    m = Ekf3YawModel(state=quiet())
    assert m.arming_failure(1.0) == "VisualOdom not healthy"  # nothing received yet
    m.receive(1.0, 1_000_000, 1.0, COV_2DEG, 0)
    m.receive(1.01, 1_010_000, 1.0, COV_2DEG, 0)  # dropped by EKF3, but VisualOdom saw it
    assert m.arming_failure(1.30) is None
    assert m.arming_failure(1.32) == "VisualOdom not healthy"


def test_ekf3_angle_error_formulas_and_clips():
    """handle_odometry: cbrt(c15^2+c18^2+c20^2) (<= 4.6) / sqrt(c15+c18+c20); clipped to
    [VISO_YAW_M_NSE, 1.5] and to >= 5 deg."""
    c = cov_with(math.radians(12.0) ** 1.5)
    assert Ekf3YawModel(angle_error="cbrt").angle_error_rad(c) == pytest.approx(math.radians(12))
    c = cov_with(math.radians(12.0) ** 2)
    assert Ekf3YawModel(angle_error="sqrt").angle_error_rad(c) == pytest.approx(math.radians(12))
    assert Ekf3YawModel(angle_error="sqrt").angle_error_rad(cov_with(9.0)) == pytest.approx(1.5)
    assert Ekf3YawModel(angle_error="sqrt").angle_error_rad(cov_with(0.0)) == pytest.approx(
        math.radians(5))
