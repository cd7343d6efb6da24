"""``simulated_bike``: plant, sensor and actuator in one process give the separate processes' run.

The test's node closes the loop as a controller that always answers APPLY (no ABS), as in
``test_plant_graph.py``; the braking distance and step count must equal the core's, and the
three nodes must be on the graph under their usual names.
"""

from __future__ import annotations

import pytest

from ebike_abs_plant import simulated_bike
from ebike_abs_tuner.graph_episode import stop_processes
from ros_helpers import private_context, spin_until
from test_bike_dynamics import brake, load_models
from test_plant_graph import (
    EPISODE_TIMEOUT_S,
    EXIT_TIMEOUT_S,
    STOP_TIMEOUT_S,
    ApplyController,
    start_node,
    unique_namespace,
)


def test_one_process_wet_stop_matches_the_core(ros_context, ros_executor, tmp_path):
    namespace = unique_namespace()
    controller = ApplyController(ros_context, namespace)
    ros_executor.add_node(controller.node)
    bike = start_node(
        'simulated_bike', namespace, tmp_path / 'bike.log',
        'surface:=wet', 'model:=single_wheel', 'wait_for_subscribers:=1', 'exit_on_finish:=true',
        'lockstep_timeout_s:=60.0',
    )  # fmt: skip
    names: set[str] = set()
    try:

        def finished() -> bool:
            names.update(controller.node.get_node_names())
            return controller.final is not None and bike.poll() is not None

        done = spin_until(ros_executor, finished, EPISODE_TIMEOUT_S)
        log = (tmp_path / 'bike.log').read_text()
        assert done, f'the episode did not finish:\n{log}'
        assert bike.returncode == 0, log
    finally:
        stop_processes([bike], STOP_TIMEOUT_S)
        ros_executor.remove_node(controller.node)
        controller.node.destroy_node()
    assert {'plant', 'wheel_speed_sensor', 'valve_actuator'} <= names
    final = controller.final
    # the thesis's single-wheel model, as in test_plant_graph.py
    reference = brake(load_models(), 'wet', road_class='A', seed=0)
    assert final.step == reference.steps
    assert final.position_m == pytest.approx(reference.final_position_m, rel=5e-3)


def test_bad_parameter_exits_with_a_clear_message(tmp_path):
    process = start_node(
        'simulated_bike', unique_namespace(), tmp_path / 'bike.log', 'teeth_per_revolution:=0'
    )
    assert process.wait(timeout=EXIT_TIMEOUT_S) == 2
    output = (tmp_path / 'bike.log').read_text()
    assert 'teeth_per_revolution = 0 is out of its range' in output
    assert 'Traceback' not in output


def test_the_sensor_and_actuator_follow_the_plant_clock_mode(tmp_path):
    for mode, sim_time in (('lockstep', True), ('realtime', False)):
        path = tmp_path / f'{mode}.yaml'
        path.write_text(f'plant:\n  ros__parameters:\n    mode: {mode}\n    autostart: false\n')
        with private_context(['--ros-args', '--params-file', str(path)]) as context:
            nodes = simulated_bike.build_nodes(context)
            try:
                names = [node.get_name() for node in nodes]
                assert names == ['plant', 'wheel_speed_sensor', 'valve_actuator']
                assert nodes[0].get_parameter('mode').value == mode
                clocks = [node.get_parameter('use_sim_time').value for node in nodes[1:]]
                assert clocks == [sim_time, sim_time]
                assert nodes[2].wall_clock is not sim_time  # the actuator's fail-safe
            finally:
                for node in nodes:
                    node.destroy_node()
