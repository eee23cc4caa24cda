"""sd_notify client and liveness-gated watchdog, against a real AF_UNIX datagram socket.

The reference is the protocol as systemd reads it: one datagram per notification, newline-separated
``KEY=VALUE`` lines, the sender identified by the kernel's SCM_CREDENTIALS (which NotifyAccess=main
checks against the main PID).
"""

from __future__ import annotations

import logging
import os
import socket
import struct
import tempfile
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from skynav.sd_notify import Notifier, Watchdog


class Receiver:
    """A bound AF_UNIX datagram socket standing in for systemd's notification socket."""

    def __init__(self, name: str) -> None:
        self.name = name  # as it would appear in $NOTIFY_SOCKET
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind("\0" + name[1:] if name.startswith("@") else name)
        # Ask the kernel to attach the sender's pid/uid/gid, as systemd does.
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_PASSCRED, 1)

    def recv(self, timeout_s: float = 2.0) -> tuple[bytes, int | None]:
        """One datagram and the sender's pid (from SCM_CREDENTIALS)."""
        self.sock.settimeout(timeout_s)
        data, ancdata, _, _ = self.sock.recvmsg(4096, socket.CMSG_SPACE(struct.calcsize("3i")))
        pid = None
        for level, kind, payload in ancdata:
            if level == socket.SOL_SOCKET and kind == socket.SCM_CREDENTIALS:
                pid, _uid, _gid = struct.unpack("3i", payload[: struct.calcsize("3i")])
        return data, pid

    def collect(self, duration_s: float) -> list[bytes]:
        """All datagrams that arrive within ``duration_s``."""
        out: list[bytes] = []
        deadline = time.monotonic() + duration_s
        while (left := deadline - time.monotonic()) > 0:
            try:
                out.append(self.recv(timeout_s=left)[0])
            except TimeoutError:
                break
        return out

    def drain(self) -> list[bytes]:
        return self.collect(0.01)

    def close(self) -> None:
        self.sock.close()


@pytest.fixture(params=["path", "abstract"])
def receiver(request: pytest.FixtureRequest) -> Iterator[Receiver]:
    if request.param == "path":
        # A short directory: AF_UNIX paths are limited to 107 bytes; tmp_path can be longer.
        with tempfile.TemporaryDirectory(prefix="sdn") as d:
            r = Receiver(str(Path(d) / "notify"))
            yield r
            r.close()
    else:
        r = Receiver(f"@skynav-test-{uuid.uuid4().hex}")
        yield r
        r.close()


def test_notifications_arrive_as_systemd_reads_them(receiver: Receiver) -> None:
    n = Notifier.from_env({"NOTIFY_SOCKET": receiver.name})
    assert n.enabled
    assert n.ready()
    assert receiver.recv() == (b"READY=1", os.getpid())
    assert n.status("mode: no sky (low DoP), heading from gyro")
    assert receiver.recv()[0] == b"STATUS=mode: no sky (low DoP), heading from gyro"
    assert n.watchdog()
    assert receiver.recv()[0] == b"WATCHDOG=1"
    assert n.stopping()
    assert receiver.recv()[0] == b"STOPPING=1"
    assert n.extend_timeout(1.5)
    assert receiver.recv()[0] == b"EXTEND_TIMEOUT_USEC=1500000"
    assert n.ready(status="running")
    assert receiver.recv()[0].split(b"\n") == [b"READY=1", b"STATUS=running"]
    n.close()


def test_status_cannot_inject_assignments(receiver: Receiver) -> None:
    n = Notifier.from_env({"NOTIFY_SOCKET": receiver.name})
    n.status("degraded\nREADY=1\r\nWATCHDOG=1")
    lines = receiver.recv()[0].split(b"\n")
    assert len(lines) == 1 and lines[0].startswith(b"STATUS=degraded")


def test_pings_from_another_thread_carry_the_main_pid(receiver: Receiver) -> None:
    # NotifyAccess=main accepts only datagrams whose SCM_CREDENTIALS pid is the main PID; a thread's
    # datagram must carry the process id, not a thread id.
    n = Notifier.from_env({"NOTIFY_SOCKET": receiver.name})
    t = threading.Thread(target=n.watchdog)
    t.start()
    t.join()
    assert receiver.recv() == (b"WATCHDOG=1", os.getpid())


