"""The deadline core (ROS-free) and the hot-path helpers of the ``cbm`` node."""

from __future__ import annotations

import gc
import os
import subprocess
import sys
import tracemalloc

import numpy as np
import pytest

from ebike_abs_controller.config import ConfigError, from_mapping
from ebike_abs_controller.controller import controller_params_path, load_ros_parameters
from ebike_abs_controller.deadline_monitor import DeadlineMonitor, DeadlineSettings
from ebike_abs_controller.hot_path import (
    GapJob,
    GcSchedule,
    HotPathSettings,
    parse_cpu_list,
    pin_to_cpus,
)


def settings(**changes) -> DeadlineSettings:
    values = dict(
        deadline_s=0.001,
        deadline_window_samples=10,
        deadline_warn_misses=2,
        deadline_fault_misses=4,
    )
    values.update(changes)
    return DeadlineSettings(**values)


def test_installed_defaults_are_one_sample_period_and_a_one_second_window():
    parameters = load_ros_parameters(controller_params_path())
    names = ('deadline_s', 'deadline_window_samples', 'deadline_warn_misses')
    loaded = from_mapping(
        DeadlineSettings,
        {name: parameters[name] for name in (*names, 'deadline_fault_misses')},
        'cbm.params.yaml',
    )
    assert loaded.deadline_s == 0.001 and loaded.deadline_window_samples == 1000
    assert loaded.deadline_warn_misses < loaded.deadline_fault_misses


def test_percentiles_max_and_interarrival_of_the_window():
    monitor = DeadlineMonitor(settings(deadline_window_samples=100, deadline_fault_misses=100))
    latencies_s = np.arange(1, 101) * 1e-5  # 10 us .. 1000 us
    for k, latency_s in enumerate(latencies_s):
        receipt_s = 1000.0 + k * 1e-3 + (0.004 if k == 50 else 0.0)  # one 5 ms gap, then 0 ms
        monitor.record(float(latency_s), receipt_s)
    stats = monitor.statistics()
    assert stats.latency_p50_us == pytest.approx(500.0)  # nearest rank: the 50th of 100
    assert stats.latency_p99_us == pytest.approx(990.0)
    assert stats.latency_max_us == pytest.approx(1000.0)
    assert stats.interarrival_p99_us == pytest.approx(5000.0, rel=1e-6)
    assert stats.deadline_misses == 0 and stats.samples == 100
    # older samples leave the window: the next 100 are all 2 us
    for k in range(100):
        monitor.record(2e-6, 2000.0 + k * 1e-3)
    stats = monitor.statistics()
    assert stats.latency_max_us == pytest.approx(2.0) and stats.latency_p99_us == pytest.approx(2.0)
    assert stats.interarrival_p99_us == pytest.approx(1000.0, rel=1e-6)


def test_empty_window_gives_nan():
    stats = DeadlineMonitor(settings()).statistics()
    assert np.isnan(stats.latency_p50_us) and np.isnan(stats.interarrival_p99_us)
    assert stats.samples == 0


def test_misses_warn_fault_and_clear_within_the_window():
    monitor = DeadlineMonitor(settings())
    changes = []
    for latency_s in (0.002, 0.0005, 0.003):
        changes.append(monitor.record(latency_s, 0.0))
    assert monitor.miss_count == 2 and monitor.warning and not monitor.faulted
    assert monitor.record(0.001, 0.0) is False  # exactly the deadline: on time
    assert monitor.record(0.0011, 0.0) is False and monitor.window_misses == 3
    assert monitor.record(0.01, 0.0) is True  # the fourth within the window: fault
    assert monitor.faulted and monitor.miss_count == 4 and not any(changes)
    # on-time samples push the misses out of the 10-sample window; clear at the WARN threshold
    cleared_after = None
    for k in range(10):
        if monitor.record(1e-4, 0.0):
            cleared_after = k + 1
            break
    assert not monitor.faulted and monitor.window_misses == 2
    assert cleared_after == 7  # the 1st and 3rd sample (misses) leave with on-time 5 and 7
    assert monitor.miss_count == 4  # the total stays


