"""The Zenoh output: publishes heading, pose, map nodes and status under ``skynav/<vehicle>/...``,
answers map queries and holds a liveliness token while the daemon runs.

Key space (``<v>`` is the vehicle id):

* ``skynav/<v>/heading``, ``skynav/<v>/pose``: the fixed-rate estimate, put from the asyncio loop
  by :meth:`ZenohOutput.publish_estimate` (congestion control DROP with a 0.1 ms wait for a free
  batch: a late sample is worthless, the next one is 20 ms away; ``express``: no batching).
* ``skynav/<v>/nodes``: a node created or moved (congestion control BLOCK: losing one would leave
  the fleet's copy of the map wrong until the next full map query).
* ``skynav/<v>/status``: degraded flags, counters, mode line (DROP: republished at 1 Hz anyway).
* ``skynav/<v>/map``: queryable; replies with the whole map from ``map_provider``.
* ``skynav/<v>/alive``: liveliness token, present from ``open()`` to ``close()`` (or a crash).

Nodes and status are queued (bounded, drops counted) and put by the output's worker thread, so a
congested link never stalls the loop; :meth:`ZenohOutput.close` is bounded too. Every sample
carries a ``skynav.sig/1`` attachment (:mod:`skynav.outputs.zenoh_signing`): the session id, a
sequence number and, with a signing key, an HMAC. The session's endpoints and security come from
:class:`~skynav.outputs.zenoh_session.ZenohSessionConfig`.

Payloads are defined in :mod:`skynav.outputs.payloads`. Zenoh runs its callbacks (the map queryable,
subscribers) on its own threads; the map provider must therefore be thread-safe, e.g.
:class:`MapSnapshot`, and inbound samples reach asyncio through :class:`AsyncioBridge`.
"""

from __future__ import annotations

import asyncio
import collections
import dataclasses
import logging
import math
import threading
import time
import weakref
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import zenoh
from skynav.estimates import MapEdge, MapNode, NavEstimate, StatusReport
from skynav.outputs import payloads
from skynav.outputs.payloads import NodeEvent
from skynav.outputs.zenoh_session import (
    ZenohConfigError,
    ZenohSessionConfig,
    key_id_problem,
    load_signing_key,
    short_error,
)
from skynav.outputs.zenoh_signing import Signer

log = logging.getLogger(__name__)

MapProvider = Callable[[], tuple[Sequence[MapNode], Sequence[MapEdge]]]

# Grace on top of Zenoh's own connect/listen timeouts before the open is declared hung.
_OPEN_GRACE_S = 2.0
_LEAVES = ("heading", "pose", "nodes", "status")


class ZenohOutputError(RuntimeError):
    """The Zenoh output cannot be opened or used (bad settings, port in use, not open)."""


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


class _Lane:
    """The worker thread that puts the non-fixed-rate samples (nodes, status) in order, off the
    caller's thread: a node put can wait under congestion (BLOCK), the asyncio loop must not.

    Nodes wait in a FIFO of at most ``capacity`` payloads; when it is full a new node is dropped
    and counted. Status keeps only the latest payload (an older one not yet sent is superseded
    and counted as dropped). Nodes go first.
    """

    def __init__(self, send: Callable[[str, bytes], None], capacity: int) -> None:
        self._send = send
        self._capacity = capacity
        self._cond = threading.Condition()
        self._nodes: collections.deque[bytes] = collections.deque()
        self._status: bytes | None = None
        self._stopping = False
        self.nodes_dropped = 0
        self.status_dropped = 0
        self._thread = threading.Thread(target=self._run, name="zenoh-out", daemon=True)
        self._thread.start()

    @property
    def nodes_queued(self) -> int:
        with self._cond:
            return len(self._nodes)

    def offer_node(self, payload: bytes) -> bool:
        """Queue a node payload; False (and counted) when the queue is full or stopping."""
        with self._cond:
            if self._stopping or len(self._nodes) >= self._capacity:
                self.nodes_dropped += 1
                return False
            self._nodes.append(payload)
            self._cond.notify()
        return True

    def offer_status(self, payload: bytes) -> bool:
        """Make ``payload`` the status to send next; False when stopping."""
        with self._cond:
            if self._stopping:
                self.status_dropped += 1
                return False
            if self._status is not None:
                self.status_dropped += 1
            self._status = payload
            self._cond.notify()
        return True

    def _run(self) -> None:
        while True:
            with self._cond:
                while not (self._nodes or self._status is not None or self._stopping):
                    self._cond.wait()
                if self._nodes:
                    leaf, payload = "nodes", self._nodes.popleft()
                elif self._status is not None:
                    leaf, payload, self._status = "status", self._status, None
                else:  # stopping and drained
                    return
            self._send(leaf, payload)

    def stop(self, timeout_s: float) -> int:
        """Send what is queued for up to ``timeout_s``, then stop; returns how many payloads were
        left unsent (counted as dropped). A worker stuck in a put is abandoned (daemon thread)."""
        with self._cond:
            self._stopping = True
            self._cond.notify()
        self._thread.join(timeout_s)
        with self._cond:
            left_nodes, self._nodes = len(self._nodes), collections.deque()
            left_status, self._status = int(self._status is not None), None
            self.nodes_dropped += left_nodes
            self.status_dropped += left_status
        return left_nodes + left_status


