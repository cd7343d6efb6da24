"""The optional rear brake of the two-wheel model (issue 11), on the batch runner's cores.

The rear caliper follows its own lever (no ABS valves on the rear); its torque brakes the rear
wheel, whose tyre force (the same Magic Formula, on the rear load of the pitch balance) brakes
the bike. Without a rear lever (the default) the plant is the front-only model of before.
"""

import math

import numpy as np
import pytest
from builtin_interfaces.msg import Time
from rclpy.parameter import Parameter

from ebike_abs_controller.brake_supervisor import (
    CAUSE_LIFT_OFF,
    CAUSE_NONE,
    initial_supervisor_state,
    supervise,
)
from ebike_abs_controller.commands import COMMAND_APPLY, COMMAND_HOLD, COMMAND_RELEASE
from ebike_abs_controller.config import ConfigError
from ebike_abs_controller.controller import load_controller_settings
from ebike_abs_controller.reference_speed import (
    REFERENCE_STATE_DTYPE,
    update_reference,
)
from ebike_abs_controller.tyre import friction_coefficient
from ebike_abs_plant import bike_dynamics as bd
from ebike_abs_plant.plant_node import PlantEpisode, PlantModels, PlantNode
from ebike_abs_tuner import simulate
from ebike_abs_tuner.batch_runner import LOCK_SLIP, BatchRunner


@pytest.fixture(scope='module')
def runner() -> BatchRunner:
    return BatchRunner()


@pytest.fixture(scope='module')
def abs_off():
    return load_controller_settings().controller_params('none')


def flat(runner: BatchRunner, surface: str = 'dry', **changes):
    default = runner.model.simulation.default_scenario
    return default.with_changes(surface=surface, road_class='flat', model='two_wheel', **changes)


def on_ground(trace: dict[str, np.ndarray]) -> np.ndarray:
    return (trace['rear_lift_m'] == 0.0) & (trace['time_s'] > 0.0)


def test_without_a_rear_lever_the_rear_wheel_rolls_and_the_bike_brakes_on_the_front_alone(
    runner, abs_off
):
    # dry without ABS: the rear lifts and the bike pitches over, so both rear branches run
    bike = runner.model.bike
    stop = flat(runner, 'dry')
    assert stop.rear_lever_pressure_bar == 0.0  # the default: no rear brake
    result = runner.run([stop], [abs_off], record=True)
    assert result.pitch_over[0]
    trace = result.trace(0)
    assert np.all(trace['rear_brake_pressure_bar'] == 0.0)
    assert np.all(trace['rear_longitudinal_force_n'] == 0.0)
    assert np.all(trace['rear_relaxed_slip'] == 0.0)  # on the ground and in the air
    down = on_ground(trace)
    # eq. 2.3 with the front tyre alone, and the rear wheel rolling with the bike, exactly
    np.testing.assert_array_equal(
        trace['rear_wheel_speed_radps'][down],
        trace['speed_mps'][down] / bike.vehicle.rear_wheel_radius_m,
    )
    assert result.episode(0)['rear_locked_time_s'] == 0.0


def test_front_only_accelerations_are_the_front_tyre_force_over_the_mass(runner):
    # the plant step itself: with the rear lever at 0 the bike's acceleration is F_x / m exactly
    model = runner.model
    plant = runner.plant_inputs([flat(runner, 'wet')])
    state, outputs = plant.state, plant.outputs
    params = plant.bike_params[0]
    for _ in range(300):
        bd.advance_episode(
            0, state, outputs, 70.0, True, False, plant.surfaces, plant.roads,
            model.road_settings.spacing_m, params, model.simulation.control_period_s, 10,
        )  # fmt: skip
        assert outputs[0, bd.O_ACCELERATION] == outputs[0, bd.O_FX] / params[bd.P_MASS]
        assert outputs[0, bd.O_REAR_FX] == 0.0


