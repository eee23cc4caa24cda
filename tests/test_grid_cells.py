"""Grid-cell network against analytic integration of known speed / heading sequences."""

from __future__ import annotations

import itertools
import math

import numba
import numpy as np
import pytest
from skynav.core.errors import ParameterError
from skynav.core.grid_cells import GridCellNetwork

JIT = not numba.config.DISABLE_JIT
# 3000 resting steps (not 10 000) keep this file fast; each 36^3 step is ~0.3 ms with the JIT and a
# Python loop over every cell without it, where the long runs are shortened further.
REST_STEPS = 3_000 if JIT else 12
LEG_STEPS = 40 if JIT else 6


def count_local_maxima_3d(P: np.ndarray, fraction: float) -> int:
    """Cells above fraction * max that are >= all 26 circular neighbours (plain reference)."""
    top = P.max()
    count = 0
    for idx in zip(*np.nonzero(fraction * top <= P), strict=True):
        v = P[idx]
        neighbours = (
            P[tuple((i + o) % n for i, o, n in zip(idx, off, P.shape, strict=True))]
            for off in itertools.product((-1, 0, 1), repeat=3)
            if off != (0, 0, 0)
        )
        if all(v >= w for w in neighbours):
            count += 1
    return count


def wrapped_error(got, expected, period):
    pairs = zip(got, expected, period, strict=True)
    return np.array([math.remainder(g - e, p) for g, e, p in pairs])


def marginal_sds(P: np.ndarray, centre) -> np.ndarray:
    out = []
    for axis in range(3):
        m = P.sum(axis=tuple(a for a in range(3) if a != axis))
        n = m.shape[0]
        d = (np.arange(n) - centre[axis] + n / 2) % n - n / 2
        out.append(math.sqrt((m * d * d).sum() / m.sum()))
    return np.array(out)


def test_resting_packet_stays_one_packet():
    net = GridCellNetwork()
    net.reset(10.0, 20.5, 33.3)
    for _ in range(50):
        net.step(0.0, 0.0, 0.0, 0.1)
    early = net.centre_cells()
    width_early = marginal_sds(net.activity, early)
    for _ in range(REST_STEPS):
        net.step(0.0, 0.0, 0.0, 0.1)
    late = net.centre_cells()
    assert count_local_maxima_3d(net.activity, 0.01) == 1
    assert np.abs(wrapped_error(late, (10.0, 20.5, 33.3), (36, 36, 36))).max() < 0.01
    assert np.abs(wrapped_error(late, early, (36, 36, 36))).max() < 1e-6
    # The width is stable (the count of non-zero cells is not: edge cells hover at the global
    # inhibition threshold and flicker in and out).
    np.testing.assert_allclose(marginal_sds(net.activity, late), width_early, rtol=1e-4)
    assert np.all((width_early > 0.5) & (width_early < 3.0))  # compact: neither spike nor smear
    assert np.count_nonzero(net.activity) < 1000


@pytest.mark.parametrize("cell_size", [(1.0, 1.0, 1.0), (0.7, 1.3, 0.5)])
def test_square_path_integrates_like_analytic(cell_size):
    net = GridCellNetwork(cell_size_m=cell_size)
    period = tuple(36 * c for c in cell_size)
    pos = np.array([3.2, 4.7, 1.1])
    net.reset(*pos)
    speed, vz, dt = 0.73, 0.05, 0.5  # 0.365 m per step: fractional shifts on every axis
    worst = np.zeros(3)
    for psi in (0.0, math.pi / 2, math.pi, 1.5 * math.pi):
        for _ in range(LEG_STEPS):
            net.step(speed, vz, psi, dt)
            pos += (speed * math.cos(psi) * dt, speed * math.sin(psi) * dt, vz * dt)
            err = np.abs(wrapped_error(net.position_m(), pos, period)) / np.array(cell_size)
            worst = np.maximum(worst, err)
    assert worst.max() < 1.0  # the brief's bound: within one cell
    # Back at the start horizontally after a closed square; z climbed steadily.
    assert np.abs(wrapped_error(net.position_m()[:2], (3.2, 4.7), period[:2])).max() < cell_size[0]
    assert count_local_maxima_3d(net.activity, 0.01) == 1


def test_diagonal_motion_crosses_every_seam_continuously():
    net = GridCellNetwork()
    net.reset(34.0, 34.5, 35.0)
    pos = np.array([34.0, 34.5, 35.0])
    psi = math.radians(30.0)
    prev = np.array(net.position_m())
    for _ in range(16 if JIT else 6):
        net.step(0.6, 0.4, psi, 1.0)
        pos += (0.6 * math.cos(psi), 0.6 * math.sin(psi), 0.4)
        now = np.array(net.position_m())
        assert np.all((now >= 0.0) & (now < 36.0))
        step = wrapped_error(now, prev, (36, 36, 36))
        np.testing.assert_allclose(step, (0.6 * math.cos(psi), 0.6 * math.sin(psi), 0.4), atol=0.2)
        assert np.abs(wrapped_error(now, pos, (36, 36, 36))).max() < 1.0
        prev = now


def test_strong_injection_moves_the_packet_to_the_injected_cell():
    net = GridCellNetwork()
    net.reset(5.0, 5.0, 5.0)
    for _ in range(20):
        net.step(0.0, 0.0, 0.0, 0.1)
    net.inject_cells(25.0, 14.0, 30.0, 2.0)
    for _ in range(30 if JIT else 8):
        net.step(0.0, 0.0, 0.0, 0.1)
    np.testing.assert_allclose(net.centre_cells(), (25.0, 14.0, 30.0), atol=0.5)
    assert count_local_maxima_3d(net.activity, 0.01) == 1


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"n_x": 0}, "n_x"),
        ({"n_z": 6}, "exc_half"),  # a 7-tap kernel does not fit 6 cells
        ({"cell_size_m": (1.0, 0.0, 1.0)}, "cell_size_m"),
        ({"cell_size_m": (1.0, 1.0)}, "cell_size_m"),
        ({"cell_size_m": 1.0}, "cell_size_m"),
        ({"exc_sigma": 0.0}, "exc_sigma"),
        ({"inh_half": 1.5}, "inh_half"),
        ({"global_inhibition": math.inf}, "global_inhibition"),
    ],
)
def test_constructor_rejects_bad_parameters(kwargs, name):
    with pytest.raises(ParameterError) as info:
        GridCellNetwork(**kwargs)
    assert info.value.name == name


def test_step_rejects_bad_input():
    net = GridCellNetwork()
    with pytest.raises(ParameterError):
        net.step(1.0, 0.0, 0.0, -0.1)
    with pytest.raises(ParameterError):
        net.step(math.inf, 0.0, 0.0, 0.1)
