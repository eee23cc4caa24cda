"""Frames of a polariser-mosaic camera under the HIL's Rayleigh sky (for the camera bridge,
:mod:`skynav.drivers.polarization_camera`).

Each 2 x 2 block of the mosaic looks, through an ideal equidistant fisheye pointed at the zenith,
at one sky direction; its four pixels read that direction's Rayleigh sky (the rig's model,
:func:`skynav.core.skylight.rayleigh_reading`, in the frame of a ring unit looking that way,
:func:`skynav.core.skylight.ring_mount`) behind polarisers at 0, 45, 90, 135°. The analyser
angle of a pixel is mapped onto that frame by the conformal lens model the driver documents,
computed here from the core's mount vectors. Below the horizon the image is dark.
"""

from __future__ import annotations

import math

import numpy as np
from skynav.core.angles import body_to_nav
from skynav.core.skylight import rayleigh_reading, ring_mount
from skynav.core.sun import sun_vector_ned
from skynav.drivers.polarization_camera import IMX250MZR_PATTERN, FisheyeCamera


def render_mosaic(
    camera: FisheyeCamera,
    blocks: tuple[int, int],
    sun_az_rad: float,
    sun_alt_rad: float,
    heading_rad: float,
    roll_rad: float = 0.0,
    pitch_rad: float = 0.0,
    intensity_counts: float = 2000.0,
    dop_max: float = 0.7,
    noise_counts: float = 0.0,
    seed: int = 0,
    pattern: tuple[tuple[int, int], tuple[int, int]] = IMX250MZR_PATTERN,
    full_scale: int = 4095,
) -> np.ndarray:
    """A (2 rows, 2 cols) x ``blocks`` uint16 mosaic frame: ``blocks`` = (rows, columns) of
    2 x 2 blocks. Counts: S0 / 2 (1 + DoP cos 2(phi - beta)) with S0 = ``intensity_counts``,
    plus Gaussian noise, clipped to ``full_scale``."""
    rows, cols = blocks
    sun_n = sun_vector_ned(sun_az_rad, sun_alt_rad)
    c_bn = body_to_nav(roll_rad, pitch_rad, heading_rad)
    top = math.radians(camera.top_azimuth_deg)
    t_img = np.array([math.cos(top), math.sin(top), 0.0])  # image up, in the body frame
    right_img = np.array([math.sin(top), -math.cos(top), 0.0])  # image right (mirrored sky)
    where = {int(pattern[r][c]): (r, c) for r in range(2) for c in range(2)}
    out = np.zeros((2 * rows, 2 * cols), dtype=np.float64)
    for row in range(rows):
        for col in range(cols):
            dx, dy = col - camera.cx, row - camera.cy
            r = math.hypot(dx, dy)
            theta = r / camera.f_px
            if r == 0.0 or theta >= math.pi / 2:
                continue  # the zenith block has no ring frame; below the horizon: dark
            az = math.atan2(-dx, -dy) + top  # clockwise from the image top, seen from above
            d, r1, r2 = ring_mount(az, math.pi / 2 - theta, 0.0)
            phi, dop = rayleigh_reading(sun_n, c_bn, d, r1, r2, dop_max)
            if math.isnan(phi):
                phi = 0.0
            h_img = (float(r1 @ right_img), -float(r1 @ t_img))  # the 0 axis on the image
            u_img = (-dx / r, -dy / r)  # the meridian towards the zenith on the image
            for a_deg, (pr, pc) in where.items():
                a = math.radians(a_deg)
                p = (math.cos(a), -camera.angle_sign * math.sin(a))
                beta = math.atan2(p[0] * u_img[0] + p[1] * u_img[1],
                                  p[0] * h_img[0] + p[1] * h_img[1])
                out[2 * row + pr, 2 * col + pc] = 0.5 * intensity_counts * (
                    1.0 + dop * math.cos(2.0 * (phi - beta)))
    if noise_counts > 0:
        out += np.random.default_rng(seed).normal(0.0, noise_counts, out.shape)
    return np.clip(np.rint(out), 0, full_scale).astype(np.uint16)
