"""Progress lines of a long batch of runs: which are running, done/total, elapsed, time left.

:class:`RunProgress` is told when a run starts, how far it has got (simulated time and speed,
from the episode's feedback) and when it ends, and writes one line per event (thread-safe: runs
report from worker threads)::

      start ice-off      ABS off           | running: ice-abs, ice-off | 0:00 elapsed
      ..... ice-abs 4.10 s sim 21.3 km/h, ice-off 3.87 s sim 20.9 km/h | 0:15 elapsed
    [ 1/12] ice-off      ABS off           57.794 m to 8 km/h, ... | 1:02 elapsed, ~4:10 left

Done lines start with ``[done/total]``; between events, :meth:`RunProgress.tick` writes a
heartbeat of the running runs every ``heartbeat_s``. The time left is the work not done, in
mean wall time per finished run (a running run counts what it has not used of that mean),
shared by the ``jobs`` running at once; it is unknown (``?``) until a run has finished.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

KMH_PER_MPS = 3.6
HEARTBEAT_S = 15.0


def clock_text(seconds: float) -> str:
    """``m:ss`` (``h:mm:ss`` from an hour on) of a duration; ``?`` when unknown."""
    if not math.isfinite(seconds):
        return '?'
    whole = max(0, round(seconds))
    hours, rest = divmod(whole, 3600)
    minutes, secs = divmod(rest, 60)
    return f'{hours}:{minutes:02d}:{secs:02d}' if hours else f'{minutes}:{secs:02d}'


@dataclass
class _Running:
    started_s: float
    sim_time_s: float = math.nan
    speed_mps: float = math.nan


class RunProgress:
    """Progress of ``total`` runs, ``jobs`` at a time (module docstring).

    Parameters
    ----------
    total : int
        Runs in the batch.
    jobs : int
        Runs at once.
    write : callable
        Takes one line (e.g. ``print`` with ``flush=True``).
    heartbeat_s : float
        Longest silence between lines while runs are running.
    clock : callable
        Monotonic time in s (injectable for tests).
    """

    def __init__(
        self,
        total: int,
        jobs: int,
        write: Callable[[str], None],
        *,
        heartbeat_s: float = HEARTBEAT_S,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.total = total
        self.jobs = max(1, jobs)
        self._write = write
        self._heartbeat_s = heartbeat_s
        self._clock = clock
        self._lock = threading.Lock()
        self._start_s = clock()
        self._last_line_s = self._start_s
        self._running: dict[str, _Running] = {}
        self._durations_s: list[float] = []

    @property
    def done(self) -> int:
        """Runs finished (succeeded or failed)."""
        return len(self._durations_s)

    def remaining_s(self) -> float:
        """Expected wall time left (NaN until a run has finished)."""
        if not self._durations_s:
            return math.nan
        mean_s = sum(self._durations_s) / len(self._durations_s)
        now = self._clock()
        running_s = sum(max(mean_s - (now - r.started_s), 0.0) for r in self._running.values())
        waiting = self.total - self.done - len(self._running)
        return (running_s + waiting * mean_s) / min(self.jobs, max(1, self.total - self.done))

    def _times(self, *, left: bool) -> str:
        elapsed = clock_text(self._clock() - self._start_s)
        return (
            f'{elapsed} elapsed, ~{clock_text(self.remaining_s())} left'
            if left
            else (f'{elapsed} elapsed')
        )

    def _emit(self, line: str) -> None:
        self._last_line_s = self._clock()
        self._write(line)

    def started(self, name: str, title: str) -> None:
        """A run has started."""
        with self._lock:
            self._running[name] = _Running(self._clock())
            running = ', '.join(self._running)
            left = bool(self._durations_s)
            self._emit(
                f'  start {name:<12} {title:<17} | running: {running} | {self._times(left=left)}'
            )

    def feedback(self, name: str, sim_time_s: float, speed_mps: float) -> None:
        """How far a running run has got (the episode's feedback); no line of its own."""
        with self._lock:
            running = self._running.get(name)
            if running is not None:
                running.sim_time_s, running.speed_mps = sim_time_s, speed_mps

    def finished(self, name: str, title: str, text: str) -> None:
        """A run has ended (``text``: its result or failure)."""
        with self._lock:
            running = self._running.pop(name, None)
            now = self._clock()
            self._durations_s.append(now - running.started_s if running else 0.0)
            self._emit(
                f'[{self.done:>2}/{self.total}] {name:<12} {title:<17} {text} | '
                f'{self._times(left=self.done < self.total)}'
            )

    def tick(self) -> None:
        """Write a heartbeat of the running runs when nothing was written for ``heartbeat_s``."""
        with self._lock:
            if not self._running or self._clock() - self._last_line_s < self._heartbeat_s:
                return
            states = ', '.join(
                f'{name} {r.sim_time_s:.2f} s sim {r.speed_mps * KMH_PER_MPS:.1f} km/h'
                if math.isfinite(r.sim_time_s)
                else f'{name} starting'
                for name, r in self._running.items()
            )
            self._emit(f'  ..... {states} | {self._times(left=bool(self._durations_s))}')
