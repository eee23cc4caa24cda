"""A polarization camera as a skylight sensor: 2 x 2 polariser-mosaic frames -> ``$PSKYR`` samples.

Sensors such as Sony's IMX250MZR / IMX264MZR put a polariser over every pixel in 2 x 2 blocks:
90° top left, 45° top right, 135° bottom left, 0° bottom right (:data:`IMX250MZR_PATTERN`, the
layout the vendors' demosaicing tools expect). Pointed at the zenith through a fisheye lens, one
frame sees the whole sky; this module cuts it into *virtual units*, small disks around the
directions the configuration's ``[skylight] units`` name (body azimuth, elevation), and turns
each disk's mean intensities into the four counts a ring unit of the serial sensor would send:
the same :class:`~skynav.drivers.skylight_protocol.RawSentence` samples, in the same analyser
frame (0 axis horizontal, tangent to the ring, to the right looking out; 90° up along the
meridian towards the zenith: docs/hardware.md), so the daemon's sky pipeline, calibration and
compass take them unchanged.

Model (what a real lens must be calibrated against):

* the lens is an ideal equidistant fisheye: a pixel at distance r from the principal point
  (cx, cy) looks at zenith angle r / f, at the image angle it lies in;
* the camera looks straight up with the image's top edge towards body azimuth
  ``top_azimuth_deg`` (clockwise from forward); seen from below the image is mirrored, so the
  image's right edge is 90° counter-clockwise from its top;
* the lens keeps angles about the optical path (conformal, meridian-preserving): a polariser at
  angle a from the pixel's inward radial direction in the image analyses the sky's E-vector at
  angle a from the local meridian. ``angle_sign`` says which way the mosaic's angles turn on the
  image as displayed (row 0 at the top): +1 counter-clockwise (45° points to the upper right).

Each virtual unit's Stokes vector (S0, S1, S2, from the four demosaiced channels) is rotated by
the angle between the pixel's analyser frame and the unit's ring frame, then written back as
the four intensities of an ideal analyser at 0, 45, 90, 135° in the ring frame, so
``raw_to_aop_dop`` of the result is the sky's angle in the unit's frame and its DoP unchanged. A
disk with any saturated pixel gives no sample for that frame (counted in ``skipped_saturated``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from .skylight_protocol import RawSentence, encode_pskyr

__all__ = [
    "IMX250MZR_PATTERN",
    "FisheyeCamera",
    "MosaicSkylightSampler",
    "VirtualUnit",
    "demosaic",
]

IMX250MZR_PATTERN = ((90, 45), (135, 0))
"""Polariser angle (degrees) of each pixel of a 2 x 2 block: rows top to bottom, columns left to
right."""

_ANALYSERS = (0, 45, 90, 135)


def demosaic(raw: np.ndarray, pattern: Sequence[Sequence[int]] = IMX250MZR_PATTERN) -> np.ndarray:
    """(H, W) mosaic -> (4, H/2, W/2) channels in analyser order I0, I45, I90, I135 (no
    interpolation: one value per 2 x 2 block, the block's own four pixels)."""
    raw = np.asarray(raw)
    if raw.ndim != 2 or raw.shape[0] % 2 or raw.shape[1] % 2:
        raise ValueError(f"a mosaic frame must be 2-D with even sides, got shape {raw.shape}")
    where = {int(pattern[r][c]): (r, c) for r in range(2) for c in range(2)}
    if sorted(where) != list(_ANALYSERS):
        raise ValueError(f"pattern {pattern} must hold 0, 45, 90 and 135 once each")
    return np.stack([raw[where[a][0]::2, where[a][1]::2] for a in _ANALYSERS])


@dataclass(frozen=True)
class FisheyeCamera:
    """An equidistant fisheye looking up, in demosaiced (block) pixels.

    ``f_px``: pixels per radian of zenith angle; ``cx``, ``cy``: the zenith's pixel (column,
    row); ``top_azimuth_deg``: body azimuth the image's top edge faces (clockwise from forward);
    ``angle_sign``: +1 if the mosaic's angles turn counter-clockwise on the displayed image.
    """

    f_px: float
    cx: float
    cy: float
    top_azimuth_deg: float = 0.0
    angle_sign: int = 1

    def __post_init__(self) -> None:
        if not (math.isfinite(self.f_px) and self.f_px > 0):
            raise ValueError(f"f_px = {self.f_px!r} is invalid; accepted: a positive number")
        if self.angle_sign not in (1, -1):
            raise ValueError(f"angle_sign = {self.angle_sign!r} is invalid; accepted: 1 or -1")

    def pixel_of(self, azimuth_deg: float, elevation_deg: float) -> tuple[float, float]:
        """(column, row) of the body direction at ``azimuth_deg`` (clockwise from forward) and
        ``elevation_deg`` above the horizontal."""
        theta = math.radians(90.0 - elevation_deg)
        # clockwise from the image's top as seen from below = counter-clockwise on the image
        rel = math.radians(azimuth_deg - self.top_azimuth_deg)
        r = self.f_px * theta
        return self.cx - r * math.sin(rel), self.cy - r * math.cos(rel)

    def ring_rotation(self, col: float, row: float) -> tuple[float, int]:
        """The map from the pixel's analyser angle a to the ring-frame angle: ``delta + sigma a``
        (radians, sigma = +-1), at pixel (col, row) off the zenith."""
        dx, dy = col - self.cx, row - self.cy
        r = math.hypot(dx, dy)
        if r == 0.0:
            raise ValueError("the zenith pixel has no ring frame (no meridian)")
        inward = (-dx / r, -dy / r)  # image vector of the meridian towards the zenith ("up")
        # "right looking out": seen from below, 90 deg clockwise on the image from up (mirrored)
        right = (-inward[1], inward[0])
        for a_deg in (0.0, 45.0):
            a = math.radians(a_deg)
            p = (math.cos(a), -self.angle_sign * math.sin(a))  # rows grow downwards
            beta = math.atan2(p[0] * inward[0] + p[1] * inward[1],
                              p[0] * right[0] + p[1] * right[1])
            if a_deg == 0.0:
                delta = beta
            else:
                step = math.remainder(beta - delta, math.pi)
                sigma = 1 if step > 0 else -1
        return delta, sigma


@dataclass(frozen=True)
class VirtualUnit:
    """A disk of the image standing for one ring unit: ``unit`` (the sentence's unit field),
    its body ``azimuth_deg`` and ``elevation_deg`` (as in ``[skylight] units``), and the disk's
    ``radius_px`` (demosaiced pixels)."""

    unit: int
    azimuth_deg: float
    elevation_deg: float
    radius_px: float = 3.0


@dataclass
class MosaicSkylightSampler:
    """Frames of a polariser-mosaic camera -> one raw sample per virtual unit and frame.

    ``saturation_counts``: a pixel at or above this is clipped; its disk gives no sample.
    """

    camera: FisheyeCamera
    units: Sequence[VirtualUnit]
    pattern: Sequence[Sequence[int]] = IMX250MZR_PATTERN
    saturation_counts: float = 4095.0
    skipped_saturated: int = 0
    _masks: list[tuple[np.ndarray, ...]] = field(default_factory=list, repr=False)
    _rotations: list[tuple[float, int]] = field(default_factory=list, repr=False)
    _shape: tuple[int, int] | None = field(default=None, repr=False)

    def _prepare(self, shape: tuple[int, int]) -> None:
        rows, cols = np.mgrid[0:shape[0], 0:shape[1]]
        self._masks, self._rotations = [], []
        for u in self.units:
            if not 0.0 < u.elevation_deg < 90.0:
                raise ValueError(f"unit {u.unit}: elevation {u.elevation_deg} deg; a virtual "
                                 "unit needs 0 < elevation < 90 (the zenith has no ring frame)")
            col, row = self.camera.pixel_of(u.azimuth_deg, u.elevation_deg)
            inside = (cols - col) ** 2 + (rows - row) ** 2 <= u.radius_px ** 2
            if not inside.any():
                raise ValueError(f"unit {u.unit}: its disk at ({col:.1f}, {row:.1f}) px is "
                                 f"outside the {shape[1]} x {shape[0]} image")
            self._masks.append(np.nonzero(inside))
            self._rotations.append(self.camera.ring_rotation(col, row))
        self._shape = shape

    def samples(self, frame: np.ndarray, t_ms: int) -> list[RawSentence]:
        """The raw samples (counts, ring-frame analyser order I0, I45, I90, I135) of one mosaic
        frame taken at sensor time ``t_ms``."""
        ch = demosaic(frame, self.pattern).astype(np.float64)
        if self._shape != ch.shape[1:]:
            self._prepare(ch.shape[1:])
        out = []
        for u, (ri, ci), (delta, sigma) in zip(self.units, self._masks, self._rotations,
                                               strict=True):
            px = ch[:, ri, ci]
            if (px >= self.saturation_counts).any():
                self.skipped_saturated += 1
                continue
            i0, i45, i90, i135 = px.mean(axis=1)
            s0 = 0.5 * (i0 + i45 + i90 + i135)
            z = complex(i0 - i90, sigma * (i45 - i135)) * complex(math.cos(2 * delta),
                                                                  math.sin(2 * delta))
            ring = [max(0.0, 0.5 * (s0 + z.real * math.cos(2 * b) + z.imag * math.sin(2 * b)))
                    for b in (0.0, math.pi / 4, math.pi / 2, 3 * math.pi / 4)]
            out.append(RawSentence(int(t_ms) % 2**32, u.unit, *ring))
        return out

    def sentences(self, frame: np.ndarray, t_ms: int) -> bytes:
        """The same samples as ``$PSKYR`` lines (the serial sensor's bytes), counts rounded to
        the protocol's 3 decimals."""
        return b"".join(encode_pskyr(s.t_ms, s.unit, *(round(v, 3) for v in s[2:]))
                        for s in self.samples(frame, t_ms))
