"""The Zenoh output: publishes heading, pose, map nodes and status under ``skynav/<vehicle>/...``,
answers map queries and holds a liveliness token while the daemon runs.

Key space (``<v>`` is the vehicle id):

* ``skynav/<v>/heading``, ``skynav/<v>/pose``: the fixed-rate estimate (congestion control DROP:
  a stale sample is worthless, the next one is 20 ms away; ``express``: sent without batching).
* ``skynav/<v>/nodes``: a node created or moved (congestion control BLOCK: losing one would leave
  the fleet's copy of the map wrong until the next full map query).
* ``skynav/<v>/status``: degraded flags, counters, mode line (DROP: republished at 1 Hz anyway).
* ``skynav/<v>/map``: queryable; replies with the whole map from ``map_provider``.
* ``skynav/<v>/alive``: liveliness token, present from ``open()`` to ``close()`` (or a crash).

Payloads are defined in :mod:`skynav.outputs.payloads`. Zenoh runs its callbacks (the map queryable,
subscribers) on its own threads; the map provider must therefore be thread-safe, e.g.
:class:`MapSnapshot`, and inbound samples reach asyncio through :class:`AsyncioBridge`.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import threading
import time
import weakref
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import zenoh
from skynav.estimates import Degraded, MapEdge, MapNode, NavEstimate
from skynav.outputs import payloads
from skynav.outputs.payloads import NodeEvent

log = logging.getLogger(__name__)

MapProvider = Callable[[], tuple[Sequence[MapNode], Sequence[MapEdge]]]

_MODES = ("peer", "client")
_IP_PROTOCOLS = frozenset({"tcp", "udp", "tls", "quic", "ws"})
# Grace on top of Zenoh's own connect/listen timeouts before the open is declared hung.
_OPEN_GRACE_S = 2.0


class ZenohOutputError(RuntimeError):
    """The Zenoh output cannot be opened or used (bad endpoint, port in use, not open)."""


class MapSnapshot:
    """A thread-safe holder of an immutable map snapshot, usable as a ``map_provider``.

    The owner (the asyncio side) calls :meth:`update` whenever the map changes; Zenoh's threads call
    the instance and get the latest ``(nodes, edges)`` tuple pair, never a half-updated one: the
    update swaps one reference under a lock, and the tuples it holds are never mutated.
    """

    def __init__(self, nodes: Sequence[MapNode] = (), edges: Sequence[MapEdge] = ()) -> None:
        self._lock = threading.Lock()
        self._value: tuple[tuple[MapNode, ...], tuple[MapEdge, ...]] = (tuple(nodes), tuple(edges))

    def update(self, nodes: Sequence[MapNode], edges: Sequence[MapEdge]) -> None:
        """Replace the snapshot (copies the sequences into tuples)."""
        value = (tuple(nodes), tuple(edges))
        with self._lock:
            self._value = value

    def __call__(self) -> tuple[tuple[MapNode, ...], tuple[MapEdge, ...]]:
        with self._lock:
            return self._value


class AsyncioBridge:
    """Hands inbound Zenoh samples, received on Zenoh's threads, to a handler on an asyncio loop.

    The callback copies the sample's key and payload to plain ``str``/``bytes`` on the Zenoh thread
    (Zenoh objects are not meant to outlive the callback) and schedules
    ``handler(key, payload)`` with ``loop.call_soon_threadsafe``. Samples arriving after the loop
    closed are dropped and counted.
    """

    def __init__(
        self, loop: asyncio.AbstractEventLoop, handler: Callable[[str, bytes], None]
    ) -> None:
        self._loop = loop
        self._handler = handler
        self.dropped = 0

    def __call__(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        data = sample.payload.to_bytes()
        try:
            self._loop.call_soon_threadsafe(self._handler, key, data)
        except RuntimeError:  # loop closed: nobody is left to receive it
            self.dropped += 1


def _check_endpoint(endpoint: object, role: str) -> str:
    """Reject endpoints Zenoh would accept but never reach (an IP endpoint without a usable port),
    so that ``open()`` fails instead of retrying forever in the background."""
    if not isinstance(endpoint, str) or "/" not in endpoint:
        raise ZenohOutputError(
            f"{role} endpoint {endpoint!r} is invalid; expected <protocol>/<address>, "
            "e.g. tcp/192.168.1.10:7447"
        )
    protocol, _, address = endpoint.partition("/")
    if protocol in _IP_PROTOCOLS:
        address = address.split("#", 1)[0].split("?", 1)[0]
        host, sep, port = address.rpartition(":")
        lowest = 0 if role == "listen" else 1  # port 0 = any free port, for a listener only
        if not (sep and host and port.isdigit() and lowest <= int(port) <= 65535):
            raise ZenohOutputError(
                f"{role} endpoint {endpoint!r} is invalid; expected {protocol}/<host>:<port> "
                f"with a port in [{lowest}, 65535]"
            )
    return endpoint


def _build_config(
    mode: str,
    connect: Sequence[str],
    listen: Sequence[str],
    multicast_scouting: bool,
    timeout_s: float,
    require_connect: bool,
) -> zenoh.Config:
    config = zenoh.Config()
    try:
        config.insert_json5("mode", json.dumps(mode))
        config.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast_scouting)))
        config.insert_json5("connect/endpoints", json.dumps(list(connect)))
        if listen:
            # An empty list keeps Zenoh's default (a peer listens on tcp/[::]:0, an OS-chosen
            # port) so that scouted peers can still reach us.
            config.insert_json5("listen/endpoints", json.dumps(list(listen)))
        config.insert_json5("connect/timeout_ms", json.dumps(max(1, int(timeout_s * 1000))))
        config.insert_json5("connect/exit_on_failure", json.dumps(require_connect))
        # A listener we were told to open and cannot (port in use) is a configuration error, so
        # fail at once. listen/timeout_ms stays at its default: a positive value makes Zenoh
        # retry until the deadline and then report only "deadline has elapsed".
        config.insert_json5("listen/exit_on_failure", "true")
    except zenoh.ZError as exc:
        raise ZenohOutputError(f"invalid Zenoh configuration: {_short(exc)}") from exc
    return config


def _short(exc: BaseException) -> str:
    """Zenoh's error text without the Rust source locations it appends (" at <file>:<line>.")."""
    text = str(exc)
    while " at /" in text:
        head, _, tail = text.rpartition(" at /")
        if ":" not in tail:
            break
        text = head
    return text.rstrip(".")


