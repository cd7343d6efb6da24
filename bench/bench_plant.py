"""Benchmark of the plant (not a test: prints numbers measured in one run).

* episodes per second of the vectorised core (:func:`bike_dynamics.advance`) for N = 1, 50 and
  500 wet 25 -> 8 km/h stops without ABS (road class A, one seed per episode);
* the substep convergence table per surface: braking distance against integration steps per
  control period, relative to 8x the configured count (``config/simulation.yaml``);
* the real-time factor of the three-node graph (plant, wheel_speed_sensor, valve_actuator as
  separate processes, an APPLY controller in this process) in lock-step, with the
  EventsExecutor and with the SingleThreadedExecutor;
* the rclpy floor: the round trip of a message to another process and back, two of which a
  lock-step period needs when its four nodes are separate processes;
* one lock-step episode with ``cbm`` as its own process, the simulation nodes either as three
  processes or as one ``simulated_bike`` process, and (a layout the project does not offer) all
  four nodes in one process;
* the rclpy floor of those three layouts: the same graph with bare nodes (``bare_graph.py``).

Run: ``make bench`` or ``python bench/bench_plant.py`` in a sourced workspace.
"""

from __future__ import annotations

import math
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import rclpy
from rclpy.context import Context
from rclpy.node import Node
from rclpy.qos import qos_profile_sensor_data

from ebike_abs_controller.bike_parameters import load_bike_params
from ebike_abs_controller.commands import (
    COMMAND_APPLY,
)
from ebike_abs_controller.node_params import EXECUTOR_ENV, make_executor, stamp_seconds, stream_qos
from ebike_abs_controller.tyre import SURFACES, load_tyre_table
from ebike_abs_msgs.msg import PlantState, ValveCommand, WheelSpeed
from ebike_abs_plant import bike_dynamics as bd
from ebike_abs_plant.road import generate_profile, load_road_config
from ebike_abs_plant.road_surface import segment_table
from ebike_abs_plant.scenario import KMH_PER_MPS, lever_pressure_at, load_simulation_settings
from ebike_abs_tuner.graph_episode import resolve_executable, stop_processes

os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')

BIKE = load_bike_params()
TYRES = load_tyre_table()
ROAD, ROAD_PSD = load_road_config()
SIMULATION = load_simulation_settings()
PERIOD_S = SIMULATION.control_period_s
STOP_TIMEOUT_S = 10.0  # a node process gets this long after SIGINT, then SIGTERM


def stop_distances(surface: str, count: int, substeps: int, road_class: str = 'A') -> np.ndarray:
    """Braking distances [m] of ``count`` no-ABS stops (seeds 0..count-1), all advanced together
    by the vectorised core; the stop-speed crossing is interpolated within the last period."""
    scenario = SIMULATION.default_scenario.with_changes(surface=surface, road_class=road_class)
    roads = np.stack([generate_profile(road_class, seed, ROAD, ROAD_PSD) for seed in range(count)])
    state = bd.initial_state(
        np.full(count, scenario.initial_speed_mps), BIKE.vehicle.wheel_radius_m, roads[:, 0]
    )
    outputs = np.zeros((count, bd.OUTPUT_COUNT))
    tyres = segment_table([(surface, ())] * count, TYRES)
    params = BIKE.as_array()
    hold, release = np.ones(count, dtype=bool), np.zeros(count, dtype=bool)
    no_rear_brake = np.zeros(count)
    active = np.ones(count, dtype=bool)
    distance = np.zeros(count)
    stop_mps = scenario.stop_speed_mps
    max_steps = math.ceil(scenario.max_duration_s / PERIOD_S - 1e-9)
    for k in range(max_steps):
        lever = np.full(count, lever_pressure_at(k * PERIOD_S, scenario.lever_pressure_bar, 0.0))
        before = state[:, [bd.S_POSITION, bd.S_SPEED]].copy()
        bd.advance(
            state, outputs, active, lever, hold, release, tyres, roads, ROAD.spacing_m, params,
            PERIOD_S, substeps, no_rear_brake,
        )  # fmt: skip
        done = active & (state[:, bd.S_SPEED] <= stop_mps)
        fraction = (before[done, 1] - stop_mps) / (before[done, 1] - state[done, bd.S_SPEED])
        distance[done] = before[done, 0] + fraction * (state[done, bd.S_POSITION] - before[done, 0])
        active &= ~done
        if not active.any():
            break
    distance[active] = state[active, bd.S_POSITION]
    return distance