def test_no_op_outside_systemd() -> None:
    n = Notifier.from_env({})
    assert not n.enabled
    assert n.watchdog_interval_s() is None
    assert n.ready() is False and n.status("x") is False and n.watchdog() is False
    assert n.stopping() is False


@pytest.mark.parametrize("name", ["relative/notify", "vsock:2:1234", "@"])
def test_unsupported_socket_names_disable_the_notifier(name: str) -> None:
    n = Notifier.from_env({"NOTIFY_SOCKET": name, "WATCHDOG_USEC": "5000000"})
    assert not n.enabled and n.watchdog_interval_s() is None and n.ready() is False


def test_a_vanished_socket_is_reported_not_raised(caplog: pytest.LogCaptureFixture) -> None:
    with tempfile.TemporaryDirectory(prefix="sdn") as d:
        n = Notifier.from_env({"NOTIFY_SOCKET": str(Path(d) / "absent")})
        with caplog.at_level(logging.WARNING, logger="skynav.sd_notify"):
            assert n.watchdog() is False
            assert n.watchdog() is False
    assert len([r for r in caplog.records if "sd_notify" in r.getMessage()]) == 1


@pytest.mark.parametrize(
    ("env", "expected"),
    [
        ({"WATCHDOG_USEC": "5000000"}, 5.0),
        ({"WATCHDOG_USEC": "250000", "WATCHDOG_PID": str(os.getpid())}, 0.25),
        ({"WATCHDOG_USEC": "5000000", "WATCHDOG_PID": str(os.getpid() + 1)}, None),  # a parent's
        ({"WATCHDOG_USEC": "0"}, None),
        ({"WATCHDOG_USEC": "-5"}, None),
        ({"WATCHDOG_USEC": "5s"}, None),
        ({"WATCHDOG_USEC": "5000000", "WATCHDOG_PID": "me"}, None),
        ({}, None),
    ],
)
def test_watchdog_interval_from_env(env: dict[str, str], expected: float | None) -> None:
    n = Notifier.from_env({"NOTIFY_SOCKET": "@skynav-unused", **env})
    assert n.watchdog_interval_s() == expected


def test_watchdog_interval_needs_a_socket() -> None:
    assert Notifier.from_env({"WATCHDOG_USEC": "5000000"}).watchdog_interval_s() is None


