"""Tests of the CBM boundaries and state machine (thesis section 3.1.1, table 3.1, table 3.4)."""

import dataclasses
import math

import numpy as np
import pytest
import yaml

from ebike_abs_controller.acceleration_estimator import EstimatorParams
from ebike_abs_controller.baselines import BaselineParams
from ebike_abs_controller.cbm import (
    B_PHASE,
    B_REFERENCE_SPEED_MPS,
    B_REFERENCE_TIME_S,
    B_RELEASE_COUNT,
    CbmParams,
    cbm_update,
    initial_cbm_state,
)
from ebike_abs_controller.commands import (
    COMMAND_APPLY,
    COMMAND_HOLD,
    COMMAND_RELEASE,
    PHASE_APPLY,
    PHASE_HOLD,
    PHASE_PASSIVE,
    PHASE_RELEASE,
)
from ebike_abs_controller.config import ConfigError
from ebike_abs_controller.controller import (
    CONTROLLER_PARAMS_DTYPE,
    KIND_CBM,
    Controller,
    ControllerParams,
    ControllerSettings,
    controller_step,
    initial_controller_state,
    load_controller_settings,
    load_ros_parameters,
)
from ebike_abs_controller.gain_table import (
    SurfaceGains,
    gain_table_path,
    gains_for_surface,
    load_gain_table,
    save_gain_table,
)
from ebike_abs_controller.jit import njit
from ebike_abs_controller.wheel_sample import WHEEL_SAMPLE_DTYPE, empty_samples, wheel_sample

PERIOD_S = 1e-3
RADIUS_M = 0.3517
WINDOW = 5
LAG = (WINDOW - 1) // 2  # estimator group delay in samples
K1 = K3 = 16.38  # thesis table 3.4, wet
REFERENCE_DECEL_MPS2 = 12.0


def cbm_params(**overrides):
    values = dict(
        k1_mps2=K1,
        k2_per_s=2.5,
        k3_mps2=K3,
        k5_mps2=5.0,
        release_delay_s=0.2,
        hold_time_s=0.0,
        min_active_speed_mps=1.0,
        reference_decel_mps2=REFERENCE_DECEL_MPS2,
        evaluation_period_s=0.0,
        wheel_radius_m=RADIUS_M,
    )
    values.update(overrides)
    return CbmParams(**values)


def controller(**overrides):
    return Controller(
        ControllerParams(
            'cbm',
            EstimatorParams(WINDOW),
            cbm_params(**overrides),
            BaselineParams(-0.1, -0.12, 0.01),
        )
    )


def rim_trace(duration_s, speed_mps, accel_mps2, jerks):
    """Wheel speed omega(t) [rad/s] every ms with piecewise-constant rim jerk.

    ``jerks`` is a list of (start_s, jerk_mps3); omega R and its derivative are continuous.
    """
    times = np.arange(int(round(duration_s / PERIOD_S)) + 1) * PERIOD_S
    starts = [start for start, _ in jerks] + [math.inf]
    speed, accel, t0, piece = speed_mps, accel_mps2, 0.0, 0
    omega = np.zeros(times.size)
    for k, t in enumerate(times):
        while t >= starts[piece + 1]:
            dt = starts[piece + 1] - t0
            jerk = jerks[piece][1]
            speed += accel * dt + 0.5 * jerk * dt * dt
            accel += jerk * dt
            t0 = starts[piece + 1]
            piece += 1
        dt = t - t0
        omega[k] = (speed + accel * dt + 0.5 * jerks[piece][1] * dt * dt) / RADIUS_M
    return times, omega


def reference_estimates(times, omega):
    """Independent least-squares parabola over the last WINDOW samples (numpy.polyfit)."""
    hat, dot, ddot = (np.full(times.size, np.nan) for _ in range(3))
    for k in range(WINDOW - 1, times.size):
        t = times[k - WINDOW + 1 : k + 1]
        c2, c1, c0 = np.polyfit(t - t.mean(), omega[k - WINDOW + 1 : k + 1], 2)
        hat[k], dot[k], ddot[k] = c0, c1, 2.0 * c2
    return hat, dot, ddot