def test_rear_brake_alone_decelerates_the_bike_by_the_rear_tyre_force(runner, abs_off):
    bike = runner.model.bike
    rear_bar = 12.0
    stop = flat(runner, 'dry', lever_pressure_bar=0.0, rear_lever_pressure_bar=rear_bar)
    result = runner.run([stop], [abs_off], record=True)
    episode, trace = result.episode(0), result.trace(0)
    assert episode['stopped'] and not episode['pitch_over'] and episode['rear_locked_time_s'] == 0
    settled = trace['time_s'] > 0.05
    rear_fx = trace['rear_longitudinal_force_n'][settled]
    # the rear wheel in equilibrium: its tyre torque balances the brake torque
    torque_nm = bike.rear_brake.torque_per_bar_nm * rear_bar
    radius_m = bike.vehicle.rear_wheel_radius_m
    assert np.median(-rear_fx) == pytest.approx(torque_nm / radius_m, rel=0.03)
    # the rear load of the pitch balance with that force: F_zr = m g d / (L - h mu_r)
    vehicle = bike.vehicle
    mass_kg = vehicle.total_mass_kg
    rear_distance_m = (1.0 - vehicle.front_weight_fraction) * vehicle.wheelbase_m
    mu_r = rear_fx / trace['rear_normal_force_n'][settled]
    expected_fz = (
        mass_kg
        * vehicle.gravity_mps2
        * rear_distance_m
        / (vehicle.wheelbase_m - vehicle.cog_height_m * mu_r)
    )
    np.testing.assert_allclose(trace['rear_normal_force_n'][settled], expected_fz, rtol=0.01)
    assert np.all(trace['rear_normal_force_n'][settled] < bike.static_rear_load_n)
    # the stop: the speed lost is the impulse of both tyre forces (the front rolls unbraked)
    period_s = runner.model.simulation.control_period_s
    impulse = np.sum(trace['rear_longitudinal_force_n'] + trace['longitudinal_force_n']) * period_s
    lost_mps = trace['speed_mps'][0] - trace['speed_mps'][-1]
    assert -impulse / mass_kg == pytest.approx(lost_mps, rel=0.01)
    decel_mps2 = np.median(-rear_fx) / mass_kg
    stop_m = (stop.initial_speed_mps**2 - stop.stop_speed_mps**2) / (2.0 * decel_mps2)
    assert episode['braking_distance_m'] == pytest.approx(stop_m, rel=0.03)


def test_rear_brake_alone_locks_the_rear_wheel_only_above_what_its_load_carries(runner, abs_off):
    # the lock-up torque mu_peak F_zr R with F_zr = m g d / (L + h mu_peak): ~23 bar on dry
    bike = runner.model.bike
    vehicle = bike.vehicle
    peak_slip, peak_mu = runner.model.tyres['dry'].peak()
    rear_distance_m = (1.0 - vehicle.front_weight_fraction) * vehicle.wheelbase_m
    weight_n = vehicle.total_mass_kg * vehicle.gravity_mps2
    peak_load_n = (
        weight_n * rear_distance_m / (vehicle.wheelbase_m + vehicle.cog_height_m * -peak_mu)
    )
    lock_bar = (
        -peak_mu * peak_load_n * vehicle.rear_wheel_radius_m / bike.rear_brake.torque_per_bar_nm
    )
    assert 15.0 < lock_bar < 35.0
    below = flat(runner, 'dry', lever_pressure_bar=0.0, rear_lever_pressure_bar=0.9 * lock_bar)
    above = below.with_changes(rear_lever_pressure_bar=1.1 * lock_bar)
    result = runner.run([below, above], [abs_off], record=True)
    assert result.trace(0)['rear_relaxed_slip'].min() > peak_slip  # the stable side throughout
    sliding = result.trace(1)['rear_relaxed_slip']
    assert sliding.min() < LOCK_SLIP
    # past the peak it slides on (it creeps near standstill: the tanh torque smoothing)
    assert np.median(sliding[200:]) < 3.0 * peak_slip


