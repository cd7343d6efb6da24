"""``simulated_bike``: the plant, wheel-speed sensor and valve actuator nodes in one process.

A simulation-only option for speed. The three nodes are the same classes, with the same names,
topics and parameters as the separate ``plant``, ``wheel_speed_sensor`` and ``valve_actuator``
processes, spun by one executor in one process; only the controller (``cbm``, the node a bike
runs, alone in its process as DESIGN.md wants) stays outside. A lock-step period then crosses
process boundaries twice (sensor -> cbm -> actuator) instead of four times, the other two hops
(plant -> sensor, actuator -> plant) being deliveries within the process (``bench/bench_plant.py``
measures both layouts and the rclpy round trip that bounds them).

Parameters: ``--ros-args`` apply to every node that declares them (``-p surface:=wet`` reaches
the plant, ``-p seed:=3`` the plant and the sensor). A name two nodes declare with different
meanings (``mode``: the plant's lockstep | realtime, the sensor's ideal | tone_wheel) goes into
a ``--params-file`` section of its node (``plant: ros__parameters: {mode: realtime}``).
``use_sim_time`` of the sensor and the actuator follows the plant's ``mode`` (lock-step: true,
realtime: false), so the actuator's wall-clock fail-safe is on exactly in realtime mode. The exit
code is the plant's (0, 1 on a lock-step timeout, 2 on bad parameters).
"""

from __future__ import annotations

import sys

import rclpy
from rclpy.context import Context
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter

from ebike_abs_controller.config import ConfigError
from ebike_abs_controller.node_params import (
    SPIN_TIMEOUT_S,
    make_executor,
    report_startup_error,
    stop_requested,
)
from ebike_abs_plant.plant_node import LOCKSTEP, PlantNode
from ebike_abs_plant.valve_actuator_node import ValveActuatorNode
from ebike_abs_plant.wheel_speed_sensor_node import WheelSpeedSensorNode

NAME = 'simulated_bike'


def build_nodes(context: Context | None = None) -> list[Node]:
    """The plant, then the sensor and the actuator on the plant's clock mode."""
    plant = PlantNode(context=context)
    nodes: list[Node] = [plant]
    try:
        sim_time = plant.get_parameter('mode').value == LOCKSTEP
        clock = [Parameter('use_sim_time', value=sim_time)]
        nodes.append(WheelSpeedSensorNode(context=context, parameter_overrides=clock))
        nodes.append(ValveActuatorNode(context=context, parameter_overrides=clock))
    except ConfigError:
        for node in nodes:
            node.destroy_node()
        raise
    return nodes


def main(args: list[str] | None = None) -> int:
    """Run the three nodes in one executor until the plant ends or Ctrl-C; the plant's code."""
    rclpy.init(args=args)
    try:
        nodes = build_nodes()
        executor = make_executor()
    except ConfigError as error:
        return report_startup_error(NAME, error)
    for node in nodes:
        executor.add_node(node)
    try:
        while executor.context.ok() and not stop_requested(nodes[0]):
            executor.spin_once(timeout_sec=SPIN_TIMEOUT_S)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        for node in nodes:
            executor.remove_node(node)
            node.destroy_node()
        rclpy.try_shutdown()
    return int(nodes[0].exit_code)


if __name__ == '__main__':
    sys.exit(main())
