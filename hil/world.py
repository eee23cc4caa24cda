"""A textured 2.5D world and a raycasting camera: real parallax and rotation for the HIL simulator.

The world is a set of vertical wall segments on flat ground, each with its own seeded texture. A
pinhole
camera at height ``camera_height_m`` looks along the vehicle heading; every image column casts one
ray,
the nearest wall sets the column's wall span (perspective: nearer walls are taller) and its texture
coordinate (so translation gives parallax, rotation gives a column shift). Sky above and ground
below are
smooth gradients. Written by hand rather than with a 3D engine because it needs nothing but numpy,
is
deterministic for a seed and renders a 64 x 32 frame in well under a millisecond.

Frames: x north, y east (metres, NED without the vertical); heading psi clockwise from north
(radians).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Lighting:
    """Global illumination of a rendering: ``gain`` scales the textures, ``offset`` adds grey levels
    (0..255). A revisit "in other conditions" uses another Lighting."""

    gain: float = 1.0
    offset: float = 0.0


@dataclass
class World:
    """Vertical textured walls: ``segments`` (S, 4) as (x0, y0, x1, y1) metres, with heights."""

    segments: np.ndarray
    height_m: np.ndarray
    textures: list[np.ndarray] = field(default_factory=list)
    texel_m: float = 0.05  # texture resolution along a wall (metres per texel)

    @staticmethod
    def random_city(
        seed: int,
        extent_m: float = 60.0,
        n_blocks: int = 30,
        block_size_m: tuple[float, float] = (2.0, 6.0),
        keep_clear: list[tuple[float, float, float, float]] | None = None,
    ) -> World:
        """A seeded world of rectangular blocks inside a walled square of side ``2 * extent_m``.

        ``keep_clear`` lists axis-aligned boxes (x0, y0, x1, y1) where no block may stand (the
        route).
        """
        rng = np.random.default_rng(seed)
        segs: list[tuple[float, float, float, float]] = []
        e = extent_m
        segs += [(-e, -e, -e, e), (-e, e, e, e), (e, e, e, -e), (e, -e, -e, -e)]
        placed = 0
        tries = 0
        while placed < n_blocks and tries < 50 * n_blocks:
            tries += 1
            w, h = rng.uniform(*block_size_m, size=2)
            cx, cy = rng.uniform(-e + w, e - w), rng.uniform(-e + h, e - h)
            box = (cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2)
            if keep_clear and any(_overlaps(box, k) for k in keep_clear):
                continue
            x0, y0, x1, y1 = box
            segs += [(x0, y0, x1, y0), (x1, y0, x1, y1), (x1, y1, x0, y1), (x0, y1, x0, y0)]
            placed += 1
        segments = np.asarray(segs, dtype=np.float64)
        heights = np.where(np.arange(len(segs)) < 4, 8.0, rng.uniform(3.0, 10.0, len(segs)))
        world = World(segments=segments, height_m=heights)
        world.textures = [world._make_texture(rng, s) for s in segments]
        return world

    def _make_texture(self, rng: np.random.Generator, seg: np.ndarray) -> np.ndarray:
        """A smooth random grey pattern along the wall (texels), values 30..230."""
        length = math.hypot(seg[2] - seg[0], seg[3] - seg[1])
        n = max(int(length / self.texel_m) + 2, 8)
        raw = rng.normal(size=n + 16)
        k = np.hanning(9)
        smooth = np.convolve(raw, k / k.sum(), mode="same")[8 : 8 + n]
        smooth = (smooth - smooth.min()) / max(np.ptp(smooth), 1e-9)
        return (30.0 + 200.0 * smooth).astype(np.float32)


def _overlaps(a: tuple[float, ...], b: tuple[float, ...]) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


@dataclass(frozen=True)
class Camera:
    """Pinhole camera: ``width`` x ``height`` pixels, horizontal field of view ``fov_h_rad``."""

    width: int = 64
    height: int = 32
    fov_h_rad: float = math.radians(90.0)
    camera_height_m: float = 1.0

    @property
    def focal_px(self) -> float:
        return (self.width / 2.0) / math.tan(self.fov_h_rad / 2.0)


def render(
    world: World, cam: Camera, x: float, y: float, psi: float, lighting: Lighting = Lighting()
) -> np.ndarray:
    """Render the grey image (uint8, H x W) seen from (x, y) metres at heading psi (rad)."""
    f = cam.focal_px
    cols = np.arange(cam.width) + 0.5 - cam.width / 2.0
    ray_psi = psi + np.arctan2(cols, f)  # a column right of centre looks clockwise of the heading
    dx, dy = np.cos(ray_psi)[:, None], np.sin(ray_psi)[:, None]
    s = world.segments
    ex, ey = (s[:, 2] - s[:, 0])[None, :], (s[:, 3] - s[:, 1])[None, :]
    ox, oy = (s[:, 0] - x)[None, :], (s[:, 1] - y)[None, :]
    # Solve origin + t*d = seg0 + u*e for t (along the ray) and u in [0, 1] (along the wall).
    den = dx * ey - dy * ex
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (ox * ey - oy * ex) / den
        u = (ox * dy - oy * dx) / den
    hit = (np.abs(den) > 1e-12) & (t > 1e-3) & (u >= 0.0) & (u <= 1.0)
    t = np.where(hit, t, np.inf)
    j = np.argmin(t, axis=1)
    rng_col = t[np.arange(cam.width), j]
    # perpendicular depth, so that a flat wall stays flat in the image
    depth = rng_col * np.cos(ray_psi - psi)
    img = np.empty((cam.height, cam.width), dtype=np.float32)
    rows = np.arange(cam.height) + 0.5 - cam.height / 2.0  # + is below the horizon
    sky = 190.0 - 40.0 * (rows / cam.height)  # brighter towards the horizon
    below = rows > 0
    ground_range = np.where(below, f * cam.camera_height_m / np.maximum(rows, 1e-6), np.inf)
    for c in range(cam.width):
        # ground texture in world coordinates, so that forward motion moves it (a speed cue)
        gx = x + ground_range * math.cos(ray_psi[c])
        gy = y + ground_range * math.sin(ray_psi[c])
        with np.errstate(invalid="ignore"):
            ground = 75.0 + 20.0 * np.sin(1.7 * gx) * np.sin(1.3 * gy)
        col = np.where(below, ground, sky)
        d = depth[c]
        if np.isfinite(d):
            seg = j[c]
            top = -f * (world.height_m[seg] - cam.camera_height_m) / d
            bottom = f * cam.camera_height_m / d
            on_wall = (rows >= top) & (rows <= bottom)
            tex = world.textures[seg]
            length = math.hypot(ex[0, seg], ey[0, seg])
            ui = min(int(u[c, seg] * length / world.texel_m), len(tex) - 1)
            # height above ground of each pixel row on the wall, for a vertical banding pattern
            z = cam.camera_height_m - rows * d / f
            band = 0.8 + 0.2 * np.cos(2.0 * math.pi * z / 1.3)
            shade = 1.0 / (1.0 + 0.02 * d)  # distant walls darker: a depth cue
            col = np.where(on_wall, tex[ui] * band * shade, col)
        img[:, c] = col
    img = img * lighting.gain + lighting.offset
    return np.clip(img, 0.0, 255.0).astype(np.uint8)
