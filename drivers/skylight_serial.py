"""Asyncio driver for the serial skylight (polarization) sensor.

It opens the port, parses the ``$PSKYA``/``$PSKYR`` sentences
(:mod:`skynav.drivers.skylight_protocol`), maps the sensor clock onto the host monotonic clock
(:mod:`skynav.drivers.sensor_clock`) and hands
:class:`~skynav.drivers.samples.PolarizationSample` records to a callback. It is a
:class:`~skynav.drivers.device.ReconnectingDevice` (``await start()``, ``await stop()``) and never
gives up: a port that is missing, not permitted, vanishes (USB unplugged) or goes silent (no valid
sentence for ``stall_timeout_s``: a loss, counted in ``stalls``) is reported once, in one log line
and in :attr:`state`, and reopened with the common capped exponential backoff.

Why pyserial-asyncio-fast rather than plain pyserial in a reader thread: the port's file descriptor
is watched by the event loop itself (``add_reader``), so bytes are handled in the loop as they
arrive, without a thread to start, stop and join on every reconnect, without a blocking ``read``
that cannot be interrupted for shutdown, and without a thread-safe hand-over queue; the arrival
time is taken in the same callback that receives the bytes, which is what the clock mapping needs.
The ``-fast`` fork is the maintained one (it reads as soon as the descriptor is ready instead of
polling). Opening and closing still go through pyserial, which configures the tty (raw mode,
baud rate) and takes the exclusive lock, so two processes cannot steal each other's bytes.
"""

from __future__ import annotations

import asyncio
import errno
import logging
import math
import time
from collections.abc import Callable, Mapping
from typing import Any, cast

import serial
import serial_asyncio_fast
from skynav.drivers.device import (
    DeviceLost,
    DeviceState,
    DeviceUnavailable,
    ReconnectingDevice,
)
from skynav.drivers.samples import PolarizationSample
from skynav.drivers.sensor_clock import SensorClock
from skynav.drivers.skylight_protocol import (
    RAW_COUNTS_RANGE,
    AopSentence,
    ParsedSentence,
    SentenceParser,
    raw_to_aop_dop,
)

__all__ = [
    "STATUS_DARK",
    "STATUS_SATURATED",
    "SkylightSerialDriver",
    "open_error_message",
]

_LOG = logging.getLogger(__name__)

STATUS_SATURATED = 1
"""Status bit the driver sets on a raw sample with a channel at or above the unit's saturation."""
STATUS_DARK = 2
"""Status bit the driver sets on a raw sample with a channel <= 0 (no light; AoP/DoP are NaN)."""

_MIN_SENTENCE_BYTES = 21  # "$PSKYA,0,0,0,0,0*hh\r\n": no sentence arrives faster than this
_BITS_PER_BYTE = 10  # 8N1 framing


def open_error_message(port: str, exc: BaseException) -> str:
    """One clear line explaining why ``port`` could not be opened (no traceback)."""
    code = getattr(exc, "errno", None)
    if code == errno.ENOENT:
        return f"skylight sensor port {port} does not exist (unplugged?); retrying"
    if code in (errno.EACCES, errno.EPERM):
        return (
            f"permission denied opening skylight sensor port {port}: add the service user to the "
            "'dialout' group (usermod -aG dialout USER) or fix the udev rule; retrying"
        )
    if code == errno.EBUSY or "lock" in str(exc).lower():
        return f"skylight sensor port {port} is in use by another process; retrying"
    return f"cannot open skylight sensor port {port}: {exc}; retrying"


class _LineProtocol(asyncio.Protocol):
    """Receives bytes from the transport; everything else is the driver's business."""

    def __init__(self, driver: SkylightSerialDriver) -> None:
        self._driver = driver
        self.lost: asyncio.Future[BaseException | None] = asyncio.get_running_loop().create_future()

    def data_received(self, data: bytes) -> None:
        self._driver._on_bytes(data, self._driver._monotonic())

    def connection_lost(self, exc: Exception | None) -> None:
        if not self.lost.done():
            self.lost.set_result(exc)


