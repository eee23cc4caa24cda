"""Angle wrapping and rotation matrices, in the conventions of MODEL.md section 0.

Frames: navigation n = North-East-Down, body b = Front-Right-Down. Rotation from body to navigation
is C_b^n = R_z(yaw) R_y(pitch) R_x(roll) (aerospace Z-Y-X). All angles in radians.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

TWO_PI = 2.0 * math.pi


@njit(cache=True, nogil=True)
def wrap_pi(a: float) -> float:
    """Wrap an angle difference to (-pi, pi] (radians)."""
    w = a - TWO_PI * math.floor(a / TWO_PI + 0.5)
    # floor(x + 0.5) maps exactly -pi to -pi; the convention is (-pi, pi].
    if w <= -math.pi:
        w += TWO_PI
    return w


@njit(cache=True, nogil=True)
def wrap_2pi(a: float) -> float:
    """Wrap a heading to [0, 2*pi) (radians)."""
    w = a - TWO_PI * math.floor(a / TWO_PI)
    if w >= TWO_PI:  # rounding of a tiny negative input
        w -= TWO_PI
    return w


@njit(cache=True, nogil=True)
def rot_x(a: float) -> np.ndarray:
    """Active rotation about x by a (radians), 3x3."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


@njit(cache=True, nogil=True)
def rot_y(a: float) -> np.ndarray:
    """Active rotation about y by a (radians), 3x3."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


@njit(cache=True, nogil=True)
def rot_z(a: float) -> np.ndarray:
    """Active rotation about z by a (radians), 3x3."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@njit(cache=True, nogil=True)
def body_to_nav(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """C_b^n = R_z(yaw) R_y(pitch) R_x(roll): maps FRD body vectors into NED (radians)."""
    return rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)
