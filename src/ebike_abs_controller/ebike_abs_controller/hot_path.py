"""Keeping a 1 kHz Python callback on time: garbage collector, CPU affinity, SCHED_FIFO (ROS-free).

* **Garbage collector**: CPython's cyclic collector runs whenever enough container objects were
  allocated, i.e. at a random sample, and a full collection walks every live object (tens of
  milliseconds in a process holding rclpy, numpy and numba). After start-up,
  :meth:`GcSchedule.start` collects once, moves every surviving object into the permanent
  generation (``gc.freeze()``, never walked again) and disables automatic collection; the node
  then collects at ``gc_collect_period_s`` at a moment it chooses (right after a command, when
  the next sample is a period away, or from a timer when no samples come), so a collection only
  walks what was allocated since the last one. Reference counting frees everything else at once,
  as usual.
* **CPU affinity** (:func:`pin_to_cpus`) and **real-time priority** (:func:`use_realtime_priority`)
  apply to every thread of the process (the executor's and the DDS middleware's), since Linux
  sets both per thread. Where the OS refuses (no ``CAP_SYS_NICE``, no ``rtprio`` limit, another
  OS), they return a one-line warning and the node runs on as before.

* **Periodic work off the sample path** (:class:`GapJob`): the collection above and the node's
  status messages are due on timers, but run in the gap right after a command while samples come
  (from the timer itself only when none came since its last tick).

Settings: :class:`HotPathSettings`, the ``cbm`` node's read-only parameters (defaults in
``config/cbm.params.yaml``).
"""

from __future__ import annotations

import gc
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from ebike_abs_controller.config import ConfigError, bounded
from ebike_abs_controller.gain_table import check_fields

REALTIME_PRIORITY_MAX = 99  # Linux SCHED_FIFO priorities: 1..99


@dataclass(frozen=True)
class HotPathSettings:
    """Start-up measures of the node's process (``config/cbm.params.yaml``).

    Attributes
    ----------
    gc_collect_period_s : float
        Period of the node's own garbage collections; 0 leaves CPython's automatic collector on
        (no freeze), as a plain rclpy node runs.
    cpu_affinity : str
        CPUs the process may run on, e.g. ``'1'`` or ``'2,3'`` ('' = all, the OS's choice).
    realtime_priority : int
        SCHED_FIFO priority 1-99 of all the process's threads (0 = normal scheduling).
    """

    gc_collect_period_s: float = bounded(0.0, 3600.0)
    cpu_affinity: str
    realtime_priority: int = bounded(0, REALTIME_PRIORITY_MAX)

    def __post_init__(self) -> None:
        check_fields(self, 'hot path')
        parse_cpu_list(self.cpu_affinity)

    @property
    def cpus(self) -> tuple[int, ...]:
        """The CPUs of ``cpu_affinity`` (empty: no pinning)."""
        return parse_cpu_list(self.cpu_affinity)


def parse_cpu_list(text: str) -> tuple[int, ...]:
    """``'0,2'`` -> (0, 2); ``''`` -> (). Raises ConfigError naming a bad or absent CPU."""
    if not text.strip():
        return ()
    cpus = []
    for item in text.split(','):
        item = item.strip()
        if not item.isdigit():
            raise ConfigError(f"cpu_affinity '{text}': {item!r} is not a CPU number (e.g. '0,1')")
        cpus.append(int(item))
    count = os.cpu_count() or 1
    absent = [cpu for cpu in cpus if cpu >= count]
    if absent:
        raise ConfigError(f"cpu_affinity '{text}': CPU {absent[0]} absent (CPUs 0-{count - 1})")
    return tuple(sorted(set(cpus)))


def _threads() -> list[int]:
    """Thread ids of this process (Linux: /proc/self/task), else just this thread (0)."""
    tasks = Path('/proc/self/task')
    return [int(path.name) for path in tasks.iterdir()] if tasks.is_dir() else [0]


def pin_to_cpus(cpus: tuple[int, ...]) -> str | None:
    """Pin every thread of the process to ``cpus``; a one-line warning if the OS refuses."""
    if not cpus:
        return None
    if not hasattr(os, 'sched_setaffinity'):
        return f'cpu_affinity {list(cpus)}: not supported on this OS; running unpinned'
    try:
        for thread in _threads():
            os.sched_setaffinity(thread, cpus)
    except OSError as error:
        return f'cpu_affinity {list(cpus)} refused ({error.strerror}); running unpinned'
    return None


def use_realtime_priority(priority: int) -> str | None:
    """SCHED_FIFO at ``priority`` for every thread; a one-line warning if the OS refuses."""
    if priority == 0:
        return None
    if not hasattr(os, 'sched_setscheduler'):
        return (
            f'realtime_priority {priority}: SCHED_FIFO not supported on this OS; normal scheduling'
        )
    try:
        for thread in _threads():
            os.sched_setscheduler(thread, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as error:
        return (
            f'realtime_priority {priority}: SCHED_FIFO refused ({error.strerror}); normal '
            'scheduling (grant CAP_SYS_NICE, or an rtprio limit in /etc/security/limits.conf)'
        )
    return None


class GapJob:
    """A periodic job kept out of the time between a sample's arrival and its command.

    Its timer calls :meth:`tick`; the node calls :meth:`after_command` once it has answered a
    sample. A tick runs the job at once when no sample was answered since the tick before, else
    the job becomes ``due`` and runs after the next command, when the next sample is a period
    away.

    Parameters
    ----------
    run : Callable[[], None]
        The job.
    """

    def __init__(self, run: Callable[[], None]) -> None:
        self._run = run
        self.due = False
        self._idle = True  # no sample answered since the last tick

    def tick(self) -> None:
        """The job's period has passed (its timer)."""
        if self._idle:
            self._run()
        else:
            self.due = True
        self._idle = True

    def after_command(self) -> None:
        """A sample was answered: run the job now if it is due."""
        self._idle = False
        if self.due:
            self.due = False
            self._run()


class GcSchedule(GapJob):
    """The node's own garbage-collection schedule (module docstring), a :class:`GapJob`.

    Parameters
    ----------
    period_s : float
        Collection period; 0: CPython's automatic collector stays on and nothing here acts.
    """

    def __init__(self, period_s: float) -> None:
        super().__init__(self.collect)
        self.period_s = period_s
        self.collections = 0

    @property
    def active(self) -> bool:
        """Whether the automatic collector is replaced by this schedule."""
        return self.period_s > 0.0

    def start(self) -> None:
        """After start-up: collect, freeze what survived, disable automatic collection."""
        if not self.active:
            return
        gc.collect()
        gc.freeze()
        gc.disable()

    def collect(self) -> None:
        """Collect now (what was allocated since the last one only; the rest is frozen)."""
        gc.collect()
        self.due = False
        self.collections += 1

    def stop(self) -> None:
        """Give the process its automatic collector back (the node is shutting down)."""
        if self.active:
            gc.unfreeze()
            gc.enable()
