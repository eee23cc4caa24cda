"""The polarization-camera bridge: mosaic frames rendered from the HIL's Rayleigh sky become the
same raw samples a ring unit of the serial sensor gives, and through the daemon's own parser and
heading solver they give the true heading.

References: the core's ideal ring unit (``rayleigh_channels`` with ``ring_mount``) looking the
same way under the same sky, and the true heading of the render.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from skynav.core.angles import body_to_nav
from skynav.core.skylight import rayleigh_channels, ring_mount, solve_heading
from skynav.core.sun import sun_vector_ned
from skynav.drivers.polarization_camera import (
    FisheyeCamera,
    MosaicSkylightSampler,
    VirtualUnit,
    demosaic,
)
from skynav.drivers.skylight_protocol import SentenceParser, raw_to_aop_dop
from skynav.hil.polarization_sky import render_mosaic

BLOCKS = (96, 96)
CAMERA = FisheyeCamera(f_px=40.0, cx=47.5, cy=47.5, top_azimuth_deg=0.0)
RING = [0, 90, 180, 270, 45, 135, 225, 315]  # the Sardinia sensor's units


def units(elevation: float = 45.0, radius: float = 3.0) -> list[VirtualUnit]:
    return [VirtualUnit(k, float(az), elevation, radius) for k, az in enumerate(RING)]


def test_demosaic_takes_each_angle_from_its_place_in_the_block() -> None:
    code = {90: 1, 45: 2, 135: 3, 0: 4}  # top left, top right, bottom left, bottom right
    raw = np.tile(np.array([[code[90], code[45]], [code[135], code[0]]]), (3, 5))
    ch = demosaic(raw)
    assert ch.shape == (4, 3, 5)
    assert [int(c[0, 0]) for c in ch] == [code[0], code[45], code[90], code[135]]
    with pytest.raises(ValueError, match="even sides"):
        demosaic(np.zeros((3, 4)))


@pytest.mark.parametrize(("sun_az", "sun_alt", "heading", "top", "sign"), [
    (120.0, 30.0, 0.0, 0.0, 1),
    (250.0, 55.0, 73.0, 0.0, 1),
    (40.0, 10.0, 200.0, 30.0, -1),
])
def test_virtual_units_read_what_a_ring_unit_reads(sun_az, sun_alt, heading, top, sign) -> None:
    camera = FisheyeCamera(CAMERA.f_px, CAMERA.cx, CAMERA.cy, top, sign)
    az, alt, psi = math.radians(sun_az), math.radians(sun_alt), math.radians(heading)
    frame = render_mosaic(camera, BLOCKS, az, alt, psi, dop_max=0.7)
    sampler = MosaicSkylightSampler(camera, units())
    got = sampler.samples(frame, 1234)
    assert [s.unit for s in got] == list(range(8)) and all(s.t_ms == 1234 for s in got)
    sun_n, c_bn = sun_vector_ned(az, alt), body_to_nav(0.0, 0.0, psi)
    for s, ring_az in zip(got, RING, strict=True):
        d, r1, r2 = ring_mount(math.radians(ring_az), math.radians(45.0), 0.0)
        ideal = rayleigh_channels(sun_n, c_bn, d, r1, r2, 2000.0, 0.7)
        aop_ref, dop_ref = raw_to_aop_dop(*ideal)
        aop, dop = raw_to_aop_dop(s.i0, s.i45, s.i90, s.i135)
        # the disk spans about +-4 deg of sky: the angle varies a little across it
        assert abs(math.degrees(math.remainder(aop - aop_ref, math.pi))) < 1.0
        assert dop == pytest.approx(dop_ref, abs=0.02)


def test_the_frames_through_the_parser_and_solver_give_the_true_heading() -> None:
    sampler = MosaicSkylightSampler(CAMERA, units())
    mounts = [ring_mount(math.radians(a), math.radians(45.0), 0.0) for a in RING]
    d = np.array([m[0] for m in mounts])
    r1 = np.array([m[1] for m in mounts])
    r2 = np.array([m[2] for m in mounts])
    errors = []
    for k, (sun_az, sun_alt, heading) in enumerate(
            [(100.0, 20.0, 10.0), (180.0, 45.0, 135.0), (260.0, 35.0, 280.0),
             (70.0, 8.0, 330.0)]):
        frame = render_mosaic(CAMERA, BLOCKS, math.radians(sun_az), math.radians(sun_alt),
                              math.radians(heading), noise_counts=5.0, seed=k)
        parser = SentenceParser()
        sentences = parser.feed(sampler.sentences(frame, 1000 * k))
        assert parser.stats.rejected == 0 and len(sentences) == 8
        phis, dops = np.empty(8), np.empty(8)
        for s in sentences:
            phis[s.unit], dops[s.unit] = raw_to_aop_dop(s.i0, s.i45, s.i90, s.i135)
        psi, _, status = solve_heading(
            math.radians(sun_az), math.radians(sun_alt), phis, dops, d, r1, r2, np.ones(8),
            0.0, 0.0, prior_psi=math.radians(heading + 20.0), prior_sigma=math.radians(30.0))
        err = abs(math.degrees(math.remainder(psi - math.radians(heading), 2 * math.pi)))
        errors.append(err)
        assert err < 1.0, (sun_az, sun_alt, heading, err, status)
    print(f"\n[polarization camera] heading errors {', '.join(f'{e:.2f}' for e in errors)} deg")


def test_the_wrong_angle_sense_is_visible_not_silent() -> None:
    """A mosaic whose angles turn the other way than configured reads mirrored angles: the
    calibration step of docs/hardware.md (a polariser sheet turned in front of the lens)
    exists to set ``angle_sign``."""
    az, alt = math.radians(120.0), math.radians(30.0)
    frame = render_mosaic(CAMERA, BLOCKS, az, alt, 0.0)
    wrong = FisheyeCamera(CAMERA.f_px, CAMERA.cx, CAMERA.cy, 0.0, -1)
    right_s = MosaicSkylightSampler(CAMERA, units()).samples(frame, 0)
    wrong_s = MosaicSkylightSampler(wrong, units()).samples(frame, 0)
    diffs = [abs(math.degrees(math.remainder(raw_to_aop_dop(*a[2:])[0] - raw_to_aop_dop(*b[2:])[0],
                                             math.pi))) for a, b in zip(right_s, wrong_s,
                                                                        strict=True)]
    assert max(diffs) > 10.0


def test_a_saturated_disk_gives_no_sample_and_is_counted() -> None:
    frame = render_mosaic(CAMERA, BLOCKS, math.radians(90.0), math.radians(30.0), 0.0)
    col, row = CAMERA.pixel_of(RING[1], 45.0)
    frame[2 * round(row), 2 * round(col)] = 4095  # one clipped pixel in unit 1's disk
    sampler = MosaicSkylightSampler(CAMERA, units())
    got = sampler.samples(frame, 0)
    assert [s.unit for s in got] == [0, 2, 3, 4, 5, 6, 7]
    assert sampler.skipped_saturated == 1


def test_bad_units_are_refused_with_the_reason() -> None:
    frame = render_mosaic(CAMERA, (16, 16), 0.0, 0.5, 0.0)
    with pytest.raises(ValueError, match="outside"):
        MosaicSkylightSampler(CAMERA, units()).samples(frame, 0)
    with pytest.raises(ValueError, match="zenith"):
        MosaicSkylightSampler(CAMERA, [VirtualUnit(0, 0.0, 90.0)]).samples(
            render_mosaic(CAMERA, BLOCKS, 0.0, 0.5, 0.0), 0)
