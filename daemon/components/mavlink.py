"""The autopilot over MAVLink: one link, which is both an input (GNSS position and UTC time for the
sun, attitude for tilt and propagation) and the output of the heading the autopilot fuses.

    link -> GNSS, UTC, ATTITUDE (to the bus only with attitude.source = "autopilot": one attitude
            source; always to the output, which fits its heading into the autopilot's yaw gate)
    fixed-rate estimate -> ODOMETRY / VISION_POSITION_ESTIMATE;  STATUS -> HEARTBEAT (1 Hz)

What it degrades: the autopilot lost (no accepted autopilot message for ``link_timeout_s``), a
profile that does not match the autopilot's type (nothing fusable is sent), and, with the
autopilot as attitude source, no attitude (judged against the stream's own gaps, docs/autopilot.md).
"""

from __future__ import annotations

import ipaddress
import os
import re
from collections.abc import Callable
from typing import Any

from skynav.drivers.device import DeviceState
from skynav.drivers.mavlink import LinkConfigError, MavlinkLink, MavlinkLinkConfig, parse_url
from skynav.drivers.samples import AttitudeSample

from ..bus import Bus
from ..component import Component
from ..config import Config, ConfigError
from ..estimates import Degraded, NavEstimate, StatusReport
from ..outputs.base import Output
from ..outputs.mavlink_output import MavlinkOutput, MavlinkOutputConfig
from ..registry import BuildContext, register
from ..topics import ATTITUDE, ESTIMATE, GNSS, UTC


class MavlinkComponent(Output):
    """The link (a device) and the MAVLink output as one part: they share one connection."""

    def __init__(self, bus: Bus, link: MavlinkLink, output: MavlinkOutput,
                 judges_attitude: bool) -> None:
        super().__init__("mavlink", bus)
        self.link = link
        self.output = output
        self.judges_attitude = judges_attitude
        self._estimates = bus[ESTIMATE]

    async def start(self) -> None:
        await self.link.start()
        await super().start()

    async def stop(self) -> None:
        await super().stop()
        self.output.close()
        await self.link.stop()

    @property
    def state(self) -> DeviceState:
        return self.link.state

    def publish_estimate(self, est: NavEstimate) -> None:
        self.output.publish_estimate(est)

    def publish_status(self, status: StatusReport) -> None:
        est = self._estimates.latest
        self.output.publish_status(status.degraded, est.heading_valid if est else False)

    def degraded(self, now: float) -> Degraded:
        d = self.output.degraded
        if not self.link.check_link(now):
            d |= Degraded.AUTOPILOT_LOST
        if self.judges_attitude and not self.link.attitude_fresh(now):
            d |= Degraded.NO_ATTITUDE
        return d

    def stats(self) -> dict[str, int]:
        out = {f"mavlink_{k}": int(v) for k, v in self.link.stats().items()}
        out.update({f"mavlink_sent_{k}": int(v) for k, v in self.output.stats().items()})
        return out


_HOST = re.compile(r"[A-Za-z0-9]([A-Za-z0-9\-]{0,62})(\.[A-Za-z0-9]([A-Za-z0-9\-]{0,62}))*\.?")


def _host_problem(host: str) -> str | None:
    try:
        ipaddress.ip_address(host)
        return None
    except ValueError:
        pass
    if len(host) <= 253 and _HOST.fullmatch(host):
        return None
    return f"host {host!r} is neither an IP address nor a host name"


def link_settings(cfg: Config) -> tuple[MavlinkLinkConfig, MavlinkOutputConfig]:
    """The typed settings of ``[mavlink]``: the link's and the output's; raises ConfigError
    naming the key."""
    mc = cfg["mavlink"]
    url = mc["url"]
    try:
        endpoint = parse_url(url)
    except LinkConfigError as exc:
        raise ConfigError(f"mavlink.url is invalid ({exc})") from None
    problem = None
    if endpoint.is_udp:
        problem = _host_problem(endpoint.host)
    elif not os.path.isabs(endpoint.device):
        problem = f"serial device {endpoint.device!r} is not an absolute path"
    if problem is not None:
        raise ConfigError(f"mavlink.url = {url!r} is invalid: {problem}")
    try:
        link = MavlinkLinkConfig.from_section(mc)
    except LinkConfigError as exc:
        raise ConfigError(f"[mavlink] gives an unusable link setting: {exc}") from None
    try:
        output = MavlinkOutputConfig.from_section(mc)
    except ValueError as exc:
        raise ConfigError(f"[mavlink] gives an unusable output setting: {exc}") from None
    return link, output


def _make(cfg: Config, on_attitude: Callable[[AttitudeSample], None] | None = None,
          **callbacks: Any) -> tuple[MavlinkLink, MavlinkOutput]:
    """The link and the output (reads the signing key; opens nothing). Every ATTITUDE goes to the
    output (the autopilot's own yaw, which its EKF gates our heading against), then to
    ``on_attitude``."""
    link_cfg, output_cfg = link_settings(cfg)
    outputs: list[MavlinkOutput] = []

    def attitude(sample: AttitudeSample) -> None:
        for out in outputs:
            out.observe_autopilot_attitude(sample)
        if on_attitude is not None:
            on_attitude(sample)

    try:
        link = MavlinkLink(link_cfg, on_attitude=attitude, **callbacks)
    except (LinkConfigError, OSError) as exc:  # the signing key's content
        raise ConfigError(f"mavlink.signing_key is invalid ({exc})") from None
    outputs.append(MavlinkOutput(link, output_cfg))
    return link, outputs[0]


def check(cfg: Config, simulated: bool) -> None:
    if cfg["mavlink"]["enabled"]:
        _make(cfg)


@register("mavlink", order=40, check=check)
def build(ctx: BuildContext) -> list[Component]:
    if not ctx.cfg["mavlink"]["enabled"]:
        return []
    bus = ctx.bus
    use_attitude = ctx.cfg.attitude.source == "autopilot"
    link, output = _make(
        ctx.cfg,
        on_gnss=bus[GNSS].publish,
        on_time=bus[UTC].publish,
        on_attitude=bus[ATTITUDE].publish if use_attitude else None,
    )
    if use_attitude:
        # the autopilot's ATTITUDE comes at 1-50 Hz with gaps: its freshness is judged against
        # the stream's own gaps, not the fixed timeout of a local IMU
        sky = ctx.shared.get("sky_component")
        if sky is not None:
            sky.attitude_judged_elsewhere = True
    return [MavlinkComponent(bus, link, output, judges_attitude=use_attitude)]
