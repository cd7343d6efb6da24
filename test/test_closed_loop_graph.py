"""Closed loop on the node graph: plant, sensors, actuator and cbm as separate processes, sim time.

The bike controller as a bike gets it: tone wheels on both wheels, the surface not given (``surface:
auto``): on wet it keeps the wheel turning and stops shorter than ABS off (on the single-wheel
model, issue 9's yardstick: in the two-wheel model an ABS-off stop that pitches over ends early).
Thesis comparison (labelled so): ``mode: thesis`` with the round-1 gain table, the ideal sensor it
was tuned with and the single-wheel model: on wet ABS on keeps the slip away from -1 and stops
shorter than ABS off, which locks the wheel; on dry at 70 bar the controller never releases (thesis
section 3.3.1). ABS off, the yardstick, comes from the batch runner: the wheel-speed sensor does
not matter without a controller, and test_batch_vs_graph.py shows both runners stop alike.
"""

import numpy as np
import pytest

from ebike_abs_controller.controller import load_controller_settings
from ebike_abs_plant.scenario import load_simulation_settings
from ebike_abs_tuner.batch_runner import BatchRunner
from ebike_abs_tuner.graph_episode import EpisodeRequest, run_graph_episode

RELEASE = 2


@pytest.fixture(scope='module')
def default_scenario():
    return load_simulation_settings().default_scenario.with_changes(model='single_wheel')


def run(scenario, controller, tmp_path):
    """Thesis comparison: mode thesis, ideal sensor."""
    return run_graph_episode(
        EpisodeRequest(
            scenario,
            controller=controller,
            log_dir=tmp_path / controller,
            sensor_mode='ideal',
            controller_parameters={'mode': 'thesis'},
        )
    )


def abs_off(scenario):
    """The KPIs of ``scenario`` without ABS, on the batch runner."""
    params = load_controller_settings(surface=scenario.surface).controller_params('none')
    return BatchRunner().run([scenario], [params]).episode(0)


def test_bike_controller_on_wet_with_tone_wheels_and_no_surface(default_scenario, tmp_path):
    wet = default_scenario.with_changes(surface='wet')
    on = run_graph_episode(
        EpisodeRequest(
            wet,
            controller='cbm',
            log_dir=tmp_path / 'bike',
            controller_parameters={'surface': 'auto'},
        )
    )
    off = abs_off(wet)
    assert off['locked']
    assert on.kpis['stopped'] and not on.kpis['locked'] and np.min(on.trace['slip']) > -0.9
    assert on.braking_distance_m < off['braking_distance_m']


def test_wet_abs_on_keeps_the_wheel_turning_and_stops_shorter(default_scenario, tmp_path):
    wet = default_scenario.with_changes(surface='wet')
    on = run(wet, 'cbm', tmp_path)
    off = abs_off(wet)
    assert off['locked']  # relaxed slip below -0.9 for more than 50 ms
    assert not on.kpis['locked'] and np.min(on.trace['slip']) > -0.5
    assert np.any(on.trace['valve_command'] == RELEASE)
    assert on.kpis['stopped'] and off['stopped']
    assert on.braking_distance_m < off['braking_distance_m']


def test_dry_controller_never_releases(default_scenario, tmp_path):
    dry = run(default_scenario.with_changes(surface='dry'), 'cbm', tmp_path)
    assert dry.kpis['stopped'] and not dry.kpis['locked']
    assert not np.any(dry.trace['valve_command'] == RELEASE)
    assert dry.kpis['release_cycles'] == 0
    assert dry.braking_distance_m == pytest.approx(3.94, rel=0.02)  # thesis table 3.3
