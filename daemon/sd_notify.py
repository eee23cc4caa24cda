"""systemd service notifications (``sd_notify``) and a liveness-gated watchdog.

Why a hand-written client: the protocol is one datagram of newline-separated ``KEY=VALUE``
lines sent to the ``AF_UNIX`` ``SOCK_DGRAM`` socket named by ``$NOTIFY_SOCKET`` (a file-system
path, or a name in the abstract namespace when it starts with ``@``). That is a few lines of the
standard library. The PyPI ``sdnotify`` package is unmaintained, and systemd's own Python bindings
(``systemd-python``) need the libsystemd headers and a C compiler on the rover; neither is worth
a dependency.

When the process was not started by systemd (no ``$NOTIFY_SOCKET``), every call is a no-op, so the
daemon runs unchanged from a shell, in tests and in replays.

:class:`Watchdog` sends ``WATCHDOG=1`` at half of systemd's watchdog interval, but only while
every registered liveness check is fresh: the event loop calls ``beat("loop")``, the core-step
thread calls ``beat("core")``, and if either stops, the pings stop and systemd restarts the service
after ``WatchdogSec``. A watchdog that pinged from its own thread regardless would only prove that
*that* thread is alive.

Use::

    notifier = Notifier.from_env()
    watchdog = Watchdog(notifier)
    watchdog.register("loop", max_age_s=1.0)   # beat("loop") from a 1 Hz (or faster) loop task
    watchdog.register("core", max_age_s=2.0)   # beat("core") after each core step
    ...                                        # open devices, compile the core
    notifier.ready("mode: nominal")
    watchdog.start()                           # systemd arms its watchdog at READY=1
    ...
    notifier.stopping(); watchdog.stop()

Times are seconds of the monotonic clock (``time.monotonic``) unless a name says otherwise.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass

__all__ = ["Notifier", "Watchdog"]

log = logging.getLogger(__name__)

# systemd reads the datagram with a bounded buffer; a status line longer than this is truncated
# by us rather than dropped by the manager.
_MAX_STATUS_CHARS = 1024
# A blocked notification socket (manager busy, receive queue full) must not stall the caller, which
# may be the event loop; after this long the message is dropped and logged.
_SEND_TIMEOUT_S = 0.5


def _socket_address(name: str) -> str | None:
    """Translate ``$NOTIFY_SOCKET`` into an address for ``socket.sendto`` (None: unsupported).

    ``@name`` is Linux's abstract namespace, spelled with a leading NUL byte at the socket layer.
    Only absolute paths and abstract names are AF_UNIX addresses; newer systemd also accepts
    ``vsock:`` addresses for virtual machines, which a rover never needs.
    """
    if name.startswith("@") and len(name) > 1:
        return "\0" + name[1:]
    if name.startswith("/"):
        return name
    return None


def _watchdog_interval_from_env(environ: Mapping[str, str], pid: int) -> float | None:
    """The watchdog interval (s) from ``$WATCHDOG_USEC``/``$WATCHDOG_PID``, None when not for us.

    Follows ``sd_watchdog_enabled(3)``: ``WATCHDOG_USEC`` is a positive integer of microseconds,
    and when ``WATCHDOG_PID`` is set the watchdog applies to that process only (a child that
    inherited the environment must not ping on its parent's behalf).
    """
    usec_text = environ.get("WATCHDOG_USEC")
    if not usec_text:
        return None
    try:
        usec = int(usec_text)
    except ValueError:
        log.warning("ignoring WATCHDOG_USEC=%r: not an integer", usec_text)
        return None
    if usec <= 0:
        return None
    pid_text = environ.get("WATCHDOG_PID")
    if pid_text:
        try:
            if int(pid_text) != pid:
                return None
        except ValueError:
            log.warning("ignoring WATCHDOG_PID=%r: not an integer", pid_text)
            return None
    return usec / 1e6


class Notifier:
    """A client of systemd's notification socket; every method is a no-op when not under systemd.

    Thread-safe: one socket, guarded by a lock, is shared by all callers. Send failures (the manager
    went away, the queue is full) are logged once and reported by the return value, never raised:
    a notification must not take the daemon down.

    Parameters
    ----------
    socket_name:
        ``$NOTIFY_SOCKET``: an absolute path or ``@abstract-name``; None or "" disables it.
    watchdog_interval_s:
        systemd's watchdog interval (s), None when the manager expects no keep-alive pings.
    """

    def __init__(self, socket_name: str | None, watchdog_interval_s: float | None = None) -> None:
        self._address = _socket_address(socket_name) if socket_name else None
        if socket_name and self._address is None:
            log.warning("NOTIFY_SOCKET=%r is not an AF_UNIX path or @name; notifications disabled",
                        socket_name)
        self._watchdog_interval_s = watchdog_interval_s if self._address else None
        self._sock: socket.socket | None = None
        self._lock = threading.Lock()
        self._warned = False

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None,
                 unset_environment: bool = False) -> Notifier:
        """Build from ``$NOTIFY_SOCKET``, ``$WATCHDOG_USEC`` and ``$WATCHDOG_PID``.

        ``environ`` defaults to ``os.environ``. With ``unset_environment`` the three variables are
        removed from ``os.environ`` afterwards, so that child processes (compilers, helpers) do not
        talk to systemd as if they were the service.
        """
        env = os.environ if environ is None else environ
        notifier = cls(env.get("NOTIFY_SOCKET"), _watchdog_interval_from_env(env, os.getpid()))
        if unset_environment:
            for name in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"):
                os.environ.pop(name, None)
        return notifier

    @property
    def enabled(self) -> bool:
        """True when a notification socket is configured (the process runs under systemd)."""
        return self._address is not None

    def watchdog_interval_s(self) -> float | None:
        """systemd's watchdog timeout ``WatchdogSec`` (s), or None when no pings are expected."""
        return self._watchdog_interval_s

    def notify(self, *assignments: str) -> bool:
        """Send ``KEY=VALUE`` assignments as one datagram; True when sent, False if off/failed."""
        if self._address is None:
            return False
        payload = "\n".join(assignments).encode("utf-8", errors="replace")
        with self._lock:
            try:
                if self._sock is None:
                    self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
                    self._sock.settimeout(_SEND_TIMEOUT_S)
                self._sock.sendto(payload, self._address)
            except OSError as e:
                if not self._warned:
                    # Once: a vanished manager would otherwise flood the log at the ping rate.
                    log.warning("sd_notify to %r failed: %s", self._address.replace("\0", "@"), e)
                    self._warned = True
                return False
        return True

    def ready(self, status: str | None = None) -> bool:
        """Tell systemd that start-up is complete (``READY=1``), optionally with a status line."""
        if status is None:
            return self.notify("READY=1")
        return self.notify("READY=1", "STATUS=" + _one_line(status))

    def status(self, text: str) -> bool:
        """Set the free-form status shown by ``systemctl status`` (``STATUS=``; one line)."""
        return self.notify("STATUS=" + _one_line(text))

    def watchdog(self) -> bool:
        """One keep-alive ping (``WATCHDOG=1``)."""
        return self.notify("WATCHDOG=1")

    def stopping(self) -> bool:
        """Tell systemd that the service is shutting down (``STOPPING=1``)."""
        return self.notify("STOPPING=1")

    def extend_timeout(self, seconds: float) -> bool:
        """Ask for ``seconds`` more before the start/stop timeout fires (``EXTEND_TIMEOUT_USEC=``).

        Useful while numba compiles on a cold cache, which can outlast ``TimeoutStartSec``.
        """
        return self.notify(f"EXTEND_TIMEOUT_USEC={max(0, round(seconds * 1e6))}")

    def close(self) -> None:
        """Close the socket; a later notification opens a new one."""
        with self._lock:
            if self._sock is not None:
                self._sock.close()
                self._sock = None


def _one_line(text: str) -> str:
    # A newline would start a new assignment in the datagram and let the text forge e.g. READY=1.
    return " ".join(text.splitlines())[:_MAX_STATUS_CHARS]


@dataclass
class _Check:
    max_age_s: float
    last_beat: float


class Watchdog:
    """Keep-alive pings gated on liveness checks.

    Register one check per part that must stay alive, with the longest acceptable silence (s);
    each part calls :meth:`beat` from its own thread. :meth:`tick` pings ``WATCHDOG=1`` when every
    check is fresh, and :meth:`start` runs :meth:`tick` every ``interval_s / 2`` on a daemon
    thread. A stale check is logged once (naming it and its age), and again only after it recovered
    and went stale anew. With no check registered, nothing contradicts liveness: the pings flow.

    All methods are thread-safe.

    Parameters
    ----------
    notifier:
        Where the pings go.
    interval_s:
        systemd's watchdog interval (s); default ``notifier.watchdog_interval_s()``. None: no
        pings are expected and :meth:`start` starts no thread (beats are then merely recorded).
    clock:
        Monotonic time source (s); injectable for tests.
    """

    def __init__(self, notifier: Notifier, interval_s: float | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self._notifier = notifier
        self._interval_s = notifier.watchdog_interval_s() if interval_s is None else interval_s
        if self._interval_s is not None and not self._interval_s > 0:
            raise ValueError(f"interval_s must be > 0, got {self._interval_s!r}")
        self._clock = clock
        self._checks: dict[str, _Check] = {}
        self._reported: set[str] = set()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def ping_period_s(self) -> float | None:
        """Time between pings (s): half of systemd's interval (``sd_watchdog_enabled(3)``)."""
        return None if self._interval_s is None else self._interval_s / 2

    def register(self, name: str, max_age_s: float) -> None:
        """Add (or re-arm) a check; it counts as fresh for ``max_age_s`` from now (start grace)."""
        if not max_age_s > 0:
            raise ValueError(f"max_age_s must be > 0, got {max_age_s!r}")
        with self._lock:
            self._checks[name] = _Check(max_age_s, self._clock())
            self._reported.discard(name)

    def unregister(self, name: str) -> None:
        """Remove a check (a part that stopped on purpose); unknown names are ignored."""
        with self._lock:
            self._checks.pop(name, None)
            self._reported.discard(name)

    def beat(self, name: str) -> None:
        """Mark check ``name`` alive now. Raises KeyError for a name never registered (a typo)."""
        now = self._clock()
        with self._lock:
            self._checks[name].last_beat = now

    def stale(self) -> dict[str, float]:
        """The checks that are stale now: name -> age of the last beat (s)."""
        now = self._clock()
        with self._lock:
            return {n: now - c.last_beat for n, c in self._checks.items()
                    if now - c.last_beat > c.max_age_s}

    def tick(self) -> bool:
        """Ping once if every check is fresh; True when a ping was sent."""
        stale = self.stale()
        with self._lock:
            newly = [n for n in stale if n not in self._reported and n in self._checks]
            recovered = [n for n in self._reported if n not in stale]
            self._reported.difference_update(recovered)
            self._reported.update(newly)
        for name in newly:
            log.warning("watchdog: liveness check %r is stale (last beat %.2f s ago); "
                        "keep-alive pings withheld", name, stale[name])
        for name in recovered:
            log.info("watchdog: liveness check %r is fresh again", name)
        if stale:
            return False
        return self._notifier.watchdog()

    def start(self) -> bool:
        """Start the ping thread; False (and no thread) when systemd expects no pings."""
        period = self.ping_period_s
        if period is None:
            return False
        with self._lock:
            if self._thread is not None:
                return True
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, args=(period,),
                                            name="sd-watchdog", daemon=True)
            self._thread.start()
        return True

    def stop(self, timeout_s: float = 1.0) -> None:
        """Stop the ping thread (waits up to ``timeout_s``)."""
        self._stop.set()
        with self._lock:
            thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout_s)

    def _run(self, period: float) -> None:
        # Event.wait, not sleep: stop() ends the thread at once instead of up to a period later.
        while not self._stop.is_set():
            self.tick()
            self._stop.wait(period)

    def __enter__(self) -> Watchdog:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
