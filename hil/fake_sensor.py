"""A fake serial skylight sensor on a pseudo-terminal.

The daemon opens ``path`` (a symlink to the pty's slave side, like udev's ``/dev/skylight``)
exactly as it
would open a USB serial device. A writer thread sends one ``$PSKYR`` sentence per unit at
``rate_hz``
from a channel provider (the sky simulator), using the project's own encoder, and can inject faults:
a garbage burst, a stall, an unplug (the pty closes and the symlink vanishes) and a replug (a new
pty,
the symlink re-pointed).
"""

from __future__ import annotations

import contextlib
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from skynav.drivers.skylight_protocol import encode_pskyr


class FakeSkylightSensor:
    """Writes ``$PSKYR`` per unit; ``channels()`` gives (K, 4) counts (I0, I45, I90, I135)."""

    def __init__(
        self,
        path: str | Path,
        channels: Callable[[], np.ndarray | None],
        rate_hz: float = 10.0,
        seed: int = 0,
    ) -> None:
        self.path = Path(path)
        self.channels = channels
        self.rate_hz = rate_hz
        self._rng = np.random.default_rng(seed)
        self._master: int | None = None
        self._slave: int | None = None
        self._stop = threading.Event()
        self.stalled = threading.Event()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._t0 = time.monotonic()
        self.sentences_written = 0
        self.garbage_bytes_written = 0

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> FakeSkylightSensor:
        self.plug()
        self._thread = threading.Thread(target=self._run, daemon=True, name="fake-skylight")
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self.unplug()

    def plug(self) -> None:
        """Create a new pty and point the symlink at it (a replug)."""
        with self._lock:
            master, slave = os.openpty()
            # a real serial line never blocks its sender: when nobody reads, bytes are lost
            os.set_blocking(master, False)
            self._master, self._slave = master, slave
            tmp = self.path.with_name(self.path.name + ".new")
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
            tmp.symlink_to(os.ttyname(slave))
            os.replace(tmp, self.path)

    def unplug(self) -> None:
        """Close the pty and remove the symlink (the device vanished)."""
        with self._lock:
            with contextlib.suppress(FileNotFoundError):
                self.path.unlink()
            for fd in (self._master, self._slave):
                if fd is not None:
                    with contextlib.suppress(OSError):
                        os.close(fd)
            self._master = self._slave = None

    # ------------------------------------------------------------------ faults
    def garbage(self, n_bytes: int = 2000) -> None:
        """Write random bytes (a noisy line)."""
        self._write(self._rng.integers(0, 256, n_bytes, dtype=np.uint8).tobytes())
        self.garbage_bytes_written += n_bytes

    # ------------------------------------------------------------------ writer
    def _write(self, data: bytes) -> None:
        with self._lock:
            if self._master is None:
                return
            # nobody reading (buffer full) or closed: a real line just loses the bytes
            with contextlib.suppress(OSError):
                os.write(self._master, data)

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        next_t = time.monotonic()
        while not self._stop.is_set():
            if not self.stalled.is_set():
                ch = self.channels()
                if ch is not None:
                    t_ms = int((time.monotonic() - self._t0) * 1000.0)
                    out = b"".join(
                        encode_pskyr(t_ms, k, *(float(round(v, 3)) for v in ch[k]))
                        for k in range(ch.shape[0])
                    )
                    self._write(out)
                    self.sentences_written += ch.shape[0]
            next_t += period
            time.sleep(max(0.0, next_t - time.monotonic()))
