"""The MAVLink link to the autopilot: a :class:`ReconnectingDevice` that reads the autopilot's
traffic into typed samples and carries our messages to it.

What comes out (callbacks, on the event loop):

* ``GPS_RAW_INT`` and ``GLOBAL_POSITION_INT`` -> ``on_gnss(GnssFix)`` (``source`` "autopilot" for
  the raw receiver, "autopilot_ekf" for the autopilot's fused position),
* ``SYSTEM_TIME`` -> ``on_time(UtcTime)`` (with the autopilot's boot clock in ``t_boot_s``),
* ``ATTITUDE`` -> ``on_attitude(AttitudeSample)`` (yaw wrapped to [0, 2*pi)),
* link up / lost -> ``on_link_change(bool)``.

Every sample's ``t_mono`` is the host's monotonic clock (s) at reception. Fields are checked before
use (:mod:`.decode`); a bad one drops its message, counted under its reason.

Who is believed. The autopilot is learnt from its first HEARTBEAT (component 1, a flight-controller
type) unless ``autopilot_system`` is configured; from then on only its system id and component 1
are used. On UDP the socket is also filtered by address (:mod:`.transport`): ``udpout`` accepts
only its configured peer, ``udpin`` only the address the autopilot's HEARTBEAT came from (until the
link is lost). With a signing key only correctly signed packets count, unless ``allow_unsigned``.
The link is *up* while any accepted, decoded autopilot message (HEARTBEAT, position, time,
attitude, TIMESYNC) arrived within ``link_timeout_s``: a HEARTBEAT alone is not special, and
telemetry that is still arriving keeps the link up through a late HEARTBEAT. Against a stranger
who forges the autopilot's address and ids only signing helps (docs/security.md, "MAVLink").

Work per tick is bounded. Datagrams are first classified from their headers (:func:`scan_headers`,
a few index operations): traffic the daemon does not use, or from other systems, is counted and
dropped without CRC checks or unpacking. Reading stops after ``read_budget_s`` per wake-up and
pauses for ``read_pause_s``; meanwhile the kernel drops what does not fit into the small receive
buffer. A flood therefore costs the event loop at most budget / (budget + pause) of its time, and
the fixed-rate output keeps its rate.

The transport is opened in a worker thread (:meth:`asyncio.loop.run_in_executor`): resolving a host
or opening a USB adapter may block. Reading uses ``loop.add_reader`` on the non-blocking socket or
port, so reception stays on the loop thread and shares pymavlink's parser with the sending side
without locks.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections import Counter, deque
from collections.abc import Callable
from typing import Any

from ..device import DeviceLost, DeviceState, DeviceUnavailable, ReconnectingDevice
from ..samples import AttitudeSample, GnssFix, UtcTime
from .config import MavlinkLinkConfig
from .decode import (
    BadValue,
    attitude_from_attitude,
    gnss_from_global_position_int,
    gnss_from_gps_raw_int,
    utc_from_system_time,
)
from .protocol import (
    AUTOPILOT_COMPONENT,
    DEFAULT_COMPONENT,
    MSG_ATTITUDE,
    MSG_GLOBAL_POSITION_INT,
    MSG_GPS_RAW_INT,
    MSG_HEARTBEAT,
    MSG_SYSTEM_TIME,
    NON_AUTOPILOT_TYPES,
    USED_MESSAGES,
    PacketHeader,
    mavlink,
    scan_headers,
)
from .ratelimit import RateLimitedLog
from .signing import configure_signing, load_signing_key
from .streams import IntervalRequests, StreamMonitor
from .timesync import TIMESYNC_PENDING, TimesyncEstimator, TimesyncMessage, timesync_targets
from .transport import NoPeer, Transport, make_transport

log = logging.getLogger("skynav.drivers.mavlink")

GnssCallback = Callable[[GnssFix], None]
TimeCallback = Callable[[UtcTime], None]
AttitudeCallback = Callable[[AttitudeSample], None]
LinkCallback = Callable[[bool], None]

TICK_S = 0.1  # housekeeping period of a session (link timeout, TIMESYNC, interval requests)
READ_CHUNK = 8  # datagrams fetched per read call (the budget is checked after each datagram)
MAX_ITEMS_PER_WAKE = 512
# Packets parsed (CRC, signature, unpacking: 20-60 us each) per datagram and per wake-up. A genuine
# autopilot sends one packet per datagram, or a few when its UDP writer coalesces; a datagram packed
# with dozens of used packets is a flood, and parsing all of them let one read call cost 12-65 ms.
MAX_PARSED_PER_DATAGRAM = 8
MAX_PARSED_PER_WAKE = 64
# Messages that carry a state (the newest replaces the older ones): of several in one datagram
# only the last is parsed, the others are counted as superseded. TIMESYNC and COMMAND_ACK are
# events (each answers something) and are all parsed, within MAX_PARSED_PER_DATAGRAM.
STATE_MESSAGES = frozenset({MSG_HEARTBEAT, MSG_SYSTEM_TIME, MSG_GPS_RAW_INT, MSG_ATTITUDE,
                            MSG_GLOBAL_POSITION_INT})

# The counters every link reports (stats()), grouped into the four classes of traffic.
FOREIGN = ("foreign_system", "foreign_component", "foreign_address", "before_autopilot")
BAD = ("bad_crc", "malformed", "signature_rejected", "bad_value", "unknown_message")
_COUNTERS = (
    "received", "used", "ignored_type", *FOREIGN, *BAD, "unsigned_accepted", "utc_unknown",
    "timesync_answered", "timesync_requests_sent", "timesync_responses", "interval_requests_sent",
    "interval_accepted", "interval_refused", "sent", "send_errors", "send_no_peer",
    "callback_errors", "link_losses", "transport_errors", "read_pauses", "datagrams",
    "superseded", "over_budget",
)


def _reset_parser(mav: Any) -> None:
    """Discard a partial packet from a pymavlink parser."""
    mav.buf = bytearray()
    mav.buf_index = 0
    mav.expected_length = mavlink.HEADER_LEN_V1 + 2
    mav.have_prefix_error = False


class _Writer:
    """The file pymavlink's encoder writes to: whatever transport is open now."""

    def __init__(self) -> None:
        self.transport: Transport | None = None

    def write(self, data: bytes) -> None:
        if self.transport is None:
            raise OSError("mavlink transport not open")
        self.transport.write(data)


