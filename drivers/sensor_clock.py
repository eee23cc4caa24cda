"""Map a device's own millisecond clock onto the host's monotonic clock.

The skylight sensor stamps each sentence with ``t_ms``, a uint32 millisecond counter from its own
crystal (it wraps every 49.7 days and runs fast or slow by up to a few hundred ppm). The host only
knows when each sentence *arrived*. Transport (UART, USB polling, the kernel, the event loop) can
only add delay, never remove it, so ``arrival - sensor_time`` is the clock offset plus a
non-negative delay; its lower envelope over time is the offset (plus the smallest delay, which no
method can separate from the offset). :class:`SensorClock` tracks that envelope:

* the wrap is undone (forward steps are taken modulo 2**32);
* ``arrival - sensor_time`` is reduced to one minimum per ``bin_s`` of sensor time; the drift
  (offset slope) is the Theil-Sen median of the pairwise slopes of the last ``n_bins`` minima, which
  shrugs off bins whose every sample was delayed (bursts after a stall);
* the offset is the lowest line of that slope under all retained minima;
* a step back of the sensor clock (reset/reboot), a sample that arrives *before* the model says it
  was taken (the sensor clock jumped ahead), samples that keep arriving more than ``max_delay_s``
  later than the model allows for longer than ``max_delay_s`` (the sensor clock lost time; a
  shorter late spell is a transport backlog and is mapped with the model), and a host gap without
  samples all re-anchor the model; each is counted in :attr:`SensorClock.stats`;
* a clock that stops (the same ``t_ms`` for longer than ``frozen_s`` of host time, while sentences
  keep arriving: a firmware fault) is *frozen* (:attr:`SensorClock.frozen`, counted once per
  episode in ``stats["frozen"]``): its samples are then timed by their arrival, an upper bound
  that is late only by the transport delay, instead of all getting the instant the clock stopped
  (which made every reading stale and the heading invalid). When ``t_ms`` moves again the model
  is re-anchored (``stats["thawed"]``).

Units: sensor time in milliseconds (int), host times in seconds (float, ``time.monotonic()``).
"""

from __future__ import annotations

import math
from collections import Counter, deque

__all__ = ["SensorClock"]

_MODULUS = 2**32
_HALF = 2**31


