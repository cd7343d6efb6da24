"""Closed loop on the node graph: plant, sensor, actuator and cbm as separate processes, sim time.

On wet, ABS on (the shipped gain table) keeps the slip away from -1 and stops shorter than ABS off,
which locks the wheel; on dry at 70 bar the controller never releases (thesis section 3.3.1).
Thesis comparison: the ideal wheel-speed sensor the round-1 gains were tuned with and the
single-wheel model (the defaults are the tone wheel and the two-wheel pitch model).
"""

import numpy as np
import pytest

from ebike_abs_plant.scenario import load_simulation_settings
from ebike_abs_tuner.graph_episode import EpisodeRequest, run_graph_episode

RELEASE = 2


@pytest.fixture(scope='module')
def default_scenario():
    return load_simulation_settings().default_scenario.with_changes(model='single_wheel')


def run(scenario, controller, tmp_path):
    return run_graph_episode(
        EpisodeRequest(
            scenario, controller=controller, log_dir=tmp_path / controller, sensor_mode='ideal'
        )
    )


def test_wet_abs_on_keeps_the_wheel_turning_and_stops_shorter(default_scenario, tmp_path):
    wet = default_scenario.with_changes(surface='wet')
    on = run(wet, 'cbm', tmp_path)
    off = run(wet, 'none', tmp_path)
    assert off.kpis['locked'] and np.min(off.trace['slip']) < -0.9
    assert not on.kpis['locked'] and np.min(on.trace['slip']) > -0.5
    assert np.any(on.trace['valve_command'] == RELEASE)
    assert on.kpis['stopped'] and off.kpis['stopped']
    assert on.braking_distance_m < off.braking_distance_m


def test_dry_controller_never_releases(default_scenario, tmp_path):
    dry = run(default_scenario.with_changes(surface='dry'), 'cbm', tmp_path)
    assert dry.kpis['stopped'] and not dry.kpis['locked']
    assert not np.any(dry.trace['valve_command'] == RELEASE)
    assert dry.kpis['release_cycles'] == 0
    assert dry.braking_distance_m == pytest.approx(3.94, rel=0.02)  # thesis table 3.3
