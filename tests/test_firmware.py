"""The compass firmware (firmware/) on the host: its encoders, Stokes solver, scheduler and
averaging, checked through the daemon's own parser (skynav.drivers.skylight_protocol) with a
simulated ADC driven by the HIL's Rayleigh sky; and the optional Cortex-M0+ cross-build.

References are independent of the firmware: the daemon's Python encoder (byte for byte), Malus'
law for a known angle and degree of polarization (analytic), and the counts the test itself fed
the simulated converters.
"""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from skynav.drivers.skylight_protocol import (
    AopSentence,
    RawSentence,
    SentenceParser,
    encode_pskya,
    encode_pskyr,
    raw_to_aop_dop,
)
from skynav.hil.firmware_sensor import (
    FIRMWARE_DIR,
    FirmwareSkylightSensor,
    FirmwareUnavailable,
    build_host_firmware,
)
from skynav.hil.rover_sim import RoverSim, SimConfig


@pytest.fixture(scope="module")
def firmware(tmp_path_factory) -> Path:
    try:
        return build_host_firmware(tmp_path_factory.mktemp("skyfw"))
    except FirmwareUnavailable as exc:
        pytest.skip(f"the firmware cannot be built here: {exc}")


def vectors(firmware: Path, lines: list[str]) -> list[str]:
    res = subprocess.run([str(firmware / "skyfw_vectors")], input="".join(lines), text=True,
                         capture_output=True, timeout=60, check=True)
    return res.stdout.replace("\r\n", "\n").splitlines()


# ------------------------------------------------------------------------------ encoders
def test_raw_sentences_are_the_daemons_byte_for_byte(firmware: Path) -> None:
    rng = np.random.default_rng(7)
    cases = [(0, 0, (0, 0, 0, 0)), (2**32 - 1, 15, (65535, 65535, 65535, 65535)),
             (123456, 0, (80, 124, 185, 87))]  # the last: docs/serial-protocol.md's example
    cases += [(int(rng.integers(0, 2**32)), int(rng.integers(0, 16)),
               tuple(int(x) for x in rng.integers(0, 65536, 4))) for _ in range(300)]
    got = vectors(firmware, [f"R {t} {u} {' '.join(map(str, c))}\n" for t, u, c in cases])
    parser = SentenceParser()
    for (t, u, c), line in zip(cases, got, strict=True):
        expected = encode_pskyr(t, u, *c)
        assert (line + "\r\n").encode() == expected
        (s,) = parser.feed(expected)
        assert s == RawSentence(t, u, *map(float, c))
    assert parser.stats.rejected == 0


def test_angle_sentences_are_the_daemons_byte_for_byte(firmware: Path) -> None:
    rng = np.random.default_rng(8)
    cases = [(4123456, 0, 37250, 4312, 0), (4123456, 1, -89500, 213, 1), (0, 15, -90000, 0, 255),
             (1, 2, 90000, 15000, 4), (5, 3, -1, 1, 0), (5, 3, 999, 99, 0)]
    cases += [(int(rng.integers(0, 2**32)), int(rng.integers(0, 16)),
               int(rng.integers(-90000, 90001)), int(rng.integers(0, 15001)),
               int(rng.integers(0, 256))) for _ in range(300)]
    got = vectors(firmware, [f"A {t} {u} {a} {d} {s}\n" for t, u, a, d, s in cases])
    parser = SentenceParser()
    for (t, u, a, d, s), line in zip(cases, got, strict=True):
        expected = encode_pskya(t, u, a / 1000.0, d / 10000.0, s)
        assert (line + "\r\n").encode() == expected, (t, u, a, d, s)
        (parsed,) = parser.feed(expected)
        assert isinstance(parsed, AopSentence) and parsed.status == s
        assert parsed.aop_deg == pytest.approx(a / 1000.0, abs=1e-9)
    assert parser.stats.rejected == 0


def test_values_outside_the_protocol_are_refused(firmware: Path) -> None:
    got = vectors(firmware, ["A 1 1 -90001 0 0\n", "A 1 1 90001 0 0\n", "A 1 1 0 15001 0\n",
                             "A 1 1 0 -1 0\n", "A 1 16 0 0 0\n", "R 1 16 1 2 3 4\n"])
    assert got == ["ERR"] * 6


