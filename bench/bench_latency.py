"""Benchmark: the ``cbm`` node's 1 kHz deadline, idle and beside the simulated bike (not a test).

Four settings, each with the node's hot-path measures off and on, printed side by side:

* **idle**: a ``cbm`` process (wall time, as on a bike) answers a 1 kHz stream of WheelSpeed
  samples published by this process. Two measures: the round trip this process sees (sample
  publication to the arrival of the ValveCommand with the same step), and the node's own
  ``/diagnostics`` (its latency from the sample's stamp to its command's publication, and its
  deadline misses).
* **bike**: the simulated bike in realtime mode (``plant`` at 1 kHz on the wall clock,
  ``wheel_speed_sensor``, ``valve_actuator``, all ``use_sim_time: false``) with ``cbm`` as its
  controller, on the same 2 cores: an ice stop with the CBM releasing. The node's own diagnostics
  (latency from the plant's stamp through the sensor, so one DDS hop more than on a bike with a
  stamping driver) and the plant's late periods (a state more than 1.5 periods after the one
  before; ``steps held`` = periods advanced / wall time).

The floor: the same two settings with bare rclpy nodes (``bench/bare_graph.py``: the same
messages, QoS and executor, nothing else in the callbacks), run last. Where the bare nodes miss a
target, no rclpy node in that layout meets it on this machine.

Hot path on: garbage collector frozen and collected once a second (``gc_collect_period_s: 1``),
``cbm`` pinned to CPU 1 (``cpu_affinity: '1'``) and, in the bike runs, the simulation processes to
CPU 0. Hot path off: CPython's automatic collector, no pinning. ``realtime_priority`` (SCHED_FIFO)
is added in a third variant where the OS permits it.

Run: ``python bench/bench_latency.py`` in a sourced workspace (``make bench`` runs it too); about
2 minutes. These shared VMs carry other agents' load, which the numbers include.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.context import Context
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile, QoSReliabilityPolicy, qos_profile_sensor_data

from bench_plant import STOP_TIMEOUT_S
from ebike_abs_controller.node_params import stamp_seconds
from ebike_abs_msgs.msg import PlantState, ValveCommand, WheelSpeed
from ebike_abs_tuner.graph_episode import resolve_executable, stop_processes

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('ROS_DOMAIN_ID', str(101 + os.getpid() % 100))

RATE_HZ = 1000.0
PERIOD_S = 1.0 / RATE_HZ
IDLE_SAMPLES = 5000
WARM_UP = 200
BIKE_DURATION_S = 8.0  # simulated = wall seconds of the realtime ice stop measured
WINDOW_SAMPLES = 20000  # the node's window covers a whole run
WHEEL_SPEED_RADPS = 19.7  # 25 km/h, steady: the CBM stays in APPLY
CBM_CPU, SIMULATION_CPU = 1, 0
START_TIMEOUT_S = 120.0
BARE_GRAPH = Path(__file__).with_name('bare_graph.py')  # the same graph with bare rclpy nodes


@dataclass(frozen=True)
class HotPath:
    """One variant of the node's start-up measures."""

    name: str
    gc_collect_period_s: float
    cpu_affinity: str
    realtime_priority: int

    def parameters(self) -> list[str]:
        return [
            f'gc_collect_period_s:={self.gc_collect_period_s}',
            f"cpu_affinity:='{self.cpu_affinity}'",
            f'realtime_priority:={self.realtime_priority}',
        ]


OFF = HotPath('off (auto gc, unpinned)', 0.0, '', 0)
ON = HotPath('on (gc frozen, CPU 1)', 1.0, str(CBM_CPU), 0)
FIFO = HotPath('on + SCHED_FIFO 50', 1.0, str(CBM_CPU), 50)


def fifo_permitted() -> bool:
    """Whether this process may use SCHED_FIFO (tried in a child, not here)."""
    code = 'import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))'
    return subprocess.run([sys.executable, '-c', code], capture_output=True).returncode == 0


