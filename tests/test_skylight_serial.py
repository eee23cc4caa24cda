"""The serial driver on real pseudo-terminals.

The driver opens the pty's slave through a symlink, as it would open a udev-named USB serial device;
the test plays the sensor on the master side. Unplugging closes the master and removes the
symlink; replugging makes a new pty and re-points the symlink."""

from __future__ import annotations

import asyncio
import errno
import logging
import math
import os
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import serial
from skynav.drivers.device import DeviceState
from skynav.drivers.samples import PolarizationSample
from skynav.drivers.skylight_protocol import encode_pskya, encode_pskyr
from skynav.drivers.skylight_serial import (
    STATUS_DARK,
    STATUS_SATURATED,
    SkylightSerialDriver,
    open_error_message,
)

LOGGER = "skynav.drivers.skylight_serial"


class FakeSensor:
    """A pty pair; ``plug`` points ``link`` at a fresh slave, ``unplug`` removes both."""

    def __init__(self, link: Path) -> None:
        self.link = link
        self.master: int | None = None

    def plug(self) -> None:
        master, slave = os.openpty()
        path = os.ttyname(slave)
        os.close(slave)  # the driver opens it by name, like a device node
        self.master = master
        tmp = self.link.with_suffix(".new")
        os.symlink(path, tmp)
        os.replace(tmp, self.link)

    def unplug(self) -> None:
        assert self.master is not None
        os.close(self.master)
        self.master = None
        self.link.unlink()

    def write(self, data: bytes) -> None:
        assert self.master is not None
        os.write(self.master, data)


async def wait_for(condition: Callable[[], bool], timeout: float = 3.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError("condition not reached in time")
        await asyncio.sleep(0.01)


def make_driver(link: Path, samples: list, **kw) -> SkylightSerialDriver:
    kw.setdefault("stall_timeout_s", 0.5)
    kw.setdefault("backoff_initial_s", 0.05)
    kw.setdefault("backoff_max_s", 0.2)
    return SkylightSerialDriver(str(link), on_sample=samples.append, **kw)


def warnings_of(caplog: pytest.LogCaptureFixture) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.name == LOGGER and r.levelno >= 30]


def test_samples_and_counters_over_a_pty(tmp_path: Path) -> None:
    async def scenario() -> None:
        sensor = FakeSensor(tmp_path / "skylight")
        sensor.plug()
        samples: list[PolarizationSample] = []
        states: list[DeviceState] = []
        driver = make_driver(
            tmp_path / "skylight",
            samples,
            units={0: {"saturation_counts": 10500}, 1: {"mount_yaw_deg": 90.0}},
            on_state=states.append,
        )
        await driver.start()
        await wait_for(lambda: driver.counters["opens"] == 1)
        t0 = time.monotonic()
        stream = (
            b"\x00\xffline noise\r\n"
            + encode_pskya(1000, 1, -30.0, 0.5, 0)
            + encode_pskya(1000, 1, -90.0, 0.25, 3)
            + encode_pskyr(1020, 0, 100, 300, 500, 300)[:-6]  # checksum torn off
            + encode_pskyr(1020, 0, 400, 350, 100, 150)
            + encode_pskyr(1040, 0, 11000, 5, 0, 7)
            + encode_pskya(1040, 5, 10.0, 0.5, 0)  # unit 5 is not configured
            + b"$PSKYA,1060,1,10.0,0.5,0*00\r\n"
        )
        for k in range(0, len(stream), 7):  # in small pieces, as a UART would
            sensor.write(stream[k : k + 7])
        await wait_for(lambda: len(samples) == 4)
        t1 = time.monotonic()
        a, b, c, d = samples
        assert (a.unit, a.t_sensor_ms, a.status, a.raw) == (1, 1000, 0, None)
        assert a.aop_rad == pytest.approx(-math.pi / 6) and a.dop == 0.5
        assert b.aop_rad == pytest.approx(math.pi / 2) and b.status == 3  # -90 deg == +90 deg
        # Raw: computed here from the Stokes definitions, independently of the driver.
        s0, s1, s2 = (400 + 350 + 100 + 150) / 2, 400 - 100, 350 - 150
        assert c.raw == (400.0, 350.0, 100.0, 150.0) and c.status == 0
        assert c.aop_rad == pytest.approx(0.5 * math.atan2(s2, s1))
        assert c.dop == pytest.approx(math.hypot(s1, s2) / s0)
        assert d.status == STATUS_SATURATED | STATUS_DARK
        for s in samples:
            assert t0 - 0.05 <= s.t_mono <= t1
        assert driver.state == DeviceState.OK and states == [DeviceState.CONNECTING, DeviceState.OK]
        p = driver.parser.stats
        assert (p["accepted"], p["noise"], p["bad_checksum"], p["non_ascii"]) == (5, 1, 1, 0)
        assert p["missing_checksum"] == 1  # the torn line ran into the next '$'
        assert p.rejected == 3
        assert driver.counters["unknown_unit"] == 1
        status = driver.status()
        assert status["state"] == "ok" and status["parser"]["accepted"] == 5
        await asyncio.wait_for(driver.stop(), 2.0)
        sensor.unplug()

    asyncio.run(scenario())


