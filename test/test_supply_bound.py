"""Supply bound: the shortest stop any valve controller could reach with the hydraulic supply."""

import dataclasses
import json

import numpy as np
import pytest

from ebike_abs_controller.controller import load_controller_settings
from ebike_abs_controller.gain_table import THESIS_GAIN_TABLE, gain_table_path
from ebike_abs_controller.tyre import SURFACES
from ebike_abs_tuner import simulate
from ebike_abs_tuner.batch_runner import K_REAR_LIFT_TIME_S, BatchRunner
from ebike_abs_tuner.supply_bound import supply_bound


@pytest.fixture(scope='module')
def runner() -> BatchRunner:
    return BatchRunner()


def matrix_scenarios(runner):
    """Surfaces x roads x rider inputs, and mu-jumps: the scenarios of the never-beaten check."""
    default = runner.model.simulation.default_scenario.with_changes(model='single_wheel')
    roads = [('flat', 0), ('C', 2)]  # the smoothest and a rough one
    riders = [
        {},
        {'lever_pressure_bar': 100.0, 'lever_rise_time_s': 0.2},
        {'lever_pressure_bar': 45.0, 'initial_speed_kmh': 40.0},
    ]
    jumps = {'wet': ((2.0, 'ice'),), 'ice': ((1.0, 'wet'),), 'snow': ((4.0, 'ice'),)}
    plain = [
        default.with_changes(surface=surface, road_class=road, seed=seed, **rider)
        for surface in SURFACES
        for road, seed in roads
        for rider in riders
    ]
    mu_jumps = [
        default.with_changes(surface=surface, road_class=road, seed=seed, mu_jumps=jump)
        for surface, jump in jumps.items()
        for road, seed in roads[:2]
    ]
    return plain + mu_jumps


def matrix_controllers(surface: str, count: int = 4):
    """ABS off, the reference controllers, shipped and thesis CBM gains, random CBM gains."""
    settings = load_controller_settings(surface=surface)
    thesis = load_controller_settings(
        surface=surface, gain_table_file=str(gain_table_path(THESIS_GAIN_TABLE))
    )
    controllers = [
        settings.controller_params(kind) for kind in ('none', 'cbm', 'bangbang', 'oracle')
    ]
    controllers.append(thesis.controller_params('cbm'))
    rng = np.random.default_rng(sum(map(ord, surface)))
    base = settings.controller_params('cbm')
    for _ in range(count):
        k1 = float(rng.uniform(2.0, 100.0))
        gains = {'k1_mps2': k1, 'k3_mps2': k1, 'release_delay_s': float(rng.uniform(0.001, 0.2))}
        controllers.append(dataclasses.replace(base, cbm=dataclasses.replace(base.cbm, **gains)))
    return controllers


def test_dry_bound_is_the_abs_off_stop_where_the_hydraulics_limit(runner):
    default = runner.model.simulation.default_scenario.with_changes(model='single_wheel')
    scenarios = [
        default.with_changes(surface='dry', road_class=road, seed=seed)
        for road, seed in (('flat', 0), ('A', 0), ('A', 5))
    ]
    off = load_controller_settings(surface='dry').controller_params('none')
    abs_off = runner.run(scenarios, [off])
    bound = supply_bound(runner, scenarios)
    assert not abs_off.locked.any()
    np.testing.assert_allclose(bound.braking_distance_m, abs_off.braking_distance_m, rtol=1e-12)
    assert all(bound.episode(i)['tyre_limited_time_s'] == 0.0 for i in range(len(scenarios)))


def test_bound_holds_the_tyre_at_its_peak_within_the_hydraulic_supply(runner):
    scenario = runner.model.simulation.default_scenario.with_changes(
        surface='snow',
        road_class='flat',
        lever_pressure_bar=60.0,
        lever_rise_time_s=0.1,
        model='single_wheel',
    )
    bound = supply_bound(runner, [scenario], record=True)
    off = load_controller_settings(surface='snow').controller_params('none')
    supply_bar = runner.run([scenario], [off], record=True).trace(0)['caliper_pressure_bar']
    peak_slip = runner.model.tyres['snow'].peak()[0]
    _, _, pressure_bar, slip = bound.traces[0][~np.isnan(bound.traces[0, :, 0])].T
    assert not bound.episode(0)['full_supply_binds']
    assert bound.episode(0)['tyre_limited_time_s'] > 3.0
    # within the supply envelope: the ABS-off caliper pressure (110 bar/s up to the lever)
    common = min(pressure_bar.size, supply_bar.size)
    assert supply_bar[-1] == 60.0 and common > 3000
    assert np.all(pressure_bar[:common] <= supply_bar[:common] + 1e-9)
    assert pressure_bar.max() < 15.0  # snow: the tyre, not the 60 bar lever, limits
    # never past the peak at a period's end, and held at it once it is reached (on a flat road)
    assert slip.min() >= peak_slip - 1e-9
    held = slip[np.argmax(slip < peak_slip + 1e-4) :]
    assert held.size > 3000 and np.abs(held - peak_slip).max() < 1e-3