def _open_bounded(config: zenoh.Config, timeout_s: float) -> zenoh.Session:
    """``zenoh.open`` in a helper thread, abandoned (and its late session closed) after
    ``timeout_s``: the caller must never hang on the network."""
    lock = threading.Lock()
    done = threading.Event()
    box: dict[str, Any] = {}

    def worker() -> None:
        try:
            session = zenoh.open(config)
        except Exception as exc:  # noqa: BLE001 - reported to the caller below
            box["error"] = exc
            done.set()
            return
        with lock:
            abandoned = box.get("abandoned", False)
            if not abandoned:
                box["session"] = session
        if abandoned:
            session.close()
        done.set()

    thread = threading.Thread(target=worker, name="zenoh-open", daemon=True)
    thread.start()
    finished = done.wait(timeout_s)
    with lock:
        if not finished and "session" not in box and "error" not in box:
            box["abandoned"] = True
            raise ZenohOutputError(f"opening the Zenoh session timed out after {timeout_s:.1f} s")
    if "error" in box:
        raise ZenohOutputError(f"cannot open the Zenoh session: {_short(box['error'])}") from box[
            "error"
        ]
    return box["session"]


# Safety net for a forgotten close(): Zenoh runs each Python callback (the map queryable, the
# subscribers) in its own non-daemon Python thread that lives until the entity is undeclared, so an
# output left open makes the interpreter wait forever at exit. `atexit` is too late (it runs after
# non-daemon threads are joined); `threading._register_atexit` runs before that join (it is how
# concurrent.futures stops its workers). Private, hence guarded: without it we rely on close().
_open_outputs: weakref.WeakSet[ZenohOutput] = weakref.WeakSet()
_exit_hook_registered = False