def test_unplug_replug_and_stall(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.DEBUG, logger=LOGGER)

    async def scenario() -> None:
        link = tmp_path / "skylight"
        sensor = FakeSensor(link)
        sensor.plug()
        samples: list[PolarizationSample] = []
        driver = make_driver(link, samples)
        await driver.start()
        await wait_for(lambda: driver.counters["opens"] == 1)
        sensor.write(encode_pskya(10, 2, 5.0, 0.4, 0))
        await wait_for(lambda: len(samples) == 1)

        # Unplug: the device disappears, its node too.
        sensor.unplug()
        await wait_for(lambda: driver.state == DeviceState.LOST)
        await wait_for(lambda: driver.counters["open_failures"] >= 3)  # it keeps trying
        lost = warnings_of(caplog)
        assert len(lost) == 1 and "lost" in lost[0]  # one line for the whole episode
        assert all("Traceback" not in r.getMessage() for r in caplog.records)

        # Replug: a new pty behind the same name; samples resume.
        sensor.plug()
        await wait_for(lambda: driver.counters["opens"] == 2)
        sensor.write(encode_pskya(20, 2, 6.0, 0.4, 0))
        await wait_for(lambda: len(samples) == 2)
        assert driver.state == DeviceState.OK
        assert samples[-1].aop_rad == pytest.approx(math.radians(6.0))
        assert driver.counters["disconnects"] == 1

        # Stall: the port stays, the sentences stop (or turn to garbage).
        sensor.write(b"garbage without a sentence\r\n")
        await wait_for(lambda: driver.counters["stalls"] >= 1, timeout=2.0)
        await wait_for(lambda: driver.counters["opens"] >= 3)  # reopened
        assert driver.counters["stalls"] >= 1
        # The sensor comes back to life on the reopened port.
        for k in range(100):
            if len(samples) > 2:
                break
            sensor.write(encode_pskya(30 + k, 2, 7.0, 0.4, 0))
            await asyncio.sleep(0.02)
        assert driver.state == DeviceState.OK and len(samples) > 2
        await asyncio.wait_for(driver.stop(), 2.0)
        sensor.unplug()

    asyncio.run(scenario())