def run(ctrl, times, omega):
    commands, phases = [], []
    for t, w in zip(times, omega, strict=True):
        commands.append(ctrl.step(t, wheel_sample(w)))
        phases.append(ctrl.phase)
    return np.array(commands), np.array(phases)


def first(condition, start=0):
    """Index of the first True of ``condition`` at or after ``start``."""
    indices = np.flatnonzero(condition[start:])
    assert indices.size, 'condition never holds'
    return start + int(indices[0])


# --- P boundaries on synthetic wheel-speed traces -------------------------------------------


def test_p1_releases_when_the_wheel_deceleration_exceeds_k1():
    # rim deceleration grows by 1 m/s^2 per ms: -omega_dot R = 1000 t
    times, omega = rim_trace(0.03, 6.9, 0.0, [(0.0, -1000.0)])
    commands, phases = run(controller(p_boundary='P1', r_boundaries=['R2']), times, omega)
    # the estimate at t_k describes t_k - 2 ms: 1000 (t_k - 0.002) > 16.38 first at t_k = 19 ms
    assert first(commands == COMMAND_RELEASE) == 19
    assert np.all(commands[:19] == COMMAND_APPLY)
    assert phases[0] == PHASE_APPLY and phases[19] == PHASE_RELEASE


def test_p1_does_not_release_below_k1():
    times, omega = rim_trace(0.3, 6.9, -15.0, [(0.0, 0.0)])  # 15 m/s^2 < k1
    commands, _ = run(controller(p_boundary='P1'), times, omega)
    assert np.all(commands == COMMAND_APPLY)


def test_p2_releases_on_the_relative_deceleration():
    # -omega_dot / omega = 10 / (omega R): exceeds k2 = 2.5 /s once omega R < 4 m/s, at
    # 6.0025 - 10 (t - 0.002) < 4, i.e. from t = 203 ms; P1 (k1 = 16.38) never holds here
    times, omega = rim_trace(0.3, 6.0025, -10.0, [(0.0, 0.0)])
    commands, _ = run(controller(p_boundary='P2', r_boundaries=['R2']), times, omega)
    assert first(commands == COMMAND_RELEASE) == 203
    commands_p1, _ = run(controller(p_boundary='P1'), times, omega)
    assert np.all(commands_p1 == COMMAND_APPLY)


def test_p3_needs_both_p1_and_p2():
    times, omega = rim_trace(0.3, 6.0025, -10.0, [(0.0, 0.0)])
    # P2 holds from 203 ms, but P1 (10 m/s^2 > k1) never: P3 never releases
    commands, _ = run(controller(p_boundary='P3'), times, omega)
    assert np.all(commands == COMMAND_APPLY)
    # with k1 below 10 m/s^2 both hold from 203 ms on
    commands, _ = run(controller(p_boundary='P3', k1_mps2=8.0, r_boundaries=['R2']), times, omega)
    assert first(commands == COMMAND_RELEASE) == 203
    # a high deceleration (P1 at once) waits for P2: 20 / (omega R) > k2 = 4 /s once
    # omega R = 6.905 - 20 (t - 0.002) < 5 m/s, i.e. from t = 97.25 ms: sample 98
    times, omega = rim_trace(0.2, 6.905, -20.0, [(0.0, 0.0)])
    commands, _ = run(controller(p_boundary='P3', k2_per_s=4.0, r_boundaries=['R2']), times, omega)
    assert first(commands == COMMAND_RELEASE) == 98


# --- R boundaries and the default state machine --------------------------------------------


def test_r2_reapplies_exactly_after_the_fixed_delay():
    # constant 25 m/s^2 deceleration: P1 holds from the second sample on, R3 never
    times, omega = rim_trace(0.12, 6.9, -25.0, [(0.0, 0.0)])
    ctrl = controller(release_delay_s=0.027)  # thesis default: P1 + (R2 or R3), snow delay
    commands, _ = run(ctrl, times, omega)
    releases = np.flatnonzero(np.diff((commands == COMMAND_RELEASE).astype(int)) == 1) + 1
    reapplies = np.flatnonzero(np.diff((commands == COMMAND_RELEASE).astype(int)) == -1) + 1
    # release at sample 1 (1 ms), APPLY at 28 ms = 1 ms + 27 ms, release again at 29 ms, ...
    np.testing.assert_array_equal(releases[:4], [1, 29, 57, 85])
    np.testing.assert_array_equal(reapplies[:4], [28, 56, 84, 112])
    assert ctrl.release_count == releases.size