def test_strong_front_braking_unloads_the_rear_so_that_it_locks_at_low_pressure(runner, abs_off):
    # 35 bar on the front (about 5.6 m/s^2, below the 7.35 m/s^2 pitch limit) takes most of the
    # rear load (static 666 N): a rear lever far below the ~23 bar of the rear alone locks it
    rear_bar = 8.0
    rear_only = flat(runner, 'dry', lever_pressure_bar=0.0, rear_lever_pressure_bar=rear_bar)
    both = rear_only.with_changes(lever_pressure_bar=35.0)
    front_only = both.with_changes(rear_lever_pressure_bar=0.0)
    result = runner.run([rear_only, both, front_only], [abs_off], record=True)
    alone, combined, front = (result.episode(i) for i in range(3))
    assert alone['rear_locked_time_s'] == 0.0
    assert combined['rear_locked_time_s'] > 0.2 and not combined['pitch_over']
    # the locked rear still brakes (sliding friction on its small load): a shorter stop
    assert combined['braking_distance_m'] < front['braking_distance_m']
    trace = result.trace(1)
    late = trace['time_s'] > 0.4
    assert np.all(trace['rear_normal_force_n'][late] < 0.3 * runner.model.bike.static_rear_load_n)


def test_a_braked_lifted_rear_wheel_stops_within_milliseconds(runner, abs_off):
    # dry, 70 bar front without ABS: the rear lifts; braked at 5 bar it stops in J_r omega_r / T_r
    # (0.157 kg m^2 x 7.5 rad/s / 27 N m = 43 ms), unbraked it spins on
    braked = flat(runner, 'dry', rear_lever_pressure_bar=5.0)
    unbraked = braked.with_changes(rear_lever_pressure_bar=0.0)
    result = runner.run([braked, unbraked], [abs_off], record=True)
    radius_m = runner.model.bike.vehicle.rear_wheel_radius_m
    for i, spinning in ((0, False), (1, True)):
        trace = result.trace(i)
        lifted = np.flatnonzero(trace['rear_lift_m'] > 0.0)
        assert lifted.size > 100
        at_lift_radps = trace['rear_wheel_speed_radps'][lifted[0]]
        speed_radps = trace['rear_wheel_speed_radps'][lifted[0] + 50]  # 50 ms after the lift
        if spinning:
            assert at_lift_radps == pytest.approx(
                trace['speed_mps'][lifted[0]] / radius_m, rel=0.01
            )
            assert speed_radps > 0.98 * at_lift_radps
        else:
            assert speed_radps < 0.2 * at_lift_radps
            assert trace['rear_longitudinal_force_n'][lifted[0] :].max() == 0.0


def test_the_rear_lever_ramps_like_the_front_one(runner, abs_off):
    stop = flat(runner, 'wet', rear_lever_pressure_bar=10.0, rear_lever_rise_time_s=0.1)
    trace = runner.run([stop], [abs_off], record=True).trace(0)
    # the state at t_k carries the rear caliper pressure of the period before (the lever at t_k-1)
    expected = np.minimum(10.0 * np.maximum(trace['time_s'] - 0.001, 0.0) / 0.1, 10.0)
    np.testing.assert_allclose(trace['rear_brake_pressure_bar'][1:], expected[1:], atol=1e-9)


def test_the_rear_relaxed_slip_follows_the_rear_kinematic_slip(runner, abs_off):
    stop = flat(runner, 'dry', lever_pressure_bar=0.0, rear_lever_pressure_bar=40.0)
    result = runner.run([stop], [abs_off], record=True)
    trace = result.trace(0)
    assert trace['rear_relaxed_slip'].min() < LOCK_SLIP  # 40 bar alone locks it
    tyre = runner.model.tyres['dry'].as_array()
    mu = np.array([friction_coefficient(s, tyre) for s in trace['rear_relaxed_slip']])
    down = on_ground(trace)
    np.testing.assert_allclose(
        trace['rear_longitudinal_force_n'][down],
        mu[down] * trace['rear_normal_force_n'][down],
        rtol=1e-9,
        atol=1e-6,
    )


