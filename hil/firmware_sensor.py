"""The compass firmware (``firmware/``) in the loop: its host build on a pseudo-terminal.

:class:`FirmwareSkylightSensor` stands where :class:`~.fake_sensor.FakeSkylightSensor` stands
(the same pty and symlink, the same ``start``/``stop``/``stalled``), but the sentences are written
by the firmware's own code, built for the host (``firmware/host``): its scheduler, its averaging,
its encoder. Only the analogue front end is simulated: the firmware asks its ADC for a
conversion (``A <t_ms> <n_units>`` on its standard output) and this module answers with the
photodiode counts the HIL's Rayleigh sky gives at that moment (``channels()``, the rig's sky
model), rounded and clipped to the converter's range as a real ADC would.

The firmware's sources are found beside the package (a source checkout); :func:`build_host_firmware`
compiles them with the system's C compiler.
"""

from __future__ import annotations

import contextlib
import shutil
import subprocess
import threading
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from .fake_sensor import FakeSkylightSensor

FIRMWARE_DIR = Path(__file__).resolve().parents[1] / "firmware"
"""The firmware's folder in a source checkout (``hil/`` and ``firmware/`` are siblings)."""

ADC_FULL_SCALE = 32767
"""The ADS1115's single-ended full scale (counts): what the simulated converter clips at."""


class FirmwareUnavailable(RuntimeError):
    """The firmware cannot be built here (no sources, no ``make`` or no C compiler)."""


def build_host_firmware(build_dir: str | Path) -> Path:
    """Build ``skyfw_host`` and ``skyfw_vectors`` into ``build_dir`` (``make host``); returns the
    folder. Raises :class:`FirmwareUnavailable` with the reason when it cannot."""
    if not (FIRMWARE_DIR / "Makefile").exists():
        raise FirmwareUnavailable(f"no firmware sources at {FIRMWARE_DIR} (not a source checkout)")
    for tool in ("make", "cc"):
        if shutil.which(tool) is None:
            raise FirmwareUnavailable(
                f"`{tool}` is not installed (apt-get install build-essential)")
    build = Path(build_dir).resolve()
    res = subprocess.run(
        ["make", "-s", "-C", str(FIRMWARE_DIR), "host", f"BUILD={build}"],
        capture_output=True, text=True, timeout=120,
    )
    if res.returncode != 0:
        raise RuntimeError(f"the firmware's host build failed:\n{res.stdout}{res.stderr}")
    return build


class FirmwareSkylightSensor(FakeSkylightSensor):
    """The firmware's host build writing to the pty; its ADC answered from ``channels()``.

    ``channels()`` gives (K, 4) counts per unit in analyser order (I0, I45, I90, I135);
    ``wiring`` is the ADC channel of each analyser (the firmware's ``--map``), so the simulated
    board hands the firmware its channels in wiring order and the firmware has to put them back.
    ``firmware_args`` are passed on (``--mode aop``, ``--cal ...``).
    """

    def __init__(
        self,
        path: str | Path,
        channels: Callable[[], np.ndarray | None],
        executable: str | Path,
        n_units: int,
        rate_hz: float = 10.0,
        oversample: int = 4,
        wiring: Sequence[int] = (0, 1, 2, 3),
        firmware_args: Sequence[str] = (),
        seed: int = 0,
    ) -> None:
        super().__init__(path, channels, rate_hz=rate_hz, seed=seed)
        self.executable = Path(executable)
        self.n_units = int(n_units)
        self.oversample = int(oversample)
        self.wiring = tuple(int(w) for w in wiring)
        self.firmware_args = tuple(firmware_args)
        self.proc: subprocess.Popen[bytes] | None = None
        self.conversions = 0
        self.firmware_report = ""

    def start(self) -> FirmwareSkylightSensor:
        self.plug()
        assert self._master is not None
        cmd = [
            str(self.executable), "--units", str(self.n_units),
            "--rate-hz", str(round(self.rate_hz)), "--oversample", str(self.oversample),
            "--map", ",".join(map(str, self.wiring)), "--uart-fd", str(self._master),
            *self.firmware_args,
        ]
        self.proc = subprocess.Popen(
            cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
            pass_fds=(self._master,),
        )
        self._thread = threading.Thread(target=self._serve_adc, daemon=True, name="firmware-adc")
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self.proc is not None:
            with contextlib.suppress(OSError):
                assert self.proc.stdin is not None
                self.proc.stdin.close()  # end of input: the firmware's host build stops
            try:
                self.proc.wait(5.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5.0)
            assert self.proc.stderr is not None
            self.firmware_report = self.proc.stderr.read().decode(errors="replace").strip()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self.unplug()

    def conversion(self) -> list[int]:
        """One conversion of every unit, in wiring order: the sky's counts, rounded and clipped
        to the converter (ADC_FULL_SCALE), as the board's ADCs would give them."""
        ch = self.channels()
        if ch is None:
            return [0] * (4 * self.n_units)
        counts = np.clip(np.rint(np.asarray(ch, dtype=float)), 0, ADC_FULL_SCALE).astype(int)
        out = np.empty((self.n_units, 4), dtype=int)
        for analyser, channel in enumerate(self.wiring):
            out[:, channel] = counts[: self.n_units, analyser]
        return out.ravel().tolist()

    def _serve_adc(self) -> None:
        assert self.proc is not None and self.proc.stdout is not None
        assert self.proc.stdin is not None
        for request in self.proc.stdout:
            if self._stop.is_set():
                break
            if not request.startswith(b"A "):
                continue
            while self.stalled.is_set() and not self._stop.is_set():
                self._stop.wait(0.05)  # the converters hang: no reply, the firmware waits
            reply = " ".join(map(str, self.conversion())) + "\n"
            try:
                self.proc.stdin.write(reply.encode())
                self.proc.stdin.flush()
            except (BrokenPipeError, ValueError, OSError):
                break
            self.conversions += 1
