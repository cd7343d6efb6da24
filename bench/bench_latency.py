"""Benchmark: sensor-to-command latency of the ``cbm`` node across processes (not a test).

A ``cbm`` process (wall time, as on a bike) answers a 1 kHz stream of WheelSpeed samples that this
process publishes; the latency of a sample is the wall time from its publication to the arrival
of the ValveCommand with the same step. Both executors the nodes can use are measured side by
side in one run (``EBIKE_ABS_EXECUTOR`` of the cbm process); this side always uses the
EventsExecutor.

Run: ``python bench/bench_latency.py`` in a sourced workspace (``make bench`` runs it too).
"""

from __future__ import annotations

import os
import signal
import subprocess
import time

import numpy as np
import rclpy
from rclpy.context import Context
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile, QoSReliabilityPolicy, qos_profile_sensor_data

from ebike_abs_msgs.msg import ValveCommand, WheelSpeed
from ebike_abs_tuner.graph_episode import resolve_executable

SAMPLES = 3000
WARM_UP = 200
RATE_HZ = 1000.0
WHEEL_SPEED_RADPS = 19.7  # 25 km/h, steady: the CBM stays in APPLY


def measure(executor_kind: str) -> np.ndarray:
    """Latencies [s] of SAMPLES samples answered by a cbm process using ``executor_kind``."""
    namespace = f'/latency_{os.getpid()}_{executor_kind}'
    env = dict(
        os.environ, EBIKE_ABS_EXECUTOR=executor_kind, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST'
    )
    process = subprocess.Popen(
        [
            str(resolve_executable('ebike_abs_controller', 'cbm')),
            '--ros-args',
            '-r',
            f'__ns:={namespace}',
            '-p',
            'surface:=wet',
            '-p',
            'sensor_timeout_s:=5.0',
        ],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    context = Context()
    rclpy.init(context=context)
    sent: dict[int, float] = {}
    received: dict[int, float] = {}
    try:
        node = Node('latency_probe', namespace=namespace, context=context)
        executor = EventsExecutor(context=context)
        executor.add_node(node)
        publisher = node.create_publisher(WheelSpeed, 'wheel/speed', qos_profile_sensor_data)
        node.create_subscription(
            ValveCommand,
            'abs/valve_command',
            lambda message: received.setdefault(message.step, time.perf_counter()),
            QoSProfile(depth=100, reliability=QoSReliabilityPolicy.RELIABLE),
        )
        deadline = time.monotonic() + 30.0
        while (
            publisher.get_subscription_count() < 1
            or node.count_publishers(f'{namespace}/abs/valve_command') < 1
        ):
            executor.spin_once(timeout_sec=0.05)
            if time.monotonic() > deadline:
                raise RuntimeError('the cbm process did not connect within 30 s')
        time.sleep(0.5)
        period = 1.0 / RATE_HZ
        next_send = time.perf_counter()
        for step in range(SAMPLES + WARM_UP):
            while time.perf_counter() < next_send:
                executor.spin_once(timeout_sec=0.0)
            message = WheelSpeed()
            message.header.stamp = node.get_clock().now().to_msg()
            message.step = step
            message.wheel_speed_radps = WHEEL_SPEED_RADPS
            message.valid = True
            sent[step] = time.perf_counter()
            publisher.publish(message)
            next_send += period
        drain = time.monotonic() + 2.0
        while time.monotonic() < drain and len(received) < len(sent):
            executor.spin_once(timeout_sec=0.01)
        node.destroy_node()
    finally:
        context.try_shutdown()
        process.send_signal(signal.SIGINT)
        try:
            process.wait(timeout=10.0)
        except subprocess.TimeoutExpired:
            process.kill()
    steps = [s for s in range(WARM_UP, SAMPLES + WARM_UP) if s in received]
    lost = SAMPLES - len(steps)
    if lost:
        print(f'  ({executor_kind}: {lost} of {SAMPLES} samples unanswered)')
    return np.array([received[s] - sent[s] for s in steps])


def main() -> None:
    """Measure both executors and print p50 / p99 / max side by side."""
    print(f'cbm sensor-to-command latency, {SAMPLES} samples at {RATE_HZ:.0f} Hz, wall time:')
    results = {kind: measure(kind) for kind in ('events', 'single_threaded')}
    for kind, latency in results.items():
        p50, p99 = np.percentile(latency, [50, 99]) * 1e6
        print(
            f'  cbm on {kind:<16} p50 {p50:7.0f} us  p99 {p99:7.0f} us  '
            f'max {latency.max() * 1e6:7.0f} us'
        )
    ratio = np.median(results['single_threaded']) / np.median(results['events'])
    print(f'  median ratio single_threaded / events: {ratio:.2f}')


if __name__ == '__main__':
    main()