# ------------------------------------------------------------------------------ Stokes solver
def test_angle_and_dop_recover_malus_law(firmware: Path) -> None:
    """I(a) = S0/2 (1 + d cos 2(phi - a)) for the four analysers: the firmware must give phi and
    d back (to float32 precision and the sentence's rounding)."""
    rng = np.random.default_rng(9)
    phi = rng.uniform(-89.9, 89.9, 400)
    dop = rng.uniform(0.0, 1.0, 400)
    s0 = rng.uniform(50.0, 60000.0, 400)
    lines = []
    for p, d, s in zip(phi, dop, s0, strict=True):
        i = [0.5 * s * (1 + d * math.cos(2 * math.radians(p - a))) for a in (0, 45, 90, 135)]
        lines.append("P " + " ".join(f"{x:.6f}" for x in i) + "\n")
    for line, p, d in zip(vectors(firmware, lines), phi, dop, strict=True):
        mdeg, dop_e4, status = map(int, line.split())
        assert status == 0
        if d > 1e-3:  # the angle of an unpolarized unit means nothing
            err = math.remainder(mdeg / 1000.0 - p, 180.0)
            assert abs(err) <= 0.002 + 0.02 * 1e-3 / d
        assert abs(dop_e4 / 1e4 - d) <= 1.5e-4


def test_angle_and_dop_agree_with_the_daemons_solver(firmware: Path) -> None:
    rng = np.random.default_rng(10)
    raw = rng.uniform(1.0, 30000.0, (300, 4))
    got = vectors(firmware, ["P " + " ".join(f"{x:.3f}" for x in r) + "\n" for r in raw])
    for r, line in zip(raw, got, strict=True):
        mdeg, dop_e4, status = map(int, line.split())
        aop, dop = raw_to_aop_dop(*r)
        assert status == 0
        if dop > 1e-3:
            assert abs(math.remainder(mdeg / 1000.0 - math.degrees(aop), 180.0)) < 0.01
        assert abs(dop_e4 / 1e4 - min(dop, 1.5)) <= 1.5e-4


def test_no_light_is_dark_not_an_angle(firmware: Path) -> None:
    assert vectors(firmware, ["P 0 0 0 0\n", "P -1 -1 -1 -1\n"]) == ["0 0 2", "0 0 2"]


# ------------------------------------------------------------------------------ the main loop
class RecordingSky:
    """The HIL's sky for one true pose, recording every conversion the firmware asked for."""

    def __init__(self, seed: int = 4) -> None:
        self.sim = RoverSim(SimConfig(seed=seed))
        self.truth = self.sim.truth(12.0)
        self.sim.sky(self.truth)  # compiles the sky model first (numba), outside the timing
        self.sent: list[np.ndarray] = []

    def __call__(self) -> np.ndarray:
        ch, _, _ = self.sim.sky(self.truth)
        self.sent.append(np.clip(np.rint(ch), 0, 32767))
        return ch


def read_pty(path: Path, seconds: float) -> bytes:
    fd = os.open(path, os.O_RDONLY | os.O_NOCTTY | os.O_NONBLOCK)
    try:
        import termios
        import tty

        tty.setraw(fd)
        termios.tcflush(fd, termios.TCIFLUSH)
        out = b""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                out += os.read(fd, 4096)
            except BlockingIOError:
                time.sleep(0.01)
        return out
    finally:
        os.close(fd)


def run_firmware(firmware: Path, tmp_path: Path, sky: RecordingSky, seconds: float,
                 **kw) -> tuple[list, SentenceParser, FirmwareSkylightSensor]:
    sensor = FirmwareSkylightSensor(tmp_path / "skylight", sky, firmware / "skyfw_host",
                                    n_units=sky.sim.n_units, **kw)
    sensor.start()
    try:
        data = read_pty(sensor.path, seconds)
    finally:
        sensor.stop()
    parser = SentenceParser()
    return parser.feed(data), parser, sensor