def test_missing_port_logs_once_then_connects(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.DEBUG, logger=LOGGER)

    async def scenario() -> None:
        link = tmp_path / "skylight"
        samples: list[PolarizationSample] = []
        driver = make_driver(link, samples)
        sleeps: list[float] = []
        real_sleep = asyncio.sleep

        async def recording_sleep(delay: float) -> None:
            sleeps.append(delay)
            await real_sleep(min(delay, 0.05))

        await driver.start()
        try:
            asyncio.sleep = recording_sleep  # observe the backoff delays
            await wait_for(lambda: driver.counters["open_failures"] >= 5)
        finally:
            asyncio.sleep = real_sleep
        assert driver.state == DeviceState.UNAVAILABLE
        lines = warnings_of(caplog)
        assert len(lines) == 1 and "does not exist" in lines[0] and str(link) in lines[0]
        backoff = [s for s in sleeps if s >= 0.05][:5]
        assert backoff[:3] == [0.05, 0.1, 0.2] and max(backoff) == 0.2  # doubled, capped
        sensor = FakeSensor(link)
        sensor.plug()
        await wait_for(lambda: driver.counters["opens"] == 1)
        sensor.write(encode_pskyr(5, 3, 10, 20, 30, 40))
        await wait_for(lambda: len(samples) == 1)
        await asyncio.wait_for(driver.stop(), 2.0)
        sensor.unplug()

    asyncio.run(scenario())


def test_stop_interrupts_the_retry_wait(tmp_path: Path) -> None:
    async def scenario() -> None:
        driver = make_driver(tmp_path / "absent", [], backoff_initial_s=30.0, backoff_max_s=30.0)
        await driver.start()
        await wait_for(lambda: driver.counters["open_failures"] == 1)
        t0 = time.monotonic()
        await asyncio.wait_for(driver.stop(), 2.0)
        assert time.monotonic() - t0 < 1.0

    asyncio.run(scenario())


def test_callback_errors_do_not_stop_the_driver(tmp_path: Path) -> None:
    async def scenario() -> None:
        link = tmp_path / "skylight"
        sensor = FakeSensor(link)
        sensor.plug()
        seen: list[int] = []

        def flaky(sample: PolarizationSample) -> None:
            seen.append(sample.t_sensor_ms)
            if sample.t_sensor_ms % 2:
                raise RuntimeError("consumer bug")

        driver = SkylightSerialDriver(str(link), on_sample=flaky, stall_timeout_s=5.0)
        await driver.start()
        await wait_for(lambda: driver.counters["opens"] == 1)
        sensor.write(b"".join(encode_pskya(t, 0, 1.0, 0.3) for t in range(1, 7)))
        await wait_for(lambda: len(seen) == 6)
        assert driver.counters["callback_errors"] == 3 and driver.state == DeviceState.OK
        await asyncio.wait_for(driver.stop(), 2.0)
        sensor.unplug()

    asyncio.run(scenario())


def test_open_error_messages_name_the_cause() -> None:
    # Permission errors cannot be provoked for real when the tests run as root, so the message
    # is checked on the exception pyserial raises for EACCES.
    exc = serial.SerialException(errno.EACCES, "could not open port /dev/skylight: [Errno 13]")
    line = open_error_message("/dev/skylight", exc)
    assert "dialout" in line and "/dev/skylight" in line and "\n" not in line
    missing = serial.SerialException(errno.ENOENT, "could not open port /dev/x: [Errno 2]")
    assert "does not exist" in open_error_message("/dev/x", missing)


def test_rejects_bad_arguments() -> None:
    with pytest.raises(ValueError):
        SkylightSerialDriver("/dev/null", on_sample=None)
    with pytest.raises(ValueError):
        SkylightSerialDriver("/dev/null", baud=0, on_sample=print)
    with pytest.raises(ValueError):
        SkylightSerialDriver("/dev/null", on_sample=print, stall_timeout_s=0.0)


# ----------------------------------------------------------------------------- status to heading


