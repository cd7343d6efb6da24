"""The ``cbm`` node's watch of its own 1 kHz deadline (ROS-free).

Every answered sample gives two times, kept in preallocated ring buffers of the last
``deadline_window_samples`` samples (nothing is allocated per sample):

* **latency**: from the sample to its command. In wall-clock mode (on a bike) it runs from the
  sample's stamp (when the sensor took it) to the publication of the command, so it includes the
  transport to the node and any wait in its executor: that is what the deadline is about. In
  simulated time (``use_sim_time``) a stamp is simulated time and says nothing about the wall
  clock, so the latency is the node's own part only (receipt to publication), and no deadline is
  checked: the lock-step handshake waits for every command, so lateness slows a simulation down
  but changes none of its results.
* **inter-arrival time**: between the receipts of consecutive samples (wall clock), which shows a
  stalled sensor path or a starved process.

A command later than ``deadline_s`` after its sample (default: one sample period, 1 ms) is a
deadline miss. Misses are counted since start and within the window: ``deadline_warn_misses``
misses within the window make the node's ``/diagnostics`` WARN; ``deadline_fault_misses`` (the
misses persist) raise the fault ``FAULT_DEADLINE_MISSED``: the node commands APPLY (plain rider
braking) and reports ERROR, until the misses within the window have fallen back to the WARN
threshold. Percentiles are computed on request (at the status rate, off the hot path) in a
preallocated scratch buffer.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ebike_abs_controller.config import ConfigError, bounded
from ebike_abs_controller.gain_table import check_fields

US_PER_S = 1e6


@dataclass(frozen=True)
class DeadlineSettings:
    """Limits of the deadline watch (values: ``config/cbm.params.yaml``).

    Attributes
    ----------
    deadline_s : float
        Longest tolerated time from a sample to its command (1 ms: one sample period at 1 kHz).
    deadline_window_samples : int
        Samples kept for percentiles and the windowed miss count (1000: the last second).
    deadline_warn_misses : int
        Misses within the window from which ``/diagnostics`` reports WARN.
    deadline_fault_misses : int
        Misses within the window that raise the deadline fault (fail-safe APPLY).
    """

    deadline_s: float = bounded(0.0, 1.0, strict_min=True)
    deadline_window_samples: int = bounded(10, 1_000_000)
    deadline_warn_misses: int = bounded(1, 1_000_000)
    deadline_fault_misses: int = bounded(1, 1_000_000)

    def __post_init__(self) -> None:
        check_fields(self, 'deadline monitor')
        if not self.deadline_warn_misses <= self.deadline_fault_misses:
            raise ConfigError(
                f'deadline monitor: deadline_warn_misses {self.deadline_warn_misses} must not '
                f'exceed deadline_fault_misses {self.deadline_fault_misses}'
            )
        if self.deadline_fault_misses > self.deadline_window_samples:
            raise ConfigError(
                f'deadline monitor: deadline_fault_misses {self.deadline_fault_misses} can never '
                f'happen within deadline_window_samples {self.deadline_window_samples}'
            )


@dataclass(frozen=True)
class DeadlineStatistics:
    """Summary of the window, in microseconds (NaN before the first sample)."""

    latency_p50_us: float
    latency_p99_us: float
    latency_max_us: float
    interarrival_p99_us: float
    deadline_misses: int
    window_misses: int
    samples: int


class DeadlineMonitor:
    """Ring buffers of latency and inter-arrival time, deadline misses and the deadline fault.

    Parameters
    ----------
    settings : DeadlineSettings
        Deadline, window and thresholds.
    check_deadline : bool
        False in simulated time: times are recorded, misses are not counted (module docstring).
    """

    def __init__(self, settings: DeadlineSettings, check_deadline: bool = True) -> None:
        self.settings = settings
        self.check_deadline = check_deadline
        size = settings.deadline_window_samples
        self._latency_s = np.zeros(size)
        self._interarrival_s = np.zeros(size)
        self._missed = np.zeros(size, dtype=np.int64)
        self._scratch = np.zeros(size)
        self._index = 0
        self._filled = 0
        self._intervals_filled = 0
        self._last_receipt_s = float('nan')
        self.miss_count = 0
        self.window_misses = 0
        self.samples = 0
        self.faulted = False

    def record(self, latency_s: float, receipt_s: float) -> bool:
        """Record one answered sample; returns whether the fault state changed.

        Parameters
        ----------
        latency_s : float
            Sample to command, s (see the module docstring for what it spans).
        receipt_s : float
            Wall-clock time the sample was received, s (for the inter-arrival time).
        """
        index = self._index
        self._latency_s[index] = latency_s
        interval_s = receipt_s - self._last_receipt_s
        self._last_receipt_s = receipt_s
        if interval_s == interval_s:  # not NaN: not the first sample
            self._interarrival_s[index] = interval_s
            if self._intervals_filled < self._interarrival_s.shape[0]:
                self._intervals_filled += 1
        missed = 1 if self.check_deadline and latency_s > self.settings.deadline_s else 0
        self.window_misses += missed - int(self._missed[index])
        self._missed[index] = missed
        self.miss_count += missed
        self.samples += 1
        self._index = index + 1 if index + 1 < self._latency_s.shape[0] else 0
        if self._filled < self._latency_s.shape[0]:
            self._filled += 1
        if not self.faulted and self.window_misses >= self.settings.deadline_fault_misses:
            self.faulted = True
            return True
        if self.faulted and self.window_misses <= self.settings.deadline_warn_misses:
            self.faulted = False
            return True
        return False

    def restart_intervals(self) -> None:
        """Forget the last receipt (a new episode: its first gap is no inter-arrival time)."""
        self._last_receipt_s = float('nan')

    @property
    def warning(self) -> bool:
        """Misses within the window at or beyond the WARN threshold."""
        return self.window_misses >= self.settings.deadline_warn_misses

    def statistics(self) -> DeadlineStatistics:
        """Percentiles and maximum of the window (off the hot path: partitions a scratch copy)."""
        latency_p50, latency_p99, latency_max = self._percentiles(self._latency_s, self._filled)
        _, interarrival_p99, _ = self._percentiles(self._interarrival_s, self._intervals_filled)
        return DeadlineStatistics(
            latency_p50_us=latency_p50 * US_PER_S,
            latency_p99_us=latency_p99 * US_PER_S,
            latency_max_us=latency_max * US_PER_S,
            interarrival_p99_us=interarrival_p99 * US_PER_S,
            deadline_misses=self.miss_count,
            window_misses=self.window_misses,
            samples=self.samples,
        )

    def _percentiles(self, values: np.ndarray, count: int) -> tuple[float, float, float]:
        """(p50, p99, max) of the first ``count`` entries (nearest rank), NaN when empty."""
        if count == 0:
            return float('nan'), float('nan'), float('nan')
        scratch = self._scratch[:count]
        np.copyto(scratch, values[:count])
        p50_rank = (count - 1) // 2
        p99_rank = min(count - 1, int(np.ceil(0.99 * count)) - 1)
        scratch.partition((p50_rank, p99_rank))
        return float(scratch[p50_rank]), float(scratch[p99_rank]), float(values[:count].max())