class MavlinkLink(ReconnectingDevice):
    """A MAVLink 2 connection to one autopilot (see the module docstring).

    Build it from a :class:`MavlinkLinkConfig` (``MavlinkLink(config, on_gnss=...)``) or, as
    before, from keyword arguments (``MavlinkLink(url, source_system, ...)``; the names are the
    config's, with ``heartbeat_timeout_s`` for ``link_timeout_s``). Construction checks the
    settings and reads the signing key: :class:`LinkConfigError` or ``OSError``, one line.
    """

    def __init__(
        self,
        config: MavlinkLinkConfig | str,
        source_system: int | None = None,
        source_component: int = DEFAULT_COMPONENT,
        signing_key_path: str | None = None,
        allow_unsigned: bool = False,
        *,
        autopilot_system: int | None = None,
        heartbeat_timeout_s: float = 3.0,
        timesync_interval_s: float = 1.0,
        signing_link_id: int = 1,
        signing_initial_timestamp: int | None = None,
        stream_rates_hz: dict[int, float] | None = None,
        on_gnss: GnssCallback | None = None,
        on_time: TimeCallback | None = None,
        on_attitude: AttitudeCallback | None = None,
        on_link_change: LinkCallback | None = None,
        monotonic: Callable[[], float] = time.monotonic,
    ) -> None:
        if not isinstance(config, MavlinkLinkConfig):
            kwargs: dict[str, Any] = {}
            if stream_rates_hz is not None:
                kwargs["stream_rates_hz"] = stream_rates_hz
            config = MavlinkLinkConfig(
                url=config,
                source_system=source_system if source_system is not None else 1,
                source_component=source_component,
                signing_key_path=signing_key_path,
                allow_unsigned=allow_unsigned,
                autopilot_system=autopilot_system,
                link_timeout_s=heartbeat_timeout_s,
                timesync_interval_s=timesync_interval_s,
                signing_link_id=signing_link_id,
                signing_initial_timestamp=signing_initial_timestamp,
                **kwargs,
            )
        super().__init__("mavlink", monotonic=monotonic)
        self.config = config
        self.endpoint = config.endpoint
        self.url = config.url
        self.source_system = config.source_system
        self.source_component = config.source_component
        self.allow_unsigned = config.allow_unsigned
        self._signing_key = (load_signing_key(config.signing_key_path)
                             if config.signing_key_path else None)
        self.on_gnss = on_gnss
        self.on_time = on_time
        self.on_attitude = on_attitude
        self.on_link_change = on_link_change

        self._writer = _Writer()
        self._mav = mavlink.MAVLink(self._writer, srcSystem=config.source_system,
                                    srcComponent=config.source_component)
        self._mav.robust_parsing = True  # bad bytes come back as BAD_DATA records, not exceptions
        if self._signing_key is not None:
            configure_signing(self._mav, self._signing_key, link_id=config.signing_link_id,
                              allow_unsigned=config.allow_unsigned,
                              initial_timestamp=config.signing_initial_timestamp)

        self._transport: Transport | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._reader_fd: int | None = None
        self._paused = False
        self._t_budget_end = math.inf  # perf_counter() when this wake-up's read budget ends
        self._parse_left = MAX_PARSED_PER_WAKE
        self._backlog: list[tuple[bytes, object]] = []  # fetched, not yet handled (budget spent)
        self._pause_times: deque[float] = deque(maxlen=10)
        self._failure: str | None = None
        self._opened = asyncio.Event()

        self._autopilot_system: int | None = config.autopilot_system
        self._autopilot_known = False
        self._autopilot_info: tuple[int, int] | None = None
        self._last_autopilot_t = math.nan
        self._link_ok = False
        self._last_fix_type = 0
        self._timesync = TimesyncEstimator()
        self._pending_ts1: deque[int] = deque(maxlen=TIMESYNC_PENDING)
        self._next_timesync = 0.0
        self._intervals = IntervalRequests(dict(config.stream_rates_hz))
        self.streams = {
            MSG_ATTITUDE: StreamMonitor("attitude"),
            MSG_GLOBAL_POSITION_INT: StreamMonitor("global_position"),
            MSG_GPS_RAW_INT: StreamMonitor("gps_raw"),
            MSG_SYSTEM_TIME: StreamMonitor("system_time", min_timeout_s=3.0, max_timeout_s=10.0),
        }
        self.traffic: Counter[str] = Counter(dict.fromkeys(_COUNTERS, 0))
        self.bad_reasons: Counter[str] = Counter()
        self._warn = RateLimitedLog(log)

    # ------------------------------------------------------------------ the device session
    async def _session(self) -> None:
        loop = asyncio.get_running_loop()
        self._loop = loop
        transport = make_transport(self.endpoint)
        try:
            await loop.run_in_executor(None, transport.open)
        except OSError as exc:
            self.traffic["transport_errors"] += 1
            raise DeviceUnavailable(f"mavlink {self.url}: cannot open: {exc}") from None
        self._transport = transport
        self._writer.transport = transport
        self._failure = None
        _reset_parser(self._mav)
        self._backlog = []
        self._attach_reader()
        self._opened.set()
        log.info("mavlink %s: open", self.url)
        try:
            while True:
                await asyncio.sleep(TICK_S)
                if self._failure is not None:
                    raise DeviceLost(f"mavlink {self.url}: transport failed ({self._failure})")
                self._tick(self._monotonic())
        finally:
            self._detach_reader()
            self._opened.clear()
            self._writer.transport = None
            self._transport = None
            transport.close()
            self._set_link(False)

    def _attach_reader(self) -> None:
        if self._transport is None or self._loop is None:
            return
        fd = self._transport.fileno()
        self._loop.add_reader(fd, self._on_readable)
        self._reader_fd = fd

    def _detach_reader(self) -> None:
        if self._loop is not None and self._reader_fd is not None:
            self._loop.remove_reader(self._reader_fd)
        self._reader_fd = None

    async def close(self) -> None:
        """Stop the link (same as :meth:`stop`; kept for older callers)."""
        await self.stop()

    async def wait_connected(self, timeout: float = 2.0) -> bool:
        """Wait until the transport is open (the autopilot may still be silent)."""
        try:
            await asyncio.wait_for(self._opened.wait(), timeout)
        except TimeoutError:
            return False
        return True

    async def __aenter__(self) -> MavlinkLink:
        await self.start()
        await self.wait_connected()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    # ------------------------------------------------------------------ public state
    @property
    def mav(self) -> Any:
        """The pymavlink encoder (message constructors ``*_encode``); usable while closed."""
        return self._mav

    @property
    def connected(self) -> bool:
        """True while the transport (socket or serial port) is open."""
        return self._transport is not None

    @property
    def link_ok(self) -> bool:
        """True while accepted autopilot messages arrive within ``link_timeout_s``."""
        return self._link_ok

    @property
    def autopilot_system(self) -> int | None:
        """The autopilot's system id once learnt (or as configured)."""
        return self._autopilot_system

    @property
    def autopilot_info(self) -> tuple[int, int] | None:
        """(MAV_TYPE, MAV_AUTOPILOT) from the autopilot's last HEARTBEAT."""
        return self._autopilot_info

    @property
    def timesync_synchronised(self) -> bool:
        return self._timesync.synchronised

    @property
    def timesync_offset_ns(self) -> int | None:
        """Autopilot clock minus our monotonic clock (ns), None until synchronised."""
        return self._timesync.offset_ns

    def autopilot_time_us(self, t_mono: float) -> int | None:
        """Our monotonic time ``t_mono`` (s) in the autopilot's clock (us, its TIMESYNC time base),
        or None until TIMESYNC is synchronised."""
        offset = self._timesync.offset_ns
        if offset is None:
            return None
        return (round(t_mono * 1e9) + offset) // 1000

    def attitude_fresh(self, now: float) -> bool:
        """Whether ATTITUDE still arrives, judged against its own observed gaps
        (:class:`StreamMonitor`): a 4 Hz bursty stream is fresh, a stream silent for several of
        its typical gaps is not."""
        return self.streams[MSG_ATTITUDE].fresh(now)

    def stats(self) -> dict[str, int]:
        """Lifecycle counters, every traffic counter, and the four classes ``received``, ``used``,
        ``foreign`` (other systems, components, addresses), ``bad`` (corrupt, unsigned, out of
        range); ``bad_<reason>`` for each out-of-range reason seen."""
        out = super().stats()
        out.update({k: int(v) for k, v in self.traffic.items()})
        out["foreign"] = sum(int(self.traffic[k]) for k in FOREIGN)
        out["bad"] = sum(int(self.traffic[k]) for k in BAD)
        out["timesync_rejected"] = self._timesync.rejected
        out["interval_accepted"] = self._intervals.accepted
        out["interval_refused"] = self._intervals.refused
        out["peer_refused"] = self._transport.refused if self._transport is not None else 0
        for reason, n in self.bad_reasons.items():
            out[f"bad_{reason}"] = int(n)
        for stream in self.streams.values():
            out[f"{stream.name}_losses"] = stream.losses
        return out

    # ------------------------------------------------------------------ sending
    def send(self, msg: Any) -> bool:
        """Encode (sign, if configured) and write one message; never blocks. False when it could
        not be sent (no transport, no peer yet, buffer full, device gone)."""
        if self._transport is None:
            self.traffic["send_errors"] += 1
            return False
        try:
            self._mav.send(msg)
        except NoPeer:
            self.traffic["send_no_peer"] += 1
            return False
        except PermissionError as exc:
            # EPERM on a UDP send is a packet filter saying no, under systemd the unit's
            # IPAddressAllow= list: say so once (then every 10 s), not a generic send error
            self.traffic["send_errors"] += 1
            self._warn.warn("eperm", "mavlink %s: sending is not permitted (%s): a packet filter "
                            "refuses the peer; under systemd add it to the unit's IPAddressAllow= "
                            "(`skynav unit-dropin` writes the list from the configuration)",
                            self.url, exc)
            return False
        except OSError as exc:
            self.traffic["send_errors"] += 1
            log.debug("mavlink send failed: %s", exc)
            return False
        self.traffic["sent"] += 1
        return True

    def request_timesync(self) -> bool:
        """Send a TIMESYNC request (ts1 = our monotonic time, ns) to the autopilot (or
        broadcast)."""
        ts1 = time.monotonic_ns()
        target = self._autopilot_system if self._autopilot_known else 0
        component = AUTOPILOT_COMPONENT if target else 0
        self._pending_ts1.append(ts1)
        ok = self.send(TimesyncMessage(0, ts1, target or 0, component))
        if ok:
            self.traffic["timesync_requests_sent"] += 1
        return ok

    def request_message_interval(self, msgid: int, rate_hz: float) -> bool:
        """MAV_CMD_SET_MESSAGE_INTERVAL: ask the autopilot to stream ``msgid`` at ``rate_hz``."""
        if not self._autopilot_known:
            return False
        interval_us = round(1e6 / rate_hz) if rate_hz > 0 else -1
        msg = self._mav.command_long_encode(
            self._autopilot_system, AUTOPILOT_COMPONENT, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
            float(msgid), float(interval_us), 0, 0, 0, 0, 0,
        )
        ok = self.send(msg)
        if ok:
            self.traffic["interval_requests_sent"] += 1
        return ok

    # ------------------------------------------------------------------ periodic work
    def _tick(self, now: float) -> None:
        self.check_link(now)
        for stream in self.streams.values():
            stream.fresh(now)  # counts losses when they happen
        if not (self._autopilot_known and self._link_ok):
            return
        if self.config.timesync_interval_s > 0 and now >= self._next_timesync:
            self.request_timesync()
            self._next_timesync = now + self.config.timesync_interval_s
        rates = {m: s.rate_hz(now) for m, s in self.streams.items()}
        for req in self._intervals.due(now, rates):
            self.request_message_interval(req.msgid, req.rate_hz)

    def check_link(self, now: float) -> bool:
        """Re-evaluate ``link_ok`` at monotonic time ``now`` (s); returns it."""
        last = self._last_autopilot_t
        ok = math.isfinite(last) and now - last <= self.config.link_timeout_s
        if self._link_ok and not ok:
            self._set_link(False)
            self._fault(DeviceState.LOST, f"mavlink {self.url}: no autopilot traffic for "
                        f"{self.config.link_timeout_s:.1f} s")
            self._unlock_peer()
        return self._link_ok

    def _set_link(self, ok: bool) -> None:
        if ok == self._link_ok:
            return
        self._link_ok = ok
        if not ok:
            self.traffic["link_losses"] += 1
        # The device lifecycle logs a change once: a loss with its reason, a recovery as "working
        # again". Only the first contact is this line's to say (and a stop is no loss to report).
        first_contact = ok and self._logged_error is None
        log.log(logging.INFO if first_contact else logging.DEBUG, "autopilot link %s",
                "up" if ok else "lost")
        if self.on_link_change is not None:
            self._call(self.on_link_change, ok)

    def _seen_autopilot(self, t: float) -> None:
        self._last_autopilot_t = t
        if not self._link_ok:
            self._set_link(True)
            self._mark_ok()
            # (Re)connected: an autopilot that rebooted forgot our stream rates and its clock.
            self._timesync.reset()
            self._pending_ts1.clear()
            self._next_timesync = t
            self._intervals.restart(t)

    def _unlock_peer(self) -> None:
        """``udpin``: the autopilot went silent; listen to any address again so that a restarted
        autopilot (perhaps on another port) is heard."""
        tr = self._transport
        if tr is None or not hasattr(tr, "unlock") or not tr.locked or \
                self.endpoint.kind != "udpin":
            return
        self._detach_reader()
        try:
            tr.unlock()
        except OSError as exc:
            self._failure = str(exc)
            return
        if not self._paused:
            self._attach_reader()

    # ------------------------------------------------------------------ receiving
    def _on_readable(self) -> None:
        """Drain the transport within the read budget (called by the loop when readable). The
        budget (time and packets parsed) is checked after every datagram and inside every
        datagram (:meth:`_on_datagram`); datagrams already fetched when it runs out wait in
        ``_backlog`` (at most ``READ_CHUNK`` - 1) for the next turn."""
        tr = self._transport
        if tr is None:
            return
        self._t_budget_end = time.perf_counter() + self.config.read_budget_s
        self._parse_left = MAX_PARSED_PER_WAKE
        n = 0
        while True:
            from_backlog = bool(self._backlog)
            if from_backlog:
                items, self._backlog = self._backlog, []
            else:
                try:
                    items = tr.read(READ_CHUNK)
                except OSError as exc:
                    self._transport_failed(exc)
                    return
                if not items:
                    return
            t = self._monotonic()
            for k, (data, addr) in enumerate(items):
                if tr.stream:
                    self._on_bytes(data, t)
                else:
                    self._on_datagram(data, addr, t)
                if not tr.stream and self._budget_spent() and k + 1 < len(items):
                    self._backlog = items[k + 1:]
                    self._pause_reading()
                    return
            if len(items) < READ_CHUNK and not tr.stream and not from_backlog:
                return  # drained
            n += len(items)
            if n >= MAX_ITEMS_PER_WAKE or self._budget_spent():
                break
        self._pause_reading()

    def _budget_spent(self) -> bool:
        return self._parse_left <= 0 or time.perf_counter() >= self._t_budget_end

    def _pause_reading(self) -> None:
        """Budget spent with data still waiting: stop reading for ``read_pause_s``."""
        if self._loop is None or self._paused:
            return
        self.traffic["read_pauses"] += 1
        self._detach_reader()
        self._paused = True
        self._loop.call_later(self.config.read_pause_s, self._resume_reading)
        now = self._monotonic()
        self._pause_times.append(now)
        if len(self._pause_times) == self._pause_times.maxlen and now - self._pause_times[0] < 1.0:
            self._warn.warn("flood", "mavlink %s: more traffic than the read budget; reading is "
                            "paused in turns and the excess dropped", self.url)

    def _resume_reading(self) -> None:
        self._paused = False
        if self._transport is not None and self._reader_fd is None:
            self._attach_reader()
            if self._backlog:  # fetched before the pause: not waiting in the socket any more
                self._on_readable()

    def _transport_failed(self, exc: BaseException) -> None:
        """The device went away (unplugged adapter, closed socket): the session ends and the base
        reopens it with backoff. Without this a dead descriptor would stay readable forever."""
        self.traffic["transport_errors"] += 1
        self._detach_reader()
        self._failure = str(exc) or type(exc).__name__

    def _on_bytes(self, data: bytes, t: float) -> None:
        """Serial: a byte stream; packets may span reads."""
        for msg in self._mav.parse_buffer(data) or []:
            self._dispatch(msg, t, None)

    def _on_datagram(self, data: bytes, addr: object, t: float) -> None:
        """UDP: one datagram holds whole packets. Classify them from their headers first; parse
        only datagrams that carry something the daemon uses."""
        self.traffic["datagrams"] += 1
        headers = scan_headers(data)
        if headers is None:
            self.traffic["malformed"] += 1
            return
        tr = self._transport
        if tr is not None and tr.locked and tr.peer is not None and addr != tr.peer:
            self._count(headers, "foreign_address")  # defensive: a connected socket filters
            return
        if len(headers) == 1:
            if self._wanted(headers[0]):
                self._parse_packets(data, t, addr)
            else:
                self._count_unwanted(headers[0])
            return
        wanted = self._wanted_of(headers)
        if not wanted:
            for h in headers:
                self._count_unwanted(h)
            return
        # Packed: parse each used packet on its own, the newest of each state message only, at
        # most MAX_PARSED_PER_DATAGRAM, and stop when the wake-up's budget is spent.
        if len(wanted) < len(headers):
            chosen = set(wanted)
            for i, h in enumerate(headers):
                if i not in chosen:
                    self._count_unwanted(h)
        newest = {headers[i].msgid: i for i in wanted if headers[i].msgid in STATE_MESSAGES}
        picks = [i for i in wanted
                 if headers[i].msgid not in STATE_MESSAGES or newest[headers[i].msgid] == i]
        self.traffic["received"] += len(wanted) - len(picks)
        self.traffic["superseded"] += len(wanted) - len(picks)
        for k, i in enumerate(picks):
            if k >= MAX_PARSED_PER_DATAGRAM or self._budget_spent():
                self.traffic["received"] += len(picks) - k
                self.traffic["over_budget"] += len(picks) - k
                return
            h = headers[i]
            self._parse_packets(data[h.offset:h.offset + h.size], t, addr)

    def _parse_packets(self, data: bytes, t: float, addr: object) -> None:
        """Parse whole packets with pymavlink and dispatch them (one unit of the parse budget
        per packet)."""
        messages = self._mav.parse_buffer(data) or []
        self._parse_left -= max(1, len(messages))
        if self._mav.buf_len() > 0:  # bytes left over: a broken packet; do not let it eat the next
            self.traffic["malformed"] += 1
            _reset_parser(self._mav)
        for msg in messages:
            self._dispatch(msg, t, addr)

    def _wanted_of(self, headers: list[PacketHeader]) -> list[int]:
        """Indices of the packets the daemon uses (:meth:`_wanted`, without a call per packet)."""
        if not self._autopilot_known:
            return [i for i, h in enumerate(headers) if self._wanted(h)]
        system = self._autopilot_system
        return [i for i, h in enumerate(headers) if h.component == AUTOPILOT_COMPONENT
                and h.system == system and h.msgid in USED_MESSAGES]

    def _wanted(self, h: PacketHeader) -> bool:
        if h.component != AUTOPILOT_COMPONENT:
            return False
        if not self._autopilot_known:  # nothing but a HEARTBEAT introduces the autopilot
            return h.msgid == MSG_HEARTBEAT and self._autopilot_system in (None, h.system)
        return h.msgid in USED_MESSAGES and h.system == self._autopilot_system

    def _count_unwanted(self, h: PacketHeader) -> None:
        self.traffic["received"] += 1
        if not self._autopilot_known:
            self.traffic["before_autopilot"] += 1
        elif h.system != self._autopilot_system:
            self.traffic["foreign_system"] += 1
        elif h.component != AUTOPILOT_COMPONENT:
            self.traffic["foreign_component"] += 1
        else:
            self.traffic["ignored_type"] += 1

    def _count(self, headers: list[PacketHeader], key: str) -> None:
        self.traffic["received"] += len(headers)
        self.traffic[key] += len(headers)

    def _dispatch(self, msg: Any, t: float, addr: object) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            reason = str(getattr(msg, "reason", ""))
            if "signature" in reason:
                self.traffic["signature_rejected"] += 1
                self._warn.warn("signature", "mavlink %s: packet with a missing or wrong "
                                "signature refused", self.url)
            elif "CRC" in reason:
                self.traffic["bad_crc"] += 1
            else:
                self.traffic["malformed"] += 1
            return
        self.traffic["received"] += 1
        if mtype.startswith("UNKNOWN_"):
            self.traffic["unknown_message"] += 1
            return
        if self._signing_key is not None and not msg.get_signed():
            self.traffic["unsigned_accepted"] += 1
        system, component = msg.get_srcSystem(), msg.get_srcComponent()
        if mtype == "HEARTBEAT" and self._autopilot_heartbeat(msg, system, component, t, addr):
            return
        if not self._autopilot_known:
            self.traffic["before_autopilot"] += 1
            return
        if system != self._autopilot_system:
            self.traffic["foreign_system"] += 1
            return
        if component != AUTOPILOT_COMPONENT:
            self.traffic["foreign_component"] += 1
            return
        handler = self._handlers.get(mtype)
        if handler is None:
            self.traffic["ignored_type"] += 1
            return
        try:
            handler(self, msg, t)
        except BadValue as exc:
            self.traffic["bad_value"] += 1
            self.bad_reasons[exc.reason] += 1
            self._warn.warn(f"bad:{exc.reason}", "mavlink: %s; message dropped", exc)
            return
        self._seen_autopilot(t)

    def _autopilot_heartbeat(self, msg: Any, system: int, component: int, t: float,
                             addr: object) -> bool:
        """Handle a HEARTBEAT that comes from the autopilot; False to let the caller classify it."""
        if (
            component != AUTOPILOT_COMPONENT
            or msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID
            or msg.type in NON_AUTOPILOT_TYPES
        ):
            return False
        if not self._autopilot_known:
            if self._autopilot_system is not None and system != self._autopilot_system:
                return False
            self._autopilot_system = system
            self._autopilot_known = True
            log.info("autopilot found: system %d (type %d, autopilot %d)", system, msg.type,
                     msg.autopilot)
        if system != self._autopilot_system:
            return False
        tr = self._transport
        if tr is not None and not tr.locked and addr is not None and hasattr(tr, "lock"):
            try:
                tr.lock(addr)  # udpin: from now on the kernel passes only the autopilot
                log.info("mavlink %s: accepting only %s", self.url, addr)
            except OSError as exc:
                self._warn.warn("lock", "mavlink %s: cannot filter by %s: %s", self.url, addr, exc)
        self.traffic["used"] += 1
        info = (int(msg.type), int(msg.autopilot))
        if self._autopilot_info is not None and info != self._autopilot_info:
            self._warn.warn("ap_type", "autopilot system %d now reports type %d, autopilot %d "
                            "(was %d, %d)", system, *info, *self._autopilot_info)
        self._autopilot_info = info
        self._seen_autopilot(t)
        return True

    def _call(self, callback: Callable[[Any], None], arg: Any) -> None:
        try:
            callback(arg)
        except Exception:  # a faulty consumer must not stop reception
            self.traffic["callback_errors"] += 1
            log.exception("mavlink callback failed")

    # ------------------------------------------------------------------ message handlers
    def _on_gps_raw_int(self, msg: Any, t: float) -> None:
        fix = gnss_from_gps_raw_int(msg, t)
        self._last_fix_type = fix.fix_type
        self._emit_gnss(fix, MSG_GPS_RAW_INT, t)

    def _on_global_position_int(self, msg: Any, t: float) -> None:
        fix = gnss_from_global_position_int(msg, t, self._last_fix_type)
        self._emit_gnss(fix, MSG_GLOBAL_POSITION_INT, t)

    def _emit_gnss(self, fix: GnssFix, msgid: int, t: float) -> None:
        self.traffic["used"] += 1
        self.streams[msgid].arrived(t)
        if self.on_gnss is not None:
            self._call(self.on_gnss, fix)

    def _on_system_time(self, msg: Any, t: float) -> None:
        sample = utc_from_system_time(msg, t)
        self.streams[MSG_SYSTEM_TIME].arrived(t)
        if sample is None:
            self.traffic["utc_unknown"] += 1
            return
        self.traffic["used"] += 1
        if self.on_time is not None:
            self._call(self.on_time, sample)

    def _on_attitude(self, msg: Any, t: float) -> None:
        sample = attitude_from_attitude(msg, t)
        self.traffic["used"] += 1
        self.streams[MSG_ATTITUDE].arrived(t)
        if self.on_attitude is not None:
            self._call(self.on_attitude, sample)

    def _on_command_ack(self, msg: Any, t: float) -> None:
        if msg.command != mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            self.traffic["ignored_type"] += 1
            return
        self.traffic["used"] += 1
        if msg.result == mavlink.MAV_RESULT_ACCEPTED:
            self._intervals.accepted += 1
        else:
            self._intervals.refused += 1
            self._warn.warn("interval", "autopilot refused a message-rate request (MAV_RESULT "
                            "%d); its configured stream rates stay in force", msg.result)

    def _on_timesync(self, msg: Any, t: float) -> None:
        system, component = msg.get_srcSystem(), msg.get_srcComponent()
        if msg.tc1 == 0:
            # A request: answer at once with our clock, echoing theirs.
            self.traffic["used"] += 1
            if self.send(TimesyncMessage(time.monotonic_ns(), msg.ts1, system, component)):
                self.traffic["timesync_answered"] += 1
            return
        target = timesync_targets(msg)
        if target not in ((self.source_system, self.source_component), (0, 0)):
            self.traffic["foreign_component"] += 1  # an answer meant for another component
            return
        if msg.ts1 not in self._pending_ts1:
            self.traffic["ignored_type"] += 1  # not one of our requests (or a late duplicate)
            return
        self._pending_ts1.remove(msg.ts1)
        self.traffic["used"] += 1
        self.traffic["timesync_responses"] += 1
        self._timesync.add(msg.ts1, msg.tc1, time.monotonic_ns())

    _handlers: dict[str, Callable[[MavlinkLink, Any, float], None]] = {
        "GPS_RAW_INT": _on_gps_raw_int,
        "GLOBAL_POSITION_INT": _on_global_position_int,
        "SYSTEM_TIME": _on_system_time,
        "ATTITUDE": _on_attitude,
        "TIMESYNC": _on_timesync,
        "COMMAND_ACK": _on_command_ack,
    }
