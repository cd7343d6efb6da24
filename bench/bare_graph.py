"""The node graph with bare rclpy nodes: the floor rclpy sets on this machine (not a test).

Each bare node passes the same messages as its real counterpart, with the same QoS, the same
executor and ``use_sim_time`` where the real node has it, and does nothing else: no dynamics, no
sensor model, no controller, no parameters, no diagnostics. One period, as in ``plant_node``'s
lock-step mode:

    plant      ValveState k      -> /clock t_k+1, PlantState k+1
    sensor     PlantState k      -> rear WheelSpeed k, front WheelSpeed k
    controller front WheelSpeed k -> ValveCommand k (keeps the newest rear WheelSpeed)
    actuator   ValveCommand k    -> ValveState k

Run one process per group of roles, named on the command line (``plant,sensor,actuator`` is the
``simulated_bike`` layout, ``controller`` the ``cbm`` process). The process holding ``plant``
waits for the other roles, runs ``--periods`` periods and prints ``real-time factor R over N
periods`` (simulated time / wall time from step 0, as the plant node reports it), then exits.
``bench_plant.py`` runs it beside the real graph.

``--realtime-s S``: the realtime mode instead (wall clock, no handshake), as in
``bench_latency.py``'s bike rows: the plant publishes PlantState on a 1 kHz wall-clock timer for
S seconds, stamped with the wall clock (every role runs with ``--realtime-s``: its nodes on
the wall clock), then prints ``late periods L of N`` (a period more than
1.5 periods after the one before) and ``rate held``; the controller, when stopped (SIGINT),
prints its ``latency p50/p99/max`` from the state's stamp to its command's publication and its
deadline misses (later than one period).
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import qos_profile_sensor_data
from rosgraph_msgs.msg import Clock

from ebike_abs_controller.node_params import make_executor, seconds_stamp, stamp_seconds, stream_qos
from ebike_abs_msgs.msg import PlantState, ValveCommand, ValveState, WheelSpeed

ROLES = ('plant', 'sensor', 'controller', 'actuator')
PERIOD_S = 0.001
DISCOVERY_S = 1.0  # after every role is matched, before step 0
START_TIMEOUT_S = 60.0


def clocked_node(name: str, sim_time: bool) -> Node:
    """A node on ``/clock`` time (``sim_time``), as the sensor, actuator and controller nodes run
    in lock-step, else on the wall clock."""
    return rclpy.create_node(
        name, parameter_overrides=[Parameter('use_sim_time', Parameter.Type.BOOL, sim_time)]
    )


class BarePlant(Node):
    """Publishes /clock and PlantState k+1 on ValveState k; counts the periods."""

    def __init__(self, periods: int) -> None:
        super().__init__('bare_plant')
        self._periods = periods
        self._clock_publisher = self.create_publisher(Clock, '/clock', 10)
        self._state_publisher = self.create_publisher(PlantState, 'plant/state', stream_qos(True))
        self.create_subscription(ValveState, 'abs/valve_state', self._on_valve_state, 10)
        self.step = -1
        self.started_s = 0.0
        self.finished_s: float | None = None
        self.realtime = False
        self.publish_times_s = np.zeros(periods)

    def start_realtime(self) -> None:
        """Publish PlantState on a 1 kHz wall-clock timer, stamped with the wall clock."""
        self.realtime = True
        self.create_timer(PERIOD_S, self._tick)

    def _tick(self) -> None:
        if self.finished_s is not None:
            return
        self.step += 1
        now_s = time.time()
        self.publish_times_s[self.step] = now_s
        state = PlantState(step=self.step)
        state.header.stamp = seconds_stamp(now_s)
        self._state_publisher.publish(state)
        if self.step + 1 == self._periods:
            self.finished_s = time.perf_counter()

    def realtime_report(self) -> str:
        intervals_s = np.diff(self.publish_times_s[: self.step + 1])
        late = int(np.count_nonzero(intervals_s > 1.5 * PERIOD_S))
        held = self.step * PERIOD_S / (self.publish_times_s[self.step] - self.publish_times_s[0])
        return (
            f'late periods {late} of {intervals_s.size} '
            f'({100.0 * late / intervals_s.size:.2f} %), rate held {held:.3f}'
        )

    def publish_step(self, step: int) -> None:
        stamp = seconds_stamp(step * PERIOD_S)
        self.step = step
        self._clock_publisher.publish(Clock(clock=stamp))
        state = PlantState(step=step)
        state.header.stamp = stamp
        self._state_publisher.publish(state)

    def _on_valve_state(self, valve_state: ValveState) -> None:
        if valve_state.step != self.step or self.finished_s is not None or self.realtime:
            return
        if self.step + 1 == self._periods:
            self.finished_s = time.perf_counter()
            return
        self.publish_step(self.step + 1)


def build(
    roles: list[str], periods: int, sim_time: bool, latencies_s: list[float]
) -> tuple[list[Node], BarePlant | None]:
    """The nodes of ``roles``; the plant (if among them) is returned on its own too. The
    controller appends its stamp-to-command latency to ``latencies_s`` when not on sim time."""
    nodes: list[Node] = []
    plant = None
    if 'plant' in roles:
        plant = BarePlant(periods)
        nodes.append(plant)
    if 'sensor' in roles:
        sensor = clocked_node('bare_sensor', sim_time)
        rear = sensor.create_publisher(WheelSpeed, 'rear_wheel/speed', stream_qos(True))
        front = sensor.create_publisher(WheelSpeed, 'wheel/speed', stream_qos(True))

        def measure(state: PlantState) -> None:
            rear.publish(WheelSpeed(header=state.header, step=state.step))
            front.publish(WheelSpeed(header=state.header, step=state.step))

        sensor.create_subscription(PlantState, 'plant/state', measure, qos_profile_sensor_data)
        nodes.append(sensor)
    if 'controller' in roles:
        controller = clocked_node('bare_controller', sim_time)
        command = controller.create_publisher(ValveCommand, 'abs/valve_command', stream_qos(True))
        newest_rear: list[WheelSpeed] = []

        def keep_rear(sample: WheelSpeed) -> None:
            newest_rear[:] = [sample]

        def answer(sample: WheelSpeed) -> None:
            command.publish(
                ValveCommand(header=sample.header, step=sample.step, command=ValveCommand.APPLY)
            )
            if not sim_time:
                latencies_s.append(time.time() - stamp_seconds(sample.header.stamp))

        controller.create_subscription(
            WheelSpeed, 'rear_wheel/speed', keep_rear, qos_profile_sensor_data
        )
        controller.create_subscription(WheelSpeed, 'wheel/speed', answer, qos_profile_sensor_data)
        nodes.append(controller)
    if 'actuator' in roles:
        actuator = clocked_node('bare_actuator', sim_time)
        valve_state = actuator.create_publisher(ValveState, 'abs/valve_state', stream_qos(True))

        def actuate(command: ValveCommand) -> None:
            valve_state.publish(ValveState(header=command.header, step=command.step))

        actuator.create_subscription(ValveCommand, 'abs/valve_command', actuate, 10)
        nodes.append(actuator)
    return nodes, plant


def all_matched(plant: BarePlant) -> bool:
    """Every role is up: the plant's state, the sensor's streams and the commands are matched."""
    namespace = plant.get_namespace().rstrip('/')
    return (
        plant.count_subscribers(f'{namespace}/plant/state') >= 1
        and plant.count_publishers(f'{namespace}/abs/valve_state') >= 1
        and plant.count_subscribers(f'{namespace}/wheel/speed') >= 1
        and plant.count_subscribers(f'{namespace}/abs/valve_command') >= 1
    )


def latency_report(latencies_s: list[float]) -> str:
    latencies_us = np.array(latencies_s) * 1e6
    p50, p99, top = np.percentile(latencies_us, [50, 99, 100])
    misses = int(np.count_nonzero(latencies_us > PERIOD_S * 1e6))
    return (
        f'latency p50 {p50:.0f} us, p99 {p99:.0f} us, max {top:.0f} us, '
        f'deadline misses {misses} of {latencies_us.size}'
    )


def run(roles: list[str], periods: int, realtime_s: float) -> int:
    rclpy.init(args=sys.argv)
    executor = make_executor()
    latencies_s: list[float] = []
    realtime = realtime_s > 0.0
    if realtime:
        periods = round(realtime_s / PERIOD_S)
    nodes, plant = build(roles, periods, not realtime, latencies_s)
    for node in nodes:
        executor.add_node(node)
    try:
        if plant is None:
            try:
                while executor.context.ok():
                    executor.spin_once(timeout_sec=0.1)
            finally:
                if latencies_s:
                    print(latency_report(latencies_s), flush=True)
            return 0
        deadline_s = time.monotonic() + START_TIMEOUT_S
        while not all_matched(plant):
            executor.spin_once(timeout_sec=0.05)
            if time.monotonic() > deadline_s:
                print('the other roles did not come up', file=sys.stderr)
                return 1
        time.sleep(DISCOVERY_S)
        if realtime:
            plant.start_realtime()
        else:
            plant.started_s = time.perf_counter()
            plant.publish_step(0)
        while plant.finished_s is None:
            executor.spin_once(timeout_sec=1.0)
        if realtime:
            print(plant.realtime_report())
            return 0
        wall_s = plant.finished_s - plant.started_s
        print(f'real-time factor {periods * PERIOD_S / wall_s:.3f} over {periods} periods')
        return 0
    except (KeyboardInterrupt, ExternalShutdownException):
        return 0
    finally:
        for node in nodes:
            executor.remove_node(node)
            node.destroy_node()
        rclpy.try_shutdown()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('roles', help=f'comma-separated, of {", ".join(ROLES)}')
    parser.add_argument('--periods', type=int, default=3000, help='lock-step periods to run')
    parser.add_argument(
        '--realtime-s', type=float, default=0.0, help='> 0: realtime mode for this long [s]'
    )
    args, _ = parser.parse_known_args()
    roles = args.roles.split(',')
    unknown = [role for role in roles if role not in ROLES]
    if unknown:
        parser.error(f'unknown role(s) {", ".join(unknown)}; choose from {", ".join(ROLES)}')
    return run(roles, args.periods, args.realtime_s)


if __name__ == '__main__':
    sys.exit(main())