def test_the_rear_brake_needs_the_two_wheel_model(runner):
    default = runner.model.simulation.default_scenario
    with pytest.raises(ConfigError, match='rear_lever_pressure_bar 20.0: the rear brake needs'):
        default.with_changes(model='single_wheel', rear_lever_pressure_bar=20.0)
    with pytest.raises(ConfigError, match='rear_lever_pressure_bar'):
        default.with_changes(rear_lever_pressure_bar=-1.0)
    with pytest.raises(ConfigError, match='rear_lever_rise_time_s'):
        default.with_changes(rear_lever_rise_time_s=math.inf)


@pytest.mark.parametrize(
    'argv',
    [
        ['--rear-brake-bar', '-5'],
        ['--rear-brake-bar', 'nan'],
        ['--rear-brake-rise-s', '-0.1'],
        ['--model', 'single_wheel', '--rear-brake-bar', '20'],
    ],
)
def test_simulate_refuses_a_bad_rear_lever_in_one_line(argv, capsys):
    assert simulate.main(['--surface', 'dry', *argv]) == 2
    err = capsys.readouterr().err
    assert err.count('\n') == 1 and err.startswith('simulate: error:') and 'rear' in err


def test_the_plant_node_episode_steps_the_rear_brake_as_the_batch_runner(runner, abs_off):
    # one right-hand side: the node's episode and the batch runner give the same states
    models = PlantModels.load()
    scenario = flat(runner, 'dry', lever_pressure_bar=0.0, rear_lever_pressure_bar=40.0)
    episode = PlantEpisode(scenario, models, scenario.lever_pressure_bar)
    for _ in range(200):
        episode.advance(True, False)
    message = episode.message(Time())
    assert message.rear_brake_pressure_bar == 40.0 and message.lever_pressure_bar == 0.0
    assert message.rear_longitudinal_force_n < 0.0
    assert message.rear_relaxed_slip < LOCK_SLIP and message.rear_kinematic_slip < LOCK_SLIP
    trace = runner.run([scenario], [abs_off], record=True).trace(0)
    assert message.speed_mps == trace['speed_mps'][200]
    assert message.rear_wheel_speed_radps == trace['rear_wheel_speed_radps'][200]
    assert message.rear_longitudinal_force_n == trace['rear_longitudinal_force_n'][200]


def test_the_plant_node_declares_the_rear_lever(ros_context):
    plant = PlantNode(
        context=ros_context,
        parameter_overrides=[
            Parameter('autostart', value=False),
            Parameter('rear_lever_pressure_bar', value=25.0),
            Parameter('rear_lever_rise_time_s', value=0.2),
        ],
    )
    try:
        descriptor = plant.describe_parameter('rear_lever_pressure_bar')
        assert descriptor.floating_point_range[0].to_value == 300.0
        assert 'rear caliper' in descriptor.description
        assert plant.get_parameter('rear_lever_rise_time_s').value == 0.2
    finally:
        plant.destroy_node()
    with pytest.raises(ConfigError, match='rear_lever_pressure_bar'):
        PlantNode(
            context=ros_context,
            parameter_overrides=[Parameter('rear_lever_pressure_bar', value=-3.0)],
        )


# --- the bike controller with a rear brake ----------------------------------------------------


def reference_after(front_mps, front_accel_mps2, rear_ok, rear_mps, rear_accel_mps2):
    """The reference record after 20 samples of constant wheel estimates."""
    params = load_controller_settings().controller_params('cbm').bike.reference.record()[()]
    ref = np.zeros(1, dtype=REFERENCE_STATE_DTYPE)
    for k in range(20):
        update_reference(
            ref[0], k * 0.001, front_mps, front_accel_mps2, rear_ok, rear_mps, rear_accel_mps2,
            False, params,
        )  # fmt: skip
    return ref[0]