def _run_bounded(fn: Callable[[], None], timeout_s: float, name: str) -> bool:
    """Run ``fn`` in a daemon thread; True if it finished within ``timeout_s`` (else abandoned)."""
    thread = threading.Thread(target=fn, name=name, daemon=True)
    thread.start()
    thread.join(timeout_s)
    return not thread.is_alive()


def _open_bounded(config: zenoh.Config, timeout_s: float) -> zenoh.Session:
    """``zenoh.open`` in a separate thread, abandoned (and its late session closed) after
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
        error = box["error"]
        raise ZenohOutputError(f"cannot open the Zenoh session: {short_error(error)}") from error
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

    The output interface: :meth:`publish_estimate` (fixed rate, on the loop, never blocks),
    :meth:`publish_node`, :meth:`publish_status` (queued for the worker thread), :meth:`close`
    (bounded) and :meth:`stats`.

    Parameters
    ----------
    vehicle
        Vehicle id, one key chunk (see :func:`skynav.outputs.payloads.check_vehicle`).
    session
        Endpoints, scouting and security (default: peer, ``tcp/127.0.0.1:7447``, no scouting).
    map_provider
        Called on a Zenoh thread for each map query; returns ``(nodes, edges)``. Must be
        thread-safe and return data nobody mutates afterwards (e.g. a :class:`MapSnapshot`).
        None: the map queryable replies with an error.
    signing_key, signing_key_id
        32-byte HMAC key for the samples' attachments (None: attachments carry no MAC) and the id
        consumers look it up by ("" = the vehicle id).
    queue_size
        Bound on the nodes waiting for the worker thread; more are dropped and counted.
    close_timeout_s
        Bound on :meth:`close` (s): half to send what is queued, the rest to close the session.
    clock, unix_clock
        Timestamps of node events and map replies: monotonic s, UTC Unix s (NaN when unknown).
        The daemon passes its own UTC estimate, so that ``unix`` is null rather than a wrong
        system clock.
    """

    def __init__(
        self,
        vehicle: str,
        session: ZenohSessionConfig | None = None,
        map_provider: MapProvider | None = None,
        *,
        signing_key: bytes | None = None,
        signing_key_id: str = "",
        queue_size: int = 256,
        close_timeout_s: float = 2.0,
        clock: Callable[[], float] = time.monotonic,
        unix_clock: Callable[[], float] = time.time,
    ) -> None:
        try:
            self.vehicle = payloads.check_vehicle(vehicle)
        except payloads.PayloadError as exc:
            raise ZenohOutputError(str(exc)) from None
        self.session_config = ZenohSessionConfig() if session is None else session
        problems = self.session_config.problems()
        if problems:
            raise ZenohOutputError("\n".join(problems))
        if signing_key is not None and len(signing_key) != 32:
            raise ZenohOutputError("signing_key must be 32 bytes")
        if key_id_problem(signing_key_id) is not None:
            raise ZenohOutputError(
                f"signing_key_id = {signing_key_id!r} is invalid; accepted: "
                f"{key_id_problem(signing_key_id)}"
            )
        if not (isinstance(queue_size, int) and queue_size >= 1):
            raise ZenohOutputError(f"queue_size = {queue_size!r} must be an integer >= 1")
        if not (math.isfinite(close_timeout_s) and close_timeout_s > 0):
            raise ZenohOutputError(f"close_timeout_s = {close_timeout_s!r} must be > 0")
        self.map_provider = map_provider
        self._signing_key = signing_key
        self.signing_key_id = signing_key_id or self.vehicle
        self._queue_size = queue_size
        self._close_timeout_s = float(close_timeout_s)
        self._clock = clock
        self._unix_clock = unix_clock
        self.prefix = f"skynav/{self.vehicle}"
        self._session: zenoh.Session | None = None
        self._signer: Signer | None = None
        self._lane: _Lane | None = None
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._declared: list[Any] = []  # queryable, subscribers: undeclared on close
        self._token: zenoh.LivelinessToken | None = None
        self._map_cache: tuple[object, bytes] | None = None
        self._map_lock = threading.Lock()
        # Each counter is written by one thread only (heading/pose: the caller's loop; nodes and
        # status: the worker; map: Zenoh's queryable thread), so plain ints need no lock.
        self._published = dict.fromkeys((*_LEAVES, "map"), 0)
        self._errors = dict.fromkeys((*_LEAVES, "map"), 0)
        # Samples the worker found the session closed for, and the lane's drops once it stopped.
        self._unsent = dict.fromkeys(("nodes", "status"), 0)

    @classmethod
    def from_section(
        cls,
        vehicle: str,
        section: Mapping[str, Any],
        map_provider: MapProvider | None = None,
        **kwargs: Any,
    ) -> ZenohOutput:
        """Build from the ``[zenoh]`` configuration section (``signing_key`` is a file there).
        Raises :class:`ZenohOutputError` with one line per mistake."""
        problems: list[str] = []
        try:
            session = ZenohSessionConfig.from_section(section)
        except ZenohConfigError as exc:
            problems += str(exc).splitlines()
            session = None
        key: bytes | None = None
        if section.get("signing_key"):
            try:
                key = load_signing_key(section["signing_key"])
            except ZenohConfigError as exc:
                problems.append(f"zenoh.signing_key: {exc}")
        if problems:
            raise ZenohOutputError("\n".join(problems))
        return cls(vehicle, session, map_provider, signing_key=key,
                   signing_key_id=section.get("signing_key_id", ""), **kwargs)

    # ----------------------------------------------------------------------------- lifecycle

    @property
    def is_open(self) -> bool:
        return self._session is not None

    @property
    def session(self) -> zenoh.Session | None:
        """The open Zenoh session (None when closed), for another output that publishes through
        the same endpoints and security (the ROS 2 output); its owner stays this output."""
        return self._session

    @property
    def session_id(self) -> str:
        """The open session's Zenoh id (hex), as carried in every attachment; "" when closed."""
        return self._signer.session_id if self._signer is not None else ""

    def has_subscribers(self, leaf: str) -> bool | None:
        """Whether a subscriber currently matches ``skynav/<v>/<leaf>`` (e.g. to skip encoding);
        None when the installed Zenoh cannot tell (``matching_status`` came with 1.5)."""
        publisher = self._publishers.get(leaf)
        if publisher is None:
            return False
        status = getattr(publisher, "matching_status", None)
        if status is None:
            return None
        # The binding returns a MatchingStatus object (always truthy), not the bool it documents.
        return bool(getattr(status, "matching", status))

    def key(self, leaf: str) -> str:
        """The full key of ``leaf`` for this vehicle, e.g. ``skynav/rover1/heading``."""
        return f"{self.prefix}/{leaf}"

    def open(self) -> None:
        """Open the session, declare publishers, the map queryable and the liveliness token, and
        start the worker thread.

        Raises :class:`ZenohOutputError` (within about ``open_timeout_s`` + 2 s) for settings
        Zenoh refuses, a listen port already in use, a certificate it cannot load, or, if
        ``require_connect``, no reachable connect endpoint.
        """
        if self._session is not None:
            raise ZenohOutputError("the Zenoh output is already open")
        try:
            config = self.session_config.to_zenoh(self.vehicle)
        except ZenohConfigError as exc:
            raise ZenohOutputError(str(exc)) from None
        for warning in self.session_config.exposure():
            log.warning("%s", warning)
        if self._signing_key is None:
            log.warning("zenoh: samples are not signed (zenoh.signing_key is empty): a consumer "
                        "cannot tell them from a local process's forgeries; `skynav keygen "
                        "/etc/skynav/zenoh.key --group skynav` makes a key (docs/security.md)")
        timeout_s = self.session_config.open_timeout_s
        session = _open_bounded(config, timeout_s + _OPEN_GRACE_S)
        self._session = session
        _close_at_exit(self)
        self._signer = Signer(str(session.zid()), self.signing_key_id, self._signing_key)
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
            raise ZenohOutputError(f"cannot declare Zenoh entities: {short_error(exc)}") from exc
        self._lane = _Lane(self._put_queued, self._queue_size)
        log.info(
            "zenoh output open: %s (%s, session %s, %s)",
            self.prefix,
            self.session_config.mode,
            self.session_id,
            "signed" if self._signing_key is not None else "unsigned",
        )

    def _declare_publisher(self, leaf: str, schema: str, **qos: Any) -> None:
        assert self._session is not None
        encoding = zenoh.Encoding.APPLICATION_JSON.with_schema(schema)
        self._publishers[leaf] = self._session.declare_publisher(
            self.key(leaf), encoding=encoding, **qos
        )

    def close(self) -> None:
        """Stop, within ``close_timeout_s``: send what is queued (half the bound), then undeclare
        the token first (the fleet sees the departure at once), everything else, and close the
        session in a separate thread, abandoned with a warning if the link is stuck. Idempotent."""
        session, self._session = self._session, None
        if session is None:
            return
        _open_outputs.discard(self)
        deadline = time.monotonic() + self._close_timeout_s
        lane, self._lane = self._lane, None
        if lane is not None:
            left = lane.stop(self._close_timeout_s / 2)
            self._unsent["nodes"] += lane.nodes_dropped
            self._unsent["status"] += lane.status_dropped
            if left:
                log.warning("zenoh: %d queued samples not sent at close", left)
        entities: list[Any] = [self._token, *self._declared, *self._publishers.values()]
        self._token = None
        self._declared = []
        self._publishers = {}

        def shutdown() -> None:
            for entity in entities:
                if entity is None:
                    continue
                try:
                    entity.undeclare()
                except zenoh.ZError as exc:  # already gone with a broken session
                    log.debug("undeclare failed: %s", short_error(exc))
                except RuntimeError as exc:  # "Already borrowed": the worker is stuck in its put
                    log.debug("undeclare skipped (in use): %s", exc)  # the session close ends it
            session.close()

        remaining = max(0.05, deadline - time.monotonic())
        if _run_bounded(shutdown, remaining, "zenoh-close"):
            log.info("zenoh output closed: %s", self.prefix)
        else:
            log.warning(
                "zenoh: closing %s did not finish within %.1f s (stuck link); left to finish "
                "in the background",
                self.prefix,
                self._close_timeout_s,
            )

    def __enter__(self) -> ZenohOutput:
        self.open()
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------------------ publish

    def _put(self, leaf: str, payload: bytes) -> bool:
        """Sign and put ``payload`` on ``leaf``; False (counted, logged once) if Zenoh fails."""
        publisher = self._publishers.get(leaf)
        signer = self._signer
        if publisher is None or signer is None:
            raise ZenohOutputError("the Zenoh output is not open")
        attachment = signer.for_publication(self.key(leaf), payload)
        try:
            publisher.put(payload, attachment=attachment)
        except zenoh.ZError as exc:
            self._errors[leaf] += 1
            log.log(
                logging.WARNING if self._errors[leaf] == 1 else logging.DEBUG,
                "zenoh put on %s failed (%d so far): %s",
                self.key(leaf),
                self._errors[leaf],
                short_error(exc),
            )
            return False
        self._published[leaf] += 1
        return True

    def _put_queued(self, leaf: str, payload: bytes) -> None:
        """The worker's put: never raises (the worker must survive a closing session)."""
        try:
            self._put(leaf, payload)
        except ZenohOutputError:  # closed while this payload waited
            self._unsent[leaf] += 1
        except Exception:  # noqa: BLE001 - a bug here must not end the worker silently
            self._errors[leaf] += 1
            log.exception("zenoh worker: put on %s failed", self.key(leaf))

    def publish_estimate(self, est: NavEstimate) -> None:
        """Publish ``est`` on ``heading`` and ``pose`` now, from the caller's thread (the fixed-
        rate loop). Never waits more than Zenoh's DROP wait (0.1 ms) per sample."""
        if self._session is None:
            raise ZenohOutputError("the Zenoh output is not open")
        self._put("heading", payloads.encode_heading(self.vehicle, est))
        self._put("pose", payloads.encode_pose(self.vehicle, est))

    def publish_node(
        self,
        node: MapNode,
        event: NodeEvent | str,
        t_mono: float | None = None,
        unix_time_s: float | None = None,
    ) -> bool:
        """Queue a created or moved node for ``skynav/<v>/nodes`` (``skynav.node/1``), stamped now
        (``clock``/``unix_clock``) unless times are given. Returns False when the queue is full
        (the node is dropped and counted). Raises :class:`~payloads.PayloadError` for a bad event.
        """
        lane = self._lane
        if lane is None:
            raise ZenohOutputError("the Zenoh output is not open")
        t = self._clock() if t_mono is None else t_mono
        unix = self._unix_clock() if unix_time_s is None else unix_time_s
        return lane.offer_node(payloads.encode_node(self.vehicle, node, event, t, unix))

    def publish_status(self, status: StatusReport) -> bool:
        """Queue the status for ``skynav/<v>/status`` (``skynav.status/1``); only the latest
        waiting one is sent. ``unix`` is ``unix_clock()`` now (the report describes the present).
        The output's own :meth:`stats` are added to the counters as ``zenoh_<name>`` (unless the
        caller already set them). The caller publishes on change and at 1 Hz.
        """
        lane = self._lane
        if lane is None:
            raise ZenohOutputError("the Zenoh output is not open")
        all_counters = dict(status.counters)
        for name, value in self.stats().items():
            all_counters.setdefault(f"zenoh_{name}", value)
        report = dataclasses.replace(status, counters=all_counters)
        data = payloads.encode_status_report(self.vehicle, report, self._unix_clock())
        return lane.offer_status(data)

    def stats(self) -> dict[str, int]:
        """Counters: ``<leaf>_published`` (heading, pose, nodes, status), ``map_replies``,
        ``nodes_dropped`` (queue full or unsent at close), ``status_dropped`` (superseded before
        it was sent), ``errors`` (puts and map replies Zenoh refused, map providers that raised),
        the totals ``published`` and ``dropped``, and ``nodes_queued`` (waiting for the worker)."""
        lane = self._lane
        out = {f"{leaf}_published": self._published[leaf] for leaf in _LEAVES}
        out["map_replies"] = self._published["map"]
        out["nodes_dropped"] = self._unsent["nodes"] + (lane.nodes_dropped if lane else 0)
        out["status_dropped"] = self._unsent["status"] + (lane.status_dropped if lane else 0)
        out["errors"] = sum(self._errors.values())
        out["published"] = sum(self._published.values())
        out["dropped"] = out["nodes_dropped"] + out["status_dropped"]
        out["nodes_queued"] = lane.nodes_queued if lane is not None else 0
        return out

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
        # never waits for its timeout because of us (Zenoh < 1.4 has no Query.drop: there the
        # final answer goes when the query object is freed, at the end of this callback).
        try:
            self._answer_map_query(query)
        finally:
            drop = getattr(query, "drop", None)
            if drop is not None:
                drop()

    def _answer_map_query(self, query: zenoh.Query) -> None:
        signer = self._signer
        if self.map_provider is None or signer is None:
            query.reply_err("skynav: this daemon has no map provider")
            return
        try:
            data = self._encoded_map()
        except Exception as exc:  # noqa: BLE001 - a provider bug must not kill Zenoh's thread
            self._errors["map"] += 1
            log.exception("map provider failed")
            query.reply_err(f"skynav: map unavailable: {exc}")
            return
        key = self.key("map")
        try:
            query.reply(
                key,
                data,
                encoding=zenoh.Encoding.APPLICATION_JSON.with_schema(payloads.MAP_SCHEMA),
                attachment=signer.for_reply(key, data, str(query.parameters)),
            )
        except zenoh.ZError as exc:
            self._errors["map"] += 1
            log.warning("zenoh map reply failed: %s", short_error(exc))
            return
        self._published["map"] += 1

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
                f"cannot subscribe to {self.key(leaf)!r}: {short_error(exc)}"
            ) from exc
        return bridge