def bench_episodes_per_second() -> None:
    print('vectorised core, wet 25 -> 8 km/h stops without ABS, road A:')
    substeps = SIMULATION.substeps('wet')
    stop_distances('wet', 2, substeps)  # compile
    for count in (1, 50, 500):
        repeats = 3 if count < 500 else 1
        best = math.inf
        for _ in range(repeats):
            started = time.perf_counter()
            distances = stop_distances('wet', count, substeps)
            best = min(best, time.perf_counter() - started)
        print(
            f'  N = {count:4d}: {best:7.3f} s, {count / best:8.1f} episodes/s '
            f'(mean distance {distances.mean():.3f} m)'
        )


def bench_convergence() -> None:
    print('substep convergence (no ABS, road A, seed 0): distance and change vs 8x configured')
    for surface in SURFACES:
        configured = SIMULATION.substeps(surface)
        reference = stop_distances(surface, 1, 8 * configured)[0]
        counts = sorted({1, 2, 4, configured, 2 * configured})
        cells = []
        for count in counts:
            distance = stop_distances(surface, 1, count)[0]
            mark = '*' if count == configured else ''
            cells.append(f'{count}{mark}: {distance:.4f} m ({(distance / reference - 1):+.4%})')
        print(f'  {surface:4s} (8x = {8 * configured}: {reference:.4f} m) ' + ', '.join(cells))
    print('  (* = substeps_per_period of config/simulation.yaml)')


class ApplyController:
    """Answers every WheelSpeed with APPLY; times the episode from state 0 to the finished one."""

    def __init__(self, context: Context, namespace: str) -> None:
        self.node = Node('bench_apply_controller', namespace=namespace, context=context)
        self.publisher = self.node.create_publisher(ValveCommand, 'abs/valve_command', 10)
        self.node.create_subscription(
            WheelSpeed, 'wheel/speed', self._answer, qos_profile_sensor_data
        )
        self.node.create_subscription(
            PlantState, 'plant/state', self._observe, qos_profile_sensor_data
        )
        self.first_s: float | None = None
        self.final: PlantState | None = None
        self.final_s = 0.0

    def _answer(self, sample: WheelSpeed) -> None:
        self.publisher.publish(
            ValveCommand(header=sample.header, step=sample.step, command=COMMAND_APPLY)
        )

    def _observe(self, state: PlantState) -> None:
        if self.first_s is None:
            self.first_s = time.perf_counter()
        if state.finished and self.final is None:
            self.final = state
            self.final_s = time.perf_counter()


def graph_run(surface: str, executor_kind: str, run: int) -> tuple[float, float, float]:
    """(simulated s, wall s from state 0 to the finished state, braking distance m)."""
    namespace = f'/bench{os.getpid()}_{run}'
    env = {**os.environ, EXECUTOR_ENV: executor_kind, 'PYTHONUNBUFFERED': '1'}
    remaps = ['-r', f'__ns:={namespace}', '-r', f'/clock:={namespace}/clock']
    nodes = [
        ('wheel_speed_sensor_node', ['use_sim_time:=true']),
        ('valve_actuator_node', ['use_sim_time:=true']),
        ('plant_node', [f'surface:={surface}', 'wait_for_subscribers:=2', 'exit_on_finish:=true']),
    ]
    context = Context()
    rclpy.init(context=context)
    os.environ[EXECUTOR_ENV] = executor_kind
    executor = make_executor(context)
    controller = ApplyController(context, namespace)
    executor.add_node(controller.node)
    processes = []
    logs = tempfile.TemporaryDirectory()
    try:
        for module, params in nodes:
            command = [sys.executable, '-m', f'ebike_abs_plant.{module}', '--ros-args', *remaps]
            for param in params:
                command += ['-p', param]
            with (Path(logs.name) / f'{module}.log').open('w') as log:
                processes.append(subprocess.Popen(command, env=env, stdout=log, stderr=log))
        deadline = time.monotonic() + 300.0
        while controller.final is None and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.1)
        if controller.final is None:
            raise RuntimeError(f'{surface} episode did not finish; logs in {logs.name}')
        final = controller.final
        return (
            stamp_seconds(final.header.stamp),
            controller.final_s - controller.first_s,
            final.position_m,
        )
    finally:
        stop_processes(processes, STOP_TIMEOUT_S)
        executor.remove_node(controller.node)
        controller.node.destroy_node()
        context.try_shutdown()
        logs.cleanup()