def test_from_env_reads_and_can_unset_the_process_environment(
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("NOTIFY_SOCKET", "@skynav-unused")
    monkeypatch.setenv("WATCHDOG_USEC", "2000000")
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    n = Notifier.from_env(unset_environment=True)
    assert n.enabled and n.watchdog_interval_s() == 2.0
    assert not {"NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"} & set(os.environ)


# --- Watchdog -------------------------------------------------------------------------------------


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_ping_period_is_half_the_interval() -> None:
    n = Notifier.from_env({"NOTIFY_SOCKET": "@skynav-unused", "WATCHDOG_USEC": "5000000"})
    assert Watchdog(n).ping_period_s == 2.5
    assert Watchdog(Notifier.from_env({})).ping_period_s is None


def test_no_thread_when_systemd_expects_no_pings() -> None:
    wd = Watchdog(Notifier.from_env({}))
    assert wd.start() is False
    wd.register("loop", 1.0)
    wd.beat("loop")  # harmless
    wd.stop()


def test_beat_of_an_unregistered_check_is_an_error() -> None:
    wd = Watchdog(Notifier.from_env({}))
    with pytest.raises(KeyError):
        wd.beat("lopo")
    with pytest.raises(ValueError):
        wd.register("loop", 0.0)


def test_stale_check_withholds_pings_and_is_logged_once(
        receiver: Receiver, caplog: pytest.LogCaptureFixture) -> None:
    clock = FakeClock()
    n = Notifier.from_env({"NOTIFY_SOCKET": receiver.name})
    wd = Watchdog(n, interval_s=2.0, clock=clock)
    assert wd.tick()  # no check registered: nothing contradicts liveness
    wd.register("loop", 1.0)
    wd.register("core", 1.0)
    clock.t += 0.9  # both within their start-up grace
    assert wd.tick()
    assert receiver.recv()[0] == b"WATCHDOG=1" and receiver.recv()[0] == b"WATCHDOG=1"
    with caplog.at_level(logging.INFO, logger="skynav.sd_notify"):
        clock.t += 0.2  # 1.1 s since registration: both stale
        wd.beat("loop")
        assert wd.stale() == {"core": pytest.approx(1.1)}
        assert not wd.tick() and not wd.tick()
        clock.t += 0.5
        assert not wd.tick()
        assert receiver.drain() == []
        warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
        assert len(warnings) == 1 and "'core'" in warnings[0] and "'loop'" not in warnings[0]
        wd.beat("core")
        wd.beat("loop")
        assert wd.tick()
        assert receiver.recv()[0] == b"WATCHDOG=1"
        assert any("'core'" in r.getMessage() and r.levelno == logging.INFO
                   for r in caplog.records)
    wd.unregister("core")
    clock.t += 5.0
    wd.beat("loop")
    assert wd.tick()  # a removed check no longer gates


class CountingNotifier(Notifier):
    def __init__(self) -> None:
        super().__init__(None)
        self.pings = 0

    def watchdog(self) -> bool:
        self.pings += 1
        return True


ops = st.lists(st.one_of(
    st.tuples(st.just("register"), st.sampled_from("abc"), st.integers(1, 50)),
    st.tuples(st.just("beat"), st.sampled_from("abc"), st.just(0)),
    st.tuples(st.just("unregister"), st.sampled_from("abc"), st.just(0)),
    st.tuples(st.just("advance"), st.just(""), st.integers(0, 60)),
    st.tuples(st.just("tick"), st.just(""), st.just(0)),
), max_size=40)


@settings(max_examples=150, deadline=None)
@given(ops)
def test_pings_match_a_plain_reference_model(sequence: list[tuple[str, str, int]]) -> None:
    # Reference: a ping happens at a tick iff every registered check was beaten (or registered) at
    # most its max age ago. Time in integer milliseconds so that ages are exact.
    clock = FakeClock()
    clock.t = 0.0
    n = CountingNotifier()
    wd = Watchdog(n, interval_s=1.0, clock=clock)
    last: dict[str, tuple[float, float]] = {}  # name -> (last beat, max age)
    expected_pings = 0
    for op, name, arg in sequence:
        if op == "register":
            wd.register(name, arg / 1000)
            last[name] = (clock.t, arg / 1000)
        elif op == "beat":
            if name in last:
                wd.beat(name)
                last[name] = (clock.t, last[name][1])
            else:
                with pytest.raises(KeyError):
                    wd.beat(name)
        elif op == "unregister":
            wd.unregister(name)
            last.pop(name, None)
        elif op == "advance":
            clock.t += arg / 1000
        else:
            fresh = all(clock.t - t0 <= age for t0, age in last.values())
            expected_pings += fresh
            assert wd.tick() == fresh
    assert n.pings == expected_pings


def test_pings_stop_while_a_thread_stops_beating_and_resume(receiver: Receiver) -> None:
    """Real threads and the real clock: WatchdogSec = 0.2 s, so a ping every 0.1 s."""
    n = Notifier.from_env({"NOTIFY_SOCKET": receiver.name, "WATCHDOG_USEC": "200000"})
    wd = Watchdog(n)
    max_age = 0.15
    wd.register("loop", max_age)
    wd.register("core", max_age)

    def beater(name: str, stop: threading.Event) -> None:
        while not stop.is_set():
            wd.beat(name)
            stop.wait(0.01)

    loop_stop, core_stop = threading.Event(), threading.Event()
    threads = [threading.Thread(target=beater, args=("loop", loop_stop), daemon=True),
               threading.Thread(target=beater, args=("core", core_stop), daemon=True)]
    for t in threads:
        t.start()
    with wd:
        healthy = receiver.collect(0.6)
        assert healthy.count(b"WATCHDOG=1") >= 3, healthy  # about 6 expected

        core_stop.set()  # the core thread hangs; the loop keeps beating
        threads[1].join()
        time.sleep(max_age + 0.1 + 0.1)  # stale after max_age; one ping may be in flight
        receiver.drain()
        assert receiver.collect(0.5) == []
        assert wd.stale().keys() == {"core"}

        core_stop.clear()
        threads[1] = threading.Thread(target=beater, args=("core", core_stop), daemon=True)
        threads[1].start()
        resumed = receiver.collect(0.6)
        assert resumed.count(b"WATCHDOG=1") >= 3, resumed
    loop_stop.set()
    core_stop.set()
    for t in threads:
        t.join()
    # stop() ended the ping thread: nothing more arrives.
    receiver.drain()
    assert receiver.collect(0.25) == []