def test_the_reference_is_the_rear_wheel_unless_it_is_evidently_slower_than_the_front():
    # unbraked rear, braked front: the rear is the reference and the front's slip is measured
    ref = reference_after(6.3, -7.0, True, 7.0, -7.0)
    assert ref['speed_mps'] == 7.0 and ref['rear_used'] and not ref['front_faster']
    assert ref['slip'] == pytest.approx(-0.1) and ref['decel_mps2'] == pytest.approx(7.0)
    # within the margin (2 % + 0.1 m/s) the rear still is: estimate noise, not a rear brake
    assert reference_after(7.2, -5.0, True, 7.0, -6.0)['rear_used']
    # a rear wheel slipping under the rear brake: the faster front is the reference, with its
    # deceleration (the rear's is its slip growing)
    ref = reference_after(6.6, -4.0, True, 5.5, -30.0)
    assert ref['speed_mps'] == 6.6 and ref['front_faster'] and not ref['rear_used']
    assert ref['slip'] == 0.0 and ref['decel_mps2'] == pytest.approx(4.0)
    # not a front wheel spinning up after a release: its estimate overshoots the bike speed
    assert reference_after(7.5, 60.0, True, 7.0, -7.0)['rear_used']


def lift_off_commands(decel_mps2, rear_ok, rear_departed):
    params = load_controller_settings().controller_params('cbm').as_array()['supervisor'][()]
    state = initial_supervisor_state(1)
    return [
        supervise(
            state[0],
            k * 0.001,
            COMMAND_APPLY,
            rear_ok,
            0.0,
            -0.1,
            decel_mps2,
            -decel_mps2,
            params,
            rear_departed,
            np.inf,
            0,
            False,
            False,
        )  # fmt: skip
        for k in range(10)
    ][-1]


def test_a_departed_rear_wheel_keeps_the_deceleration_limit_of_the_lift_off_protection():
    # the limit 7.35 m/s^2: hold from lift_off_hold_fraction (0.833) of it, release from
    # lift_off_release_fraction (1.014; config/cbm.params.yaml)
    assert lift_off_commands(7.5, False, True) == (COMMAND_RELEASE, CAUSE_LIFT_OFF)
    assert lift_off_commands(6.5, False, True) == (COMMAND_HOLD, CAUSE_NONE)
    assert lift_off_commands(5.0, False, True) == (COMMAND_APPLY, CAUSE_NONE)
    # no rear sensor at all: the front-only controller as before (no rear, no protection)
    assert lift_off_commands(7.5, False, False) == (COMMAND_APPLY, CAUSE_NONE)


@pytest.mark.parametrize('surface', ['dry', 'wet'])
def test_the_bike_controller_with_a_rear_brake_locks_neither_the_front_nor_pitches_over(
    runner, abs_off, surface
):
    # 20 and 40 bar on the rear lock it as the front brake unloads it (the realistic hard case:
    # the rear reads far below the bike); ABS off goes over the bars
    bike = load_controller_settings().controller_params('cbm')
    front_only = flat(runner, surface)
    stops = [front_only.with_changes(rear_lever_pressure_bar=bar) for bar in (20.0, 40.0)]
    stops.append(stops[0].with_changes(rear_lever_rise_time_s=0.2))
    result = runner.run([*stops, front_only, stops[0]], [bike] * 4 + [abs_off])
    reference_m = result.episode(3)['braking_distance_m']  # ABS on without the rear brake
    assert result.pitch_over[4]
    for i in range(3):
        episode = result.episode(i)
        assert episode['stopped'] and not episode['pitch_over'], (i, episode)
        assert episode['max_rear_lift_m'] <= 0.05
        assert not episode['locked'] and episode['locked_time_s'] == 0.0
        assert episode['rear_locked_time_s'] > 0.3  # the rear did lock
        assert episode['braking_distance_m'] < reference_m  # the rear brake still helps