def bench_graph() -> None:
    print('three-node graph in lock-step (separate processes, APPLY controller in-process):')
    run = 0
    for executor_kind in ('events', 'single_threaded'):
        for surface in ('wet', 'ice'):
            simulated_s, wall_s, distance = graph_run(surface, executor_kind, run)
            run += 1
            steps = round(simulated_s / PERIOD_S)
            print(
                f'  {executor_kind:15s} {surface:4s}: {steps:6d} periods in {wall_s:6.2f} s wall, '
                f'real-time factor {simulated_s / wall_s:5.2f}, {1e3 * wall_s / steps:.3f} ms per '
                f'period, distance {distance:.4f} m'
            )


# The floor of any lock-step period: rclpy round trips between two processes. A period of the
# graph is plant -> sensor -> controller -> actuator -> plant: four hops, two round trips.
PONG = """
import rclpy
from ebike_abs_controller.node_params import make_executor, spin
from ebike_abs_msgs.msg import ValveCommand

rclpy.init()
node = rclpy.create_node('pong')
publisher = node.create_publisher(ValveCommand, 'pong', 10)
node.create_subscription(ValveCommand, 'ping', publisher.publish, 10)
try:
    spin(node, make_executor())
except KeyboardInterrupt:
    pass
"""
PING_PONGS = 2000


def ping_pong_round_trip_s(namespace: str) -> np.ndarray:
    """Round-trip times [s] of PING_PONGS messages to a pong process and back (reliable)."""
    env = {**os.environ, EXECUTOR_ENV: 'events'}
    pong = subprocess.Popen(
        [sys.executable, '-c', PONG, '--ros-args', '-r', f'__ns:={namespace}'], env=env
    )
    context = Context()
    rclpy.init(context=context)
    os.environ[EXECUTOR_ENV] = 'events'
    executor = make_executor(context)
    node = Node('ping', namespace=namespace, context=context)
    executor.add_node(node)
    answers: list[int] = []
    publisher = node.create_publisher(ValveCommand, 'ping', 10)
    node.create_subscription(ValveCommand, 'pong', lambda m: answers.append(m.step), 10)
    round_trips = np.zeros(PING_PONGS)
    try:
        deadline = time.monotonic() + 60.0
        while (
            publisher.get_subscription_count() < 1 or node.count_publishers(f'{namespace}/pong') < 1
        ):
            executor.spin_once(timeout_sec=0.05)
            if time.monotonic() > deadline:
                raise RuntimeError('the pong process did not come up')
        time.sleep(0.5)
        for k in range(PING_PONGS + 100):
            sent = time.perf_counter()
            publisher.publish(ValveCommand(step=k))
            while not answers or answers[-1] != k:
                executor.spin_once(timeout_sec=1.0)
            if k >= 100:
                round_trips[k - 100] = time.perf_counter() - sent
        return round_trips
    finally:
        executor.remove_node(node)
        node.destroy_node()
        context.try_shutdown()
        pong.send_signal(signal.SIGINT)
        pong.wait(timeout=10.0)


def bench_rclpy_floor() -> None:
    print('rclpy floor: ValveCommand ping-pong between two processes (EventsExecutor, reliable):')
    round_trips_us = ping_pong_round_trip_s(f'/pingpong{os.getpid()}') * 1e6
    p50, p99 = np.percentile(round_trips_us, [50, 99])
    print(
        f'  round trip p50 {p50:.0f} us, p99 {p99:.0f} us over {PING_PONGS}; a lock-step '
        f'period (2 round trips) cannot beat {2 * p50 / 1e3:.2f} ms: real-time factor <= '
        f'{1e3 * PERIOD_S / (2 * p50 / 1e3):.2f} with the nodes as separate processes'
    )


PUBLISHES = 2000


