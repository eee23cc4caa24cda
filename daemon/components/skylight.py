"""The skylight compass on its serial port (:mod:`skynav.drivers.skylight_serial`): samples to
``POLARIZATION``. What its absence degrades: NO_SENSOR (the heading then coasts on the gyro); a
sensor clock that stopped: SENSOR_CLOCK (its samples are timed by their arrival)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from ..component import Absent, Component, DeviceComponent
from ..config import Config, ConfigError
from ..estimates import Degraded
from ..registry import BuildContext, register
from ..topics import POLARIZATION


def _driver(cfg: Config, on_sample: Callable[[Any], None]):
    from skynav.drivers.skylight_serial import SkylightSerialDriver

    sky = cfg.skylight
    units = {u.unit: ({} if u.saturation_counts is None
                      else {"saturation_counts": u.saturation_counts}) for u in sky.units}
    try:
        return SkylightSerialDriver(sky.port, sky.baud, units, on_sample=on_sample,
                                    stall_timeout_s=sky.stall_timeout_s)
    except ValueError as exc:
        raise ConfigError(f"[skylight] gives an unusable driver setting: {exc}") from None


def check(cfg: Config, simulated: bool) -> None:
    """The driver's own checks, opening nothing (run by `config check` and at start)."""
    if cfg.skylight.source != "none":
        _driver(cfg, lambda sample: None)


@register("skylight", order=50, check=check)
def build(ctx: BuildContext) -> list[Component]:
    if ctx.cfg.skylight.source == "none":
        return [Absent("skylight", Degraded.NO_SENSOR)]
    driver = _driver(ctx.cfg, ctx.bus[POLARIZATION].publish)
    return [SkylightComponent(driver)]


class SkylightComponent(DeviceComponent):
    """The sensor: NO_SENSOR while it does not deliver, SENSOR_CLOCK while its clock stands."""

    def __init__(self, driver: Any) -> None:
        super().__init__(driver, Degraded.NO_SENSOR)

    def degraded(self, now: float) -> Degraded:
        d = super().degraded(now)
        if self.device.clock.frozen:
            d |= Degraded.SENSOR_CLOCK
        return d