@pytest.mark.parametrize(('delay_s', 'samples'), [(0.001, 1), (0.0275, 28), (0.056, 56)])
def test_r2_delay_is_exact_to_one_sample(delay_s, samples):
    state = initial_cbm_state(1)
    params = cbm_params(release_delay_s=delay_s, r_boundaries=['R2']).as_array()
    commands = [cbm_update(0, state, k * PERIOD_S, 19.0, -60.0, 0.0, params) for k in range(80)]
    # first call: PASSIVE -> APPLY; second: release; then exactly `samples` samples of RELEASE
    assert commands[:2] == [COMMAND_APPLY, COMMAND_RELEASE]
    assert commands[1 : 1 + samples] == [COMMAND_RELEASE] * samples
    assert commands[1 + samples] == COMMAND_APPLY


def test_r3_reapplies_when_the_wheel_acceleration_exceeds_k3():
    # deceleration grows (P1 at 19 ms); from 25.3 ms the wheel spins up at +2000 m/s^3
    times, omega = rim_trace(0.08, 6.9, 0.0, [(0.0, -1000.0), (0.0253, 2000.0)])
    _, dot, _ = reference_estimates(times, omega)
    commands, _ = run(controller(), times, omega)  # P1 + (R2 or R3), R2 delay 0.2 s
    release = first(commands == COMMAND_RELEASE)
    assert release == 19
    expected = first(dot * RADIUS_M > K3, release + 1)
    assert first(commands == COMMAND_APPLY, release) == expected
    assert np.all(commands[release:expected] == COMMAND_RELEASE)


def test_r1_reapplies_when_p_no_longer_holds():
    times, omega = rim_trace(0.08, 6.9, 0.0, [(0.0, -1000.0), (0.0253, 2000.0)])
    _, dot, _ = reference_estimates(times, omega)
    commands, _ = run(controller(r_boundaries=['R1']), times, omega)
    release = first(commands == COMMAND_RELEASE)
    expected = first(-dot * RADIUS_M <= K1, release + 1)
    assert first(commands == COMMAND_APPLY, release) == expected
    # R1 comes before R3 on this trace
    assert expected < first(dot * RADIUS_M > K3, release + 1)


def r4_trace():
    # decelerating harder and harder (omega_ddot < 0) -> release at 19 ms; recovery with
    # growing acceleration (omega_ddot > 0) from 25.3 ms; the acceleration peaks at 45.3 ms
    return rim_trace(0.1, 6.9, 0.0, [(0.0, -1000.0), (0.0253, 3000.0), (0.0453, -3000.0)])


def test_r4_needs_the_recovery_to_pass_its_peak_acceleration():
    times, omega = r4_trace()
    _, _, ddot = reference_estimates(times, omega)
    commands, _ = run(controller(r_boundaries=['R4']), times, omega)
    release = first(commands == COMMAND_RELEASE)
    assert ddot[release] < 0.0  # a literal R4 would end the release at once
    armed = first(ddot > 0.0, release + 1)
    expected = first(ddot < 0.0, armed + 1)
    assert first(commands == COMMAND_APPLY, release) == expected


def test_r5_also_needs_the_acceleration_below_k5():
    times, omega = r4_trace()
    _, dot, ddot = reference_estimates(times, omega)
    k5 = 10.0
    commands, _ = run(controller(r_boundaries=['R5'], k5_mps2=k5), times, omega)
    release = first(commands == COMMAND_RELEASE)
    armed = first(ddot > 0.0, release + 1)
    expected = first((ddot < 0.0) & (dot * RADIUS_M < k5), armed + 1)
    r4_time = first(ddot < 0.0, armed + 1)
    assert expected > r4_time  # k5 makes it wait beyond R4
    assert first(commands == COMMAND_APPLY, release) == expected


