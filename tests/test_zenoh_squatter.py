"""A squatter on the Zenoh listen port: another local process holds it when the daemon starts.
The Zenoh part then runs degraded (``zenoh_down``) and retries with backoff until the port is
free, or, with ``zenoh.required = true``, the start fails with one line. Real Zenoh sessions and a
real TCP listener on the loopback."""

from __future__ import annotations

import asyncio
import logging
import socket
import time

import pytest
from skynav import config
from skynav.bus import Bus
from skynav.component import StartupError
from skynav.components import zenoh as zenoh_component
from skynav.components.zenoh import ZenohComponent, make_output
from skynav.drivers.device import DeviceState
from skynav.estimates import Degraded, NavEstimate
from skynav.health import PROVIDES
from zenoh_testkit import Collector, client_session, vehicle_id


def _config(port: int, **zenoh: object) -> config.Config:
    return config.from_dict({"vehicle": {"name": vehicle_id()},
                             "zenoh": {"listen": [f"tcp/127.0.0.1:{port}"],
                                       "open_timeout_s": 2.0, **zenoh}})


def _squatter() -> tuple[socket.socket, int]:
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.bind(("127.0.0.1", 0))
    s.listen()
    return s, s.getsockname()[1]


def _estimate(t: float) -> NavEstimate:
    return NavEstimate(
        t_mono=t, heading_rad=1.0, heading_var_rad2=1e-4, heading_valid=True, x_m=0.0,
        y_m=0.0, z_m=0.0, position_var_m2=1.0, position_valid=True, speed_mps=0.0,
        yaw_rate_rps=0.0, reset_counter=0, degraded=Degraded.NONE,
    )


def test_a_taken_port_is_a_degraded_mode_that_retries_until_the_port_is_free(caplog) -> None:
    squatter, port = _squatter()
    cfg = _config(port)
    vehicle = cfg["vehicle"]["name"]
    got = Collector()

    async def main() -> dict:
        part = ZenohComponent(Bus(), make_output(cfg), retry_first_s=0.2, retry_max_s=0.4)
        seen: dict = {}
        with caplog.at_level(logging.INFO, logger="skynav.zenoh"):
            await part.start()  # no exception: the daemon runs on without Zenoh
            seen["state"] = part.state
            seen["degraded"] = part.degraded(time.monotonic())
            await asyncio.sleep(1.0)  # a few attempts while the squatter holds the port
            seen["failures"] = part.open_failures
            squatter.close()
            for _ in range(100):
                if part.state == DeviceState.OK:
                    break
                await asyncio.sleep(0.1)
            seen["state_after"] = part.state
            seen["degraded_after"] = part.degraded(time.monotonic())
            reader = client_session([f"tcp/127.0.0.1:{port}"], timeout_ms=1000)
            reader.declare_subscriber(f"skynav/{vehicle}/heading", got)
            try:
                for i in range(100):
                    part.publish_estimate(_estimate(float(i)))
                    await asyncio.sleep(0.02)
                    if got.snapshot():
                        break
            finally:
                reader.close()
                await part.stop()
        seen["stats"] = part.stats()
        return seen

    try:
        seen = asyncio.run(main())
    finally:
        squatter.close()
    assert seen["state"] == DeviceState.UNAVAILABLE
    assert seen["degraded"] == Degraded.ZENOH_DOWN
    assert seen["failures"] >= 3  # retried meanwhile
    assert seen["state_after"] == DeviceState.OK and seen["degraded_after"] == Degraded.NONE
    assert got.payloads(f"skynav/{vehicle}/heading"), "nothing published after the retry"
    errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 1 and "zenoh_down" in errors[0].getMessage()
    assert any("session open after" in r.getMessage() for r in caplog.records)
    assert seen["stats"]["zenoh_open_attempts"] == seen["stats"]["zenoh_open_failures"] + 1


def test_with_required_a_taken_port_stops_the_start() -> None:
    squatter, port = _squatter()
    cfg = _config(port, required=True)
    try:
        part = ZenohComponent(Bus(), make_output(cfg), required=bool(cfg["zenoh"]["required"]))
        with pytest.raises(StartupError, match=r"in use.*zenoh.required = true"):
            asyncio.run(part.start())
        assert part.state != DeviceState.OK
    finally:
        squatter.close()


def test_required_is_checked_and_documented() -> None:
    cfg = config.from_dict({"zenoh": {"enabled": False, "required": True}})
    with pytest.raises(config.ConfigError, match="zenoh.required = true needs zenoh.enabled"):
        zenoh_component.check(cfg, simulated=False)
    zenoh_component.check(config.from_dict({"zenoh": {"required": True}}), simulated=False)
    assert Degraded.ZENOH_DOWN in PROVIDES
