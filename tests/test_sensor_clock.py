"""SensorClock against synthetic clocks whose truth is known: a sensor crystal off by +-100 ppm,
random transport delay, the uint32 wrap, resets, gaps, jumps, a backlog after a stall."""

from __future__ import annotations

import math

import numpy as np
import pytest
from skynav.drivers.sensor_clock import SensorClock

RATE_HZ = 50.0
T0_HOST = 5000.0  # host monotonic time of the first emission (s)


def sensor_ms(t_host: np.ndarray, ppm: float, t_ms0: int) -> np.ndarray:
    """uint32 millisecond counter of a crystal running (1 + ppm 1e-6) times the host rate."""
    ticks = np.floor((t_host - T0_HOST) * (1.0 + ppm * 1e-6) * 1000.0).astype(np.int64) + t_ms0
    return ticks % 2**32


def delays(rng: np.random.Generator, n: int) -> np.ndarray:
    """UART + USB + scheduler: a fixed 0.5 ms, an exponential 2 ms tail, 2 % spikes up to 80 ms."""
    d = 0.0005 + rng.exponential(0.002, n)
    spikes = rng.random(n) < 0.02
    d[spikes] += rng.uniform(0.0, 0.08, spikes.sum())
    return d


def run(clock: SensorClock, t_ms: np.ndarray, arrival: np.ndarray) -> np.ndarray:
    return np.array([clock.update(int(t), float(a)) for t, a in zip(t_ms, arrival, strict=True)])


@pytest.mark.parametrize("ppm", [100.0, -100.0])
def test_drift_delay_and_wrap(ppm: float) -> None:
    rng = np.random.default_rng(7)
    t_true = T0_HOST + np.arange(int(120 * RATE_HZ)) / RATE_HZ
    # Start 40 s before the uint32 wrap, so that it wraps a third of the way in.
    t_ms = sensor_ms(t_true, ppm, 2**32 - 40_000)
    assert np.any(np.diff(t_ms) < 0)  # the wrap is in the data
    arrival = t_true + delays(rng, t_true.size)
    clock = SensorClock()
    mapped = run(clock, t_ms, arrival)
    err_ms = (mapped - t_true) * 1000.0
    after = t_true > T0_HOST + 1.0
    # The millisecond counter truncates (up to 1 ms) and the smallest delay (0.5 ms) is
    # indistinguishable from offset, so errors of about 1.5 ms are the floor.
    assert np.max(np.abs(err_ms[after])) < 3.0
    assert np.median(np.abs(err_ms[after])) < 2.0
    assert np.all(mapped <= arrival)  # never later than it was seen
    # Host offset = arrival - sensor time falls when the sensor crystal is fast.
    assert clock.drift * 1e6 == pytest.approx(-ppm, abs=25.0)
    assert clock.reanchors == 0


def test_sensor_reset_reanchors_once() -> None:
    rng = np.random.default_rng(8)
    t_true = T0_HOST + np.arange(int(60 * RATE_HZ)) / RATE_HZ
    t_ms = sensor_ms(t_true, 100.0, 123_456_789)
    reboot = t_true >= T0_HOST + 30.0
    # Reboot: the counter restarts from 0 at 30.2 s (the boot takes 0.2 s: no samples meanwhile).
    keep = ~((t_true >= T0_HOST + 30.0) & (t_true < T0_HOST + 30.2))
    t_ms[reboot] = (
        sensor_ms(t_true[reboot], 100.0, 0) - sensor_ms(np.array([T0_HOST + 30.2]), 100.0, 0)[0]
    )
    t_true, t_ms = t_true[keep], t_ms[keep]
    assert t_ms.min() >= 0
    arrival = t_true + delays(rng, t_true.size)
    clock = SensorClock()
    mapped = run(clock, t_ms, arrival)
    err_ms = np.abs(mapped - t_true) * 1000.0
    assert clock.stats["resets"] == 1
    assert clock.reanchors == 1
    settled = (t_true > T0_HOST + 1.0) & ~((t_true > T0_HOST + 30.0) & (t_true < T0_HOST + 31.5))
    assert np.max(err_ms[settled]) < 3.0
    # Right after the reset the estimate rests on few samples; still far better than 100 ms.
    assert np.max(err_ms[t_true > T0_HOST + 30.0]) < 100.0


def test_gap_reanchors_and_recovers() -> None:
    rng = np.random.default_rng(9)
    t_true = T0_HOST + np.arange(int(60 * RATE_HZ)) / RATE_HZ
    t_ms = sensor_ms(t_true, -100.0, 1_000)
    keep = (t_true < T0_HOST + 20.0) | (t_true > T0_HOST + 35.0)  # 15 s without samples
    t_true, t_ms = t_true[keep], t_ms[keep]
    clock = SensorClock(gap_s=10.0)
    mapped = run(clock, t_ms, t_true + delays(rng, t_true.size))
    assert clock.stats["gaps"] == 1 and clock.reanchors == 1
    err_ms = np.abs(mapped - t_true) * 1000.0
    assert np.max(err_ms[t_true > T0_HOST + 36.0]) < 3.0


def test_forward_jump_of_sensor_clock_is_detected() -> None:
    rng = np.random.default_rng(10)
    t_true = T0_HOST + np.arange(int(30 * RATE_HZ)) / RATE_HZ
    t_ms = sensor_ms(t_true, 0.0, 5_000)
    t_ms[t_true >= T0_HOST + 15.0] += 10_000  # the counter skips 10 s
    clock = SensorClock()
    mapped = run(clock, t_ms, t_true + delays(rng, t_true.size))
    assert clock.stats["jumps_ahead"] == 1
    err_ms = np.abs(mapped - t_true) * 1000.0
    assert np.max(err_ms[t_true > T0_HOST + 16.5]) < 3.0


