"""Head-direction network against analytic integration of known heading and height sequences."""

from __future__ import annotations

import math

import numba
import numpy as np
import pytest
from skynav.core.errors import ParameterError
from skynav.core.head_direction import HeadDirectionNetwork

JIT = not numba.config.DISABLE_JIT
# Without the JIT every cell is a Python loop iteration; the long runs are shortened there only.
REST_STEPS = 10_000 if JIT else 150
CELL_RAD = 2 * math.pi / 36


def count_local_maxima(P: np.ndarray, fraction: float) -> int:
    """Cells above fraction * max that are >= all 8 circular neighbours (plain reference)."""
    n0, n1 = P.shape
    top = P.max()
    count = 0
    for i in range(n0):
        for j in range(n1):
            v = P[i, j]
            if v < fraction * top:
                continue
            if all(
                v >= P[(i + a) % n0, (j + b) % n1]
                for a in (-1, 0, 1)
                for b in (-1, 0, 1)
                if (a, b) != (0, 0)
            ):
                count += 1
    return count


def marginal_sd(P: np.ndarray, axis: int, centre: float) -> float:
    m = P.sum(axis=1 - axis)
    n = m.shape[0]
    d = (np.arange(n) - centre + n / 2) % n - n / 2
    return float(np.sqrt((m * d * d).sum() / m.sum()))


def heading_error_cells(net: HeadDirectionNetwork, psi_true: float) -> float:
    return math.remainder(net.heading_rad() - psi_true, 2 * math.pi) / CELL_RAD


@pytest.mark.parametrize(("psi_cells", "z_cells"), [(10.0, 5.0), (10.5, 20.5), (3.3, 35.8)])
def test_resting_packet_stays_one_packet_for_many_steps(psi_cells, z_cells):
    net = HeadDirectionNetwork()
    net.reset(psi_cells * CELL_RAD, z_cells)
    for _ in range(100):
        net.step(0.0, 0.0)
    c_early = net.centre_cells()
    w_early = [marginal_sd(net.activity, a, c_early[a]) for a in (0, 1)]
    for _ in range(REST_STEPS - 100):
        net.step(0.0, 0.0)
    c_late = net.centre_cells()
    w_late = [marginal_sd(net.activity, a, c_late[a]) for a in (0, 1)]
    assert count_local_maxima(net.activity, 0.01) == 1
    for a, target in enumerate((psi_cells, z_cells)):
        assert abs(math.remainder(c_late[a] - target, 36)) < 0.01
        assert abs(math.remainder(c_late[a] - c_early[a], 36)) < 1e-6
        assert w_late[a] == pytest.approx(w_early[a], rel=1e-6)
        assert 0.5 < w_late[a] < 3.0  # a compact packet, neither a spike nor a smear
    assert math.isclose(net.activity.sum(), 1.0, rel_tol=1e-12)


@pytest.mark.parametrize("cells_per_step", [0.02, 0.1, 0.37, 0.5, 0.9, 1.0, 2.3, -0.7])
def test_constant_turn_rate_integrates_like_analytic(cells_per_step):
    net = HeadDirectionNetwork()
    psi0 = 0.3
    net.reset(psi0, 0.0)
    rate = cells_per_step * CELL_RAD
    steps = 400 if JIT else 40
    worst = 0.0
    for k in range(1, steps + 1):
        net.step(rate, 0.0)
        worst = max(worst, abs(heading_error_cells(net, psi0 + k * rate)))
    assert worst < 1.0  # the brief's bound: one cell (10 degrees)
    assert count_local_maxima(net.activity, 0.01) == 1


def test_heading_crosses_north_continuously():
    net = HeadDirectionNetwork()
    psi = math.radians(340.0)
    net.reset(psi, 0.0)
    prev = net.heading_rad()
    rate = math.radians(1.3)
    for _ in range(40):  # 340 -> 32 degrees, through cell 35 -> 0
        net.step(rate, 0.0)
        psi += rate
        now = net.heading_rad()
        assert 0.0 <= now < 2 * math.pi
        assert math.remainder(now - prev, 2 * math.pi) == pytest.approx(rate, abs=0.2 * rate)
        assert abs(math.remainder(now - psi, 2 * math.pi)) < CELL_RAD
        prev = now


def test_height_integrates_and_wraps():
    net = HeadDirectionNetwork(height_cell_m=0.5)
    net.reset(1.0, 16.0)  # cell 32 of 36; the period is 18 m
    z = 16.0
    for _ in range(60 if JIT else 20):
        net.step(0.0, 0.113)
        z += 0.113
        assert abs(math.remainder(net.height_m() - z, 18.0)) < 0.5
    assert abs(math.remainder(net.heading_rad() - 1.0, 2 * math.pi)) < 0.01 * CELL_RAD


def test_strong_injection_moves_the_packet_to_the_injected_heading():
    net = HeadDirectionNetwork()
    net.reset(0.0, 3.0)
    for _ in range(50):
        net.step(0.0, 0.0)
    target = math.radians(183.0)
    net.inject(target, 12.0, 2.0)  # twice the packet's own activity, 18 cells away
    for _ in range(30):
        net.step(0.0, 0.0)
    assert abs(math.remainder(net.heading_rad() - target, 2 * math.pi)) < 0.5 * CELL_RAD
    assert abs(net.height_m() - 12.0) < 0.5
    assert count_local_maxima(net.activity, 0.01) == 1


def test_repeated_small_injections_pull_the_packet_gradually():
    net = HeadDirectionNetwork()
    net.reset(0.0, 0.0)
    target = 3.0 * CELL_RAD
    errors = []
    for _ in range(200 if JIT else 60):
        net.inject(target, 0.0, 0.1)  # NeuroSLAM's view-cell energy
        net.step(0.0, 0.0)
        errors.append(abs(heading_error_cells(net, target)))
    assert errors[0] < 3.0
    assert errors[-1] < 0.1 if JIT else errors[-1] < 1.0


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"n_heading": 0}, "n_heading"),
        ({"n_heading": 8}, "exc_half"),  # a 9-tap kernel does not fit 8 cells
        ({"n_height": 36.0}, "n_height"),
        ({"height_cell_m": 0.0}, "height_cell_m"),
        ({"exc_sigma": -1.0}, "exc_sigma"),
        ({"inh_half": -1}, "inh_half"),
        ({"inh_sigma": math.nan}, "inh_sigma"),
        ({"global_inhibition": -0.1}, "global_inhibition"),
        ({"global_inhibition": 1.0}, "global_inhibition"),
    ],
)
def test_constructor_rejects_bad_parameters(kwargs, name):
    with pytest.raises(ParameterError) as info:
        HeadDirectionNetwork(**kwargs)
    assert info.value.name == name


def test_step_rejects_non_finite_input():
    net = HeadDirectionNetwork()
    with pytest.raises(ParameterError):
        net.step(math.nan, 0.0)
    with pytest.raises(ParameterError):
        net.inject(0.0, 0.0, -1.0)
