"""HIL: the compass firmware in the loop. The firmware's host build (firmware/, the same C the
RP2040 runs) writes its sentences to the pseudo-terminal the daemon reads, its simulated ADC
answered from the rig's Rayleigh sky; the real daemon process turns them into the heading the
autopilot receives over MAVLink. Pass criteria are the nominal scenario's (tests/hil/
test_scenarios.py): 1 deg p95 under a clear sky, the 50 Hz rate, and no degraded mode but the
camera's (this scenario runs without one: it judges the heading); the firmware kept its sampling
grid (no overrun).
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import pytest
from skynav.estimates import Degraded
from skynav.hil.firmware_sensor import (
    FirmwareSkylightSensor,
    FirmwareUnavailable,
    build_host_firmware,
)
from skynav.hil.rover_sim import SimConfig
from skynav.hil.scenarios import HilRun, percentile

pytestmark = pytest.mark.hil

CLEAR_SKY_P95_DEG = 1.0
RATE_HZ = 50.0


def test_firmware_in_the_loop_gives_the_nominal_heading(tmp_path: Path) -> None:
    try:
        build = build_host_firmware(tmp_path / "skyfw")
    except FirmwareUnavailable as exc:
        pytest.skip(f"the firmware cannot be built here: {exc}")
    cache = Path(os.environ["NUMBA_CACHE_DIR"])
    cache.mkdir(parents=True, exist_ok=True)
    run = HilRun(tmp_path / "run", SimConfig(seed=3, laps=20, side_m=20.0, lap_offset_m=0.05),
                 cache, camera="none")
    rig = run.rig
    rig.sim.sky(rig.truth(0.0))  # compile the sky model before the firmware's clock starts
    # the firmware's wiring as the Sardinia units were wired (channels 135, 45, 90, 0)
    rig.sensor = FirmwareSkylightSensor(
        rig.sensor_path, rig._channels, build / "skyfw_host", n_units=rig.sim.n_units,
        rate_hz=rig.sensor_rate_hz * rig.speed_factor, oversample=4, wiring=(3, 1, 2, 0),
    )
    try:
        run.start(ready_timeout_s=240.0)
        healthy = run.wait_mode(lambda d: d == Degraded.NO_CAMERA, time.monotonic(), 60.0)
        assert healthy is not None, f"not healthy: {run.current_mode()!r}"
        t0 = time.monotonic()
        time.sleep(15.0)
        t1 = time.monotonic()
        err = run.heading_errors_deg(t0, t1)
        rate = run.odometry_rate_hz(t0, t1)
        modes = run.modes_between(t0, t1)
        status = run.status_messages(t0)
    finally:
        run.stop()
    report = rig.sensor.firmware_report
    print(f"\n[firmware] {len(err)} ODOMETRY, {rate:.2f} Hz; heading error median "
          f"{np.median(err):.3f} deg, p95 {percentile(err, 95):.3f} deg, max {err.max():.3f} "
          f"deg; {rig.sensor.conversions} conversions; {report}")
    assert "Traceback" not in run.log_text()
    assert percentile(err, 95) <= CLEAR_SKY_P95_DEG
    assert rate >= 0.8 * RATE_HZ  # the figure is printed; a shared machine may miss ticks
    assert modes and all(d == Degraded.NO_CAMERA for d in modes)
    assert status and all(s.degraded == Degraded.NO_CAMERA for _, s in status)
    assert report.startswith("skyfw_host: samples=") and " overruns=0" in report
