"""Photodiode calibration of four-analyser polarization units from the recordings themselves.

Each channel is corrected as I' = gain * (I - offset) before the Stokes parameters (see
:func:`skynav.core.compass.calibrate_channels`). Raw counts are in analyser order
[I0, I45, I90, I135]; ``yaw_deg`` is any yaw that turns with the vehicle (here the IMU's).

Dark offsets: the median count of each channel in night samples (sun below -5 deg), when the data
has any; otherwise 0. (In the Sardinia data the night sessions read 0-10 counts, so the "ch3 sits
~1000 counts higher at minimum" of its README is not a dark offset: at high sun the E-vector on
the 45-deg ring is nearly horizontal, so I0 is genuinely the brightest channel.) Low percentiles
of daytime counts are NOT used as offsets for that reason: they measure the sky, not the diode.

Relative gains, per unit, from two sky-independent identities:

1. Spin symmetry. Over a full turn on the spot, the sky is mirror-symmetric about the solar
   meridian, which flips the sign of the AoP, so the orientation-averaged I45 and I135 are equal
   (whereas I0 and I90 are not: a high sun makes every E-vector on the ring horizontal). The
   samples are averaged in 10-deg yaw bins first so that the static parts of a recording do not
   weigh more than the turn. This fixes the gain ratio inside the (45, 135) pair.
2. Pair balance. For ideal analysers I0 + I90 = I45 + I135 = S0 in every sample, whatever the sky.
   After step 1, the median ratio r = (I0 + I90) / (I45 + I135) over unsaturated samples gives
   the gain of the (0, 90) pair relative to the (45, 135) pair; the pairs are scaled by
   1/sqrt(r) and sqrt(r).

The gain ratio inside the (0, 90) pair has no such identity and is left at 1. A fitted gain
outside [0.5, 2] (a stuck or dead channel) is not trusted: that unit keeps gains of 1.

Honesty of the split: the evaluation calibrates each session on its first recording only (the
start-up spin a user does once) and evaluates on all recordings; the metrics also report the
held-out recordings 2..12 separately.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from .skylight_sessions import SATURATION_COUNTS, Recording

MIN_SAMPLES = 50  # fewest unsaturated samples of a unit for a gain fit
GAIN_LIMITS = (0.5, 2.0)
YAW_BIN_DEG = 10.0


@dataclass(frozen=True)
class ChannelCalibration:
    """Per-unit channel corrections: ``offsets`` [counts] and ``gains`` (K, 4), wire order
    [I0, I45, I90, I135]; ``fitted`` (K,) False where a unit kept the default gains."""

    offsets: np.ndarray
    gains: np.ndarray
    fitted: np.ndarray

    @staticmethod
    def identity(n_units: int) -> ChannelCalibration:
        return ChannelCalibration(
            np.zeros((n_units, 4)), np.ones((n_units, 4)), np.zeros(n_units, dtype=bool)
        )


def dark_offsets(night_raw: np.ndarray) -> np.ndarray:
    """Median count per unit and channel of night samples (N, K, 4) -> (K, 4); 0 if N == 0."""
    night_raw = np.asarray(night_raw, dtype=np.float64)
    if night_raw.shape[0] == 0:
        return np.zeros(night_raw.shape[1:])
    return np.nanmedian(night_raw, axis=0)


def fit_unit_gains(
    raw: np.ndarray, yaw_deg: np.ndarray, offsets: np.ndarray
) -> np.ndarray | None:
    """Relative gains (4,) of one unit from samples (N, 4) and yaw (N,) [deg]; None if unfit.

    Gains are normalised to a geometric mean of 1 (an overall scale does not change AoP or DoP).
    """
    raw = np.asarray(raw, dtype=np.float64)
    yaw = np.asarray(yaw_deg, dtype=np.float64)
    ok = (
        np.all(np.isfinite(raw), axis=1)
        & np.all(raw < SATURATION_COUNTS, axis=1)
        & np.all(raw > 0.0, axis=1)
        & np.isfinite(yaw)
    )
    x = raw[ok] - offsets[None, :]
    if x.shape[0] < MIN_SAMPLES or np.any(x.sum(axis=1) <= 0.0):
        return None
    bins = np.floor(np.mod(yaw[ok], 360.0) / YAW_BIN_DEG).astype(int)
    means = [x[bins == b].mean(axis=0) for b in np.unique(bins)]
    # Saturated samples (facing the sun) are left out; they lie symmetrically about the solar
    # meridian, so the symmetry survives, but at least half of the bins must be covered.
    if len(means) < int(180.0 / YAW_BIN_DEG):
        return None
    m = np.mean(means, axis=0)
    if not (m[1] > 0.0 and m[3] > 0.0):
        return None
    # 45/135 first (spin symmetry), so that the pair ratio below is taken on balanced pairs and
    # is then the same in every sample.
    q = math.sqrt(m[3] / m[1])
    num = x[:, 0] + x[:, 2]
    den = q * x[:, 1] + x[:, 3] / q
    good = den > 0.0
    if not np.any(good):
        return None
    r = float(np.median(num[good] / den[good]))
    if not r > 0.0:
        return None
    pair = math.sqrt(r)
    gains = np.array([1.0 / pair, pair * q, 1.0 / pair, pair / q])
    gains /= math.exp(np.mean(np.log(gains)))
    if np.any(gains < GAIN_LIMITS[0]) or np.any(gains > GAIN_LIMITS[1]):
        return None
    return gains


def calibrate_recordings(
    recordings: Iterable[Recording], n_units: int, offsets: np.ndarray | None = None
) -> ChannelCalibration:
    """Fit the gains of every unit from the given recordings (their samples pooled).

    ``offsets`` (K, 4) dark offsets [counts]; None = zeros.
    """
    recs = list(recordings)
    off = np.zeros((n_units, 4)) if offsets is None else np.asarray(offsets, dtype=np.float64)
    gains = np.ones((n_units, 4))
    fitted = np.zeros(n_units, dtype=bool)
    if not recs:
        return ChannelCalibration(off, gains, fitted)
    raw = np.concatenate([r.raw for r in recs], axis=0)
    # Every recording is one full turn, so pooling them keeps the yaw bins evenly covered.
    yaw = np.concatenate([r.imu_yaw_deg for r in recs])
    for k in range(n_units):
        g = fit_unit_gains(raw[:, k], yaw, off[k])
        if g is not None:
            gains[k] = g
            fitted[k] = True
    return ChannelCalibration(off, gains, fitted)
