"""The daemon as a whole: command line, systemd notification and watchdog, the simulated run.

The supervisor runs in-process against the real simulators (a pty speaking the serial protocol, a
pymavlink autopilot on UDP, Zenoh on loopback); the command line runs as a real subprocess.
"""

from __future__ import annotations

import asyncio
import io
import json
import logging
import os
import re
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from skynav import config
from skynav.hil.rig import SimRig
from skynav.hil.rover_sim import SimConfig
from skynav.hil.simulate import run_simulated, simulated_config
from skynav.status_line import StatusLine, format_elapsed
from skynav.supervisor import Supervisor

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "systemd" / "skynav.toml"


def _skynav(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "skynav.cli", *args], capture_output=True, text=True, timeout=120
    )


def test_config_check_and_show_from_the_command_line(tmp_path: Path) -> None:
    ok = _skynav("config", "check", str(EXAMPLE))
    assert ok.returncode == 0, ok.stderr
    assert "ok" in ok.stdout
    bad = tmp_path / "bad.toml"
    bad.write_text("[publisher]\nrate_hz = 1000\n")
    res = _skynav("config", "check", str(bad))
    assert res.returncode == 2
    err = res.stderr.strip().splitlines()
    assert (
        len(err) == 1 and "publisher.rate_hz = 1000 is invalid" in err[0]
    )  # one line, no traceback
    shown = _skynav("config", "show", str(EXAMPLE))
    assert shown.returncode == 0
    # what `show` prints is itself a valid configuration equal to the file's effective one
    again = tmp_path / "shown.toml"
    again.write_text(shown.stdout)
    assert config.to_toml(config.load(again)) == config.to_toml(config.load(EXAMPLE))  # NaN-safe


def test_the_readme_simulated_run_with_its_relative_output_folder(tmp_path: Path) -> None:
    """The README's first command as a user types it: `--out` defaults to a relative folder, in
    which the simulators make their devices; the configuration wants absolute device paths."""
    res = subprocess.run(
        [sys.executable, "-m", "skynav.cli", "run", "--simulate", "--duration", "4"],
        capture_output=True, text=True, timeout=300, cwd=tmp_path, stdin=subprocess.DEVNULL)
    assert res.returncode == 0, res.stderr[-2000:]
    summary = json.loads((tmp_path / "skynav-sim" / "summary.json").read_text(encoding="utf-8"))
    assert summary["exit_code"] == 0 and summary["odometry_messages"] > 0


def test_a_corrupt_map_is_a_clear_error_and_is_not_touched(tmp_path: Path) -> None:
    state = tmp_path / "state"
    state.mkdir()
    garbage = b"this is not a map" * 100
    (state / "map.sqlite").write_bytes(garbage)
    cfg = tmp_path / "c.toml"
    cfg.write_text(
        f'[vehicle]\nstate_dir = "{state}"\n[skylight]\nsource = "none"\n'
        '[camera]\nsource = "none"\n[mavlink]\nenabled = false\n[zenoh]\nenabled = false\n'
    )
    res = _skynav("run", "--config", str(cfg), "--duration", "1")
    assert res.returncode == 2
    assert "map store" in res.stderr and "Traceback" not in res.stderr
    assert (state / "map.sqlite").read_bytes() == garbage


class _NotifyListener:
    """A NOTIFY_SOCKET that records every datagram with its arrival time."""

    def __init__(self, path: Path) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.settimeout(0.2)
        self.messages: list[tuple[float, str]] = []
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            self.messages.append((time.monotonic(), data.decode()))

    def times(self, key: str) -> list[float]:
        return [t for t, m in self.messages if key in m.split("\n")]

    def close(self) -> None:
        self._stop.set()
        self.thread.join(1.0)
        self.sock.close()