def test_r_boundaries_combine_with_or():
    times, omega = rim_trace(0.08, 6.9, 0.0, [(0.0, -1000.0), (0.0253, 2000.0)])
    _, dot, _ = reference_estimates(times, omega)
    release = 19
    r3 = first(dot * RADIUS_M > K3, release + 1)
    # a short R2 delay ends the release before R3 does
    commands, _ = run(controller(release_delay_s=0.005), times, omega)
    assert first(commands == COMMAND_APPLY, release) == release + 5 < r3
    commands, _ = run(controller(release_delay_s=0.2), times, omega)
    assert first(commands == COMMAND_APPLY, release) == r3


# --- phases, HOLD, passive, evaluation rate -----------------------------------------------


def test_hold_phase_after_a_release_and_p_in_hold():
    state = initial_cbm_state(1)
    params = cbm_params(release_delay_s=0.003, hold_time_s=0.004, r_boundaries=['R2']).as_array()
    decel = [0.0, 30.0] + [0.0] * 10 + [30.0] * 2
    commands, phases = [], []
    for k, d in enumerate(decel):
        commands.append(cbm_update(0, state, k * PERIOD_S, 19.0, -d / RADIUS_M, 0.0, params))
        phases.append(int(state[0, B_PHASE]))
    r, h, a = COMMAND_RELEASE, COMMAND_HOLD, COMMAND_APPLY
    # APPLY, release at 1 ms for 3 ms, HOLD for 4 ms, APPLY; P in HOLD releases again
    assert commands[:12] == [a, r, r, r, h, h, h, h, a, a, a, a]
    assert phases[4] == PHASE_HOLD
    assert commands[12:14] == [r, r]
    assert state[0, B_RELEASE_COUNT] == 2
    state2 = initial_cbm_state(1)
    for k in range(8):  # decelerating throughout: HOLD -> RELEASE at once
        cbm_update(0, state2, k * PERIOD_S, 19.0, -30.0 / RADIUS_M, 0.0, params)
    assert state2[0, B_PHASE] == PHASE_RELEASE and state2[0, B_RELEASE_COUNT] == 2


def test_passive_below_the_minimum_active_speed():
    times, omega = rim_trace(0.1, 0.9, -40.0, [(0.0, 0.0)])  # slower than 1 m/s, braking hard
    ctrl = controller()
    commands, phases = run(ctrl, times[:20], omega[:20])
    assert np.all(commands == COMMAND_APPLY) and np.all(phases == PHASE_PASSIVE)
    # a release in progress ends when the reference speed falls below the minimum speed: the
    # wheel stops at once, v_ref = 19 R - 12 m/s^2 (t - 1 ms) drops below 1 m/s after 473.5 ms
    state = initial_cbm_state(1)
    params = cbm_params(r_boundaries=['R3']).as_array()
    cbm_update(0, state, 0.0, 19.0, -100.0, 0.0, params)
    assert cbm_update(0, state, 0.001, 19.0, -100.0, 0.0, params) == COMMAND_RELEASE
    commands = [cbm_update(0, state, k * PERIOD_S, 0.0, 0.0, 0.0, params) for k in range(2, 600)]
    passive_from = (19.0 * RADIUS_M - 1.0) / REFERENCE_DECEL_MPS2 + 0.001  # 0.4735 s
    k_passive = 2 + commands.index(COMMAND_APPLY)
    assert k_passive == math.ceil(passive_from / PERIOD_S)
    assert state[0, B_PHASE] == PHASE_PASSIVE


def test_reference_speed_follows_the_wheel_and_falls_at_most_at_the_bound():
    state = initial_cbm_state(1)
    params = cbm_params(evaluation_period_s=0.01).as_array()
    speed_mps = 5.0
    # first sample: v_ref = omega_hat R
    cbm_update(0, state, 0.0, speed_mps / RADIUS_M, 0.0, 0.0, params)
    assert state[0, B_REFERENCE_SPEED_MPS] == pytest.approx(speed_mps, rel=1e-12)
    # the wheel stops: v_ref falls at 12 m/s^2, updated at every sample (not only evaluations)
    for k in range(1, 101):
        cbm_update(0, state, k * PERIOD_S, 0.0, 0.0, 0.0, params)
        assert state[0, B_REFERENCE_TIME_S] == k * PERIOD_S
        expected = speed_mps - REFERENCE_DECEL_MPS2 * k * PERIOD_S
        assert state[0, B_REFERENCE_SPEED_MPS] == pytest.approx(expected, rel=1e-12)
    # the wheel spins up again above the ramp: v_ref follows it at once
    cbm_update(0, state, 0.101, 4.5 / RADIUS_M, 0.0, 0.0, params)
    assert state[0, B_REFERENCE_SPEED_MPS] == pytest.approx(4.5, rel=1e-12)


