"""Visual odometry on synthetic image pairs of known motion: a smooth random texture zoomed (forward
motion), translated by whole rows (vertical motion) or cut at shifted columns (yaw)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from skynav.core.errors import ParameterError
from skynav.core.templates import patch_normalize, scanline_profile
from skynav.core.visual_odometry import (
    rotation_from_profiles,
    row_profiles,
    vertical_speed,
    visual_speed,
)

W, H = 64, 32
P = 384  # panorama columns over 360 deg: one column per view pixel for a 60 deg, 64 px view
K = P / (2.0 * math.pi)


def texture(rng: np.random.Generator, h: int, w: int, blur: float) -> np.ndarray:
    """Smooth random texture (Gaussian-blurred white noise, periodic), grey levels around 128."""
    fy = np.fft.fftfreq(h)[:, None]
    fx = np.fft.fftfreq(w)[None, :]
    gain = np.exp(-2.0 * (math.pi * blur) ** 2 * (fx**2 + fy**2))
    t = np.real(np.fft.ifft2(np.fft.fft2(rng.normal(size=(h, w))) * gain))
    return 128.0 + 40.0 * t / t.std()


def zoomed(scene: np.ndarray, z: float) -> np.ndarray:
    """The central H x W view of ``scene`` magnified by z about its centre (bilinear)."""
    sh, sw = scene.shape
    cy, cx = (sh - 1) / 2.0, (sw - 1) / 2.0
    m = np.array([[z, 0.0, (1 - z) * cx], [0.0, z, (1 - z) * cy]])
    big = cv2.warpAffine(scene.astype(np.float32), m, (sw, sh), flags=cv2.INTER_LINEAR)
    y0, x0 = (sh - H) // 2, (sw - W) // 2
    return big[y0 : y0 + H, x0 : x0 + W]


def profile(img: np.ndarray) -> np.ndarray:
    return scanline_profile(patch_normalize(img))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_visual_speed_is_zero_for_identical_frames_and_grows_with_forward_motion(seed: int) -> None:
    scene = texture(np.random.default_rng(seed), 96, 128, blur=3.0)
    prev = profile(zoomed(scene, 1.0))
    assert visual_speed(prev, prev, 0, 2.0, 10.0) == 0.0
    zooms = [1.0, 1.02, 1.05, 1.10, 1.20]
    v = [visual_speed(prev, profile(zoomed(scene, z)), 0, 1.0, 1e6) for z in zooms]
    assert v[0] == pytest.approx(0.0, abs=1e-6)
    assert all(b > a for a, b in zip(v, v[1:], strict=False)), v
    # The gain scales the speed linearly, and the cap holds.
    cur = profile(zoomed(scene, 1.10))
    assert visual_speed(prev, cur, 0, 3.0, 1e6) == pytest.approx(3.0 * v[3], rel=1e-6)
    assert visual_speed(prev, cur, 0, 1e6, 2.5) == 2.5


def test_visual_speed_does_not_count_yaw_as_motion() -> None:
    pano = patch_normalize(texture(np.random.default_rng(3), H, P, blur=1.5))
    prof = scanline_profile(pano)
    cut = lambda c: prof[(c - W // 2 + np.arange(W)) % P]  # noqa: E731
    prev, cur = cut(100), cut(107)  # pure clockwise yaw by 7 columns
    assert visual_speed(prev, cur, 7, 1.0, 1e6) == 0.0
    assert visual_speed(prev, cur, 0, 1.0, 1e6) > 0.1
    assert math.isnan(visual_speed(prev, cur, W, 1.0, 1e6))  # no shared columns: unknown


@pytest.mark.parametrize("seed", [4, 5])
def test_vertical_speed_zero_for_identical_and_monotone_in_row_translation(seed: int) -> None:
    scene = texture(np.random.default_rng(seed), 80, 96, blur=2.5)
    y0, x0 = 20, 16

    def frame(m: int) -> np.ndarray:  # the scene moved down by m rows in the image
        return patch_normalize(scene[y0 - m : y0 - m + H, x0 : x0 + W])

    prev = frame(0)
    assert vertical_speed(prev, prev, 0, 1.0, 1e6) == 0.0
    v = [vertical_speed(prev, frame(m), 0, 1.0, 1e6) for m in range(5)]
    assert all(b > a for a, b in zip(v, v[1:], strict=False)), v
    assert vertical_speed(prev, frame(3), 0, 1e6, 0.7) == 0.7
    # Signed variant: scene moving down in the image = camera going up = positive.
    assert vertical_speed(prev, frame(2), 0, 1.0, 1e6, rho_rows=4) > 0.0
    assert vertical_speed(prev, frame(-2), 0, 1.0, 1e6, rho_rows=4) < 0.0
    assert vertical_speed(prev, prev, 0, 1.0, 1e6, rho_rows=4) == 0.0


def test_vertical_speed_crops_the_yaw_out() -> None:
    scene = patch_normalize(texture(np.random.default_rng(6), H, 128, blur=2.0))
    prev = scene[:, 20 : 20 + W]
    cur = scene[:, 29 : 29 + W]  # yaw by 9 columns: cur[:, n] = prev[:, n + 9]
    pa, pb = row_profiles(prev, cur, 9)
    np.testing.assert_allclose(pa, scene[:, 29 : 20 + W].mean(axis=1), atol=1e-6)
    np.testing.assert_array_equal(pa, pb)
    assert vertical_speed(prev, cur, 9, 1.0, 1e6) == 0.0
    assert vertical_speed(prev, cur, 0, 1.0, 1e6) > 0.0  # without the crop the yaw leaks in
    pa, pb = row_profiles(cur, prev, -9)  # the other way round
    np.testing.assert_array_equal(pa, pb)


@pytest.mark.parametrize("m", [-13, -6, -1, 0, 4, 11])
def test_rotation_from_profiles_recovers_known_column_shift(m: int) -> None:
    pano = texture(np.random.default_rng(7), H, P, blur=1.5)
    cut = lambda c: pano[:, (c - W // 2 + np.arange(W)) % P]  # noqa: E731
    prev, cur = profile(cut(200)), profile(cut(200 + m))
    dpsi, s = rotation_from_profiles(prev, cur, 16, K)
    assert s == m
    assert dpsi == pytest.approx(m * 2.0 * math.pi / P, abs=1e-12)  # clockwise positive


def test_parameter_errors() -> None:
    a = np.zeros(W, np.float32)
    with pytest.raises(ParameterError):
        visual_speed(a, a, 0, -1.0, 1.0)
    with pytest.raises(ParameterError):
        vertical_speed(np.zeros((H, W)), np.zeros((H, W)), 0, 1.0, math.inf)
    with pytest.raises(ParameterError):
        row_profiles(np.zeros((H, W)), np.zeros((H, W + 1)), 0)
    with pytest.raises(ParameterError):
        rotation_from_profiles(a, a, 4, 0.0)
