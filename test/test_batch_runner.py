"""Batch runner: the same cores as the nodes, N episodes at once (no ROS)."""

import dataclasses
import math

import numpy as np
import pytest

from ebike_abs_controller.config import ConfigError
from ebike_abs_controller.controller import ROUND1_GAIN_TABLE, load_controller_settings
from ebike_abs_controller.gain_table import gain_table_path, load_gain_table
from ebike_abs_plant.wheel_speed_sensor import rear_sensor_seed
from ebike_abs_tuner.batch_runner import TRACE_CHANNELS, BatchRunner, PlantModel


@pytest.fixture(scope='module')
def runner() -> BatchRunner:
    # thesis comparison: the ideal sensor the round-1 gains were tuned with, single-wheel model
    return BatchRunner(PlantModel.thesis())


@pytest.fixture(scope='module')
def tone_runner() -> BatchRunner:
    return BatchRunner()  # the default: tone wheels with edge jitter on both wheels


def cbm(surface: str, k1: float, delay: float):
    # thesis mode: table 3.1 alone, as in round 1
    settings = load_controller_settings(
        mode='thesis', surface=surface, k1_mps2=k1, k3_mps2=k1, release_delay_s=delay
    )
    return settings.controller_params('cbm')


def test_batch_equals_loop_of_single_episodes(runner):
    default = runner.model.simulation.default_scenario
    scenarios = [
        default.with_changes(surface='wet'),
        default.with_changes(surface='snow', road_class='C', seed=3),
        default.with_changes(surface='dry', road_class='flat'),
        default.with_changes(surface='wet', lever_rise_time_s=0.2),
    ]
    controllers = [
        cbm('wet', 14.0, 0.02),
        cbm('snow', 30.0, 0.05),
        load_controller_settings(surface='dry').controller_params('none'),
        load_controller_settings(surface='wet').controller_params('oracle'),
    ]
    batch = runner.run(scenarios, controllers)
    for i, (scenario, controller) in enumerate(zip(scenarios, controllers, strict=True)):
        single = runner.run([scenario], [controller])
        np.testing.assert_allclose(single.kpis[0], batch.kpis[i], rtol=1e-12, atol=0.0)


def test_abs_off_wet_locks_and_thesis_gains_do_not_prevent_it(runner):
    wet = runner.model.simulation.default_scenario.with_changes(surface='wet')
    settings = load_controller_settings(surface='wet')
    off = runner.run([wet], [settings.controller_params('none')]).episode(0)
    thesis = runner.run([wet], [cbm('wet', 16.38, 0.001)]).episode(0)
    table = load_gain_table(gain_table_path(ROUND1_GAIN_TABLE))['wet']  # round 1's GA table
    tuned = runner.run([wet], [cbm('wet', table.k1_mps2, table.release_delay_s)]).episode(0)
    assert off['locked'] and off['min_slip'] < -0.9 and off['release_cycles'] == 0
    # a 1 ms release at 110 bar/s removes 0.11 bar: the thesis's wet gains cannot unlock the wheel
    assert thesis['locked'] and thesis['release_cycles'] > 0
    assert not tuned['locked']
    assert tuned['braking_distance_m'] < off['braking_distance_m']


def test_time_below_a_slip_counted_on_the_trace_matches_the_kpis(runner):
    # the acceptance tables count the recorded instants t_k, the KPIs the states after each
    # period: the two differ by at most the first and the last period below the threshold
    wet = runner.model.simulation.default_scenario.with_changes(surface='wet')
    controllers = [load_controller_settings(surface='wet').controller_params('none')]
    controllers.append(cbm('wet', 14.0, 0.02))
    result = runner.run([wet, wet], controllers, record=True)
    period = runner.model.simulation.control_period_s
    locked = result.sampled_time_below_slip_s(-0.9, period)
    near = result.sampled_time_below_slip_s(-0.5, period)
    episodes = [result.episode(i) for i in range(2)]
    assert locked[0] > 0.3  # ABS off locks
    np.testing.assert_allclose(locked, [e['locked_time_s'] for e in episodes], atol=2 * period)
    np.testing.assert_allclose(near, [e['near_lock_time_s'] for e in episodes], atol=2 * period)
    with pytest.raises(ValueError, match='record=True'):
        runner.run([wet], controllers[:1]).sampled_time_below_slip_s(-0.9, period)


