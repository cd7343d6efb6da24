"""Compile the project's numba kernels into the on-disk cache before the tests start.

``conftest.py`` runs this script twice, at once, when a pytest-xdist session starts and before
its workers do: ``batch`` (the batch runner's and the supply bound's kernels) and ``nodes`` (the
kernels the plant, sensor, actuator and controller nodes compile at construction). With an empty
cache (CI) both workers would otherwise compile the same kernels each, at the same time, as their
first tests need them; here each kernel is compiled once, the two sets side by side on two cores.
The tests then load them from the cache like any later process.
"""

from __future__ import annotations

import sys


def warm_batch() -> None:
    """The batch runner's episode kernel (every controller kind), traced and not, and the
    supply bound's, regular and pitch-safe."""
    from ebike_abs_controller.controller import load_controller_settings
    from ebike_abs_plant.scenario import load_simulation_settings
    from ebike_abs_tuner.batch_runner import BatchRunner
    from ebike_abs_tuner.supply_bound import supply_bound

    scenario = load_simulation_settings().default_scenario.with_changes(max_duration_s=0.05)
    controller = load_controller_settings(surface=scenario.surface).controller_params('cbm')
    runner = BatchRunner()
    for record in (False, True):
        runner.run([scenario], [controller], record=record)
        supply_bound(runner, [scenario], record=record)
    supply_bound(runner, [scenario.with_changes(model='single_wheel')])


def warm_nodes() -> None:
    """Construct each node once: they compile and run their kernels at construction."""
    from rclpy.context import Context

    from ebike_abs_controller.cbm_node import CbmNode
    from ebike_abs_controller.reference_controller_node import ReferenceControllerNode
    from ebike_abs_plant.plant_node import PlantNode
    from ebike_abs_plant.valve_actuator_node import ValveActuatorNode
    from ebike_abs_plant.wheel_speed_sensor_node import WheelSpeedSensorNode

    context = Context()
    context.init()
    try:
        for node_class in (
            PlantNode,
            WheelSpeedSensorNode,
            ValveActuatorNode,
            CbmNode,
            ReferenceControllerNode,
        ):
            node_class(context=context).destroy_node()
    finally:
        context.try_shutdown()


SETS = {'batch': warm_batch, 'nodes': warm_nodes}

if __name__ == '__main__':
    SETS[sys.argv[1]]()