def publish_cost_us(message_type: type, reliable_stream: bool, subscribers: int) -> float:
    """Mean wall time [us] of one ``publish()`` of a ``message_type`` with ``subscribers``
    best-effort subscriptions in this process (taken by no executor)."""
    context = Context()
    rclpy.init(context=context)
    node = Node('publish_cost', namespace=f'/publish{os.getpid()}', context=context)
    try:
        publisher = node.create_publisher(
            message_type, 'state', stream_qos(True) if reliable_stream else 10
        )
        for _ in range(subscribers):
            node.create_subscription(
                message_type, 'state', lambda _m: None, qos_profile_sensor_data
            )
        message = message_type()
        time.sleep(0.5)  # matched
        for _ in range(100):
            publisher.publish(message)
        started = time.perf_counter()
        for step in range(PUBLISHES):
            message.step = step
            publisher.publish(message)
        return (time.perf_counter() - started) / PUBLISHES * 1e6
    finally:
        node.destroy_node()
        context.try_shutdown()


def bench_publish_cost() -> None:
    print('rclpy publish(), mean per call (this process; subscribers in this process):')
    for message_type in (PlantState, ValveCommand):
        cells = []
        for reliable_stream, label in ((False, 'depth 10'), (True, 'depth 5000')):
            for subscribers in (0, 1):
                cost_us = publish_cost_us(message_type, reliable_stream, subscribers)
                cells.append(f'{label}, {subscribers} sub: {cost_us:.0f} us')
        print(f'  {message_type.__name__:12s} reliable ' + '; '.join(cells))


REAL_TIME_FACTOR = re.compile(r'real-time factor ([0-9.]+)')

# Not a layout the project offers (cbm stays in its own process, as on a bike): the simulated
# bike's three nodes and cbm in one executor, to set beside the bare nodes' one-process floor.
ONE_PROCESS = """
import sys
import rclpy
from rclpy.parameter import Parameter
from ebike_abs_controller.cbm_node import CbmNode
from ebike_abs_controller.node_params import SPIN_TIMEOUT_S, make_executor, stop_requested
from ebike_abs_plant.simulated_bike import build_nodes

rclpy.init(args=sys.argv)
nodes = [*build_nodes(), CbmNode(parameter_overrides=[Parameter('use_sim_time', value=True)])]
executor = make_executor()
for node in nodes:
    executor.add_node(node)
while executor.context.ok() and not stop_requested(nodes[0]):
    executor.spin_once(timeout_sec=SPIN_TIMEOUT_S)
for node in nodes:
    executor.remove_node(node)
    node.destroy_node()
rclpy.try_shutdown()
"""


def cbm_episode_rtf(surface: str, combined: bool, run: int, one_process: bool = False):
    """(real-time factor, braking distance) of one lock-step episode with ``cbm`` as its own
    process, as the plant logs it; ``combined``: plant, sensor and actuator in one
    ``simulated_bike`` process; ``one_process``: ``cbm`` in that process too (ONE_PROCESS)."""
    namespace = f'/layout{os.getpid()}_{run}'
    remaps = ['-r', f'__ns:={namespace}', '-r', f'/clock:={namespace}/clock']
    scenario = [f'surface:={surface}', 'max_duration_s:=3.0', 'exit_on_finish:=true']
    plant_params = [*scenario, 'wait_for_subscribers:=1', 'lockstep_timeout_s:=60.0']
    if one_process:
        launches = [('one_process', plant_params)]
    elif combined:
        launches = [('simulated_bike', plant_params)]
    else:
        launches = [
            ('wheel_speed_sensor_node', ['use_sim_time:=true']),
            ('valve_actuator_node', ['use_sim_time:=true']),
            ('plant_node', plant_params),
        ]
    logs = tempfile.TemporaryDirectory()
    processes = []
    try:
        cbm = [str(resolve_executable('ebike_abs_controller', 'cbm')), '--ros-args', *remaps,
               '-p', 'use_sim_time:=true', '-p', f'surface:={surface}']  # fmt: skip
        if not one_process:
            with (Path(logs.name) / 'cbm.log').open('w') as log:
                processes.append(subprocess.Popen(cbm, stdout=log, stderr=log))
        for module, params in launches:
            program = ['-c', ONE_PROCESS] if one_process else ['-m', f'ebike_abs_plant.{module}']
            command = [sys.executable, *program, '--ros-args', *remaps]
            for param in params:
                command += ['-p', param]
            with (Path(logs.name) / f'{module}.log').open('w') as log:
                processes.append(subprocess.Popen(command, stdout=log, stderr=log))
        plant = processes[-1]
        plant.wait(timeout=300.0)
        text = (Path(logs.name) / f'{launches[-1][0]}.log').read_text()
        found = REAL_TIME_FACTOR.search(text)
        if plant.returncode != 0 or found is None:
            raise RuntimeError(f'{surface} episode failed (exit {plant.returncode}):\n{text}')
        distance = re.search(r'braking distance ([0-9.]+) m', text).group(1)
        return float(found.group(1)), distance
    finally:
        stop_processes(processes, STOP_TIMEOUT_S)
        logs.cleanup()


