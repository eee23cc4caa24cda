"""docs/zenoh.md's reader example against ``skynav run --simulate``, as a new user runs it: the
endpoint read from the simulated run's log line, ``KEY_FILE = ""`` (the simulated daemon does not
sign), nothing else changed."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest
from test_zenoh_docs import example

LINE = re.compile(r"zenoh: peer listening on (tcp/127\.0\.0\.1:\d+); keys skynav/(\w+)/\.\.\.; "
                  r"unsigned \(no signing_key\)")


@pytest.mark.slow
def test_the_reader_example_runs_against_the_simulated_daemon(tmp_path: Path) -> None:
    daemon = subprocess.Popen(
        [sys.executable, "-m", "skynav.cli", "run", "--simulate", "--duration", "40",
         "--out", str(tmp_path / "sim")],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=dict(os.environ))
    try:
        endpoint = vehicle = None
        is_open = False
        deadline = time.monotonic() + 240  # a cold numba cache compiles first
        assert daemon.stderr is not None
        while not is_open and time.monotonic() < deadline:
            line = daemon.stderr.readline()
            if not line:
                break
            match = LINE.search(line)
            if match:
                endpoint, vehicle = match.groups()
            is_open = endpoint is not None and "zenoh output open" in line
        assert endpoint, "the simulated run never said where it listens"
        assert is_open, "the simulated run never opened its Zenoh output"
        assert vehicle == "rover1"
        code = example()
        for old, new in (('"tcp/127.0.0.1:7447"', repr(endpoint)),
                         ('KEY_FILE = "/etc/skynav/zenoh/rover1.hmac"', 'KEY_FILE = ""'),
                         ("LISTEN_S = 10.0", "LISTEN_S = 3.0")):
            assert old in code, f"the example no longer has {old}"
            code = code.replace(old, new)
        proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                              timeout=90.0)
    finally:
        daemon.terminate()
        try:
            daemon.wait(30)
        except subprocess.TimeoutExpired:
            daemon.kill()
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert "SampleKind.PUT skynav/rover1/alive" in lines
    assert any(line.startswith("rover1 HeadingMessage(") for line in lines), lines[:20]
    assert not [line for line in lines if line.startswith("rejected")]