def _rayleigh_units():
    """Five units (zenith + ring of four at 45 deg) and what each reads from a Rayleigh sky for
    a level sensor facing ``heading``: (mounts, reading(t_unix, heading) -> [(aop_deg, dop,
    (i0, i45, i90, i135))])."""
    from skynav.core.angles import body_to_nav
    from skynav.core.skylight import rayleigh_channels, rayleigh_reading
    from skynav.core.sun import sun_position, sun_vector_ned
    from skynav.sky_pipeline import UnitMount, mount_vectors

    mounts = [UnitMount(0, 0.0, 90.0)] + [UnitMount(1 + i, az, 45.0)
                                          for i, az in enumerate((0.0, 90.0, 180.0, 270.0))]
    d, r1, r2 = mount_vectors(mounts)

    def reading(unix: float, heading: float):
        az, alt = sun_position(unix, 39.26, 8.44)
        sun, c_bn = sun_vector_ned(az, alt), body_to_nav(0.0, 0.0, heading)
        out = []
        for k in range(len(mounts)):
            phi, dop = rayleigh_reading(sun, c_bn, d[k], r1[k], r2[k], 0.6)
            ch = rayleigh_channels(sun, c_bn, d[k], r1[k], r2[k], 4000.0, 0.6)
            out.append((math.degrees(phi), dop, tuple(float(x) for x in ch)))
        return out

    return mounts, reading


def test_flagged_sentences_never_become_a_heading_over_a_pty(tmp_path: Path) -> None:
    """$PSKYA with status != 0 and $PSKYR at the configured saturation reach the sky pipeline
    through a real pty and the real driver, and never become a heading."""
    from skynav.core.compass import CompassParams
    from skynav.heading_filter import HeadingFilter
    from skynav.sky_pipeline import SkyPipeline

    mounts, reading = _rayleigh_units()
    unix0 = 1_652_349_600.0
    SAT = 2600.0  # raw counts: the brightest analysers of some units reach it (4000 * 1.6 / 2)

    async def scenario() -> None:
        sensor = FakeSensor(tmp_path / "skylight")
        sensor.plug()
        hf = HeadingFilter()
        t_mono0 = time.monotonic()
        sky = SkyPipeline(mounts, CompassParams(), hf, 39.26, 8.44,
                          unix_time=lambda t: unix0 + (t - t_mono0))
        units = {m.unit: {"saturation_counts": SAT} for m in mounts}
        driver = SkylightSerialDriver(str(tmp_path / "skylight"), units=units,
                                      on_sample=sky.on_sample, stall_timeout_s=2.0)
        await driver.start()
        await wait_for(lambda: driver.counters["opens"] == 1)

        async def send(k: int, kind: str, status: int = 0) -> None:
            rows = reading(unix0 + 0.1 * k, 1.2)
            lines = b""
            for unit, (aop, dop, ch) in enumerate(rows):
                if kind == "A":
                    lines += encode_pskya(100 * k, unit, aop, dop, status)
                else:
                    lines += encode_pskyr(100 * k, unit, *ch)
            sensor.write(lines)
            await wait_for(lambda: driver.counters["samples"] == 5 * (k + 1))
            await asyncio.sleep(0.02)

        for k in range(5):  # good $PSKYA readings: a heading (after the compass's 3 to confirm)
            await send(k, "A")
        assert hf.has_fix and sky.counts["fixes_valid"] == 3
        fixes = hf.counts["fixes_accepted"]
        for k in range(5, 15):  # the same skies, every unit flagged "dark" by the sensor
            await send(k, "A", status=2)
        assert hf.counts["fixes_accepted"] == fixes  # not one more fix
        assert sky.counts["fault_dark"] == 50 and sky.counts["readings_all_flagged"] == 10
        assert sky.state().sensor_fault and sky.state().last_status == "sensor_fault"
        # raw readings: the units whose brightest channel reaches the configured saturation
        # are flagged by the driver and left out
        expected = 0
        for k in range(15, 20):
            rows = reading(unix0 + 0.1 * k, 1.2)
            clipped = sum(max(ch) >= SAT for _, _, ch in rows)
            usable = sum(max(ch) < SAT and dop >= CompassParams().min_dop for _, dop, ch in rows)
            expected += clipped
            await send(k, "R")
            assert sky.last_fix is not None and sky.last_fix.n_units_used == usable < 5
        assert 0 < sky.counts["fault_saturated"] == expected
        await asyncio.wait_for(driver.stop(), 2.0)
        sensor.unplug()

    asyncio.run(scenario())


