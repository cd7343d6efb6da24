"""Issue 11 on the batch runner: the bike controller keeps the rear wheel on the ground.

Two-wheel model, flat road, tone-wheel sensors on both wheels, surface not given (the defaults of
``config/cbm.params.yaml``), lever step. Without ABS the bike goes over the bars on dry and wet;
with the lift-off protection it must stop with the rear down, within 5 % of the pitch-safe supply
bound (the shortest stop any valve controller can reach without lifting the rear).
"""

import json

import pytest

from ebike_abs_controller.controller import load_controller_settings
from ebike_abs_tuner import simulate
from ebike_abs_tuner.batch_runner import BatchRunner
from ebike_abs_tuner.supply_bound import supply_bound

MAX_REAR_LIFT_M = 0.05
BOUND_FACTOR = 1.05


@pytest.fixture(scope='module')
def runner() -> BatchRunner:
    return BatchRunner()


def scenario(runner: BatchRunner, surface: str, speed_kmh: float, lever_bar: float):
    default = runner.model.simulation.default_scenario
    return default.with_changes(
        surface=surface,
        road_class='flat',
        model='two_wheel',
        initial_speed_kmh=speed_kmh,
        lever_pressure_bar=lever_bar,
    )


def test_the_defaults_are_the_realistic_setting(runner):
    settings = load_controller_settings()
    assert settings.mode == 'bike' and settings.surface == 'auto'
    assert settings.lift_off_protection
    assert runner.model.sensor.mode == 'tone_wheel'


@pytest.mark.parametrize('surface', ['dry', 'wet'])
def test_protection_keeps_the_rear_down_within_5_percent_of_the_pitch_safe_bound(runner, surface):
    stop = scenario(runner, surface, 25.0, 70.0)
    bike = load_controller_settings().controller_params('cbm')
    off = load_controller_settings().controller_params('none')
    result = runner.run([stop, stop], [bike, off])
    with_abs, without = result.episode(0), result.episode(1)
    assert without['pitch_over']  # the model shows the physics
    assert with_abs['stopped'] and not with_abs['pitch_over']
    assert with_abs['max_rear_lift_m'] <= MAX_REAR_LIFT_M
    bound_m = float(supply_bound(runner, [stop]).braking_distance_m[0])
    assert with_abs['braking_distance_m'] <= BOUND_FACTOR * bound_m


@pytest.mark.parametrize('surface', ['dry', 'wet'])
def test_no_pitch_over_at_45_kmh_and_100_bar(runner, surface):
    stop = scenario(runner, surface, 45.0, 100.0)
    bike = load_controller_settings().controller_params('cbm')
    episode = runner.run([stop], [bike]).episode(0)
    assert episode['stopped'] and not episode['pitch_over']
    assert episode['max_rear_lift_m'] <= MAX_REAR_LIFT_M


def test_without_the_protection_the_expert_setting_goes_over_the_bars(runner):
    stop = scenario(runner, 'dry', 25.0, 70.0)
    expert = load_controller_settings(lift_off_protection=False).controller_params('cbm')
    assert runner.run([stop], [expert]).episode(0)['pitch_over']


@pytest.mark.parametrize('surface', ['snow', 'ice'])
def test_on_snow_and_ice_the_tyre_not_the_pitch_limits(runner, surface):
    two = scenario(runner, surface, 25.0, 70.0)
    bike = load_controller_settings().controller_params('cbm')
    result = runner.run([two, two.with_changes(model='single_wheel')], [bike])
    assert result.episode(0)['rear_lift_time_s'] == 0.0
    two_m, single_m = result.braking_distance_m
    assert two_m == pytest.approx(single_m, rel=0.01)


def test_simulate_can_run_the_bike_controller_without_the_protection(capsys):
    """``simulate --no-lift-off-protection``: issue 9's acceptance setting from the command line
    (the dry flat stop then pitches over, as the batch runner's protection-off run does)."""

    def pitch_over(*flags):
        assert simulate.main(['--surface', 'dry', '--road', 'flat', '--json', *flags]) == 0
        return json.loads(capsys.readouterr().out)['pitch_over']

    assert pitch_over() is False
    assert pitch_over('--no-lift-off-protection') is True
