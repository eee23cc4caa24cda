"""What the EKF yaw models share: the propagated yaw state and the record of each message."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import StrEnum

TAU = 2.0 * math.pi


class YawOutcome(StrEnum):
    """What an EKF did with one external-yaw message."""

    FUSED = "fused"  # passed the innovation gate and was fused
    CLAMPED = "clamped"  # failed the gate, fused anyway with a clamped innovation (on the ground)
    REJECTED = "rejected"  # failed the gate, not fused
    RESET = "reset"  # the yaw was reset to the message
    STARTED = "started"  # vision-yaw fusion started with this message (fused or reset)
    NOT_STARTED = "not_started"  # fusion is off and this message did not meet the start conditions
    DROPPED = "dropped"  # never reached the filter (rate limit, NaN)


@dataclass
class YawState:
    """The estimator's yaw (rad, [0, 2 pi)) and its variance (rad^2), propagated in time.

    ``gyro_bias_rps`` is the part of the autopilot gyro's z bias its EKF has not learned: the yaw
    drifts by it while nothing corrects the yaw (an outage). ``gyro_noise_rps`` is the rate noise
    density whose square grows the variance per second."""

    gyro_noise_rps: float = 0.015
    gyro_bias_rps: float = 0.0
    yaw: float = math.nan
    var: float = math.pi ** 2
    t: float = math.nan

    def predict(self, t: float, yaw_rate: float) -> None:
        """Propagate to ``t`` (s) with the vehicle's true yaw rate (rad/s) plus the bias."""
        if math.isfinite(self.t) and math.isfinite(self.yaw):
            dt = max(0.0, t - self.t)
            self.yaw = (self.yaw + (yaw_rate + self.gyro_bias_rps) * dt) % TAU
            self.var += self.gyro_noise_rps ** 2 * dt
        self.t = t if not math.isfinite(self.t) else max(self.t, t)

    def yaw_at(self, t: float, yaw_rate: float) -> float:
        """The yaw the autopilot reports at ``t`` (its ATTITUDE); the state is not changed."""
        if not math.isfinite(self.yaw):
            return math.nan
        dt = max(0.0, t - self.t) if math.isfinite(self.t) else 0.0
        return (self.yaw + (yaw_rate + self.gyro_bias_rps) * dt) % TAU

    def reset_to(self, yaw: float, var: float) -> None:
        self.yaw, self.var = yaw % TAU, var

    def update(self, innovation: float, obs_var: float) -> None:
        """A scalar Kalman update with ``innovation`` = predicted - observed (the EKFs' sign)."""
        s = self.var + obs_var
        k = self.var / s
        self.yaw = (self.yaw - k * innovation) % TAU
        self.var *= 1.0 - k


@dataclass
class YawRecord:
    """Counters and history of a model (``history``: (t, yaw after, obs variance, fused))."""

    accepted: int = 0
    rejected: int = 0
    clamped: int = 0
    resets: int = 0
    starts: int = 0
    stops: int = 0
    dropped: int = 0
    history: list[tuple[float, float, float, bool]] = field(default_factory=list)
    outcomes: list[tuple[float, YawOutcome]] = field(default_factory=list)


class YawModelViews:
    """The read-only views the fake autopilot and the tests use, for a model that holds a
    ``state`` (:class:`YawState`) and a ``record`` (:class:`YawRecord`)."""

    state: YawState
    record: YawRecord

    @property
    def yaw(self) -> float:
        return self.state.yaw

    @property
    def history(self) -> list[tuple[float, float, float, bool]]:
        return self.record.history

    @property
    def resets(self) -> int:
        return self.record.resets

    @property
    def rejected(self) -> int:
        return self.record.rejected

    @property
    def accepted(self) -> int:
        return self.record.accepted


def innovation(predicted: float, observed: float) -> float:
    """predicted - observed, wrapped to [-pi, pi] (rad)."""
    return math.remainder(predicted - observed, TAU)