def test_window_ends_episode_at_window_or_stop(runner):
    default = runner.model.simulation.default_scenario
    none = load_controller_settings(surface='wet').controller_params('none')
    ice = runner.run([default.with_changes(surface='ice')], [none], window_s=0.85).episode(0)
    dry = runner.run([default.with_changes(surface='dry')], [none], window_s=0.85).episode(0)
    assert ice['end_time_s'] == pytest.approx(0.85) and not ice['stopped']
    assert dry['stopped'] and dry['end_time_s'] < 0.85
    # thesis table 3.3: 3.94 m on dry, 5.49 m on ice within 0.85 s
    assert dry['braking_distance_m'] == pytest.approx(3.94, rel=0.02)
    assert ice['braking_distance_m'] == pytest.approx(5.49, rel=0.06)


def test_trace_is_consistent_with_kpis(runner):
    wet = runner.model.simulation.default_scenario.with_changes(surface='wet')
    result = runner.run([wet], [cbm('wet', 14.0, 0.02)], record=True)
    trace = result.trace(0)
    episode = result.episode(0)
    assert set(trace) == set(TRACE_CHANNELS)
    period = runner.model.simulation.control_period_s
    np.testing.assert_allclose(np.diff(trace['time_s']), period)
    releases = np.sum((trace['command'][1:] == 2) & (trace['command'][:-1] != 2))
    assert releases + (trace['command'][0] == 2) == episode['release_cycles']
    assert trace['caliper_pressure_bar'].max() <= trace['lever_pressure_bar'].max() + 1e-9
    assert trace['position_m'][-1] <= episode['braking_distance_m']
    assert np.nanmin(trace['relaxed_slip']) >= episode['min_slip'] - 1e-12


def test_kpis_are_the_same_with_and_without_traces(tone_runner):
    # without traces the plant skips its per-period outputs; the KPIs take F_x and the rear
    # lift from the state directly, bit for bit as the outputs (the recorded trace) hold them
    base = tone_runner.model.simulation.default_scenario
    scenarios = [
        base.with_changes(surface='dry', initial_speed_kmh=45.0, lever_pressure_bar=100.0),
        base.with_changes(surface='wet', road_class='B', seed=3, rear_lever_pressure_bar=40.0),
        base.with_changes(surface='wet', mu_jumps=((2.0, 'ice'),)),
    ]
    bike = load_controller_settings().controller_params('cbm')
    controllers = [dataclasses.replace(bike, kind='none'), bike, bike]
    recorded = tone_runner.run(scenarios, controllers, record=True)
    plain = tone_runner.run(scenarios, controllers)
    np.testing.assert_array_equal(plain.kpis, recorded.kpis)
    for i in range(len(scenarios)):
        trace, episode = recorded.trace(i), recorded.episode(i)
        assert np.nanmax(np.abs(trace['longitudinal_force_n'][1:])) == episode['peak_fx_n']
    pitched = recorded.episode(0)  # 45 km/h, 100 bar, no ABS: pitches over, the rear highest
    assert pitched['pitch_over'] and pitched['max_rear_lift_m'] > 0.05
    wheelbase = tone_runner.model.bike.vehicle.wheelbase_m
    lift = wheelbase * math.sin(math.radians(pitched['max_pitch_deg']))
    assert pitched['max_rear_lift_m'] == pytest.approx(lift, rel=1e-12)
    assert pitched['max_rear_lift_m'] >= np.nanmax(recorded.trace(0)['rear_lift_m'])


def test_cut_short_is_extrapolated_and_flagged(runner):
    ice = runner.model.simulation.default_scenario.with_changes(surface='ice')
    none = load_controller_settings(surface='ice').controller_params('none')
    full = runner.run([ice], [none]).episode(0)
    cut = runner.run([ice], [none], lock_abort_s=0.2).episode(0)
    assert cut['cut_short'] and not full['cut_short']
    assert cut['end_time_s'] < 1.0 < full['end_time_s']
    assert cut['braking_distance_m'] == pytest.approx(full['braking_distance_m'], rel=0.5)