class Probe:
    """This process's node in the namespace: diagnostics of cbm, commands, plant states."""

    def __init__(self, context: Context, namespace: str) -> None:
        self.node = Node('latency_probe', namespace=namespace, context=context)
        self.executor = EventsExecutor(context=context)
        self.executor.add_node(self.node)
        self.namespace = namespace
        self.diagnostics: dict[str, str] = {}
        self.received: dict[int, float] = {}
        self.states: list[tuple[int, float]] = []
        self.node.create_subscription(
            DiagnosticArray, 'diagnostics', self._on_diagnostics, QoSProfile(depth=100)
        )
        self.node.create_subscription(
            ValveCommand,
            'abs/valve_command',
            lambda m: self.received.setdefault(m.step, time.perf_counter()),
            QoSProfile(depth=1000, reliability=QoSReliabilityPolicy.RELIABLE),
        )
        self.node.create_subscription(
            PlantState,
            'plant/state',
            lambda m: self.states.append((m.step, stamp_seconds(m.header.stamp))),
            QoSProfile(depth=1000, reliability=QoSReliabilityPolicy.BEST_EFFORT),
        )

    def _on_diagnostics(self, array: DiagnosticArray) -> None:
        for status in array.status:
            if status.name.startswith('cbm'):
                self.diagnostics = {kv.key: kv.value for kv in status.values}

    def spin_until(self, predicate, timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while not predicate():
            if time.monotonic() > deadline:
                raise RuntimeError(f'{what} within {timeout_s} s')
            self.executor.spin_once(timeout_sec=0.05)

    def close(self) -> None:
        self.executor.remove_node(self.node)
        self.node.destroy_node()


def pinned(cpu: int | None):
    """A Popen preexec_fn pinning the child to ``cpu`` (None: no pinning)."""
    if cpu is None:
        return None
    return lambda: os.sched_setaffinity(0, {cpu})


def start_cbm(namespace: str, hot_path: HotPath, log: Path) -> subprocess.Popen:
    command = [
        str(resolve_executable('ebike_abs_controller', 'cbm')),
        '--ros-args', '-r', f'__ns:={namespace}', '-r', f'/diagnostics:={namespace}/diagnostics',
        '-p', 'use_sim_time:=false', '-p', 'surface:=ice', '-p', 'sensor_timeout_s:=5.0',
        '-p', f'deadline_window_samples:={WINDOW_SAMPLES}',
        '-p', f'deadline_warn_misses:={WINDOW_SAMPLES}',
        '-p', f'deadline_fault_misses:={WINDOW_SAMPLES}',
    ]  # fmt: skip
    for parameter in hot_path.parameters():
        command += ['-p', parameter]
    with log.open('w') as output:
        return subprocess.Popen(command, stdout=output, stderr=subprocess.STDOUT)


def start_simulation(
    module: str, namespace: str, log: Path, cpu: int | None, *params: str
) -> subprocess.Popen:
    command = [sys.executable, '-m', f'ebike_abs_plant.{module}', '--ros-args',
               '-r', f'__ns:={namespace}', '-p', 'use_sim_time:=false']  # fmt: skip
    for param in params:
        command += ['-p', param]
    with log.open('w') as output:
        return subprocess.Popen(
            command, stdout=output, stderr=subprocess.STDOUT, preexec_fn=pinned(cpu)
        )


def node_row(diagnostics: dict[str, str]) -> dict[str, float]:
    return {
        'p50': float(diagnostics['latency_p50_us']),
        'p99': float(diagnostics['latency_p99_us']),
        'max': float(diagnostics['latency_max_us']),
        'misses': int(diagnostics['deadline_misses']),
        'samples': int(diagnostics['last_step']) + 1,
    }


def run_idle(hot_path: HotPath | None, run: int) -> tuple[dict, dict | str]:
    """(round trip seen here, the node's own) statistics of IDLE_SAMPLES samples; ``hot_path``
    None: a bare rclpy controller (bare_graph.py) instead of cbm, its own line as it prints it."""
    namespace = f'/latency_{os.getpid()}_{run}'
    logs = tempfile.TemporaryDirectory()
    log = Path(logs.name) / 'controller.log'
    if hot_path is None:
        with log.open('w') as output:
            process = subprocess.Popen(
                [sys.executable, str(BARE_GRAPH), 'controller', '--realtime-s=1',
                 '--ros-args', '-r', f'__ns:={namespace}'],
                stdout=output,
            )  # fmt: skip
    else:
        process = start_cbm(namespace, hot_path, log)
    context = Context()
    rclpy.init(context=context)
    probe = Probe(context, namespace)
    try:
        publisher = probe.node.create_publisher(WheelSpeed, 'wheel/speed', qos_profile_sensor_data)
        probe.spin_until(
            lambda: (
                publisher.get_subscription_count() > 0 and (hot_path is None or probe.diagnostics)
            ),
            START_TIMEOUT_S,
            'the controller process did not come up',
        )
        time.sleep(0.5 if hot_path is None else 0.0)  # matched both ways
        sent: dict[int, float] = {}
        next_send = time.perf_counter()
        total = IDLE_SAMPLES + WARM_UP
        for step in range(total):
            while (wait_s := next_send - time.perf_counter()) > 0.0:
                probe.executor.spin_once(timeout_sec=wait_s)  # waits for events, no busy loop
            message = WheelSpeed(step=step, wheel_speed_radps=WHEEL_SPEED_RADPS, valid=True)
            message.header.stamp = probe.node.get_clock().now().to_msg()
            sent[step] = time.perf_counter()
            publisher.publish(message)
            next_send += PERIOD_S
        if hot_path is None:
            probe.spin_until(lambda: total - 1 in probe.received, 10.0, 'no last command')
        else:
            probe.spin_until(
                lambda: probe.diagnostics.get('last_step') == str(total - 1),
                10.0,
                'no diagnostics of the last sample',
            )
        steps = [s for s in range(WARM_UP, total) if s in probe.received]
        round_trip_us = np.array([probe.received[s] - sent[s] for s in steps]) * 1e6
        seen = {
            'p50': float(np.percentile(round_trip_us, 50)),
            'p99': float(np.percentile(round_trip_us, 99)),
            'max': float(round_trip_us.max()),
            'misses': int(np.count_nonzero(round_trip_us > PERIOD_S * 1e6)),
            'samples': IDLE_SAMPLES,
            'lost': IDLE_SAMPLES - len(steps),
        }
        if hot_path is None:
            stop_processes([process], STOP_TIMEOUT_S)
            return seen, log.read_text().strip()
        return seen, node_row(probe.diagnostics)
    finally:
        probe.close()
        context.try_shutdown()
        stop_processes([process], STOP_TIMEOUT_S)
        logs.cleanup()


def run_bike(hot_path: HotPath, run: int) -> tuple[dict, dict]:
    """(the node's own statistics, the plant's periods) of a realtime ice stop."""
    namespace = f'/latency_{os.getpid()}_{run}'
    logs = tempfile.TemporaryDirectory()
    log_dir = Path(logs.name)
    simulation_cpu = SIMULATION_CPU if hot_path.cpu_affinity else None
    processes = [
        start_cbm(namespace, hot_path, log_dir / 'cbm.log'),
        start_simulation('wheel_speed_sensor_node', namespace, log_dir / 's.log', simulation_cpu),
        start_simulation('valve_actuator_node', namespace, log_dir / 'a.log', simulation_cpu),
    ]
    context = Context()
    rclpy.init(context=context)
    probe = Probe(context, namespace)
    try:
        probe.spin_until(
            lambda: (
                probe.diagnostics
                and probe.node.count_subscribers(f'{namespace}/abs/valve_command') >= 2
                and probe.node.count_subscribers(f'{namespace}/wheel/speed') >= 1
            ),
            START_TIMEOUT_S,
            'cbm, sensor and actuator did not come up',
        )
        plant = start_simulation(
            'plant_node', namespace, log_dir / 'plant.log', simulation_cpu,
            'mode:=realtime', 'surface:=ice', f'max_duration_s:={BIKE_DURATION_S}',
            'wait_for_subscribers:=2', 'exit_on_finish:=true',
        )  # fmt: skip
        processes.append(plant)
        probe.spin_until(
            lambda: plant.poll() is not None,
            BIKE_DURATION_S + 60.0,
            f'the realtime plant did not finish: {(log_dir / "plant.log").read_text()}',
        )
        final_step = max(step for step, _ in probe.states)
        probe.spin_until(
            lambda: int(probe.diagnostics.get('last_step', '-1')) >= final_step - 1,
            10.0,
            'no diagnostics of the last sample',
        )
        return node_row(probe.diagnostics), plant_periods(probe.states)
    finally:
        probe.close()
        context.try_shutdown()
        stop_processes(processes, STOP_TIMEOUT_S)
        logs.cleanup()


def plant_periods(states: list[tuple[int, float]]) -> dict:
    """Late periods among consecutive received states, and the rate held."""
    states = sorted(set(states))
    steps = np.array([s for s, _ in states])
    stamps = np.array([t for _, t in states])
    consecutive = np.diff(steps) == 1
    intervals = np.diff(stamps)[consecutive]
    elapsed_s = stamps[-1] - stamps[0]
    return {
        'late': int(np.count_nonzero(intervals > 1.5 * PERIOD_S)),
        'pairs': int(intervals.size),
        'held': (steps[-1] - steps[0]) * PERIOD_S / elapsed_s,
        'interval_p99_us': float(np.percentile(intervals, 99) * 1e6),
    }


def run_bare_bike(run: int) -> tuple[str, str]:
    """(the bare controller's latency line, the bare plant's periods line) of the bike layout
    with bare rclpy nodes (bare_graph.py, realtime mode, four processes, hot path off)."""
    namespace = f'/bare_latency_{os.getpid()}_{run}'
    remaps = [f'--realtime-s={BIKE_DURATION_S}', '--ros-args', '-r', f'__ns:={namespace}']
    logs = tempfile.TemporaryDirectory()
    controller_log = Path(logs.name) / 'controller.log'
    with controller_log.open('w') as output:
        controller = subprocess.Popen(
            [sys.executable, str(BARE_GRAPH), 'controller', *remaps], stdout=output
        )
    others = [
        subprocess.Popen(
            [sys.executable, str(BARE_GRAPH), role, *remaps], stdout=subprocess.DEVNULL
        )
        for role in ('sensor', 'actuator')
    ]
    try:
        plant = subprocess.run(
            [sys.executable, str(BARE_GRAPH), 'plant', *remaps],
            capture_output=True, text=True, timeout=BIKE_DURATION_S + START_TIMEOUT_S,
        )  # fmt: skip
        if plant.returncode != 0:
            raise RuntimeError(f'bare realtime plant failed:\n{plant.stdout}{plant.stderr}')
        stop_processes([controller, *others], STOP_TIMEOUT_S)
        return controller_log.read_text().strip(), plant.stdout.strip()
    finally:
        stop_processes([controller, *others], STOP_TIMEOUT_S)
        logs.cleanup()


def line(label: str, row: dict) -> str:
    return (
        f'  {label:<44} p50 {row["p50"]:6.0f} us  p99 {row["p99"]:6.0f} us  '
        f'max {row["max"]:7.0f} us  misses {row["misses"]:5d} / {row["samples"]} '
        f'({100.0 * row["misses"] / max(row["samples"], 1):.2f} %)'
    )


def main() -> None:
    """Measure every setting and print them side by side."""
    variants = [OFF, ON] + ([FIFO] if fifo_permitted() else [])
    if FIFO not in variants:
        print('(SCHED_FIFO not permitted here: no realtime_priority variant)')
    load = os.getloadavg()
    print(
        f'cbm deadline 1 ms, {RATE_HZ:.0f} Hz, wall time; load average {load[0]:.1f} '
        f'on {os.cpu_count()} CPUs at the start (other agents share this machine)'
    )
    run = 0
    print(f'idle: {IDLE_SAMPLES} samples from this process to cbm')
    for variant in variants:
        seen, own = run_idle(variant, run)
        run += 1
        print(line(f'hot path {variant.name}, round trip here', seen))
        print(line(f'hot path {variant.name}, node (stamp->cmd)', own))
        if seen['lost']:
            print(f'    ({seen["lost"]} samples unanswered)')
    seen, own = run_idle(None, run)
    run += 1
    print(line('bare rclpy controller, round trip here', seen))
    print(f'  {"bare rclpy controller, node (stamp->cmd)":<44} {own}')
    print(f'bike: realtime ice stop, {BIKE_DURATION_S:.0f} s, plant + sensor + actuator + cbm')
    for variant in variants:
        own, periods = run_bike(variant, run)
        run += 1
        print(line(f'hot path {variant.name}, node (stamp->cmd)', own))
        print(
            f'  {"":<44} plant: {periods["late"]} late of {periods["pairs"]} periods '
            f'({100.0 * periods["late"] / max(periods["pairs"], 1):.2f} %), interval p99 '
            f'{periods["interval_p99_us"]:.0f} us, rate held {periods["held"]:.3f}'
        )
    latency, periods = run_bare_bike(run)
    print(f'  {"bare rclpy nodes (bare_graph.py), the floor":<44} {latency}')
    print(f'  {"":<44} plant: {periods}')
    print(f'load average at the end: {os.getloadavg()[0]:.1f}')


if __name__ == '__main__':
    main()