def test_raw_mode_sends_every_unit_at_the_rate_with_the_averaged_counts(
        firmware: Path, tmp_path: Path) -> None:
    sky = RecordingSky()
    wiring = (3, 1, 2, 0)  # the Sardinia units' order was 135, 45, 90, 0: test a permutation
    sentences, parser, sensor = run_firmware(firmware, tmp_path, sky, 3.0, rate_hz=20,
                                             oversample=4, wiring=wiring)
    k = sky.sim.n_units
    assert parser.stats.rejected == 0 and len(sentences) >= 40 * k
    assert all(isinstance(s, RawSentence) for s in sentences)
    # one sentence per unit per sample, in unit order, every unit of a sample with the same t_ms
    n = len(sentences) // k * k
    units = np.array([s.unit for s in sentences[:n]]).reshape(-1, k)
    assert (units == np.arange(k)).all()
    t = np.array([s.t_ms for s in sentences[:n]]).reshape(-1, k)
    assert (t == t[:, :1]).all()
    period = np.diff(t[:, 0])
    # a fixed 50 ms grid: each sample is taken when due (the host may wake a few ms late)
    assert np.median(period) == pytest.approx(50, abs=2)
    assert sensor.firmware_report.startswith("skyfw_host: samples=")
    # the counts are the mean of the 4 conversions the simulated ADC gave for that sample, in
    # analyser order (the wiring undone), rounded to whole counts. The pty was opened after the
    # firmware started, so find the sample the first sentence read belongs to.
    sent = np.array(sky.sent)  # (conversions, K, 4), analyser order, in the order asked
    means = sent[: len(sent) // 4 * 4].reshape(-1, 4, k, 4).mean(axis=1)
    got = np.array([[s.i0, s.i45, s.i90, s.i135] for s in sentences[:n]]).reshape(-1, k, 4)
    first = [j for j in range(len(means)) if np.abs(means[j] - got[0]).max() <= 0.5 + 1e-9]
    assert len(first) == 1, first
    m = means[first[0]: first[0] + len(got)]
    assert len(m) == len(got)
    assert np.abs(got - m).max() <= 0.5 + 1e-9


def test_angle_mode_matches_the_daemons_solution_of_the_same_counts(
        firmware: Path, tmp_path: Path) -> None:
    """With the rig's factory calibration loaded, the unit's own angle equals what the daemon's
    solver gives for the calibrated counts, and the sky's true angle within the noise."""
    sky = RecordingSky()
    sim = sky.sim
    cal = []
    for u in range(sim.n_units):
        o = ",".join(f"{x:.4f}" for x in sim.offsets[u])
        g = ",".join(f"{1.0 / x:.6f}" for x in sim.gains[u])
        cal += ["--cal", f"{u}:{o}:{g}"]
    sentences, parser, _ = run_firmware(firmware, tmp_path, sky, 2.0, rate_hz=10, oversample=1,
                                        firmware_args=["--mode", "aop", *cal])
    assert parser.stats.rejected == 0 and len(sentences) >= 10 * sim.n_units
    assert all(isinstance(s, AopSentence) and s.status == 0 for s in sentences)
    k = sim.n_units
    got = sentences[: len(sentences) // k * k]

    def solved(counts: np.ndarray) -> list[tuple[float, float]]:
        # the daemon's solver on the calibrated counts the simulated ADC gave (offsets, gains
        # applied as the [skylight] units keys are: (counts - offset) * gain)
        out = []
        for u in range(k):
            aop, dop = raw_to_aop_dop(*((counts[u] - sim.offsets[u]) / sim.gains[u]))
            out.append((math.degrees(aop), dop))
        return out

    def agrees(group: list, counts: np.ndarray) -> bool:
        return all(abs(math.remainder(s.aop_deg - a, 180.0)) < 0.01 and abs(s.dop - d) < 2e-4
                   for s, (a, d) in zip(group, solved(counts), strict=True))

    # each sample used one conversion (oversample 1); find the one the first sentences used
    sent = sky.sent
    first = [j for j in range(len(sent)) if agrees(got[:k], sent[j])]
    assert len(first) == 1
    for n in range(len(got) // k):
        assert agrees(got[n * k:(n + 1) * k], sent[first[0] + n]), n
    # and the sky's true angle for this pose, within the noise, where the unit is polarized
    clean = RoverSim(SimConfig(seed=4, noise=type(sim.cfg.noise)(noise_fraction=0.0)))
    ch, _, _ = clean.sky(sky.truth)
    for s in got:
        aop, dop = raw_to_aop_dop(*((ch[s.unit] - clean.offsets[s.unit]) / clean.gains[s.unit]))
        if dop > 0.3:
            assert abs(math.remainder(s.aop_deg - math.degrees(aop), 180.0)) < 3.0


# ------------------------------------------------------------------------------ cross-build
def test_cross_build_for_the_rp2040_core(tmp_path: Path) -> None:
    """The portable logic builds for the RP2040's Cortex-M0+ with -Werror and links against
    newlib-nano (make cross). Optional: skipped where Debian's gcc-arm-none-eabi is absent."""
    for tool in ("arm-none-eabi-gcc", "make"):
        if shutil.which(tool) is None:
            pytest.skip(f"{tool} is not installed (apt-get install gcc-arm-none-eabi "
                        "libnewlib-arm-none-eabi make)")
    res = subprocess.run(["make", "-s", "-C", str(FIRMWARE_DIR), "cross", f"BUILD={tmp_path}"],
                         capture_output=True, text=True, timeout=300)
    if res.returncode != 0 and "nano.specs" in res.stderr:
        pytest.skip("newlib-nano is missing (apt-get install libnewlib-arm-none-eabi)")
    assert res.returncode == 0, res.stderr
    elf = tmp_path / "skyfw_m0plus.elf"
    header = elf.read_bytes()[:20]
    assert header[:4] == b"\x7fELF" and header[4] == 1  # 32-bit
    assert int.from_bytes(header[18:20], "little") == 40  # e_machine EM_ARM
    size = subprocess.run(["arm-none-eabi-size", str(elf)], capture_output=True, text=True)
    print(f"\n[cross] {size.stdout.strip()}")
    text, data, bss = (int(x) for x in size.stdout.splitlines()[1].split()[:3])
    assert text + data < 256 * 1024 and data + bss < 64 * 1024  # far inside the RP2040's
