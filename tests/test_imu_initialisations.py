"""The IMU-initialisation reference of E1: which recordings share one IMU initialisation, found
from the recordings' own first IMU yaw (a fresh IMU starts within 0.3 deg of zero; "turn back to
IMU zero" leaves the robot 0.35-0.65 deg short), never from the compass."""

from __future__ import annotations

from skynav.replay.skylight_eval import IMU_INIT_START_DEG, imu_initialisations


def test_a_fresh_imu_starts_a_new_initialisation():
    # 10-00 Thursday 12-05-22: the first IMU yaw of its 12 recordings (session.json)
    first = [-0.30, 0.55, 0.62, -0.01, 0.62, 0.62, -0.01, 0.61, 0.63, -0.04, 0.62, 0.55]
    assert imu_initialisations(first) == [0, 0, 0, 1, 1, 1, 2, 2, 2, 3, 3, 3]


def test_the_first_recording_always_starts_one_and_turned_back_starts_continue():
    assert imu_initialisations([0.61, 0.62, 0.47, -0.13, 0.59]) == [0, 0, 0, 1, 1]
    assert imu_initialisations([0.5, 0.4, 0.35]) == [0, 0, 0]
    assert imu_initialisations([]) == []


def test_the_threshold_sits_between_the_two_kinds_of_start():
    assert imu_initialisations([0.0, IMU_INIT_START_DEG - 1e-6]) == [0, 1]
    assert imu_initialisations([0.0, IMU_INIT_START_DEG + 1e-6]) == [0, 0]
    assert imu_initialisations([0.0, -0.23]) == [0, 1]
