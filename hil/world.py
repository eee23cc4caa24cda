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
deterministic for a seed and renders a 64 x 32 frame in about 3 ms (docs/hil.md, "Cost").

Frames: x north, y east (metres, NED without the vertical); heading psi clockwise from north
(radians).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Lighting:
    """Illumination of a rendering: ``gain`` scales the whole image, ``offset`` adds grey levels
    (0..255). A revisit "in other conditions" uses another Lighting.

    With a sun (``sun_azimuth_rad`` finite: clockwise from north; ``sun_altitude_rad`` above the
    horizon) the walls are lit by an ``ambient`` share plus a ``direct`` share times the cosine of
    the angle between the wall's visible side and the sun (walls facing away get only the ambient
    light), the ground by ambient + direct x sin(altitude), and the sky is scaled by ``sky_gain``
    with a glow towards the sun near the horizon. :func:`sun_lighting` derives all of it from the
    sun's position. Without a sun (the default) the rendering is the plain textured world.
    """

    gain: float = 1.0
    offset: float = 0.0
    sun_azimuth_rad: float = math.nan
    sun_altitude_rad: float = math.nan
    ambient: float = 1.0
    direct: float = 0.0
    sky_gain: float = 1.0


def sun_lighting(azimuth_rad: float, altitude_rad: float) -> Lighting:
    """The lighting of a clear day for a sun at (azimuth, altitude) rad: full brightness with the
    sun 60 degrees up or more, darker and with longer contrasts towards the horizon (an evening),
    a dim ambient light only once it has set. The curve is a plausible model, not a measurement:
    brightness b = sqrt(clip(sin(alt) / sin(60 deg), 0.05, 1))."""
    b = math.sqrt(min(max(math.sin(altitude_rad) / math.sin(math.radians(60.0)), 0.05), 1.0))
    return Lighting(
        gain=0.35 + 0.65 * b,
        sun_azimuth_rad=azimuth_rad,
        sun_altitude_rad=altitude_rad,
        ambient=0.55,
        direct=0.6 if altitude_rad > 0.0 else 0.0,
        sky_gain=0.45 + 0.55 * b,
    )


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

    @staticmethod
    def road_network(
        seed: int,
        street_boxes: list[tuple[float, float, float, float]],
        block_boxes: list[tuple[float, float, float, float]],
        extent_m: float,
        n_blocks: int = 40,
        facade_share: float = 0.4,
        n_facades: int = 3,
    ) -> World:
        """A seeded town around a street grid: one building on every ``block_boxes`` cell, random
        buildings outside the streets (``street_boxes`` stay clear), all inside a walled square of
        side ``2 * extent_m``.

        A share ``facade_share`` of the walls carries one of ``n_facades`` shared periodic facade
        patterns (rows of windows) instead of a texture of its own: places are recognisable but
        not all unique, as in a real town, which is what tests perceptual aliasing.
        """
        rng = np.random.default_rng(seed)
        e = extent_m
        segs: list[tuple[float, float, float, float]] = [
            (-e, -e, -e, e), (-e, e, e, e), (e, e, e, -e), (e, -e, -e, -e)]
        boxes = list(block_boxes)
        tries = 0
        while len(boxes) < len(block_boxes) + n_blocks and tries < 50 * n_blocks:
            tries += 1
            w, h = rng.uniform(2.0, 6.0, size=2)
            cx, cy = rng.uniform(-e + w, e - w), rng.uniform(-e + h, e - h)
            box = (cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2)
            if any(_overlaps(box, k) for k in street_boxes + boxes):
                continue
            boxes.append(box)
        for x0, y0, x1, y1 in boxes:
            segs += [(x0, y0, x1, y0), (x1, y0, x1, y1), (x1, y1, x0, y1), (x0, y1, x0, y0)]
        segments = np.asarray(segs, dtype=np.float64)
        heights = np.where(np.arange(len(segs)) < 4, 8.0, rng.uniform(3.0, 10.0, len(segs)))
        world = World(segments=segments, height_m=heights)
        periods = rng.uniform(0.8, 1.6, n_facades)  # window pitch of each facade (m)
        levels = rng.uniform(60.0, 170.0, n_facades)
        textures = []
        for s in segments:
            if rng.uniform() < facade_share:
                k = int(rng.integers(n_facades))
                textures.append(world._facade_texture(s, periods[k], levels[k]))
            else:
                textures.append(world._make_texture(rng, s))
        world.textures = textures
        return world

    def with_season(self, seed: int, strength: float = 1.0) -> World:
        """The same geometry with the textures changed as a season changes them: per wall a seeded
        contrast (x 0.75..1.25 at ``strength`` 1), brightness shift (sigma 12 grey levels) and a
        smooth stain pattern (sigma 12 grey levels). ``seed`` 0 returns the world unchanged."""
        if seed == 0 or strength == 0.0:
            return self
        rng = np.random.default_rng([seed, 7919])
        textures = []
        for tex in self.textures:
            mean = float(tex.mean())
            contrast = 1.0 + strength * rng.uniform(-0.25, 0.25)
            shift = strength * rng.normal(0.0, 12.0)
            k = np.hanning(15)
            stain = np.convolve(rng.normal(size=len(tex) + 16), k / k.sum(), mode="same")[8:]
            stain = stain[: len(tex)] / max(float(np.std(stain)), 1e-9)
            new = mean + (tex - mean) * contrast + shift + strength * 12.0 * stain
            textures.append(np.clip(new, 10.0, 245.0).astype(np.float32))
        return World(self.segments, self.height_m, textures, self.texel_m)

    def _facade_texture(self, seg: np.ndarray, period_m: float, level: float) -> np.ndarray:
        """A periodic facade (window, pier, window...) of pitch ``period_m`` along the wall, the
        same on every wall that uses it (the phase starts at the wall's first corner)."""
        length = math.hypot(seg[2] - seg[0], seg[3] - seg[1])
        n = max(int(length / self.texel_m) + 2, 8)
        u = (np.arange(n) * self.texel_m / period_m) % 1.0
        window = (u > 0.3) & (u < 0.8)
        return np.where(window, level - 45.0, level + 45.0).astype(np.float32)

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