@pytest.mark.parametrize('surface', SURFACES)
def test_no_controller_of_the_matrix_beats_the_bound(runner, surface):
    scenarios = [s for s in matrix_scenarios(runner) if s.surface == surface]
    controllers = matrix_controllers(surface)
    bound = supply_bound(runner, scenarios).braking_distance_m
    window = supply_bound(runner, scenarios, window_s=0.85).braking_distance_m
    pairs = [(s, c) for s in scenarios for c in controllers]
    stops = runner.run([s for s, _ in pairs], [c for _, c in pairs])
    windowed = runner.run([s for s, _ in pairs], [c for _, c in pairs], window_s=0.85)
    stop_ratio = stops.braking_distance_m.reshape(len(scenarios), -1) / bound[:, None]
    window_ratio = windowed.braking_distance_m.reshape(len(scenarios), -1) / window[:, None]
    assert stop_ratio.min() >= 1.0 - 1e-9, f'{surface}: a controller beat the bound'
    assert window_ratio.min() >= 1.0 - 1e-9, f'{surface}: a controller beat the 0.85 s bound'
    # where ABS off locks, the tyre limits: there the bound is strictly shorter than ABS off
    off_locked = stops.locked.reshape(len(scenarios), -1)[:, 0]
    assert np.all(stop_ratio[off_locked, 0] > 1.0 + 1e-3)
    assert off_locked.any() == (surface != 'dry')


def test_pitch_safe_bound_keeps_the_rear_down_and_no_such_controller_beats_it(runner):
    default = runner.model.simulation.default_scenario.with_changes(model='two_wheel')
    scenarios = [
        default.with_changes(surface=surface, road_class=road, seed=2, **rider)
        for surface in ('dry', 'wet')
        for road in ('flat', 'A', 'B')
        for rider in (
            {},
            {'initial_speed_kmh': 45.0, 'lever_pressure_bar': 100.0},
        )
    ]
    bound = supply_bound(runner, scenarios)
    limit = runner.model.bike.pitch_limit_mps2
    for i in range(len(scenarios)):
        episode = bound.episode(i)
        assert episode['stopped'] and not episode['pitch_over']
        # the deceleration at every period's end is at most the limit; the tyre's lag can still
        # lift the rear for a millisecond or two after the pressure has been cut
        assert episode['rear_lift_time_s'] <= 0.003 and episode['mean_decel_mps2'] < limit
    # dry, flat, 25 km/h, 70 bar: about 4.3 m by hand (110 bar/s to 7.35 m/s^2, then held)
    assert 4.0 < bound.braking_distance_m[0] < 4.5
    for surface in ('dry', 'wet'):
        controllers = matrix_controllers(surface)
        chosen = [i for i, s in enumerate(scenarios) if s.surface == surface]
        pairs = [(scenarios[i], c) for i in chosen for c in controllers]
        runs = runner.run([s for s, _ in pairs], [c for _, c in pairs])
        kept_down = runs.kpis[:, K_REAR_LIFT_TIME_S] <= 0.003
        ratio = (
            runs.braking_distance_m.reshape(len(chosen), -1)
            / bound.braking_distance_m[chosen, None]
        )
        assert ratio.reshape(-1)[kept_down].min() >= 1.0 - 1e-9
    dry_off = runner.run([scenarios[0]], [matrix_controllers('dry', 0)[0]]).episode(0)
    assert dry_off['pitch_over']  # without ABS the rider goes over the bar


def test_simulate_reports_epsilon_next_to_abs_off(capsys):
    argv = ['--surface', 'dry', '--abs', 'off', '--road', 'flat', '--model', 'single_wheel']
    assert simulate.main([*argv, '--json']) == 0
    dry_off = json.loads(capsys.readouterr().out)
    assert dry_off['epsilon'] == pytest.approx(1.0, abs=1e-12)
    assert dry_off['distance_to_abs_off'] == 1.0
    assert dry_off['supply_bound_m'] == pytest.approx(dry_off['braking_distance_m'], rel=1e-12)
    assert simulate.main(['--surface', 'wet', '--model', 'single_wheel', '--json']) == 0
    wet = json.loads(capsys.readouterr().out)
    assert wet['epsilon'] > 1.0 and wet['abs_off_distance_m'] > wet['supply_bound_m']
    assert wet['epsilon'] == pytest.approx(wet['braking_distance_m'] / wet['supply_bound_m'])