def test_a_wheel_locking_at_20_kmh_keeps_the_cbm_active_and_released():
    # 20 km/h; from 20 ms the wheel locks: omega R falls linearly to 0 within 50 ms, then stays
    speed_mps = 20.0 / 3.6
    times = np.arange(601) * PERIOD_S
    omega = np.maximum(speed_mps * (1.0 - np.maximum(times - 0.02, 0.0) / 0.05), 0.0) / RADIUS_M
    ctrl = controller(release_delay_s=0.2)  # ice-like: P1 with R2 (0.2 s) or R3
    commands, phases, references = [], [], []
    for t, w in zip(times, omega, strict=True):
        commands.append(ctrl.step(t, wheel_sample(w)))
        phases.append(ctrl.phase)
        references.append(ctrl.reference_speed_mps)
    commands, phases, references = np.array(commands), np.array(phases), np.array(references)
    # P1 releases within a few ms of the lock start (111 m/s^2 > k1)
    release = first(commands == COMMAND_RELEASE)
    assert 0.02 < times[release] < 0.03
    # the wheel's own speed is below the minimum from 62 ms on: the CBM stays active and keeps
    # the pressure released (R2 ends the release after 0.2 s, R3 never holds on a locked wheel)
    slow = first(omega * RADIUS_M < 1.0)
    assert times[slow] == pytest.approx(0.062)
    assert np.all(phases[release : release + 200] == PHASE_RELEASE)
    assert phases[release + 200] == PHASE_APPLY and release + 200 > slow + 100
    # v_ref: the wheel speed until the lock starts, then a ramp falling at exactly 12 m/s^2
    np.testing.assert_allclose(references[:20], speed_mps, rtol=1e-9)
    passive = first(phases == PHASE_PASSIVE)
    np.testing.assert_allclose(
        np.diff(references[release:passive]), -REFERENCE_DECEL_MPS2 * PERIOD_S, rtol=1e-9
    )
    # passive once v_ref < 1 m/s: about 0.38 s after the lock started, not when the wheel stopped
    assert references[passive] < 1.0 <= references[passive - 1]
    lock_to_passive_s = (speed_mps - 1.0) / REFERENCE_DECEL_MPS2
    assert times[passive] == pytest.approx(0.02 + lock_to_passive_s, abs=0.005)
    assert np.all(commands[passive:] == COMMAND_APPLY)


def test_a_bike_slowing_at_5_mps2_goes_passive_below_the_minimum_speed():
    # a genuine stop: the wheel rolls with the bike, 5 m/s^2 < a_ref, so v_ref = omega_hat R and
    # the CBM goes passive when the (2 ms late) estimate crosses 1 m/s: 3.0025 - 5 (t - 2 ms) < 1
    times, omega = rim_trace(0.55, 3.0025, -5.0, [(0.0, 0.0)])
    ctrl = controller()
    phases, references, speeds = [], [], []
    for t, w in zip(times, omega, strict=True):
        assert ctrl.step(t, wheel_sample(w)) == COMMAND_APPLY  # 5 m/s^2 < k1: never a release
        phases.append(ctrl.phase)
        references.append(ctrl.reference_speed_mps)
        speeds.append(ctrl.omega_hat_radps * RADIUS_M)
    np.testing.assert_allclose(references, speeds, rtol=1e-12)
    phases = np.array(phases)
    passive = first(phases == PHASE_PASSIVE)
    assert passive == 403  # t = 403 ms > 402.5 ms
    assert np.all(phases[1:passive] == PHASE_APPLY) and np.all(phases[passive:] == PHASE_PASSIVE)
    assert ctrl.release_count == 0


