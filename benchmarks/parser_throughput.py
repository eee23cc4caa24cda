"""Throughput of the skylight sentence parser on one core (prints sentences per second).

Run: ``python benchmarks/parser_throughput.py [n_sentences]``. The stream mixes ``$PSKYA`` and
``$PSKYR`` sentences and is fed in 1024-byte chunks (pyserial-asyncio's read size). It is measured
clean, with 5 % of the sentences corrupted, and through the whole per-sentence path of the driver
(parse, clock mapping, raw decoding). The target is >= 50 000 sentences/s for the parser; at
100 Hz x 8 units a sensor sends 800 sentences/s. Nothing is asserted.
"""

from __future__ import annotations

import random
import sys
import time

from skynav.drivers.sensor_clock import SensorClock
from skynav.drivers.skylight_protocol import (
    AopSentence,
    SentenceParser,
    encode_pskya,
    encode_pskyr,
    raw_to_aop_dop,
)

CHUNK = 1024


def make_stream(n: int, corrupt_fraction: float, seed: int = 1) -> bytes:
    rng = random.Random(seed)
    parts = []
    for k in range(n):
        t_ms = 10 * k
        unit = k % 8
        if k % 2:
            line = encode_pskya(t_ms, unit, rng.uniform(-90, 90), rng.uniform(0, 1), 0)
        else:
            line = encode_pskyr(t_ms, unit, *(rng.randrange(50, 10500) for _ in range(4)))
        if rng.random() < corrupt_fraction:
            b = bytearray(line)
            b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
            line = bytes(b)
        parts.append(line)
    return b"".join(parts)


def chunks(stream: bytes) -> list[bytes]:
    return [stream[i : i + CHUNK] for i in range(0, len(stream), CHUNK)]


def time_parser(pieces: list[bytes], repeats: int = 3) -> tuple[float, int]:
    best = float("inf")
    count = 0
    for _ in range(repeats):
        parser = SentenceParser()
        t0 = time.perf_counter()
        count = 0
        for piece in pieces:
            count += len(parser.feed(piece))
        best = min(best, time.perf_counter() - t0)
    return best, count


def time_pipeline(pieces: list[bytes]) -> tuple[float, int]:
    parser = SentenceParser()
    clock = SensorClock()
    t0 = time.perf_counter()
    count = 0
    for k, piece in enumerate(pieces):
        t_arrival = 1000.0 + 0.001 * k
        for s in parser.feed(piece):
            clock.update(s.t_ms, t_arrival)
            if not isinstance(s, AopSentence):
                raw_to_aop_dop(s.i0, s.i45, s.i90, s.i135)
            count += 1
    return time.perf_counter() - t0, count


def main() -> None:
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 200_000
    for label, fraction in (("clean", 0.0), ("5% corrupted", 0.05)):
        stream = make_stream(n, fraction)
        pieces = chunks(stream)
        seconds, count = time_parser(pieces)
        print(
            f"parser, {label:>13}: {count / seconds:>10,.0f} sentences/s "
            f"({len(stream) / seconds / 1e6:.1f} MB/s; {n - count} rejected of {n})"
        )
    seconds, count = time_pipeline(chunks(make_stream(n, 0.0)))
    print(f"parse + clock + decode:  {count / seconds:>10,.0f} sentences/s")


if __name__ == "__main__":
    main()