def test_each_episode_is_cut_at_its_own_distance_cap(runner):
    base = runner.model.simulation.default_scenario
    wet, ice = base.with_changes(surface='wet'), base.with_changes(surface='ice')
    none = load_controller_settings(surface='ice').controller_params('none')
    full = runner.run([wet, ice], [none])
    # one cap per episode: the wet stop's own (half its ABS-off distance) cuts it, the ice
    # stop's (twice its own) leaves it alone; one cap for both would cut both or neither
    wet_m, ice_m = full.braking_distance_m
    capped = runner.run([wet, ice], [none], distance_cap_m=[0.5 * wet_m, 2.0 * ice_m])
    assert capped.episode(0)['cut_short'] and not capped.episode(1)['cut_short']
    assert capped.episode(1)['braking_distance_m'] == full.episode(1)['braking_distance_m']
    with pytest.raises(ValueError, match='one per episode'):
        runner.run([wet, ice], [none], distance_cap_m=[1.0, 2.0, 3.0])


def test_bad_input_is_refused(runner):
    wet = runner.model.simulation.default_scenario.with_changes(surface='wet')
    none = load_controller_settings(surface='wet').controller_params('none')
    with pytest.raises(ValueError, match='do not pair'):
        runner.run([wet, wet], [none, none, none])
    with pytest.raises(ValueError, match='window_s'):
        runner.run([wet], [none], window_s=math.nan)
    with pytest.raises(ConfigError, match='mud'):
        wet.with_changes(surface='mud')
    with pytest.raises(ValueError, match='record=True'):
        runner.run([wet], [none]).trace(0)


def test_plant_step_refinement_barely_changes_a_closed_loop_stop(runner):
    snow = runner.model.simulation.default_scenario.with_changes(surface='snow')
    controller = dataclasses.replace(cbm('snow', 30.0, 0.05))
    coarse = runner.run([snow], [controller]).braking_distance_m[0]
    fine = runner.run([snow], [controller], substeps_scale=2).braking_distance_m[0]
    assert abs(fine - coarse) / fine < 0.01


def test_a_model_with_a_substeps_factor_is_the_finer_step_everywhere(runner):
    # the supply bound and bench/ take the model, not the run's substeps_scale
    finer = runner.model.with_substeps_factor(2)
    for surface, steps in runner.model.simulation.substeps_per_period.items():
        assert finer.simulation.substeps(surface) == 2 * steps
    snow = runner.model.simulation.default_scenario.with_changes(surface='snow')
    controller = cbm('snow', 30.0, 0.05)
    scaled = runner.run([snow], [controller], substeps_scale=2).kpis
    np.testing.assert_array_equal(BatchRunner(finer).run([snow], [controller]).kpis, scaled)
    for bad in (0, 1.5):
        with pytest.raises(ValueError, match=f'got {bad}'):
            runner.model.with_substeps_factor(bad)


def test_rear_sensor_measures_the_rear_wheel(tone_runner):
    assert tone_runner.model.sensor.mode == 'tone_wheel' and tone_runner.model.sensor.edge_jitter_s
    # snow: the two-wheel model's rear wheel stays on the ground and rolls with the bike
    snow = tone_runner.model.simulation.default_scenario.with_changes(surface='snow')
    assert snow.model == 'two_wheel'
    none = load_controller_settings(surface='snow').controller_params('none')
    result = tone_runner.run([snow, snow.with_changes(rear_sensor=False)], [none], record=True)
    with_rear, without_rear = result.trace(0), result.trace(1)
    radius = tone_runner.model.bike.vehicle.rear_wheel_radius_m
    np.testing.assert_allclose(
        with_rear['rear_wheel_speed_radps'], with_rear['speed_mps'] / radius, rtol=1e-12
    )
    # a tone wheel measures the mean speed over the last tooth period (48 teeth), read up to one
    # period later: on a slowing wheel it lies between the true speed now and 1.5 tooth periods
    # ago, up to the 5 us edge jitter (< 0.5 % of a tooth period here)
    time_s, truth = with_rear['time_s'], with_rear['rear_wheel_speed_radps']
    measured = with_rear['measured_rear_wheel_speed_radps']
    settled = time_s > 0.03
    tooth_period_s = 2.0 * math.pi / 48 / truth
    earlier = np.interp(time_s - 1.5 * tooth_period_s, time_s, truth)
    assert np.all(measured[settled] >= truth[settled] * 0.995)
    assert np.all(measured[settled] <= earlier[settled] * 1.005)
    assert np.abs(measured[settled] / truth[settled] - 1.0).mean() < 0.03
    assert np.all(np.isnan(without_rear['measured_rear_wheel_speed_radps']))
    # the rear sensor does not change the plant: ABS off, same stop with and without it
    np.testing.assert_array_equal(result.kpis[0], result.kpis[1])
    np.testing.assert_array_equal(
        with_rear['measured_wheel_speed_radps'], without_rear['measured_wheel_speed_radps']
    )


