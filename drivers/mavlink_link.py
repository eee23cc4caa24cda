"""The MAVLink link to the autopilot: transport, inbound decoding and clock synchronisation.

The link owns one pymavlink connection (UDP or serial) and turns the autopilot's traffic into typed,
timestamped samples:

* ``GPS_RAW_INT`` and ``GLOBAL_POSITION_INT`` -> :class:`GnssFix` (``source`` "autopilot" for the
  raw receiver, "autopilot_ekf" for the autopilot's fused position),
* ``SYSTEM_TIME`` -> :class:`UtcTime` (a ``time_unix_usec`` of 0 means "unknown" and yields
  nothing),
* ``ATTITUDE`` -> :class:`AttitudeSample` (``source`` "autopilot"; yaw wrapped to [0, 2*pi)),
* ``HEARTBEAT`` of the autopilot -> its system id is learnt and link loss detected (``link_ok``),
* ``TIMESYNC`` requests are answered; answers to our own requests estimate the autopilot's clock
  offset (:meth:`MavlinkLink.autopilot_time_us`).

Every sample's ``t_mono`` is ``time.monotonic()`` (seconds) at reception. Malformed bytes, bad-CRC
packets, rejected signatures, and messages from other systems or foreign components are dropped and
counted in :attr:`MavlinkLink.stats`; nothing in the stream can raise out of the receive path.

Transport: pymavlink is blocking by design, but its UDP sockets are non-blocking and its serial
port is opened with ``timeout=0``, so the link registers the connection's file descriptor with
``loop.add_reader`` and drains whatever is ready on each wake-up. That keeps reception on the event
loop thread without a worker thread or polling latency; a thread executor would need locking around
pymavlink's parser state, which is shared with the sending side. Only when a connection exposes no
file descriptor does the link fall back to polling every ``POLL_INTERVAL_S``.

``MAVLINK20=1`` is set before pymavlink is imported: pymavlink chooses its wire protocol and dialect
module once, at import, from that variable, and ODOMETRY (id 331), message extensions and signing
exist only in MAVLink 2. ``setdefault`` keeps an explicit choice made by the caller's environment.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import hmac
import logging
import math
import os
import struct
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402  (must follow the MAVLINK20 choice above)

from .samples import AttitudeSample, GnssFix, UtcTime  # noqa: E402

log = logging.getLogger(__name__)

mavlink = mavutil.mavlink

TAU = 2.0 * math.pi
AUTOPILOT_COMPONENT = mavlink.MAV_COMP_ID_AUTOPILOT1
# MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY: the component id autopilots expect of a source of external
# vision estimates; fixed by the design.
DEFAULT_COMPONENT = mavlink.MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY
POLL_INTERVAL_S = 0.005
MAX_MESSAGES_PER_WAKE = 256  # then yield to the loop so a flood cannot starve other tasks
UINT16_UNKNOWN = 0xFFFF
# Below this ground speed a course from the EKF velocity is dominated by noise (m/s).
MIN_COURSE_SPEED_MPS = 0.3
# TIMESYNC: how many of our requests may be outstanding, how many answers are kept, how many are
# needed before the offset is trusted, and the longest round trip accepted (seconds).
TIMESYNC_PENDING = 32
TIMESYNC_WINDOW = 16
TIMESYNC_MIN_SAMPLES = 3
TIMESYNC_MAX_RTT_S = 0.2
SIGNING_KEY_BYTES = 32
# Reopening a lost device: first retry after RECONNECT_MIN_S, doubling up to RECONNECT_MAX_S.
RECONNECT_MIN_S = 0.5
RECONNECT_MAX_S = 10.0

# Heartbeats of these vehicle types never come from a flight controller.
_NON_AUTOPILOT_TYPES = frozenset(
    {
        mavlink.MAV_TYPE_GCS,
        mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
        mavlink.MAV_TYPE_GIMBAL,
        mavlink.MAV_TYPE_ADSB,
        mavlink.MAV_TYPE_CAMERA,
    }
)


class LinkConfigError(ValueError):
    """A link setting (URL, signing key) is invalid; the message names the setting."""


def to_mavutil_device(url: str) -> tuple[str, dict[str, Any]]:
    """Map a skynav link URL to a pymavlink device string and keyword arguments.

    ``udpin:HOST:PORT`` (listen), ``udpout:HOST:PORT`` (send to), ``serial:DEVICE:BAUD`` (for
    example ``serial:/dev/ttyAMA0:921600``). Raises :class:`LinkConfigError` for anything else.
    """
    scheme, sep, rest = url.partition(":")
    if not sep or not rest:
        raise LinkConfigError(f"mavlink url {url!r}: expected udpin:, udpout: or serial:")
    if scheme in ("udpin", "udpout"):
        host, _, port = rest.rpartition(":")
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise LinkConfigError(f"mavlink url {url!r}: expected {scheme}:HOST:PORT")
        return f"{scheme}:{host}:{int(port)}", {}
    if scheme == "serial":
        device, _, baud = rest.rpartition(":")
        if not device or not baud.isdigit() or int(baud) <= 0:
            raise LinkConfigError(f"mavlink url {url!r}: expected serial:DEVICE:BAUD")
        return device, {"baud": int(baud)}
    raise LinkConfigError(f"mavlink url {url!r}: unknown scheme {scheme!r}")


def load_signing_key(path: str | os.PathLike[str]) -> bytes:
    """Read a MAVLink 2 signing key: exactly 32 raw bytes, or 64 hexadecimal characters (surrounding
    whitespace, such as a trailing newline, is ignored)."""
    data = Path(path).read_bytes()
    if len(data) == SIGNING_KEY_BYTES:
        return data
    text = data.strip()
    if len(text) == 2 * SIGNING_KEY_BYTES:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    raise LinkConfigError(
        f"signing key {str(path)!r}: expected 32 raw bytes or 64 hex characters, "
        f"got {len(data)} bytes"
    )


def _wrap_2pi(angle: float) -> float:
    """Wrap an angle (radians) to [0, 2*pi); ``%`` alone can return 2*pi for tiny negatives."""
    r = angle % TAU
    return 0.0 if r >= TAU else r


class _TimesyncMessage(mavlink.MAVLink_timesync_message):  # type: ignore[name-defined]
    """TIMESYNC with the target_system / target_component extension fields.

    The dialect bundled with pymavlink predates those fields, yet the protocol asks a responder to
    address its answer to the requester; older decoders simply ignore the two extra bytes.
    """

    def __init__(self, tc1: int, ts1: int, target_system: int, target_component: int) -> None:
        super().__init__(tc1, ts1)
        self.target_system = target_system
        self.target_component = target_component

    def pack(self, mav: Any, force_mavlink1: bool = False) -> bytes:
        payload = struct.pack(
            "<qqBB", self.tc1, self.ts1, self.target_system, self.target_component
        )
        return self._pack(mav, self.crc_extra, payload, force_mavlink1=force_mavlink1)


def _timesync_targets(msg: Any) -> tuple[int, int]:
    """target_system, target_component of a received TIMESYNC, read from its raw bytes (0, 0 when
    the sender used the old two-field layout or MAVLink 2 trimmed trailing zeros)."""
    buf = msg.get_msgbuf()
    header = 10 if buf[0] == mavlink.PROTOCOL_MARKER_V2 else 6
    payload = bytes(buf[header : header + buf[1]])
    ts = payload[16] if len(payload) > 16 else 0
    tc = payload[17] if len(payload) > 17 else 0
    return ts, tc


def _check_signature(mav: Any, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
    """MAVLink 2 signature check that verifies the signature *before* it trusts the timestamp.

    pymavlink's own check records a packet's timestamp for its stream before comparing signatures,
    so one forged packet with a far-future timestamp would make every genuine packet of that stream
    "old" and block the link. Here only an authentic packet can move a stream's timestamp. The rules
    are the protocol's: a stream's timestamps must increase; a new stream may be at most one minute
    (6e6 units of 10 us) behind our own timestamp.
    """
    signing = mav.signing
    digest = hashlib.sha256(signing.secret_key + bytes(msgbuf[:-6])).digest()[:6]
    if not hmac.compare_digest(digest, bytes(msgbuf[-6:])):
        return False
    tlow, thigh = struct.unpack("<IH", bytes(msgbuf[-12:-6]))
    timestamp = tlow + (thigh << 32)
    stream = (msgbuf[-13], src_system, src_component)
    last = signing.stream_timestamps.get(stream)
    if last is not None and timestamp <= last:
        return False  # replayed or reordered
    if last is None and timestamp + 6_000_000 < signing.timestamp:
        return False  # a "new" stream from too far in the past
    signing.stream_timestamps[stream] = timestamp
    signing.timestamp = max(signing.timestamp, timestamp)
    return True


def _reset_parser(mav: Any) -> None:
    """Discard a partial packet from a pymavlink parser."""
    mav.buf = bytearray()
    mav.buf_index = 0
    mav.expected_length = mavlink.HEADER_LEN_V1 + 2
    mav.have_prefix_error = False


class TimesyncEstimator:
    """Offset of a remote clock from ours, from TIMESYNC round trips.

    Each answer gives ``offset = tc1 - (ts1 + t_rx) / 2`` (ns, remote minus local), exact when the
    two legs of the round trip take equally long. The estimate is the offset of the answer with the
    shortest round trip among the last ``window``: queueing delay only ever lengthens a round trip,
    so the shortest one is the least asymmetric.
    """

    def __init__(
        self,
        window: int = TIMESYNC_WINDOW,
        min_samples: int = TIMESYNC_MIN_SAMPLES,
        max_rtt_ns: int = int(TIMESYNC_MAX_RTT_S * 1e9),
    ) -> None:
        self._samples: deque[tuple[int, int]] = deque(maxlen=window)  # (rtt_ns, offset_ns)
        self._min_samples = min_samples
        self._max_rtt_ns = max_rtt_ns
        self.rejected = 0

    def add(self, ts1_ns: int, tc1_ns: int, t_rx_ns: int) -> bool:
        """Add one answer (our send time, remote time, our receive time; ns). False if rejected."""
        rtt = t_rx_ns - ts1_ns
        if rtt < 0 or rtt > self._max_rtt_ns:
            self.rejected += 1
            return False
        # Integer arithmetic: the clocks are ~1e18 ns, beyond float64's exact range.
        self._samples.append((rtt, tc1_ns - (ts1_ns + t_rx_ns) // 2))
        return True

    @property
    def synchronised(self) -> bool:
        return len(self._samples) >= self._min_samples

    @property
    def offset_ns(self) -> int | None:
        """Remote minus local clock (ns), or None until synchronised."""
        if not self.synchronised:
            return None
        return min(self._samples)[1]

    @property
    def rtt_ns(self) -> int | None:
        """Shortest round trip in the window (ns), or None until synchronised."""
        return min(self._samples)[0] if self.synchronised else None


GnssCallback = Callable[[GnssFix], None]
TimeCallback = Callable[[UtcTime], None]
AttitudeCallback = Callable[[AttitudeSample], None]
LinkCallback = Callable[[bool], None]


class MavlinkLink:
    """A MAVLink 2 connection to one autopilot, read on the asyncio loop.

    Parameters
    ----------
    url : ``udpin:HOST:PORT``, ``udpout:HOST:PORT`` or ``serial:DEVICE:BAUD``.
    source_system : our system id; by convention the autopilot's own system id.
    source_component : our component id (197 by the design).
    signing_key_path : file with the 32-byte MAVLink 2 signing key (raw, or 64 hex characters);
        None disables signing. With a key every outgoing packet is signed.
    allow_unsigned : with a key, whether unsigned (or wrongly signed) incoming packets are still
        accepted; rejected ones are counted in ``stats["signature_rejected"]``.
    autopilot_system : accept only this autopilot system id; None learns it from the first
        autopilot HEARTBEAT.
    heartbeat_timeout_s : the link is lost when no autopilot HEARTBEAT arrived for this long (s).
    timesync_interval_s : period of our TIMESYNC requests once the autopilot is known (s);
        0 disables them.
    signing_link_id : MAVLink 2 signing link id (0..255).
    signing_initial_timestamp : signing timestamp to start from (10 us units since 2015-01-01 UTC);
        None derives it from the wall clock, which the receiver requires to never go backwards.
    on_gnss, on_time, on_attitude : sample callbacks, called on the loop thread.
    on_link_change : called with the new ``link_ok`` on every change.
    """

    def __init__(
        self,
        url: str,
        source_system: int,
        source_component: int = DEFAULT_COMPONENT,
        signing_key_path: str | None = None,
        allow_unsigned: bool = True,
        *,
        autopilot_system: int | None = None,
        heartbeat_timeout_s: float = 3.0,
        timesync_interval_s: float = 1.0,
        signing_link_id: int = 1,
        signing_initial_timestamp: int | None = None,
        on_gnss: GnssCallback | None = None,
        on_time: TimeCallback | None = None,
        on_attitude: AttitudeCallback | None = None,
        on_link_change: LinkCallback | None = None,
    ) -> None:
        self._device, self._device_kwargs = to_mavutil_device(url)
        ids = (("source_system", source_system), ("source_component", source_component))
        for name, value in ids:
            if not 1 <= value <= 255:
                raise LinkConfigError(f"{name} = {value!r}: expected 1..255")
        if not 0 <= signing_link_id <= 255:
            raise LinkConfigError(f"signing_link_id = {signing_link_id!r}: expected 0..255")
        if heartbeat_timeout_s <= 0:
            raise LinkConfigError(f"heartbeat_timeout_s = {heartbeat_timeout_s!r}: expected > 0")
        self.url = url
        self.source_system = source_system
        self.source_component = source_component
        self._signing_key = load_signing_key(signing_key_path) if signing_key_path else None
        self.allow_unsigned = allow_unsigned
        self._signing_link_id = signing_link_id
        self._signing_initial_timestamp = signing_initial_timestamp
        self._expected_autopilot = autopilot_system
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self.timesync_interval_s = timesync_interval_s
        self.on_gnss = on_gnss
        self.on_time = on_time
        self.on_attitude = on_attitude
        self.on_link_change = on_link_change

        self._conn: Any = None
        self._detached_mav = mavlink.MAVLink(
            None, srcSystem=source_system, srcComponent=source_component
        )
        self._signing_timestamp_seen: int | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._reader_fd: int | None = None
        self._poll_task: asyncio.Task[None] | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._autopilot_system: int | None = autopilot_system
        self._autopilot_info: tuple[int, int] | None = None  # (MAV_TYPE, MAV_AUTOPILOT)
        self._last_heartbeat: float | None = None
        self._link_ok = False
        self._last_fix_type = 0
        self._timesync = TimesyncEstimator()
        self._pending_ts1: deque[int] = deque(maxlen=TIMESYNC_PENDING)
        self._stats: dict[str, int] = dict.fromkeys(
            (
                "received", "used", "bad_crc", "malformed", "signature_rejected",
                "unsigned_accepted", "unknown_message", "foreign_system", "foreign_component",
                "before_heartbeat", "ignored_type", "utc_unknown", "timesync_answered",
                "timesync_requests_sent", "timesync_responses", "timesync_rejected", "sent",
                "send_errors", "callback_errors", "link_losses", "transport_errors",
            ),
            0,
        )

    # ------------------------------------------------------------------ lifecycle

    def open(self) -> None:
        """Open the connection (idempotent). Called by :meth:`start`; usable without a loop.
        Raises OSError when the device cannot be opened."""
        if self._conn is not None:
            return
        conn = mavutil.mavlink_connection(
            self._device,
            source_system=self.source_system,
            source_component=self.source_component,
            **self._device_kwargs,
        )
        # Bad bytes must come back as BAD_DATA records (counted), never as exceptions.
        conn.mav.robust_parsing = True
        if self._signing_key is not None:
            allow = (lambda _mav, _msgid: True) if self.allow_unsigned else None
            initial = self._signing_initial_timestamp
            if self._signing_timestamp_seen is not None:
                # Reopened: the receiver rejects signing timestamps that go backwards.
                initial = max(initial or 0, self._signing_timestamp_seen + 1)
            conn.setup_signing(
                self._signing_key,
                sign_outgoing=True,
                allow_unsigned_callback=allow,
                initial_timestamp=initial,
                link_id=self._signing_link_id,
            )
            mav = conn.mav
            mav.check_signature = lambda buf, sys_id, comp_id: _check_signature(
                mav, buf, sys_id, comp_id
            )
        self._conn = conn

    async def start(self) -> None:
        """Open the connection and start receiving on the running loop. A device that cannot be
        opened yet (a serial adapter not plugged in) is retried in the background with backoff."""
        self._loop = asyncio.get_running_loop()
        try:
            self._attach()
        except OSError as exc:
            self._stats["transport_errors"] += 1
            log.warning("mavlink %s: cannot open (%s); retrying", self.url, exc)
        self._tasks.append(asyncio.create_task(self._supervise(), name="mavlink-supervise"))

    def _attach(self) -> None:
        self.open()
        fd = getattr(self._conn, "fd", None)
        if fd is not None and self._loop is not None:
            self._loop.add_reader(fd, self._on_readable)
            self._reader_fd = fd
        elif self._loop is not None:
            self._poll_task = asyncio.create_task(self._poll(), name="mavlink-poll")

    def _detach(self) -> None:
        if self._loop is not None and self._reader_fd is not None:
            self._loop.remove_reader(self._reader_fd)
        self._reader_fd = None
        if self._poll_task is not None:
            self._poll_task.cancel()
            self._poll_task = None
        if self._conn is not None:
            if self._signing_key is not None:
                self._signing_timestamp_seen = self._conn.mav.signing.timestamp
            with contextlib.suppress(OSError):
                self._conn.close()
            self._conn = None

    def _transport_failed(self, exc: BaseException) -> None:
        """The device went away (unplugged adapter, closed socket): drop it; the supervisor
        reopens it with backoff. Without this a dead descriptor would stay readable forever."""
        self._stats["transport_errors"] += 1
        log.warning("mavlink %s: transport failed (%s); reconnecting", self.url, exc)
        self._detach()

    async def close(self) -> None:
        """Stop receiving and close the connection (idempotent)."""
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await task
        self._tasks.clear()
        self._detach()
        self._loop = None

    async def __aenter__(self) -> MavlinkLink:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    # ------------------------------------------------------------------ public state

    @property
    def mav(self) -> Any:
        """The pymavlink ``MAVLink`` encoder (message constructors ``*_encode``). While the device
        is away a detached encoder is returned, so that callers can still build messages."""
        return self._conn.mav if self._conn is not None else self._detached_mav

    @property
    def connected(self) -> bool:
        """True while the device (socket or serial port) is open."""
        return self._conn is not None

    @property
    def link_ok(self) -> bool:
        """True while autopilot HEARTBEATs arrive within ``heartbeat_timeout_s``."""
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
    def stats(self) -> dict[str, int]:
        """A copy of the counters (messages received, used, dropped by reason, sent)."""
        out = dict(self._stats)
        out["timesync_rejected"] = self._timesync.rejected
        return out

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

    # ------------------------------------------------------------------ sending

    def send(self, msg: Any) -> bool:
        """Encode (sign, if configured) and write one message. False when the transport failed."""
        if self._conn is None:
            self._stats["send_errors"] += 1
            return False
        try:
            self._conn.mav.send(msg)
        except OSError as exc:  # a dead serial port or unreachable host
            self._stats["send_errors"] += 1
            log.debug("mavlink send failed: %s", exc)
            return False
        self._stats["sent"] += 1
        return True

    def request_timesync(self) -> bool:
        """Send a TIMESYNC request (ts1 = our monotonic time, ns) to the autopilot (or
        broadcast)."""
        ts1 = time.monotonic_ns()
        target = self._autopilot_system or 0
        component = AUTOPILOT_COMPONENT if target else 0
        self._pending_ts1.append(ts1)
        ok = self.send(_TimesyncMessage(0, ts1, target, component))
        if ok:
            self._stats["timesync_requests_sent"] += 1
        return ok

    # ------------------------------------------------------------------ receiving

    def _on_readable(self) -> None:
        """Drain the connection: called by the loop when the descriptor is readable."""
        if self._conn is None:
            return
        if isinstance(self._conn, mavutil.mavudp):
            self._drain_datagrams()
            return
        for _ in range(MAX_MESSAGES_PER_WAKE):
            try:
                msg = self._conn.recv_msg()
            except OSError as exc:  # includes serial.SerialException
                self._transport_failed(exc)
                return
            if msg is None:
                return
            self._dispatch(msg, time.monotonic())
        # Budget spent with data possibly left in pymavlink's buffer: continue on the next turn.
        if self._loop is not None:
            self._loop.call_soon(self._on_readable)

    def _drain_datagrams(self) -> None:
        """UDP: parse datagram by datagram. A datagram holds whole packets, so bytes left over at
        its end are a broken packet; dropping them keeps it from swallowing the next datagram's
        packets, which a byte-stream parser would otherwise append to it."""
        conn = self._conn
        for _ in range(MAX_MESSAGES_PER_WAKE):
            try:
                data = conn.recv()  # also records the sender, so that udpin replies reach it
            except OSError as exc:
                self._transport_failed(exc)
                return
            if not data:
                return
            t_mono = time.monotonic()
            messages = conn.mav.parse_buffer(data) or []
            if conn.mav.buf_len() > 0:
                self._stats["malformed"] += 1
                _reset_parser(conn.mav)
            for msg in messages:
                self._dispatch(msg, t_mono)
        if self._loop is not None:
            self._loop.call_soon(self._on_readable)

    async def _poll(self) -> None:
        while self._conn is not None:
            self._on_readable()
            await asyncio.sleep(POLL_INTERVAL_S)

    async def _supervise(self) -> None:
        """Detect link loss, reopen a lost device with backoff, send periodic TIMESYNC requests."""
        period = min(0.1, self.heartbeat_timeout_s / 4)
        next_sync = time.monotonic()
        backoff = RECONNECT_MIN_S
        next_open = time.monotonic()
        while True:
            await asyncio.sleep(period)
            now = time.monotonic()
            self.check_link(now)
            if self._conn is None:
                if now >= next_open:
                    try:
                        self._attach()
                        backoff = RECONNECT_MIN_S
                        log.info("mavlink %s: open", self.url)
                    except OSError as exc:
                        self._stats["transport_errors"] += 1
                        log.debug("mavlink %s: reopen failed: %s", self.url, exc)
                        next_open = now + backoff
                        backoff = min(2 * backoff, RECONNECT_MAX_S)
                continue
            if (
                self.timesync_interval_s > 0
                and self._autopilot_system is not None
                and now >= next_sync
            ):
                self.request_timesync()
                next_sync = now + self.timesync_interval_s

    def check_link(self, now: float) -> bool:
        """Re-evaluate ``link_ok`` at monotonic time ``now`` (s); returns it."""
        last = self._last_heartbeat
        ok = last is not None and now - last <= self.heartbeat_timeout_s
        self._set_link(ok)
        return ok

    def _set_link(self, ok: bool) -> None:
        if ok == self._link_ok:
            return
        self._link_ok = ok
        if not ok:
            self._stats["link_losses"] += 1
        log.info("autopilot link %s", "up" if ok else "lost")
        if self.on_link_change is not None:
            self._call(self.on_link_change, ok)

    def _call(self, callback: Callable[[Any], None], arg: Any) -> None:
        try:
            callback(arg)
        except Exception:  # a faulty consumer must not stop reception
            self._stats["callback_errors"] += 1
            log.exception("mavlink callback failed")

    def _dispatch(self, msg: Any, t_mono: float) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            reason = str(getattr(msg, "reason", ""))
            if "signature" in reason:
                self._stats["signature_rejected"] += 1
            elif "CRC" in reason:
                self._stats["bad_crc"] += 1
            else:
                self._stats["malformed"] += 1
            return
        self._stats["received"] += 1
        if mtype.startswith("UNKNOWN_"):
            self._stats["unknown_message"] += 1
            return
        if self._signing_key is not None and not msg.get_signed():
            self._stats["unsigned_accepted"] += 1
        system, component = msg.get_srcSystem(), msg.get_srcComponent()
        if mtype == "HEARTBEAT" and self._maybe_autopilot_heartbeat(msg, system, component, t_mono):
            return
        if self._autopilot_system is None:
            self._stats["before_heartbeat"] += 1
            return
        if system != self._autopilot_system:
            self._stats["foreign_system"] += 1
            return
        if component != AUTOPILOT_COMPONENT:
            self._stats["foreign_component"] += 1
            return
        handler = self._handlers.get(mtype)
        if handler is None:
            self._stats["ignored_type"] += 1
            return
        handler(self, msg, t_mono)

    def _maybe_autopilot_heartbeat(self, msg: Any, system: int, component: int, t: float) -> bool:
        """Handle a HEARTBEAT that comes from the autopilot; False to let the caller classify it."""
        if (
            component != AUTOPILOT_COMPONENT
            or msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID
            or msg.type in _NON_AUTOPILOT_TYPES
        ):
            return False
        if self._autopilot_system is None:
            if self._expected_autopilot is not None and system != self._expected_autopilot:
                return False
            self._autopilot_system = system
            log.info("autopilot found: system %d (type %d, autopilot %d)", system, msg.type,
                     msg.autopilot)
        if system != self._autopilot_system:
            return False
        self._stats["used"] += 1
        self._autopilot_info = (msg.type, msg.autopilot)
        self._last_heartbeat = t
        self._set_link(True)
        return True

    # ------------------------------------------------------------------ message handlers

    def _on_gps_raw_int(self, msg: Any, t: float) -> None:
        fix = int(msg.fix_type)
        self._last_fix_type = fix
        lat = msg.lat * 1e-7 if fix >= 2 else math.nan
        lon = msg.lon * 1e-7 if fix >= 2 else math.nan
        alt = msg.alt * 1e-3 if fix >= 3 else math.nan  # GPS_RAW_INT.alt is MSL, mm
        speed = math.nan if msg.vel == UINT16_UNKNOWN else msg.vel * 1e-2
        course = math.nan if msg.cog == UINT16_UNKNOWN else _wrap_2pi(math.radians(msg.cog * 1e-2))
        self._emit_gnss(GnssFix(t, lat, lon, alt, fix, speed, course, source="autopilot"))

    def _on_global_position_int(self, msg: Any, t: float) -> None:
        # The autopilot's fused position carries no fix type: report the receiver's latest one, so
        # that a position without GNSS behind it is never taken for a fix.
        fix = self._last_fix_type
        lat = msg.lat * 1e-7 if fix >= 2 else math.nan
        lon = msg.lon * 1e-7 if fix >= 2 else math.nan
        alt = msg.alt * 1e-3 if fix >= 3 else math.nan  # MSL, mm
        vn, ve = msg.vx * 1e-2, msg.vy * 1e-2  # NED, cm/s
        speed = math.hypot(vn, ve)
        course = _wrap_2pi(math.atan2(ve, vn)) if speed >= MIN_COURSE_SPEED_MPS else math.nan
        self._emit_gnss(GnssFix(t, lat, lon, alt, fix, speed, course, source="autopilot_ekf"))

    def _emit_gnss(self, fix: GnssFix) -> None:
        self._stats["used"] += 1
        if self.on_gnss is not None:
            self._call(self.on_gnss, fix)

    def _on_system_time(self, msg: Any, t: float) -> None:
        if msg.time_unix_usec == 0:
            self._stats["utc_unknown"] += 1
            return
        self._stats["used"] += 1
        if self.on_time is not None:
            self._call(self.on_time, UtcTime(t, msg.time_unix_usec * 1e-6, source="autopilot"))

    def _on_attitude(self, msg: Any, t: float) -> None:
        self._stats["used"] += 1
        if self.on_attitude is not None:
            sample = AttitudeSample(
                t, msg.roll, msg.pitch, _wrap_2pi(msg.yaw),
                msg.rollspeed, msg.pitchspeed, msg.yawspeed, source="autopilot",
            )
            self._call(self.on_attitude, sample)

    def _on_timesync(self, msg: Any, t: float) -> None:
        system, component = msg.get_srcSystem(), msg.get_srcComponent()
        if msg.tc1 == 0:
            # A request: answer at once with our clock, echoing theirs.
            self._stats["used"] += 1
            if self.send(_TimesyncMessage(time.monotonic_ns(), msg.ts1, system, component)):
                self._stats["timesync_answered"] += 1
            return
        target = _timesync_targets(msg)
        if target not in ((self.source_system, self.source_component), (0, 0)):
            self._stats["foreign_component"] += 1  # an answer meant for another component
            return
        if msg.ts1 not in self._pending_ts1:
            self._stats["ignored_type"] += 1  # not one of our requests (or a late duplicate)
            return
        self._pending_ts1.remove(msg.ts1)
        self._stats["used"] += 1
        self._stats["timesync_responses"] += 1
        self._timesync.add(msg.ts1, msg.tc1, time.monotonic_ns())

    _handlers: dict[str, Callable[[MavlinkLink, Any, float], None]] = {
        "GPS_RAW_INT": _on_gps_raw_int,
        "GLOBAL_POSITION_INT": _on_global_position_int,
        "SYSTEM_TIME": _on_system_time,
        "ATTITUDE": _on_attitude,
        "TIMESYNC": _on_timesync,
    }