def test_evaluation_period_holds_the_command_between_evaluations():
    state = initial_cbm_state(1)
    params = cbm_params(
        evaluation_period_s=0.005, release_delay_s=0.012, r_boundaries=['R2']
    ).as_array()
    commands = [cbm_update(0, state, k * PERIOD_S, 19.0, -60.0, 0.0, params) for k in range(26)]
    r, a = COMMAND_RELEASE, COMMAND_APPLY
    # evaluated at 0 (-> APPLY), 5 (release), 10, 15 (< 12 ms), 20 (>= 12 ms: APPLY), 25 (release)
    assert commands == [a] * 5 + [r] * 15 + [a] * 5 + [r]


def test_cbm_params_validation_names_the_bad_value():
    with pytest.raises(ConfigError, match="'P4'"):
        cbm_params(p_boundary='P4')
    with pytest.raises(ConfigError, match='R6'):
        cbm_params(r_boundaries=['R2', 'R6'])
    with pytest.raises(ConfigError, match='non-empty'):
        cbm_params(r_boundaries=[])
    with pytest.raises(ConfigError, match='distinct'):
        cbm_params(r_boundaries=['R2', 'R2'])
    with pytest.raises(ConfigError, match='list of names'):
        cbm_params(r_boundaries='R2')
    with pytest.raises(ConfigError, match='k1_mps2: 0.0 must be greater than 0'):
        cbm_params(k1_mps2=0.0)
    with pytest.raises(ConfigError, match='release_delay_s: -0.001'):
        cbm_params(release_delay_s=-0.001)
    with pytest.raises(ConfigError, match='finite'):
        cbm_params(k3_mps2=math.inf)
    with pytest.raises(ConfigError, match='reference_decel_mps2: 0.0 must be greater than 0'):
        cbm_params(reference_decel_mps2=0.0)
    assert cbm_params(r_boundaries=['R5', 'R1']).r_mask == 0b10001


# --- controller dispatch, settings and gain table -----------------------------------------


@njit
def batch_loop(times, front, rear, params, state, commands):
    """The batch runner's pattern: one jitted loop over N episodes calling controller_step."""
    for k in range(times.size):
        for i in range(front.shape[0]):
            commands[i, k] = controller_step(
                i, state, times[k], front[i, k], rear[i], np.nan, params
            )


def test_jitted_batch_loop_matches_the_single_episode_class():
    times = np.arange(120) * PERIOD_S
    decels = np.random.default_rng(1).uniform(5.0, 40.0, 50)
    omega = np.array([rim_trace(0.119, 6.9, -a, [(0.0, 0.0)])[1] for a in decels])
    params = controller(release_delay_s=0.01).params
    vector = params.as_array()
    assert vector.dtype == CONTROLLER_PARAMS_DTYPE and vector['kind'] == KIND_CBM  # thesis cbm
    assert vector['cbm'][0] == 1  # P1
    expected = np.array([run(Controller(params), times, w)[0] for w in omega])
    state = initial_controller_state(omega.shape[0])
    commands = np.zeros(omega.shape, dtype=np.int64)
    front = np.zeros(omega.shape, dtype=WHEEL_SAMPLE_DTYPE)
    front['speed_radps'], front['valid'], front['present'] = omega, True, True
    batch_loop(times, front, empty_samples(omega.shape[0]), vector.reshape(1)[0], state, commands)
    np.testing.assert_array_equal(commands, expected)
    np.testing.assert_array_equal(state['command'], commands[:, -1])
    assert state['release_count'].max() > 0 and state['release_count'].min() == 0