def test_sim_time_records_but_counts_no_miss():
    monitor = DeadlineMonitor(settings(), check_deadline=False)
    for _ in range(10):
        assert monitor.record(1.0, 0.0) is False
    assert monitor.miss_count == 0 and not monitor.faulted
    assert monitor.statistics().latency_max_us == pytest.approx(1e6)


def test_record_allocates_nothing_that_stays():
    monitor = DeadlineMonitor(settings(deadline_window_samples=1000, deadline_fault_misses=1000))
    for k in range(2000):  # fill and wrap once before measuring
        monitor.record(1e-4, k * 1e-3)
    tracemalloc.start()
    try:
        before, _ = tracemalloc.get_traced_memory()
        for k in range(20000):
            monitor.record(2e-4, 10.0 + k * 1e-3)
        after, _ = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert after - before < 1024, f'{after - before} bytes kept by 20000 records'


@pytest.mark.parametrize(
    'changes, match',
    [
        ({'deadline_s': 0.0}, 'deadline_s'),
        ({'deadline_warn_misses': 5}, 'must not exceed deadline_fault_misses'),
        ({'deadline_fault_misses': 11, 'deadline_warn_misses': 2}, 'can never happen'),
    ],
)
def test_bad_settings_are_refused(changes, match):
    with pytest.raises(ConfigError, match=match):
        settings(**changes)


def test_cpu_lists():
    assert parse_cpu_list('') == () and parse_cpu_list(' 0 ') == (0,)
    assert parse_cpu_list('0,0') == (0,)
    with pytest.raises(ConfigError, match="'x' is not a CPU number"):
        parse_cpu_list('0,x')
    with pytest.raises(ConfigError, match='CPU 4096 absent'):
        HotPathSettings(gc_collect_period_s=1.0, cpu_affinity='4096', realtime_priority=0)


def test_pinning_applies_to_every_thread_and_can_be_undone():
    original = os.sched_getaffinity(0)
    cpu = min(original)
    try:
        assert pin_to_cpus((cpu,)) is None
        tasks = [int(name) for name in os.listdir('/proc/self/task')]
        assert all(os.sched_getaffinity(task) == {cpu} for task in tasks)
    finally:
        pin_to_cpus(tuple(sorted(original)))
    assert os.sched_getaffinity(0) == original


def test_realtime_priority_is_set_or_refused_with_one_line():
    # in a child process: a SCHED_FIFO pytest would be a hazard on a shared machine
    code = (
        'import os\n'
        'from ebike_abs_controller.hot_path import use_realtime_priority\n'
        'warning = use_realtime_priority(10)\n'
        'fifo = os.sched_getscheduler(0) == os.SCHED_FIFO\n'
        'print(fifo, warning)\n'
    )
    done = subprocess.run(
        [sys.executable, '-c', code], capture_output=True, text=True, timeout=60, check=True
    )
    fifo, _, warning = done.stdout.strip().partition(' ')
    if fifo == 'True':
        assert warning == 'None'
    else:
        assert warning.startswith('realtime_priority 10: SCHED_FIFO refused (')
        assert '\n' not in warning


def test_a_gap_job_waits_for_the_next_command_while_samples_come():
    runs: list[int] = []
    job = GapJob(lambda: runs.append(len(runs)))
    job.tick()  # no sample since the last tick: at once
    assert runs == [0]
    job.after_command()
    job.tick()  # a sample came since: due, not run
    assert runs == [0] and job.due
    job.after_command()  # right after the next command
    assert runs == [0, 1] and not job.due
    job.after_command()
    assert runs == [0, 1]  # once per tick
    job.tick()
    job.tick()  # none since the tick before: at once
    assert runs == [0, 1, 2]


def test_gc_schedule_freezes_disables_and_gives_back():
    assert gc.isenabled()
    schedule = GcSchedule(1.0)
    schedule.start()
    try:
        assert not gc.isenabled() and gc.get_freeze_count() > 0
        schedule.due = True
        schedule.collect()
        assert schedule.collections == 1 and not schedule.due
    finally:
        schedule.stop()
    assert gc.isenabled() and gc.get_freeze_count() == 0
    automatic = GcSchedule(0.0)
    automatic.start()
    assert gc.isenabled() and not automatic.active
