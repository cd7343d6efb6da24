"""Console entry points of the plant's nodes, importing their module only when called.

As :mod:`ebike_abs_controller.entry_points`: a Ctrl-C while a node imports (seconds: rclpy,
numpy, numba, the compiled cores) gives one line and exit code 130 instead of a traceback.
"""

from __future__ import annotations

from ebike_abs_controller.entry_points import run_main


def plant() -> int:
    """``ros2 run ebike_abs_plant plant``."""
    return run_main('ebike_abs_plant.plant_node', 'plant')


def wheel_speed_sensor() -> int:
    """``ros2 run ebike_abs_plant wheel_speed_sensor``."""
    return run_main('ebike_abs_plant.wheel_speed_sensor_node', 'wheel_speed_sensor')


def valve_actuator() -> int:
    """``ros2 run ebike_abs_plant valve_actuator``."""
    return run_main('ebike_abs_plant.valve_actuator_node', 'valve_actuator')


def simulated_bike() -> int:
    """``ros2 run ebike_abs_plant simulated_bike``."""
    return run_main('ebike_abs_plant.simulated_bike', 'simulated_bike')
