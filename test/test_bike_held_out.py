"""Issue 9's wet target for the bike controller on roads it was not tuned on (batch runner).

Closed loop on the batch runner: tone wheels on both wheels, the surface not given (``surface:
auto``, the defaults of ``config/cbm.params.yaml``), 25 -> 8 km/h, 70 bar step; the single-wheel
model with ``lift_off_protection: false``, the setting issue 9 states its targets in. Neither the
flat road (no tuning run of the settings used here trains on it: the GA's training classes are
A-C; only the lift-off thresholds, off here, were tuned with issue 11's flat stops) nor the class
A seeds 100-104 (``bench/acceptance_bike.py``'s held-out roads) were tuned on.
"""

import numpy as np
import pytest

from ebike_abs_controller.controller import load_controller_settings
from ebike_abs_tuner.batch_runner import BatchRunner

WET_FLAT_TARGET_M = 4.20  # issue 9
HELD_OUT_SEEDS = range(100, 105)


@pytest.fixture(scope='module')
def wet_stops():
    runner = BatchRunner()
    base = runner.model.simulation.default_scenario.with_changes(
        surface='wet', model='single_wheel'
    )
    roads = [('flat', 0)] + [('A', seed) for seed in HELD_OUT_SEEDS]
    scenarios = [base.with_changes(road_class=road, seed=seed) for road, seed in roads]
    settings = load_controller_settings(lift_off_protection=False)
    assert settings.surface == 'auto' and runner.model.sensor.mode == 'tone_wheel'
    bike = runner.run(scenarios, [settings.controller_params('cbm')]).braking_distance_m
    off = runner.run(scenarios, [settings.controller_params('none')]).braking_distance_m
    return bike, off


def test_wet_flat_stop_meets_issue_9s_distance_target(wet_stops):
    bike, off = wet_stops
    # before the friction estimate stopped probing during the pressure rise, the schedule
    # reached the dry entry before the first run-away and the wheel locked (= ABS off)
    assert bike[0] <= WET_FLAT_TARGET_M < off[0]


def test_wet_stops_on_held_out_class_a_roads_are_shorter_than_abs_off(wet_stops):
    bike, off = wet_stops
    assert np.all(bike[1:] < off[1:])
