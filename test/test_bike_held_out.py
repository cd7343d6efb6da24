"""Issue 9's wet and ice targets for the bike controller on roads it was not tuned on.

Closed loop on the batch runner: tone wheels on both wheels, the surface not given (``surface:
auto``, the defaults of ``config/cbm.params.yaml``), 25 -> 8 km/h, 70 bar step; the single-wheel
model with ``lift_off_protection: false``, the setting issue 9 states its targets in. Neither the
flat road (no tuning run of the settings used here trains on it: the GA's training classes are
A-C; only the lift-off thresholds, off here, were tuned with issue 11's flat stops) nor classes
A and B seeds 100-104 (``bench/acceptance_bike.py``'s held-out roads; the low-speed slip hold was
chosen on seeds 0-5) were tuned on.
"""

import numpy as np
import pytest

from ebike_abs_controller.controller import load_controller_settings
from ebike_abs_tuner.batch_runner import K_END_TIME_S, K_LOCKED_TIME_S, BatchRunner

WET_FLAT_TARGET_M = 4.20  # issue 9
ICE_LOCKED_SHARE_TARGET = 0.05  # issue 9: time at slip < -0.9 <= 5 % of the stop (steerable)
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


def test_ice_stops_on_held_out_roads_keep_the_wheel_turning():
    # the low-speed slip hold's margin: before it the wheel was locked for up to 12.4 % of these
    # stops (it was chosen on training roads, README "Running cbm on a bike")
    runner = BatchRunner()
    base = runner.model.simulation.default_scenario.with_changes(
        surface='ice', model='single_wheel'
    )
    scenarios = [
        base.with_changes(road_class=road, seed=seed)
        for road in ('A', 'B')
        for seed in HELD_OUT_SEEDS
    ]
    settings = load_controller_settings(lift_off_protection=False)
    kpis = runner.run(scenarios, [settings.controller_params('cbm')]).kpis
    locked_share = kpis[:, K_LOCKED_TIME_S] / kpis[:, K_END_TIME_S]
    assert np.all(locked_share <= ICE_LOCKED_SHARE_TARGET), locked_share