def cast_columns(
    world: World, cam: Camera, x: float, y: float, psi: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One ray per image column from (x, y) metres at heading psi (rad): the rays' headings (W,),
    the wall each hits (W,), where along every wall each ray crosses it (W, S; 0..1) and the
    perpendicular depth of the hit (W,; inf where the ray hits nothing). The geometry of a view."""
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
    return ray_psi, j, u, rng_col * np.cos(ray_psi - psi)


def render(
    world: World, cam: Camera, x: float, y: float, psi: float, lighting: Lighting = Lighting()
) -> np.ndarray:
    """Render the grey image (uint8, H x W) seen from (x, y) metres at heading psi (rad)."""
    f = cam.focal_px
    ray_psi, j, u, depth = cast_columns(world, cam, x, y, psi)
    dx, dy = np.cos(ray_psi)[:, None], np.sin(ray_psi)[:, None]
    s = world.segments
    ex, ey = (s[:, 2] - s[:, 0])[None, :], (s[:, 3] - s[:, 1])[None, :]
    img = np.empty((cam.height, cam.width), dtype=np.float32)
    rows = np.arange(cam.height) + 0.5 - cam.height / 2.0  # + is below the horizon
    sky = 190.0 - 40.0 * (rows / cam.height)  # brighter towards the horizon
    below = rows > 0
    ground_range = np.where(below, f * cam.camera_height_m / np.maximum(rows, 1e-6), np.inf)
    wall_light, ground_light, sky_col = _sun_shading(lighting, ray_psi, dx[:, 0], dy[:, 0],
                                                     ex[0, j], ey[0, j], cam.width)
    for c in range(cam.width):
        # ground texture in world coordinates, so that forward motion moves it (a speed cue)
        gx = x + ground_range * math.cos(ray_psi[c])
        gy = y + ground_range * math.sin(ray_psi[c])
        with np.errstate(invalid="ignore"):
            ground = 75.0 + 20.0 * np.sin(1.7 * gx) * np.sin(1.3 * gy)
        col = np.where(below, ground * ground_light, sky * sky_col[c])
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
            col = np.where(on_wall, tex[ui] * band * shade * wall_light[c], col)
        img[:, c] = col
    img = img * lighting.gain + lighting.offset
    return np.clip(img, 0.0, 255.0).astype(np.uint8)


def _sun_shading(
    lighting: Lighting, ray_psi: np.ndarray, dx: np.ndarray, dy: np.ndarray, ex: np.ndarray,
    ey: np.ndarray, width: int,
) -> tuple[np.ndarray, float, np.ndarray]:
    """Per column: the light on the wall it sees (1 without a sun), the light on the ground and
    the sky's gain. ``dx``, ``dy`` are the rays' directions, ``ex``, ``ey`` the direction of the
    wall each column hits (its normal is perpendicular; the visible side faces the ray)."""
    if not math.isfinite(lighting.sun_azimuth_rad):
        return np.ones(width), 1.0, np.ones(width)
    az, alt = lighting.sun_azimuth_rad, lighting.sun_altitude_rad
    length = np.maximum(np.hypot(ex, ey), 1e-12)
    nx, ny = -ey / length, ex / length
    facing = np.where(nx * dx + ny * dy > 0.0, -1.0, 1.0)  # flip to the side the ray sees
    cos_sun = facing * (nx * math.cos(az) + ny * math.sin(az)) * math.cos(max(alt, 0.0))
    wall = lighting.ambient + lighting.direct * np.maximum(cos_sun, 0.0)
    ground = lighting.ambient + lighting.direct * math.sin(max(alt, 0.0))
    # a glow around the sun's azimuth, strongest when it is low (an evening or morning sky)
    d_az = np.remainder(ray_psi - az + math.pi, 2 * math.pi) - math.pi
    low = max(0.0, 1.0 - abs(alt) / math.radians(30.0))
    sky = lighting.sky_gain * (1.0 + 0.35 * low * np.exp(-((d_az / 0.6) ** 2)))
    return wall, ground, sky