class SensorClock:
    """Sensor ``t_ms`` -> host monotonic seconds, from the host arrival time of each sample.

    Parameters
    ----------
    bin_s
        Sensor-time width of one minimum bin (s).
    n_bins
        Number of retained bins (the estimation window is ``bin_s * n_bins`` seconds).
    max_drift
        Bound on the drift estimate (dimensionless, 1e-3 = 1000 ppm); a larger apparent drift is
        clipped, since no crystal is that far off.
    max_delay_s
        Samples arriving more than this after the model's prediction, for longer than this,
        re-anchor the model (s).
    early_tolerance_s
        A sample arriving more than this *before* the model's prediction re-anchors it (s).
    gap_s
        Host-time gap without samples after which the model is re-anchored (s).
    reorder_ms
        A backward step of the sensor clock up to this size (ms) is reordering, not a reset.
    frozen_s
        The same ``t_ms`` arriving for longer than this (host s) is a stopped clock. The sentences
        of one reading share a ``t_ms``, so this must exceed the sensor's reading period.
    """

    def __init__(
        self,
        *,
        bin_s: float = 1.0,
        n_bins: int = 30,
        max_drift: float = 1e-3,
        max_delay_s: float = 1.0,
        early_tolerance_s: float = 0.05,
        gap_s: float = 10.0,
        reorder_ms: int = 200,
        frozen_s: float = 0.5,
    ) -> None:
        for name, value in (
            ("bin_s", bin_s),
            ("max_delay_s", max_delay_s),
            ("early_tolerance_s", early_tolerance_s),
            ("gap_s", gap_s),
            ("frozen_s", frozen_s),
        ):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} = {value!r} is invalid; accepted: a positive number")
        if n_bins < 2:
            raise ValueError(f"n_bins = {n_bins!r} is invalid; accepted: an integer >= 2")
        if not 0 <= max_drift < 0.1:
            raise ValueError(f"max_drift = {max_drift!r} is invalid; accepted: 0 <= x < 0.1")
        self.bin_s = float(bin_s)
        self.max_drift = float(max_drift)
        self.max_delay_s = float(max_delay_s)
        self.early_tolerance_s = float(early_tolerance_s)
        self.gap_s = float(gap_s)
        self.reorder_ms = int(reorder_ms)
        self.frozen_s = float(frozen_s)
        self.stats: Counter[str] = Counter(
            samples=0, resets=0, jumps_ahead=0, late=0, gaps=0, reordered=0, late_samples=0,
            frozen=0, thawed=0, frozen_samples=0,
        )
        self.frozen = False
        """True while the sensor clock stands still (samples are timed by their arrival)."""
        self._bins: deque[tuple[float, float]] = deque(maxlen=int(n_bins))
        self.drift = 0.0
        """Current drift estimate: d(offset)/d(sensor time), dimensionless (+1e-4 = host gains)."""
        self._last_mapped = math.nan
        self._anchored = False
        self._anchor(0, math.nan)

    # -- model state -------------------------------------------------------------------------
    def _anchor(self, t_ms: int, arrival: float) -> None:
        """Start a new sensor epoch at raw ``t_ms``; the drift estimate is kept (same crystal)."""
        self._epoch_raw = t_ms  # raw t_ms of the epoch's first sample
        self._last_raw = t_ms
        self._unwrapped = 0  # ms since the epoch's first sample
        self._last_arrival = arrival
        self._bins.clear()
        self._cur_bin = 0
        self._cur_min: tuple[float, float] | None = None  # (sensor s, offset s) of the open bin
        self._floor = math.inf  # min over closed bins of (offset - drift * s)
        self._late_since = math.inf  # host time of the first of consecutive late samples
        self._same_since = arrival  # host arrival of the first sample with the current raw t_ms

    def _close_bin(self) -> None:
        if self._cur_min is None:
            return
        self._bins.append(self._cur_min)
        self._cur_min = None
        points = list(self._bins)
        if len(points) >= 4 and points[-1][0] - points[0][0] >= 3 * self.bin_s:
            slopes = sorted(
                (o2 - o1) / (s2 - s1)
                for i, (s1, o1) in enumerate(points)
                for s2, o2 in points[i + 1 :]
                if s2 > s1
            )
            k = len(slopes)
            median = 0.5 * (slopes[(k - 1) // 2] + slopes[k // 2])
            self.drift = min(max(median, -self.max_drift), self.max_drift)
        self._floor = min(o - self.drift * s for s, o in points)

    def _offset_at(self, s: float) -> float:
        """Model offset (host - sensor, s) at sensor time ``s`` (s since the epoch)."""
        floor = self._floor
        if self._cur_min is not None:
            cs, co = self._cur_min
            floor = min(floor, co - self.drift * cs)
        return floor + self.drift * s

    # -- public API ----------------------------------------------------------------------------
    def update(self, t_ms: int, t_arrival: float) -> float:
        """Take one sample's sensor time (ms, uint32) and host arrival time (s); return its host
        monotonic time (s), never later than ``t_arrival``."""
        t_ms = int(t_ms) % _MODULUS
        self.stats["samples"] += 1
        if not self._anchored:
            self._anchored = True
            self._anchor(t_ms, t_arrival)
        else:
            step = (t_ms - self._last_raw) % _MODULUS
            if step == 0 and t_arrival - self._same_since > self.frozen_s \
                    and t_arrival - self._last_arrival <= self.gap_s:
                return self._frozen_sample(t_arrival)
            if step != 0:
                self._same_since = t_arrival
            if step != 0 and self.frozen:  # running again: where it stands now is a new epoch
                self.frozen = False
                self.stats["thawed"] += 1
                self._anchor(t_ms, t_arrival)
            elif step >= _HALF:  # the sensor clock went back
                back = _MODULUS - step
                if back <= self.reorder_ms:
                    # An older sample arriving late: map it with the model, do not move the clock.
                    self.stats["reordered"] += 1
                    s = (self._unwrapped - back) / 1000.0
                    mapped = min(s + self._offset_at(s), t_arrival)
                    self._last_mapped = max(self._last_mapped, mapped)
                    return mapped
                self.stats["resets"] += 1
                self._anchor(t_ms, t_arrival)
            elif t_arrival - self._last_arrival > self.gap_s:
                self.stats["gaps"] += 1
                self._anchor(t_ms, t_arrival)
            else:
                s_new = (self._unwrapped + step) / 1000.0
                residual = t_arrival - (s_new + self._offset_at(s_new))
                if residual < -self.early_tolerance_s:
                    self.stats["jumps_ahead"] += 1
                    self._anchor(t_ms, t_arrival)
                elif residual > self.max_delay_s and (
                    t_arrival - self._late_since > self.max_delay_s
                ):
                    # Late for longer than a backlog could last: the sensor clock lost time.
                    self.stats["late"] += 1
                    self._anchor(t_ms, t_arrival)
                else:
                    if residual > self.max_delay_s:
                        # Possibly a transport backlog draining (after a stall): map it with the
                        # model, and re-anchor only if the lateness persists.
                        self.stats["late_samples"] += 1
                        if math.isinf(self._late_since):
                            self._late_since = t_arrival
                    else:
                        self._late_since = math.inf
                    self._unwrapped += step
                    self._last_raw = t_ms
        self._last_arrival = t_arrival
        s = self._unwrapped / 1000.0
        offset = t_arrival - s
        b = int(s // self.bin_s)
        if b != self._cur_bin:
            self._close_bin()
            self._cur_bin = b
        if self._cur_min is None or offset < self._cur_min[1]:
            self._cur_min = (s, offset)
        mapped = min(s + self._offset_at(s), t_arrival)
        self._last_mapped = mapped
        return mapped

    def _frozen_sample(self, t_arrival: float) -> float:
        """A sample of a stopped clock: timed by its arrival; the model is left as it was."""
        if not self.frozen:
            self.frozen = True
            self.stats["frozen"] += 1
        self.stats["frozen_samples"] += 1
        self._last_arrival = t_arrival
        self._last_mapped = t_arrival
        return t_arrival

    @property
    def reanchors(self) -> int:
        """How many times the model was re-anchored (resets + jumps ahead + late + gaps)."""
        st = self.stats
        return st["resets"] + st["jumps_ahead"] + st["late"] + st["gaps"]

    @property
    def last_time(self) -> float:
        """Host monotonic time (s) of the latest sample, NaN before the first."""
        return self._last_mapped

    def age(self, t_now: float) -> float:
        """Seconds between host time ``t_now`` and the latest sample (inf before the first)."""
        if math.isnan(self._last_mapped):
            return math.inf
        return t_now - self._last_mapped