@pytest.mark.slow
def test_notify_ready_then_watchdog_pings_that_stop_when_the_core_stalls(tmp_path, monkeypatch):
    listener = _NotifyListener(tmp_path / "notify.sock")
    monkeypatch.setenv("NOTIFY_SOCKET", str(tmp_path / "notify.sock"))
    monkeypatch.setenv("WATCHDOG_USEC", "600000")  # pings every 0.3 s
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    rig = SimRig(SimConfig(seed=2, laps=1, side_m=20.0), tmp_path / "sim")
    cfg = simulated_config(config.from_dict({}), rig, tmp_path / "sim")
    release = threading.Event()
    stalled_at: list[float] = []

    async def scenario() -> None:
        sup = Supervisor(cfg, duration_s=14.0, core_stall_s=1.0, simulator=rig)
        task = asyncio.create_task(sup.run())
        while not listener.times("READY=1"):
            await asyncio.sleep(0.05)
        await asyncio.sleep(3.0)
        real_step = sup.core.nav.step

        def stuck_step(*a, **k):  # the core step never returns (a hung kernel)
            release.wait(20.0)
            return real_step(*a, **k)

        sup.core.nav.step = stuck_step
        stalled_at.append(time.monotonic())
        await asyncio.sleep(5.0)
        release.set()
        await task

    rig.start()
    try:
        asyncio.run(scenario())
    finally:
        release.set()
        rig.stop()
        listener.close()
    ready = listener.times("READY=1")
    pings = listener.times("WATCHDOG=1")
    assert len(ready) == 1
    t_stall = stalled_at[0]
    before = [t for t in pings if ready[0] < t < t_stall]
    # after the stall: the check goes stale 1 s after the hung step began (the next frame, 0.1 s
    # later; more on a loaded machine), plus one ping period
    during = [t for t in pings if t_stall + 2.5 < t < t_stall + 4.5]
    assert len(before) >= 5, pings
    assert during == [], during
    assert any("STATUS=" in m for _, m in listener.messages)
    assert any("STOPPING=1" in m for _, m in listener.messages)


@pytest.mark.slow
def test_simulated_run_heading_reaches_the_autopilot_accurately(tmp_path: Path) -> None:
    summary = asyncio.run(run_simulated(config.from_dict({}), tmp_path, 15.0, seed=3))
    print(summary)
    assert summary["odometry_rate_hz"] > 30.0  # 50 Hz nominal; printed above
    assert summary["heading_error_deg_p95"] < 1.0  # against the simulator's truth
    # scored at time_usec: a stamp later than the arrival would be a heading from the future
    assert 0.0 <= summary["odometry_latency_ms_median"] < 100.0
    assert summary["heading_within_3sigma"] >= 0.99  # and the declared sigma is honest
    assert summary["nodes"] > 20
    # every node is scored against the truth at its creation, in the map's own origin
    assert summary["nodes_unscored"] == 0 and summary["nodes_scored"] == summary["nodes"]
    assert summary["node_position_error_m_max"] < 3.0
    assert summary["exit_code"] == 0
    assert Path(summary["map_png"]).stat().st_size > 1000


# ------------------------------------------------------------------------------- status line


class _Stream(io.StringIO):
    """A captured stderr that says whether it is a terminal."""

    def __init__(self, tty: bool) -> None:
        super().__init__()
        self.tty = tty

    def isatty(self) -> bool:
        return self.tty


def _as_a_terminal_shows(raw: str) -> list[str]:
    """The lines a terminal shows for ``raw``: carriage return to column 0, ESC [ K erases to the
    end of the line (ECMA-48 EL 0), newline, printable characters overwrite."""
    lines, col, i = [""], 0, 0
    while i < len(raw):
        if raw.startswith("\033[K", i):
            lines[-1] = lines[-1][:col]
            i += 3
            continue
        ch = raw[i]
        if ch == "\r":
            col = 0
        elif ch == "\n":
            lines.append("")
            col = 0
        else:
            line = lines[-1].ljust(col)
            lines[-1] = line[:col] + ch + line[col + 1:]
            col += 1
        i += 1
    return lines


def _status_and_logger(tty: bool, name: str):
    stream = _Stream(tty)
    handler = logging.StreamHandler(stream)
    handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    logger = logging.getLogger(name)
    logger.handlers[:] = [handler]
    logger.propagate = False
    logger.setLevel(logging.INFO)
    clock = iter([100.0, 101.0, 102.0, 103.0, 104.0]).__next__
    return stream, handler, logger, StatusLine(stream, clock=clock)