def test_saturation_counts_is_a_unit_option_of_the_configuration() -> None:
    from skynav import config

    units = [{"unit": 0, "azimuth_deg": 0.0, "elevation_deg": 90.0, "saturation_counts": 4000}]
    cfg = config.from_dict({"skylight": {"units": units}})
    assert cfg["skylight"]["units"][0]["saturation_counts"] == 4000
    for bad in (0, 70000, "full", True):
        with pytest.raises(config.ConfigError, match="skylight.units"):
            config.from_dict({"skylight": {"units": [dict(units[0], saturation_counts=bad)]}})
    with pytest.raises(ValueError, match="saturation_counts"):
        SkylightSerialDriver("/dev/null", units={0: {"saturation_counts": -1}},
                             on_sample=lambda s: None)


def test_a_frozen_sensor_clock_keeps_the_heading_and_is_flagged(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """The sensor keeps sending readings at 10 Hz but its t_ms stops for 3 s, then runs again:
    over a real pty, the real driver and the sky pipeline, the heading stays valid throughout
    (sampled at 50 Hz, as the publisher does), every reading of the frozen spell still becomes a
    fix, the driver says the clock stopped and ran again. (Before: the frozen readings all got the
    instant the clock stopped, were stale, and the heading became invalid.)"""
    from skynav.core.compass import CompassParams
    from skynav.heading_filter import HeadingFilter
    from skynav.sky_pipeline import SkyPipeline

    mounts, reading = _rayleigh_units()
    unix0 = 1_652_349_600.0

    async def scenario() -> tuple[list[bool], dict, list[int]]:
        sensor = FakeSensor(tmp_path / "skylight")
        sensor.plug()
        hf = HeadingFilter()
        t_mono0 = time.monotonic()
        sky = SkyPipeline(mounts, CompassParams(), hf, 39.26, 8.44,
                          unix_time=lambda t: unix0 + (t - t_mono0))
        driver = SkylightSerialDriver(str(tmp_path / "skylight"), on_sample=sky.on_sample,
                                      stall_timeout_s=2.0)
        await driver.start()
        await wait_for(lambda: driver.counters["opens"] == 1)
        valid: list[bool] = []
        frozen_seen: list[int] = []
        fixes_at: list[int] = []

        async def sample_estimates(until: float) -> None:
            while time.monotonic() < until:
                valid.append(hf.estimate(time.monotonic())[2])
                await asyncio.sleep(0.02)

        for k in range(55):  # 5.5 s of readings; t_ms stands still from reading 15 to 44
            t_ms = 100 * min(k, 15) if k < 45 else 100 * k
            rows = reading(unix0 + 0.1 * k, 1.2)
            sensor.write(b"".join(encode_pskya(t_ms, u, aop, dop, 0)
                                  for u, (aop, dop, _) in enumerate(rows)))
            if k >= 5:  # once the compass has confirmed its first fix
                await sample_estimates(time.monotonic() + 0.1)
            else:
                await asyncio.sleep(0.1)
            frozen_seen.append(int(getattr(driver.clock, "frozen", False)))
            fixes_at.append(sky.counts["fixes_valid"])
        stats = dict(driver.clock.stats)
        await asyncio.wait_for(driver.stop(), 2.0)
        sensor.unplug()
        return valid, stats, fixes_at + frozen_seen

    valid, stats, rest = asyncio.run(scenario())
    fixes_at, frozen_seen = rest[:55], rest[55:]
    assert len(valid) > 200 and all(valid), f"{valid.count(False)} of {len(valid)} invalid"
    assert fixes_at[44] - fixes_at[20] >= 22  # (almost) every frozen reading is a fix
    assert stats["frozen"] == 1 and stats["thawed"] == 1 and stats["frozen_samples"] >= 100
    assert any(frozen_seen[20:45]) and not frozen_seen[-1]
    messages = warnings_of(caplog)
    assert any("clock stopped" in m for m in messages)
    assert any("clock runs again" in m for m in messages)