def test_controller_class_getters_reset_and_set_params():
    ctrl = controller(release_delay_s=0.005, r_boundaries=['R2'])
    times, omega = rim_trace(0.02, 6.9, -25.0, [(0.0, 0.0)])
    run(ctrl, times, omega)
    assert ctrl.release_count == 4  # releases at 1, 7, 13 and 19 ms, 5 ms each
    assert ctrl.omega_hat_radps == pytest.approx(omega[-1 - LAG], rel=1e-9)
    assert ctrl.wheel_deceleration_mps2 == pytest.approx(25.0, rel=1e-6)
    assert ctrl.omega_ddot_radps3 == pytest.approx(0.0, abs=1e-3)
    assert ctrl.estimate_lag_s == pytest.approx(LAG * PERIOD_S)
    ctrl.set_params(controller(release_delay_s=0.5, r_boundaries=['R2']).params)
    assert ctrl.release_count == 4  # same kind: the state is kept
    ctrl.reset()
    assert (ctrl.release_count, ctrl.phase, ctrl.command) == (0, PHASE_PASSIVE, COMMAND_APPLY)


def test_thesis_gain_table_and_surface_selection():
    table = load_gain_table(gain_table_path('cbm_gains_thesis.yaml'))
    assert sorted(table) == ['dry', 'ice', 'snow', 'wet']
    expected = {'wet': (16.38, 0.001), 'snow': (30.43, 0.027), 'ice': (51.59, 0.056)}
    for surface, (k, delay) in expected.items():
        gains = gains_for_surface(surface, table)
        assert (gains.k1_mps2, gains.k3_mps2, gains.release_delay_s) == (k, k, delay)
    dry, wet = table['dry'], table['wet']
    assert (dry.k1_mps2, dry.k3_mps2, dry.release_delay_s) == (
        wet.k1_mps2,
        wet.k3_mps2,
        wet.release_delay_s,
    )
    with pytest.raises(ConfigError, match=r"unknown surface 'gravel'.*\['dry', 'ice', 'snow'"):
        gains_for_surface('gravel', table)


def test_gain_table_round_trip_with_metadata(tmp_path):
    table = {
        'wet': SurfaceGains(12.5, 14.0, 0.004, source='GA', seed=0, fitness=4.18),
        'ice': SurfaceGains(40.0, 40.0, 0.06),
    }
    path = tmp_path / 'gains.yaml'
    save_gain_table(path, table, header='GA-tuned\nseed 0')
    assert path.read_text().startswith('# GA-tuned\n# seed 0\nsurfaces:')
    assert load_gain_table(path) == table


@pytest.mark.parametrize(
    ('entry', 'message'),
    [
        ({'k1_mps2': -1.0, 'k3_mps2': 1.0, 'release_delay_s': 0.01}, 'k1_mps2: -1.0'),
        ({'k1_mps2': 'fast', 'k3_mps2': 1.0, 'release_delay_s': 0.01}, "'fast'"),
        ({'k1_mps2': 1.0, 'k3_mps2': 1.0}, 'missing key'),
        ({'k1_mps2': 1.0, 'k3_mps2': 1.0, 'release_delay_s': 0.01, 'k2': 3}, 'unknown key'),
        ({'k1_mps2': 1.0, 'k3_mps2': 1.0, 'release_delay_s': 0.01, 'seed': 'x'}, 'seed'),
    ],
)
def test_bad_gain_table_entries_are_refused(tmp_path, entry, message):
    path = tmp_path / 'gains.yaml'
    path.write_text(yaml.safe_dump({'surfaces': {'wet': entry}}))
    with pytest.raises(ConfigError, match=message):
        load_gain_table(path)