class SkylightSerialDriver(ReconnectingDevice):
    """Read a skylight sensor on a serial port and deliver :class:`PolarizationSample` records.

    Parameters
    ----------
    port
        Device path, e.g. ``/dev/skylight`` (a udev symlink) or ``/dev/ttyUSB0``.
    baud
        Line rate (bit/s).
    units
        Unit index -> per-unit options, or None to accept every unit 0..15. Only the listed units
        are delivered (others are counted in ``stats["unknown_unit"]``). The driver reads one
        option, ``saturation_counts`` (raw counts at which a ``$PSKYR`` channel is saturated; it
        then sets :data:`STATUS_SATURATED`); other options (mounting, ...) are the daemon's.
    on_sample
        Called in the event loop with each sample. An exception from it is counted and logged
        once; it does not stop the driver.
    stall_timeout_s
        No valid sentence for this long (s) -> a loss (state ``lost``) and the port is reopened.
    backoff_initial_s, backoff_max_s
        Delay before the first retry after a failure, doubled per consecutive failure up to the cap
        (s).
    on_state
        Optional, called with the new :class:`~skynav.drivers.device.DeviceState` on every change.
    clock
        The sensor-clock mapper (a default :class:`SensorClock` if None).
    monotonic
        Host clock (s); ``time.monotonic`` except in tests.
    """

    def __init__(
        self,
        port: str,
        baud: int = 115200,
        units: Mapping[int, Mapping[str, Any]] | None = None,
        on_sample: Callable[[PolarizationSample], None] | None = None,
        *,
        stall_timeout_s: float = 2.0,
        backoff_initial_s: float = 0.5,
        backoff_max_s: float = 30.0,
        on_state: Callable[[str], None] | None = None,
        clock: SensorClock | None = None,
        monotonic: Callable[[], float] = time.monotonic,
    ) -> None:
        if on_sample is None:
            raise ValueError("on_sample is required: a callable taking a PolarizationSample")
        if not (isinstance(baud, int) and baud > 0):
            raise ValueError(f"baud = {baud!r} is invalid; accepted: a positive integer")
        if not (math.isfinite(stall_timeout_s) and stall_timeout_s > 0):
            raise ValueError(
                f"stall_timeout_s = {stall_timeout_s!r} is invalid; accepted: a positive number")
        super().__init__("skylight", backoff_initial_s=backoff_initial_s,
                         backoff_max_s=backoff_max_s, monotonic=monotonic, logger=_LOG)
        self.port = port
        self.baud = baud
        self._units = None if units is None else {int(k): dict(v or {}) for k, v in units.items()}
        for unit, options in (self._units or {}).items():
            sat = options.get("saturation_counts")
            if sat is not None and not (_is_real(sat) and 0 < sat <= RAW_COUNTS_RANGE[1]):
                raise ValueError(f"unit {unit}: saturation_counts = {sat!r} is invalid; accepted: "
                                 f"a number in (0, {RAW_COUNTS_RANGE[1]:g}] (raw counts)")
        self._on_sample = on_sample
        if on_state is not None:
            self.on_state(on_state)
        self.stall_timeout_s = float(stall_timeout_s)
        self.clock = clock if clock is not None else SensorClock()
        self.parser = SentenceParser()
        self.counters.update(disconnects=0, stalls=0, samples=0, unknown_unit=0, callback_errors=0)
        # Serialisation time of the shortest sentence: its last byte cannot arrive earlier than
        # this after the sensor started sending, so it is taken off every arrival time.
        self._min_latency_s = _MIN_SENTENCE_BYTES * _BITS_PER_BYTE / baud
        self._last_valid = -math.inf
        self._callback_error_logged = False

    # -- status ------------------------------------------------------------------------------
    def status(self) -> dict[str, Any]:
        """Everything the status topic needs: state, driver, parser and clock counters, sample age
        (s since the latest sample, inf before the first)."""
        return {
            "port": self.port,
            "state": str(self.state),
            "driver": dict(self.counters),
            "parser": dict(self.parser.stats),
            "clock": dict(self.clock.stats),
            "drift": self.clock.drift,
            "age_s": self.clock.age(self._monotonic()),
        }

    def _driver_stats(self) -> dict[str, int]:
        return {f"serial_{k}": int(v) for k, v in self.parser.stats.items()}

    # -- bytes -> samples ---------------------------------------------------------------------
    def _on_bytes(self, data: bytes, t_arrival: float) -> None:
        sentences = self.parser.feed(data)
        if not sentences:
            return
        self._last_valid = t_arrival
        if self.state != DeviceState.OK:
            _LOG.info("skylight sensor on %s: receiving valid sentences", self.port)
            self._mark_ok()
        t_arrival -= self._min_latency_s
        for sentence in sentences:
            sample = self._to_sample(sentence, t_arrival)
            if sample is None:
                continue
            self.counters["samples"] += 1
            try:
                self._on_sample(sample)
            except Exception as exc:
                self.counters["callback_errors"] += 1
                if not self._callback_error_logged:
                    self._callback_error_logged = True
                    _LOG.error("skylight on_sample callback failed (%r); counting the rest", exc)

    def _to_sample(self, s: ParsedSentence, t_arrival: float) -> PolarizationSample | None:
        options: Mapping[str, Any] = {}
        if self._units is not None:
            if s.unit not in self._units:
                self.counters["unknown_unit"] += 1
                return None
            options = self._units[s.unit]
        # Every accepted sentence feeds the clock, whatever becomes of its sample.
        was_frozen = self.clock.frozen
        t_mono = self.clock.update(s.t_ms, t_arrival)
        if self.clock.frozen != was_frozen:
            if self.clock.frozen:
                _LOG.warning("skylight: the sensor's clock stopped (t_ms %d for more than %.1f s); "
                             "samples are timed by their arrival until it runs again", s.t_ms,
                             self.clock.frozen_s)
            else:
                _LOG.warning("skylight: the sensor's clock runs again (t_ms %d)", s.t_ms)
        if isinstance(s, AopSentence):
            aop = math.radians(s.aop_deg)
            if aop <= -0.5 * math.pi:  # -90 deg is the same axis as +90 deg: keep (-pi/2, pi/2]
                aop += math.pi
            return PolarizationSample(t_mono, s.t_ms, s.unit, aop, s.dop, s.status, None)
        raw = (s.i0, s.i45, s.i90, s.i135)
        status = 0
        # saturation_counts: the unit's raw full scale (the "skylight" units' configuration); a
        # clipped channel no longer measures its analyser, so the sample is flagged, not used
        saturation = options.get("saturation_counts")
        if saturation is not None and max(raw) >= saturation:
            status |= STATUS_SATURATED
        if min(raw) <= 0.0:
            status |= STATUS_DARK
        aop, dop = raw_to_aop_dop(*raw)
        return PolarizationSample(t_mono, s.t_ms, s.unit, aop, dop, status, raw)

    # -- port lifecycle ----------------------------------------------------------------------
    async def _session(self) -> None:
        """Open the port, read until it is lost or stalls, close it (the base class retries)."""
        loop = asyncio.get_running_loop()
        try:
            transport, proto = await serial_asyncio_fast.create_serial_connection(
                loop,
                lambda: _LineProtocol(self),
                self.port,
                baudrate=self.baud,
                exclusive=True,
            )
        except (serial.SerialException, OSError, ValueError) as exc:
            raise DeviceUnavailable(open_error_message(self.port, exc)) from None
        protocol = cast(_LineProtocol, proto)  # built by the factory above
        self._opened()
        opened_at = self._monotonic()
        self.parser.reset()  # a partial line from before the reopen is not to be joined
        _LOG.debug("skylight sensor port %s opened", self.port)
        try:
            outcome = await self._read_until_trouble(protocol, opened_at)
        finally:
            # pyserial-asyncio-fast's abort() is not idempotent (a second call, e.g. after the
            # transport aborted itself on a read error, fails in a background task): abort only an
            # open transport
            if not transport.is_closing():
                transport.abort()
            if not protocol.lost.done():
                # Let the transport really close the fd before it is reopened (bounded, so that a
                # close stuck in the kernel cannot hang the driver; shielded, so that a stop
                # still waits for it).
                await asyncio.shield(asyncio.wait({protocol.lost}, timeout=2.0))
        if outcome == "stalled":
            self.counters["stalls"] += 1
            raise DeviceLost(
                f"skylight sensor on {self.port}: no valid sentence for "
                f"{self.stall_timeout_s:g} s; reopening the port"
            )
        self.counters["disconnects"] += 1
        # An unplugged device's node is usually gone too: that is the same event, reported now,
        # so "does not exist" while reconnecting goes to debug.
        self._reported(open_error_message(self.port, OSError(errno.ENOENT, "no such file")))
        raise DeviceLost(f"skylight sensor port {self.port} was lost ({outcome}); reconnecting")

    async def _read_until_trouble(self, protocol: _LineProtocol, opened_at: float) -> str:
        """Wait until the port is lost (returns its reason) or stalls (returns "stalled")."""
        while True:
            since = max(self._last_valid, opened_at)
            remaining = since + self.stall_timeout_s - self._monotonic()
            if remaining <= 0:
                return "stalled"
            done, _ = await asyncio.wait({protocol.lost}, timeout=remaining)
            if done:
                exc = protocol.lost.result()
                return str(exc) if exc is not None else "closed"


def _is_real(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
