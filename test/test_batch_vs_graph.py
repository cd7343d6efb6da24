"""DESIGN principle 2: the node graph and the batch runner give the same braking distance.

One scenario and seed (the wet default of config/simulation.yaml, 25 -> 8 km/h), each controller
kind on both runners: the graph (separate processes over DDS, lock-step) and the batch runner
(the same cores in-process). Both do, per control period, sensor -> controller -> valves -> plant
with the lever pressure at t_k, so the distances agree far better than the 0.5 % required here.
"""

import pytest

from ebike_abs_controller.controller import load_controller_settings
from ebike_abs_plant.scenario import load_simulation_settings
from ebike_abs_tuner.batch_runner import BatchRunner
from ebike_abs_tuner.graph_episode import EpisodeRequest, run_graph_episode

TOLERANCE = 0.005  # relative


@pytest.fixture(scope='module')
def scenario():
    return load_simulation_settings().default_scenario.with_changes(surface='wet', seed=0)


@pytest.mark.parametrize('controller', ['cbm', 'none', 'oracle'])
def test_graph_braking_distance_equals_the_batch_runners(scenario, controller, tmp_path):
    params = load_controller_settings(surface=scenario.surface).controller_params(controller)
    batch = BatchRunner().run([scenario], [params]).episode(0)
    gains = {}
    if controller == 'cbm':
        gains = {
            'k1_mps2': params.cbm.k1_mps2,
            'k3_mps2': params.cbm.k3_mps2,
            'release_delay_s': params.cbm.release_delay_s,
        }
    graph = run_graph_episode(
        EpisodeRequest(scenario, controller=controller, gains=gains, log_dir=tmp_path)
    )
    assert graph.missing_states == 0, 'the observer lost plant states'
    assert graph.kpis['stopped'] and batch['stopped']
    expected, got = batch['braking_distance_m'], graph.braking_distance_m
    assert abs(got - expected) < TOLERANCE * expected, (
        f'{controller}: graph {got:.6f} m vs batch {expected:.6f} m '
        f'({100 * (got - expected) / expected:+.3f} %)'
    )
    assert graph.kpis['release_cycles'] == batch['release_cycles']
    # two-wheel model (the default): wet at 70 bar lifts the rear, and ABS off pitches over
    assert graph.kpis['pitch_over'] == batch['pitch_over']
    assert graph.kpis['max_pitch_deg'] == pytest.approx(batch['max_pitch_deg'], abs=0.05)
    assert graph.kpis['rear_lift_time_s'] == pytest.approx(batch['rear_lift_time_s'], abs=0.0015)
    assert graph.kpis['stop_time_s'] == pytest.approx(batch['stop_time_s'], rel=TOLERANCE)