def test_rear_sensor_seed_is_derived_and_deterministic():
    seeds = [rear_sensor_seed(seed) for seed in range(100)]
    assert seeds == [rear_sensor_seed(seed) for seed in range(100)]
    assert len(set(seeds)) == 100 and not set(seeds) & set(range(100))
    assert all(0 <= seed < 2**31 for seed in seeds)


def test_mu_jump_changes_the_tyre_under_the_front_contact(runner):
    default = runner.model.simulation.default_scenario.with_changes(road_class='flat')
    wet = default.with_changes(surface='wet')
    wet_ice = wet.with_changes(mu_jumps=((2.0, 'ice'),))
    ice_wet = default.with_changes(surface='ice', mu_jumps=((2.0, 'wet'),))
    none = load_controller_settings(surface='wet').controller_params('none')
    result = runner.run([wet, wet_ice, ice_wet], [none], record=True)
    plain, down, up = (result.trace(i) for i in range(3))
    # the peak friction under the front tyre steps at 2 m (table 2.2: wet 0.82, ice 0.1)
    for trace, before, after in ((down, 0.82, 0.1), (up, 0.1, 0.82)):
        on_first = trace['position_m'] < 2.0
        assert on_first.any() and (~on_first).any()
        assert trace['peak_friction'][on_first] == pytest.approx(before, abs=1e-6)
        assert trace['peak_friction'][~on_first] == pytest.approx(after, abs=1e-6)
    # before the jump the wet->ice run is the wet run, bit for bit (same substeps)
    before = int(np.sum(down['position_m'] < 2.0))
    np.testing.assert_array_equal(down['speed_mps'][:before], plain['speed_mps'][:before])
    # after it the force collapses to ice's (a locked wheel: |Fx| <= 0.1 Fz) and the stop is longer
    late = down['position_m'] > 2.2
    assert np.all(np.abs(down['longitudinal_force_n'][late]) <= 0.1 * down['normal_force_n'][late])
    assert result.braking_distance_m[1] > 2.0 * result.braking_distance_m[0]
    # ice -> wet: slow on the ice, then the wet road's grip
    decel = -np.gradient(up['speed_mps'], up['time_s'])
    assert decel[up['position_m'] < 1.9].max() < 1.0 < decel[up['position_m'] > 2.3].mean()


def test_two_wheel_dry_stop_without_abs_pitches_over(tone_runner):
    default = tone_runner.model.simulation.default_scenario.with_changes(road_class='flat')
    dry = default.with_changes(surface='dry')
    none = load_controller_settings(surface='dry').controller_params('none')
    result = tone_runner.run([dry, dry.with_changes(model='single_wheel')], [none], record=True)
    two, single = result.episode(0), result.episode(1)
    assert two['pitch_over'] and result.pitch_over.tolist() == [True, False]
    assert two['max_pitch_deg'] == pytest.approx(36.87, abs=0.2)
    assert two['max_rear_lift_m'] > 0.7 and two['rear_lift_time_s'] > 0.3
    # the stop speed is reached in the air; the rider goes over the bars after it
    assert two['stopped'] and two['end_time_s'] > two['stop_time_s']
    assert single['max_pitch_deg'] == 0.0 and single['rear_lift_time_s'] == 0.0
    assert single['braking_distance_m'] == pytest.approx(3.94, rel=0.02)  # round 1 / thesis
    trace = result.trace(0)
    lifted = trace['pitch_angle_rad'] > 0.0
    assert np.all(trace['rear_normal_force_n'][lifted] == 0.0)
    # a lifted, unbraked rear wheel only spins down by its bearing drag (0.3 rad/s^2)
    rear = trace['rear_wheel_speed_radps'][lifted]
    lift_time_s = trace['time_s'][lifted]
    assert np.all(np.diff(rear) <= 0.0)
    spin_down = (rear[0] - rear[-1]) / (lift_time_s[-1] - lift_time_s[0])
    assert 0.1 < spin_down < 1.0
    radius = tone_runner.model.bike.vehicle.rear_wheel_radius_m
    assert rear[-1] > 2.0 * trace['speed_mps'][lifted][-1] / radius
    # so the rear sensor keeps measuring it
    measured = trace['measured_rear_wheel_speed_radps'][lifted]
    assert np.all(np.abs(measured[20:] / rear[20:] - 1.0) < 0.02)