def test_settings_file_and_gain_overrides():
    table = load_gain_table()  # the installed config/cbm_gains.yaml
    settings = load_controller_settings()
    params = settings.controller_params('cbm')
    assert (settings.mode, settings.surface) == ('bike', 'auto')  # cbm.params.yaml
    assert params.bike is not None and bool(params.bike.schedule['auto'])
    # auto starts from the entry nearest to the initial friction estimate (0.82: wet)
    assert params.cbm.k1_mps2 == table['wet'].k1_mps2
    assert params.cbm.wheel_radius_m == RADIUS_M  # config/bike.yaml
    assert params.cbm.r_boundaries == ('R2', 'R3')
    assert params.cbm.reference_decel_mps2 == REFERENCE_DECEL_MPS2
    assert params.baseline.reference_slip == -0.1  # thesis section 2.5
    dry = load_controller_settings(surface='dry').controller_params('cbm')
    assert dry.cbm.k1_mps2 == table['dry'].k1_mps2 and not bool(dry.bike.schedule['auto'])
    thesis = load_controller_settings(mode='thesis', surface='wet').controller_params('cbm')
    round1 = load_gain_table(gain_table_path('cbm_gains_round1.yaml'))
    assert thesis.bike is None and thesis.cbm.k1_mps2 == round1['wet'].k1_mps2
    with pytest.raises(ConfigError, match='mode thesis needs a surface'):
        load_controller_settings(mode='thesis').controller_params('cbm')
    snow = load_controller_settings(surface='snow', k3_mps2=20.0).controller_params('cbm')
    assert (snow.cbm.k1_mps2, snow.cbm.k3_mps2, snow.cbm.release_delay_s) == (
        table['snow'].k1_mps2,
        20.0,
        table['snow'].release_delay_s,
    )
    # all three gains given: the table is not read at all
    explicit = load_controller_settings(
        gain_table_file='/nonexistent/gains.yaml', k1_mps2=1.0, k3_mps2=2.0, release_delay_s=0.1
    )
    assert explicit.controller_params('cbm').cbm.k1_mps2 == 1.0
    with pytest.raises(ConfigError, match='cannot read config file /nonexistent/gains.yaml'):
        load_controller_settings(gain_table_file='/nonexistent/gains.yaml').controller_params('cbm')
    with pytest.raises(ConfigError, match="unknown surface 'mud'"):
        load_controller_settings(surface='mud').controller_params('cbm')
    with pytest.raises(ConfigError, match="kind 'pid'"):
        settings.controller_params('pid')
    with pytest.raises(ConfigError, match='estimator_window_samples: 1'):
        load_controller_settings(estimator_window_samples=1)
    with pytest.raises(ConfigError, match='unknown key'):
        load_controller_settings(k4_mps2=1.0)
    with pytest.raises(ConfigError, match='reference_decel_mps2: -1.0 must be greater than 0'):
        load_controller_settings(reference_decel_mps2=-1.0).controller_params('cbm')


def test_the_settings_file_is_the_only_source_of_their_values():
    # every setting without an "unset" default is in the file, with exactly the file's value
    parameters = load_ros_parameters()
    settings = load_controller_settings()
    for field in dataclasses.fields(ControllerSettings):
        if field.default is dataclasses.MISSING:
            value = getattr(settings, field.name)
            assert field.name in parameters, field.name
            expected = parameters[field.name]
            assert value == (tuple(expected) if isinstance(expected, list) else expected)
        else:
            assert field.default is None, field.name  # "unset": gain table / bike.yaml
    with pytest.raises(TypeError, match='missing'):
        ControllerSettings(surface='wet')  # no duplicated defaults to fall back on


@pytest.mark.parametrize(
    ('edit', 'message'),
    [
        (lambda p: p.pop('k2_per_s'), "missing key 'k2_per_s'"),
        (lambda p: p.update(reference_decel_mps2='fast'), "reference_decel_mps2: .*'fast'"),
        (lambda p: p.update(min_active_speed_mps=-1.0), 'min_active_speed_mps: -1.0 must be'),
        (lambda p: p.update(k4_mps2=1.0), r"unknown key\(s\) \['k4_mps2'\]"),
    ],
)
def test_a_bad_settings_file_names_the_file_key_and_value(tmp_path, edit, message):
    parameters = load_ros_parameters()
    edit(parameters)
    path = tmp_path / 'cbm.params.yaml'
    path.write_text(yaml.safe_dump({'/**': {'ros__parameters': parameters}}))
    with pytest.raises(ConfigError, match=f'{path}:ros__parameters.*{message}'):
        load_controller_settings(path)


def test_a_settings_file_without_parameters_is_refused(tmp_path):
    path = tmp_path / 'cbm.params.yaml'
    path.write_text('cbm: {}\n')
    with pytest.raises(ConfigError, match=f'{path}: expected "/\\*\\*: ros__parameters'):
        load_controller_settings(path)
    with pytest.raises(ConfigError, match=f'cannot read config file {tmp_path}/missing.yaml'):
        load_controller_settings(tmp_path / 'missing.yaml')
