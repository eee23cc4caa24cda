"""The evaluation cases of a two-session drive: the standard one and the ones that break a map.

A recognition figure measured only where every place is mapped says nothing of what the map does
where a place is not: a map that "recognises" an unmapped stretch, or the same stretch driven the
other way, has a false loop in it. Each case turns the recorded sessions (map drive first, query
drive second) into the sessions a replay runs:

``standard``
    the map drive, then the query drive (E2 as before).
``unmapped``
    the first half of the map drive (by distance along the route), then the second half of the
    query drive: every place the query drive sees is unmapped, so every recognition into the map
    is false (and the rover must stay lost). ``unmapped-b``: the halves the other way round.
``reversed``
    the map drive, then the query drive backwards: frames in reverse order, the course + 180 deg
    (the route driven the other way). The camera images are the recorded ones, so the views look
    alike while the heading says the rover faces the other way: in absolute mode a reversed pass
    must make its own nodes and never merge into the map.
``sessions3``
    the map drive, the query drive, and the query drive again at a varied speed (0.6-1.6x): three
    sessions build one map (each later one relocalizes and should add few nodes).

Pure functions on lists of :class:`~skynav.replay.generic_dataset.ReplayFrame`.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import replace

from .generic_dataset import ReplayFrame
from .speed_variants import vary_speed

CASES = ("standard", "unmapped", "unmapped-b", "reversed", "sessions3")


def _along(f: ReplayFrame) -> float:
    return f.along_track_m if math.isfinite(f.along_track_m) else math.nan


def split_by_distance(frames: list[ReplayFrame], at_m: float) -> tuple[list[ReplayFrame],
                                                                       list[ReplayFrame]]:
    """(frames before ``at_m`` along the route, frames at or after it). Frames without an
    along-track distance go with the half the previous frame went to."""
    first: list[ReplayFrame] = []
    second: list[ReplayFrame] = []
    side = first
    for f in frames:
        a = _along(f)
        if math.isfinite(a):
            side = first if a < at_m else second
        side.append(f)
    return first, second


def route_midpoint_m(frames: list[ReplayFrame]) -> float:
    """Half the along-track extent of ``frames`` (m)."""
    a = [_along(f) for f in frames if math.isfinite(_along(f))]
    if not a:
        raise ValueError("the drive has no along-track distances: cannot split it by distance")
    return 0.5 * (min(a) + max(a))


def _restart_clock(frames: list[ReplayFrame], t0: float) -> list[ReplayFrame]:
    """The frames with time restarting at ``t0`` and the first step's dt 0 (a new session)."""
    out = []
    t = t0
    for i, f in enumerate(frames):
        dt = 0.0 if i == 0 else f.dt_s
        t += dt
        out.append(replace(f, t_s=t, dt_s=dt))
    return out


def reverse_drive(frames: list[ReplayFrame]) -> list[ReplayFrame]:
    """The drive backwards (module docstring): reversed order, heading and course + pi, each
    step's interval and speed those of the recorded step it retraces."""
    if not frames:
        return []
    n = len(frames)
    out: list[ReplayFrame] = []
    t = frames[-1].t_s
    for j in range(n):
        src = frames[n - 1 - j]
        if j == 0:
            dt, speed = 0.0, 0.0
        else:
            step = frames[n - j]  # the recorded step from src to the frame shown before
            dt, speed = step.dt_s, (step.speed_mps or 0.0)
        t += dt

        def turn(a: float) -> float:
            return (a + math.pi) % (2 * math.pi) if math.isfinite(a) else a

        out.append(replace(
            src, t_s=t, dt_s=dt, speed_mps=speed, heading_rad=turn(src.heading_rad),
            gt_heading_rad=turn(src.gt_heading_rad)))
    return out


def build_case(case: str, sessions: list[list[ReplayFrame]], seed: int = 1
               ) -> list[list[ReplayFrame]]:
    """The sessions a replay runs for ``case`` (module docstring) from the recorded map drive and
    query drive (``sessions[0]``, ``sessions[1]``). ``seed``: the speed profile of sessions3."""
    if case not in CASES:
        raise ValueError(f"unknown case {case!r}: one of {', '.join(CASES)}")
    if case == "standard":
        return sessions
    if len(sessions) < 2:
        raise ValueError(f"case {case!r} needs a map drive and a query drive (two sessions)")
    map_drive, query = sessions[0], sessions[1]
    if case in ("unmapped", "unmapped-b"):
        mid = route_midpoint_m(map_drive)
        m1, m2 = split_by_distance(map_drive, mid)
        q1, q2 = split_by_distance(query, mid)
        m, q = (m1, q2) if case == "unmapped" else (m2, q1)
        if not m or not q:
            raise ValueError("the drives do not overlap enough to split them by distance")
        return [_restart_clock(m, map_drive[0].t_s), _restart_clock(q, query[0].t_s)]
    if case == "reversed":
        return [map_drive, reverse_drive(query)]
    # sessions3: the query drive again at a varied speed, a day later on the replay's clock
    again, _ = vary_speed(query, seed)
    again = [replace(f, session=f"{f.session}-again") for f in again]
    return [map_drive, query, _restart_clock(again, query[-1].t_s + 86400.0)]


def add_case_arguments(ap: argparse.ArgumentParser) -> None:
    """The case and sensor-model options of a replay (``--case``, ``--odometer``, ``--compass``),
    shared by ``skynav replay`` and ``python -m skynav.replay.image_replay``."""
    ap.add_argument("--case", choices=CASES, default="standard",
                    help="the evaluation case: standard; unmapped / unmapped-b (the query drive "
                    "through places the map never saw); reversed (the query drive backwards); "
                    "sessions3 (three sessions, one map)")
    ap.add_argument("--odometer", choices=("rover", "ideal"), default="rover",
                    help="Nordland: rover (+4 %% scale error, 5 %% noise per frame; default) or "
                    "ideal (the true speed); a generic dataset's recorded speed is used as is")
    ap.add_argument("--compass", choices=("e1", "gaussian"), default="e1",
                    help="Nordland: e1 (the skylight compass's measured errors: bias, heavy tail, "
                    "dropouts; default) or gaussian (the course plus N(0, 1 deg))")