def test_on_a_terminal_a_log_record_erases_the_status_line_and_it_comes_back_after() -> None:
    stream, handler, logger, status = _status_and_logger(True, "skynav.test.tty")
    status.attach(logger)
    status("mode A")
    logger.info("first")
    status("mode B")
    logger.warning("second")
    status.done()
    assert _as_a_terminal_shows(stream.getvalue()) == [
        "INFO skynav.test.tty: first",
        "WARNING skynav.test.tty: second",
        "0:00:02 | mode B | out -",
        "",
    ]
    assert logger.handlers == [handler]  # done() gives logging its own handler back
    # the control: without attach, the log line is written after the status on the same line
    stream, _, logger, status = _status_and_logger(True, "skynav.test.tty2")
    status("mode A")
    logger.info("first")
    assert _as_a_terminal_shows(stream.getvalue())[0] == (
        "0:00:01 | mode A | out -INFO skynav.test.tty2: first")


def test_into_a_pipe_the_status_is_whole_lines_between_whole_log_lines() -> None:
    stream, _, logger, status = _status_and_logger(False, "skynav.test.pipe")
    status.attach(logger)
    status("mode A")
    logger.info("first")
    status("mode B")
    status.done()
    raw = stream.getvalue()
    assert "\r" not in raw and "\033" not in raw
    assert raw.splitlines() == ["0:00:01 | mode A | out -", "INFO skynav.test.pipe: first",
                                "0:00:02 | mode B | out -"]


def test_the_status_line_shows_elapsed_time_and_the_rate_sent() -> None:
    assert [format_elapsed(s) for s in (0.0, 59.9, 3600.0, 36061.0)] == [
        "0:00:00", "0:00:59", "1:00:00", "10:01:01"]
    now = [1000.0]
    status = StatusLine(_Stream(False), clock=lambda: now[0])
    status.take_counters(1001.0, {"mavlink_sent_ODOMETRY": 40, "publisher_ticks": 55})
    now[0] = 1001.0
    assert status.line("m") == "0:00:01 | m | out -"  # one report: no interval yet
    # 100 ODOMETRY in the 2 s between two reports; the publisher's ticks are not what was sent
    status.take_counters(1003.0, {"mavlink_sent_ODOMETRY": 140, "publisher_ticks": 155})
    now[0] = 1000.0 + 3725.0
    assert status.line("m") == "1:02:05 | m | out 50.0/s (to autopilot)"
    # no MAVLink output: the estimates the publisher handed out
    status = StatusLine(_Stream(False), clock=lambda: 0.0)
    status.take_counters(10.0, {"publisher_ticks": 0})
    status.take_counters(10.5, {"publisher_ticks": 12})
    assert status.line("m").endswith("| out 24.0/s (estimates)")


def test_the_simulated_run_status_line_into_a_pipe(tmp_path: Path) -> None:
    """``--status-line`` into a pipe: whole lines, each with the elapsed time and, from the
    second report on, the rate of ODOMETRY the MAVLink output sent (50 Hz nominal)."""
    res = subprocess.run(
        [sys.executable, "-m", "skynav.cli", "run", "--simulate", "--duration", "4",
         "--status-line", "--out", str(tmp_path / "sim")],
        capture_output=True, text=True, timeout=300, stdin=subprocess.DEVNULL)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "\r" not in res.stderr and "\033" not in res.stderr
    line = re.compile(r"^(\d+):(\d\d):(\d\d) \| .* \| out (-|(\d+\.\d)/s \(to autopilot\))$")
    found = [m for s in res.stderr.splitlines() if (m := line.match(s))]
    print([m[0] for m in found])
    assert len(found) >= 3, res.stderr[-2000:]
    rates = [float(m[5]) for m in found if m[5]]
    # nothing is sent before the heading is valid (0.0/s at the start), then about 50 per second
    assert rates and all(0.0 <= r <= 60.0 for r in rates) and rates[-1] > 0.0, rates