def test_backlog_after_a_stall_is_mapped_without_reanchoring() -> None:
    """A 3 s transport stall: the samples taken meanwhile arrive in a burst when it clears."""
    rng = np.random.default_rng(11)
    t_true = T0_HOST + np.arange(int(40 * RATE_HZ)) / RATE_HZ
    t_ms = sensor_ms(t_true, 100.0, 77)
    arrival = t_true + delays(rng, t_true.size)
    stalled = (t_true > T0_HOST + 20.0) & (t_true < T0_HOST + 23.0)
    burst_start = T0_HOST + 23.0
    arrival[stalled] = burst_start + np.arange(stalled.sum()) * 0.0005  # 2000 sentences/s
    arrival = np.maximum.accumulate(arrival)  # a serial line keeps order
    clock = SensorClock()
    mapped = run(clock, t_ms, arrival)
    assert clock.reanchors == 0
    assert clock.stats["late_samples"] > 0
    err_ms = np.abs(mapped - t_true) * 1000.0
    assert np.max(err_ms[t_true > T0_HOST + 1.0]) < 3.0


def test_lasting_lateness_reanchors() -> None:
    """The sensor goes quiet for 3 s and its counter stands still meanwhile (it lost 3 s without
    going backwards): samples stay late, which no backlog explains, so the model re-anchors."""
    rng = np.random.default_rng(12)
    t_true = T0_HOST + np.arange(int(30 * RATE_HZ)) / RATE_HZ
    t_ms = sensor_ms(t_true, 0.0, 50_000)
    quiet = (t_true >= T0_HOST + 15.0) & (t_true < T0_HOST + 18.0)
    t_ms[t_true >= T0_HOST + 18.0] -= 3_000
    t_true, t_ms = t_true[~quiet], t_ms[~quiet]
    clock = SensorClock(max_delay_s=1.0)
    mapped = run(clock, t_ms, t_true + delays(rng, t_true.size))
    assert clock.stats["late"] == 1 and clock.reanchors == 1
    err_ms = np.abs(mapped - t_true) * 1000.0
    assert np.max(err_ms[t_true > T0_HOST + 20.5]) < 3.0


def test_small_backward_step_is_reordering_not_a_reset() -> None:
    clock = SensorClock()
    for k in range(100):
        clock.update(10_000 + 20 * k, 100.0 + 0.02 * k + 0.001)
    m = clock.update(10_000 + 20 * 90, 100.0 + 0.02 * 100)  # an old sample, late
    assert clock.stats["reordered"] == 1 and clock.reanchors == 0
    assert m == pytest.approx(100.0 + 0.02 * 90, abs=0.002)


def test_age() -> None:
    clock = SensorClock()
    assert clock.age(1.0) == math.inf
    mapped = clock.update(500, 10.0)
    assert mapped == 10.0  # the first sample can only be placed at its arrival
    assert clock.age(10.25) == pytest.approx(0.25)


def test_rejects_bad_parameters() -> None:
    with pytest.raises(ValueError):
        SensorClock(bin_s=0.0)
    with pytest.raises(ValueError):
        SensorClock(n_bins=1)
    with pytest.raises(ValueError):
        SensorClock(max_drift=0.5)


def test_a_stopped_clock_is_timed_by_arrival_flagged_and_re_anchored_when_it_runs() -> None:
    """Readings at 10 Hz arriving 5 ms after they were taken; from t = 5 s the sensor's t_ms stands
    still for 2 s while readings keep coming. After ``frozen_s`` every sample is timed by its
    arrival (not by the instant the clock stopped), the clock says it is frozen, and when t_ms
    moves again the mapping is the sensor's own once more."""
    from skynav.components.skylight import SkylightComponent
    from skynav.drivers.skylight_serial import SkylightSerialDriver
    from skynav.estimates import Degraded

    c = SensorClock(frozen_s=0.5)
    mapped = []
    for k in range(120):
        t = 0.1 * k
        t_ms = 100 * k if not 50 <= k < 70 else 5000
        mapped.append((t, c.update(t_ms, t + 0.005), c.frozen))
    frozen = [(t, m) for t, m, f in mapped if f]
    assert frozen and min(t for t, _ in frozen) <= 5.65 and max(t for t, _ in frozen) == 6.9
    assert all(m == t + 0.005 for t, m in frozen)  # the arrival
    before = [m for t, m, f in mapped if 5.0 <= t < 5.5]
    assert all(abs(m - 5.005) < 1e-9 for m in before)  # the first 0.5 s: the stopped instant
    assert c.stats["frozen"] == 1 and c.stats["thawed"] == 1 and not c.frozen
    for t, m, _ in mapped[75:]:
        assert t <= m <= t + 0.005 + 1e-9

    driver = SkylightSerialDriver("/dev/null-skylight", on_sample=lambda s: None)
    part = SkylightComponent(driver)
    driver.clock.frozen = True  # what update() sets; the component reads it
    assert part.degraded(0.0) & Degraded.SENSOR_CLOCK
    driver.clock.frozen = False
    assert not part.degraded(0.0) & Degraded.SENSOR_CLOCK
