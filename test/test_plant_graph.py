"""The plant-side nodes as separate processes over real DDS, in lock-step simulated time.

``plant``, ``wheel_speed_sensor`` and ``valve_actuator`` run as ``python -m`` processes in a
namespace of their own (``/clock`` remapped into it), so tests do not hear each other; the test's
own node closes the loop as a controller that always answers APPLY (no ABS). The braking distance
must equal the in-process core run's.
"""

from __future__ import annotations

import itertools
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from rclpy.node import Node
from rclpy.qos import qos_profile_sensor_data

from ebike_abs_controller.commands import (
    COMMAND_APPLY,
)
from ebike_abs_msgs.msg import PlantState, ValveCommand, WheelSpeed
from ebike_abs_plant.plant_node import EXIT_LOCKSTEP_TIMEOUT
from ebike_abs_tuner.graph_episode import stop_processes
from ros_helpers import spin_until
from test_bike_dynamics import brake, load_models

EPISODE_TIMEOUT_S = 120.0
EXIT_TIMEOUT_S = 30.0
STOP_TIMEOUT_S = 5.0  # a node process gets this long after SIGINT
_namespaces = itertools.count()


def unique_namespace() -> str:
    return f'/t{os.getpid()}_{next(_namespaces)}'


def start_node(module: str, namespace: str, log_path: Path, *params: str) -> subprocess.Popen:
    """``python -m ebike_abs_plant.<module>`` in ``namespace`` with ``-p`` ``params``."""
    command = [
        sys.executable, '-m', f'ebike_abs_plant.{module}', '--ros-args',
        '-r', f'__ns:={namespace}', '-r', f'/clock:={namespace}/clock',
    ]  # fmt: skip
    for param in params:
        command += ['-p', param]
    env = {**os.environ, 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST', 'PYTHONUNBUFFERED': '1'}
    with log_path.open('w') as log:
        return subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=env)


class ApplyController:
    """A controller without ABS: answers every WheelSpeed with APPLY (same step and stamp)."""

    def __init__(self, context, namespace: str):
        self.node = Node('apply_controller', namespace=namespace, context=context)
        self.commands = self.node.create_publisher(ValveCommand, 'abs/valve_command', 10)
        self.node.create_subscription(
            WheelSpeed, 'wheel/speed', self._answer, qos_profile_sensor_data
        )
        self.node.create_subscription(
            PlantState, 'plant/state', self._observe, qos_profile_sensor_data
        )
        self.answered = 0
        self.final: PlantState | None = None

    def _answer(self, sample: WheelSpeed) -> None:
        self.commands.publish(
            ValveCommand(header=sample.header, step=sample.step, command=COMMAND_APPLY)
        )
        self.answered += 1

    def _observe(self, state: PlantState) -> None:
        if state.finished:
            self.final = state


def test_no_abs_wet_stop_matches_the_core(ros_context, ros_executor, tmp_path):
    namespace = unique_namespace()
    controller = ApplyController(ros_context, namespace)
    ros_executor.add_node(controller.node)
    processes = []
    try:
        processes.append(
            start_node(
                'wheel_speed_sensor_node', namespace, tmp_path / 'sensor.log', 'use_sim_time:=true'
            )
        )
        processes.append(
            start_node(
                'valve_actuator_node', namespace, tmp_path / 'actuator.log', 'use_sim_time:=true'
            )
        )
        plant = start_node(
            'plant_node', namespace, tmp_path / 'plant.log',
            'surface:=wet', 'model:=single_wheel', 'wait_for_subscribers:=2',
            'exit_on_finish:=true',
            'lockstep_timeout_s:=60.0',
        )  # fmt: skip
        processes.append(plant)
        finished = spin_until(
            ros_executor,
            lambda: controller.final is not None and plant.poll() is not None,
            EPISODE_TIMEOUT_S,
        )
        plant_log = (tmp_path / 'plant.log').read_text()
        assert finished, f'the episode did not finish:\n{plant_log}'
        assert plant.returncode == 0, plant_log
        assert 'episode 1 finished' in plant_log
    finally:
        stop_processes(processes, STOP_TIMEOUT_S)
        ros_executor.remove_node(controller.node)
        controller.node.destroy_node()

    final = controller.final
    # the thesis's single-wheel model (the graph equals the batch runner in the two-wheel model
    # too: test_batch_vs_graph.py)
    reference = brake(load_models(), 'wet', road_class='A', seed=0)
    assert final.step == reference.steps
    assert final.position_m == pytest.approx(reference.final_position_m, rel=5e-3)
    assert final.speed_mps <= 8.0 / 3.6 and final.relaxed_slip < -0.9  # locked without ABS
    assert controller.answered >= final.step


def test_bad_parameter_exits_with_a_clear_message(tmp_path):
    process = start_node('plant_node', unique_namespace(), tmp_path / 'plant.log', 'surface:=mud')
    assert process.wait(timeout=EXIT_TIMEOUT_S) == 2
    output = (tmp_path / 'plant.log').read_text()
    assert "surface = 'mud' is not one of ['dry', 'wet', 'snow', 'ice']" in output
    assert 'Traceback' not in output
    sensor = start_node(
        'wheel_speed_sensor_node', unique_namespace(), tmp_path / 'sensor.log',
        'teeth_per_revolution:=0',
    )  # fmt: skip
    assert sensor.wait(timeout=EXIT_TIMEOUT_S) == 2
    output = (tmp_path / 'sensor.log').read_text()
    assert 'teeth_per_revolution = 0 is out of its range [1, 10000]' in output
    assert 'Traceback' not in output


def test_lockstep_timeout_exits_non_zero_naming_the_step(tmp_path):
    started = time.monotonic()
    process = start_node(
        'plant_node', unique_namespace(), tmp_path / 'plant.log',
        'wait_for_subscribers:=0', 'lockstep_timeout_s:=0.5',
    )  # fmt: skip
    assert process.wait(timeout=EXIT_TIMEOUT_S) == EXIT_LOCKSTEP_TIMEOUT
    assert time.monotonic() - started > 0.5
    output = (tmp_path / 'plant.log').read_text()
    assert 'lock-step timeout: no ValveState for step 0' in output
    assert 'Traceback' not in output