def _close_open_outputs() -> None:
    for output in list(_open_outputs):
        output.close()


def _close_at_exit(output: ZenohOutput) -> None:
    global _exit_hook_registered
    _open_outputs.add(output)
    if not _exit_hook_registered:
        register = getattr(threading, "_register_atexit", None)
        if register is not None:
            register(_close_open_outputs)
        _exit_hook_registered = True


class ZenohOutput:
    """Publishes skynav's estimates for one vehicle over Zenoh.

    Parameters
    ----------
    vehicle
        Vehicle id, one key chunk (see :func:`skynav.outputs.payloads.check_vehicle`).
    mode
        ``"peer"`` (default) or ``"client"`` (through a router, for a fleet).
    connect, listen
        Zenoh endpoints such as ``"tcp/192.168.1.10:7447"``. An empty ``listen`` keeps Zenoh's
        default listener.
    multicast_scouting
        Discover peers/routers by UDP multicast.
    map_provider
        Called on a Zenoh thread for each map query; returns ``(nodes, edges)``. Must be
        thread-safe and return data nobody mutates afterwards (e.g. a :class:`MapSnapshot`).
        None: the map queryable replies with an error.
    open_timeout_s
        Bound on ``open()`` (s): Zenoh's connect timeout, plus a 2 s grace for the hard bound.
    require_connect
        Fail ``open()`` if no ``connect`` endpoint is reachable. Default (None): True in client
        mode (a client without its router is useless), False in peer mode (peers come and go;
        Zenoh keeps retrying in the background).
    clock, unix_clock
        Timestamps for the map reply (monotonic s, Unix s); the daemon's clocks by default.
    """

    def __init__(
        self,
        vehicle: str,
        mode: str = "peer",
        connect: Sequence[str] = (),
        listen: Sequence[str] = (),
        multicast_scouting: bool = True,
        map_provider: MapProvider | None = None,
        *,
        open_timeout_s: float = 5.0,
        require_connect: bool | None = None,
        clock: Callable[[], float] = time.monotonic,
        unix_clock: Callable[[], float] = time.time,
    ) -> None:
        try:
            self.vehicle = payloads.check_vehicle(vehicle)
        except payloads.PayloadError as exc:
            raise ZenohOutputError(str(exc)) from None
        if mode not in _MODES:
            raise ZenohOutputError(f"Zenoh mode {mode!r} is invalid; accepted: {list(_MODES)}")
        if isinstance(connect, str) or isinstance(listen, str):
            raise ZenohOutputError("connect and listen are lists of endpoints, not strings")
        if not (math.isfinite(open_timeout_s) and open_timeout_s > 0):
            raise ZenohOutputError(f"open_timeout_s = {open_timeout_s!r} must be > 0")
        self.mode = mode
        self.connect = tuple(connect)
        self.listen = tuple(listen)
        self.multicast_scouting = bool(multicast_scouting)
        self.map_provider = map_provider
        self.open_timeout_s = float(open_timeout_s)
        self.require_connect = (mode == "client") if require_connect is None else require_connect
        self._clock = clock
        self._unix_clock = unix_clock
        self.prefix = f"skynav/{self.vehicle}"
        self._session: zenoh.Session | None = None
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._declared: list[Any] = []  # queryable, subscribers: undeclared on close
        self._token: zenoh.LivelinessToken | None = None
        self._map_cache: tuple[object, bytes] | None = None
        self._map_lock = threading.Lock()
        self.published = {"heading": 0, "pose": 0, "nodes": 0, "status": 0, "map": 0}
        self.map_errors = 0

    # ----------------------------------------------------------------------------- lifecycle

    @property
    def is_open(self) -> bool:
        return self._session is not None

    def has_subscribers(self, leaf: str) -> bool:
        """Whether a subscriber currently matches ``skynav/<v>/<leaf>`` (e.g. to skip encoding)."""
        publisher = self._publishers.get(leaf)
        if publisher is None:
            return False
        # The binding returns a MatchingStatus object (always truthy), not the bool it documents.
        status = publisher.matching_status
        return bool(getattr(status, "matching", status))

    def key(self, leaf: str) -> str:
        """The full key of ``leaf`` for this vehicle, e.g. ``skynav/rover1/heading``."""
        return f"{self.prefix}/{leaf}"

    def open(self) -> None:
        """Open the session and declare publishers, the map queryable and the liveliness token.

        Raises :class:`ZenohOutputError` (within about ``open_timeout_s`` + 2 s) for a malformed
        or unsupported endpoint, a listen port already in use, or, if ``require_connect``, no
        reachable connect endpoint.
        """
        if self._session is not None:
            raise ZenohOutputError("the Zenoh output is already open")
        for endpoint in self.connect:
            _check_endpoint(endpoint, "connect")
        for endpoint in self.listen:
            _check_endpoint(endpoint, "listen")
        config = _build_config(
            self.mode,
            self.connect,
            self.listen,
            self.multicast_scouting,
            self.open_timeout_s,
            self.require_connect,
        )
        session = _open_bounded(config, self.open_timeout_s + _OPEN_GRACE_S)
        self._session = session
        _close_at_exit(self)
        try:
            fixed_rate = {
                "congestion_control": zenoh.CongestionControl.DROP,
                "priority": zenoh.Priority.DATA_HIGH,
                "express": True,
            }
            self._declare_publisher("heading", payloads.HEADING_SCHEMA, **fixed_rate)
            self._declare_publisher("pose", payloads.POSE_SCHEMA, **fixed_rate)
            self._declare_publisher(
                "nodes",
                payloads.NODE_SCHEMA,
                congestion_control=zenoh.CongestionControl.BLOCK,
                priority=zenoh.Priority.DATA,
            )
            self._declare_publisher(
                "status",
                payloads.STATUS_SCHEMA,
                congestion_control=zenoh.CongestionControl.DROP,
                priority=zenoh.Priority.DATA,
            )
            self._declared.append(
                session.declare_queryable(self.key("map"), self._on_map_query, complete=True)
            )
            self._token = session.liveliness().declare_token(self.key("alive"))
        except zenoh.ZError as exc:
            self.close()
            raise ZenohOutputError(f"cannot declare Zenoh entities: {_short(exc)}") from exc
        log.info("zenoh output open: %s (%s)", self.prefix, self.mode)

    def _declare_publisher(self, leaf: str, schema: str, **qos: Any) -> None:
        assert self._session is not None
        encoding = zenoh.Encoding.APPLICATION_JSON.with_schema(schema)
        self._publishers[leaf] = self._session.declare_publisher(
            self.key(leaf), encoding=encoding, **qos
        )

    def close(self) -> None:
        """Undeclare the token first (the fleet sees the departure at once), then everything else,
        and close the session. Idempotent."""
        session, self._session = self._session, None
        if session is None:
            return
        _open_outputs.discard(self)
        entities: list[Any] = [self._token, *self._declared, *self._publishers.values()]
        self._token = None
        self._declared = []
        self._publishers = {}
        for entity in entities:
            if entity is None:
                continue
            try:
                entity.undeclare()
            except zenoh.ZError as exc:  # already gone with a broken session: nothing to undo
                log.debug("undeclare failed: %s", _short(exc))
        session.close()
        log.info("zenoh output closed: %s", self.prefix)

    def __enter__(self) -> ZenohOutput:
        self.open()
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------------------ publish

    def _put(self, leaf: str, payload: bytes) -> None:
        publisher = self._publishers.get(leaf)
        if publisher is None:
            raise ZenohOutputError("the Zenoh output is not open")
        publisher.put(payload)
        self.published[leaf] += 1

    def publish_heading(self, est: NavEstimate) -> None:
        """Publish ``est``'s heading on ``skynav/<v>/heading`` (``skynav.heading/1``)."""
        self._put("heading", payloads.encode_heading(self.vehicle, est))

    def publish_pose(self, est: NavEstimate) -> None:
        """Publish ``est``'s pose on ``skynav/<v>/pose`` (``skynav.pose/1``)."""
        self._put("pose", payloads.encode_pose(self.vehicle, est))

    def publish_node(
        self,
        node: MapNode,
        event: NodeEvent | str,
        t_mono: float,
        unix_time_s: float = math.nan,
    ) -> None:
        """Publish a created or moved node on ``skynav/<v>/nodes`` (``skynav.node/1``).

        Uses congestion control BLOCK: under a congested link this call can wait (up to Zenoh's
        block timeout); nodes are created at a few hertz at most.
        """
        self._put("nodes", payloads.encode_node(self.vehicle, node, event, t_mono, unix_time_s))

    def publish_status(
        self,
        t_mono: float,
        degraded: Degraded,
        counters: Mapping[str, int],
        mode: str | None = None,
        unix_time_s: float = math.nan,
    ) -> None:
        """Publish the status on ``skynav/<v>/status`` (``skynav.status/1``); ``mode`` defaults to
        ``degraded.describe()``. The caller publishes on change and at 1 Hz."""
        line = Degraded(degraded).describe() if mode is None else mode
        self._put(
            "status",
            payloads.encode_status(self.vehicle, t_mono, degraded, counters, line, unix_time_s),
        )

    # ------------------------------------------------------------------------------ map query

    def _encoded_map(self) -> bytes:
        """The map reply. Re-encoded only when the provider returns a new snapshot object."""
        assert self.map_provider is not None
        snapshot = self.map_provider()
        with self._map_lock:
            cached = self._map_cache
            if cached is not None and cached[0] is snapshot:
                return cached[1]
        nodes, edges = snapshot
        data = payloads.encode_map(self.vehicle, nodes, edges, self._clock(), self._unix_clock())
        with self._map_lock:
            self._map_cache = (snapshot, data)
        return data

    def _on_map_query(self, query: zenoh.Query) -> None:
        # Runs on a Zenoh thread. Always answer (or fail) and drop the query, so that a querier
        # never waits for its timeout because of us.
        with query:
            if self.map_provider is None:
                query.reply_err("skynav: this daemon has no map provider")
                return
            try:
                data = self._encoded_map()
            except Exception as exc:  # noqa: BLE001 - a provider bug must not kill Zenoh's thread
                self.map_errors += 1
                log.exception("map provider failed")
                query.reply_err(f"skynav: map unavailable: {exc}")
                return
            query.reply(
                self.key("map"),
                data,
                encoding=zenoh.Encoding.APPLICATION_JSON.with_schema(payloads.MAP_SCHEMA),
            )
            self.published["map"] += 1

    # ------------------------------------------------------------------------------ inbound

    def subscribe(
        self,
        leaf: str,
        loop: asyncio.AbstractEventLoop,
        handler: Callable[[str, bytes], None],
    ) -> AsyncioBridge:
        """Subscribe to ``skynav/<v>/<leaf>`` (e.g. ``input/speed``); ``handler(key, payload)`` runs
        on ``loop``. Undeclared by :meth:`close`."""
        if self._session is None:
            raise ZenohOutputError("the Zenoh output is not open")
        bridge = AsyncioBridge(loop, handler)
        try:
            self._declared.append(self._session.declare_subscriber(self.key(leaf), bridge))
        except zenoh.ZError as exc:
            raise ZenohOutputError(
                f"cannot subscribe to {self.key(leaf)!r}: {_short(exc)}"
            ) from exc
        return bridge