def bench_layouts() -> None:
    print(
        'lock-step episode with cbm (3 s simulated at most), real-time factor as the plant logs it:'
    )
    run = 0
    layouts = {
        '4 processes': (False, False),
        'simulated_bike + cbm (2 processes)': (True, False),
        'all in one process (not offered)': (True, True),
    }
    for surface in ('wet', 'ice'):
        cells = []
        for layout, (combined, one_process) in layouts.items():
            rtf, distance = cbm_episode_rtf(surface, combined, run, one_process)
            run += 1
            cells.append(f'{layout}: {rtf:.2f} ({distance} m)')
        print(f'  {surface:4s} ' + '   '.join(cells))


BARE_GRAPH = Path(__file__).with_name('bare_graph.py')
BARE_PERIODS = 3000
BARE_LAYOUTS = {
    '4 processes': ['sensor', 'actuator', 'controller', 'plant'],
    'simulated_bike + cbm (2 processes)': ['controller', 'plant,sensor,actuator'],
    'all in one process': ['plant,sensor,actuator,controller'],
}


def bare_lockstep_rtf(groups: list[str], run: int) -> float:
    """Real-time factor of BARE_PERIODS lock-step periods of bare rclpy nodes (bare_graph.py),
    one process per group of roles; the last group holds the plant."""
    namespace = f'/bare{os.getpid()}_{run}'
    remaps = ['--ros-args', '-r', f'__ns:={namespace}', '-r', f'/clock:={namespace}/clock']
    env = {**os.environ, EXECUTOR_ENV: 'events'}
    others = [
        subprocess.Popen([sys.executable, str(BARE_GRAPH), group, *remaps], env=env)
        for group in groups[:-1]
    ]
    try:
        plant = subprocess.run(
            [sys.executable, str(BARE_GRAPH), groups[-1], '--periods', str(BARE_PERIODS),
             *remaps],
            env=env, capture_output=True, text=True, timeout=300.0,
        )  # fmt: skip
        found = REAL_TIME_FACTOR.search(plant.stdout)
        if plant.returncode != 0 or found is None:
            raise RuntimeError(f'bare lock-step run failed:\n{plant.stdout}{plant.stderr}')
        return float(found.group(1))
    finally:
        stop_processes(others, STOP_TIMEOUT_S)


def bench_bare_layouts() -> None:
    print(
        f'rclpy floor of a lock-step period: the same messages, QoS and executor with bare nodes '
        f'(bench/bare_graph.py, no model, no controller), {BARE_PERIODS} periods:'
    )
    cells = []
    for run, (layout, groups) in enumerate(BARE_LAYOUTS.items()):
        cells.append(f'{layout}: {bare_lockstep_rtf(groups, run):.2f}')
    print('  real-time factor ' + '   '.join(cells))


def main() -> None:
    print(
        f'control period {PERIOD_S} s, stop {SIMULATION.default_scenario.initial_speed_kmh} -> '
        f'{SIMULATION.default_scenario.stop_speed_kmh} km/h '
        f'({SIMULATION.default_scenario.stop_speed_mps * KMH_PER_MPS:.1f})'
    )
    bench_episodes_per_second()
    bench_convergence()
    bench_graph()
    bench_rclpy_floor()
    bench_publish_cost()
    bench_layouts()
    bench_bare_layouts()


if __name__ == '__main__':
    main()
