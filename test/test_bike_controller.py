"""Tests of the bike controller's stages and pipeline (mode bike; issues 9, 11 and 14 item 1)."""

import functools
import math

import numpy as np
import pytest

from ebike_abs_controller.brake_supervisor import (
    CAUSE_LIFT_OFF,
    CAUSE_NONE,
    CAUSE_SLIP_SAFETY_NET,
    initial_supervisor_state,
    supervise,
)
from ebike_abs_controller.commands import COMMAND_APPLY, COMMAND_HOLD, COMMAND_RELEASE
from ebike_abs_controller.controller import Controller, load_controller_settings
from ebike_abs_controller.edge_timing_estimator import initial_edge_state, update_estimate
from ebike_abs_controller.friction_estimator import friction_at, update_friction
from ebike_abs_controller.gain_schedule import scheduled_gains, scheduled_peak_slip
from ebike_abs_controller.gain_table import load_gain_table
from ebike_abs_controller.plausibility_gate import (
    SAMPLE_ACCEPTED,
    SAMPLE_REJECTED,
    initial_gate_state,
)
from ebike_abs_controller.plausibility_gate import gate_sample as gate
from ebike_abs_controller.tyre import load_tyre_table
from ebike_abs_controller.wheel_sample import WHEEL_SAMPLE_DTYPE, wheel_sample
from ebike_abs_plant import bike_dynamics as bd
from ebike_abs_plant.road_surface import segment_table
from ebike_abs_plant.scenario import lever_pressure_at
from ebike_abs_plant.valve_timing import initial_valve_state, update_valves
from ebike_abs_plant.wheel_speed_sensor import (
    fill_sample,
    initial_sensor_state,
    load_sensor_params,
    rear_sensor_seed,
    sample_sensor,
)
from ebike_abs_tuner.batch_runner import BatchRunner, PlantModel

RADIUS_M = 0.3517
PERIOD_S = 1e-3
TEETH = 48
PITCH_RAD = 2.0 * math.pi / TEETH


def bike_settings(**overrides):
    return load_controller_settings(**overrides)


def bike_params(**overrides):
    return bike_settings(**overrides).controller_params('cbm')


# --- synthetic tone-wheel edge trains ---------------------------------------------------------


def edge_train(omega0, alpha, duration_s, jitter_s=0.0, seed=0):
    """Samples every ms of a tone wheel whose speed is omega0 + alpha t (true omega, alpha)."""
    rng = np.random.default_rng(seed)
    times = np.arange(int(round(duration_s / PERIOD_S))) * PERIOD_S
    # edge k at the angle k pitch: solve omega0 t + alpha t^2 / 2 = k pitch
    angle_end = omega0 * duration_s + 0.5 * alpha * duration_s**2
    k = np.arange(1, int(angle_end / PITCH_RAD) + 1)
    if alpha == 0.0:
        edges = k * PITCH_RAD / omega0
    else:
        edges = (-omega0 + np.sqrt(omega0**2 + 2.0 * alpha * k * PITCH_RAD)) / alpha
    edges = np.floor((edges + rng.normal(0.0, jitter_s, edges.size)) * 1e6) / 1e6
    samples = np.zeros(times.size, dtype=WHEEL_SAMPLE_DTYPE)
    samples['present'] = True
    samples['teeth_per_revolution'] = TEETH
    for j, t in enumerate(times):
        n = int(np.searchsorted(edges, t, side='right'))
        samples[j]['edge_count'] = n
        if n >= 2:
            period = edges[n - 1] - edges[n - 2]
            since = t - edges[n - 1]
            samples[j]['last_tooth_period_s'] = period
            samples[j]['time_since_last_edge_s'] = since
            samples[j]['speed_radps'] = PITCH_RAD / max(period, since)
            samples[j]['valid'] = True
    return times, samples


def run_estimator(times, samples, params):
    est = initial_edge_state(1)
    record = params.as_array()['edge'][()]
    out = np.full((times.size, 3), np.nan)
    for j, t in enumerate(times):
        if samples[j]['valid']:
            update_estimate(est[0], t, samples[j], RADIUS_M, record)
        if est[0]['valid']:
            out[j] = (
                est[0]['omega_now_radps'],
                est[0]['omega_dot_radps2'],
                est[0]['estimate_time_s'],
            )
    return out, est[0]


@pytest.mark.parametrize(('omega0', 'alpha'), [(19.75, -45.0), (19.75, 0.0), (10.0, -20.0)])
def test_edge_estimator_lag_and_noise_on_a_synthetic_edge_train(omega0, alpha):
    params = bike_params()
    times, samples = edge_train(omega0, alpha, 0.3, jitter_s=2e-6, seed=3)
    out, est = run_estimator(times, samples, params)
    settled = times > 0.1
    accel_error = (out[settled, 1] - alpha) * RADIUS_M
    rms = float(np.sqrt(np.mean(accel_error**2)))
    # 2 us of jitter on ~7-13 ms tooth periods: well below 1 m/s^2 RMS at the rim
    assert rms < 1.0, rms
    truth_now = omega0 + alpha * times[settled]
    lag_s = -np.mean(out[settled, 0] - truth_now) / alpha if alpha else 0.0
    assert abs(lag_s) < 0.002  # omega_now: the line extrapolated to the sample instant
    assert np.max(np.abs(out[settled, 0] - truth_now)) < 0.02 * omega0
    estimate_lag = np.mean(times[settled] - out[settled, 2])
    # omega_hat lags by the fitted points' mean age: half the 20 ms window (at least
    # edge_min_points = 3 edges, i.e. two tooth periods) plus half a tooth period, plus the
    # time from the last edge to the sample (half a period on average)
    period_s = PITCH_RAD / omega0
    expected = 0.5 * max(0.02, 2.0 * period_s) + period_s
    assert estimate_lag == pytest.approx(expected, rel=0.6), (estimate_lag, expected)
    assert est['glitch_count'] == 0


def test_edge_estimator_is_far_less_noisy_than_differentiating_the_staircase():
    params = bike_params()
    times, samples = edge_train(19.75, -45.0, 0.3, jitter_s=5e-6, seed=1)
    out, _ = run_estimator(times, samples, params)
    staircase = np.gradient(samples['speed_radps'], PERIOD_S)
    settled = times > 0.05
    edge_rms = np.sqrt(np.mean(((out[settled, 1] + 45.0) * RADIUS_M) ** 2))
    staircase_rms = np.sqrt(np.mean(((staircase[settled] + 45.0) * RADIUS_M) ** 2))
    assert edge_rms < 0.02 * staircase_rms


def missing_tooth(samples, at_index):
    """The first edge at or after ``at_index`` is lost: one period is two (speed halves)."""
    out = samples.copy()
    first = at_index + int(np.flatnonzero(np.diff(samples['edge_count'][at_index:]) > 0)[0]) + 1
    nxt = first + int(np.flatnonzero(np.diff(samples['edge_count'][first:]) > 0)[0]) + 1
    previous_period = samples[first - 1]['last_tooth_period_s']
    base_since = samples[first - 1]['time_since_last_edge_s']
    for j in range(first, nxt):
        since = base_since + (j - first + 1) * PERIOD_S
        out[j]['edge_count'] = samples[first - 1]['edge_count']
        out[j]['last_tooth_period_s'] = previous_period
        out[j]['time_since_last_edge_s'] = since
        out[j]['speed_radps'] = PITCH_RAD / max(previous_period, since)
    double = samples[first]['last_tooth_period_s'] + samples[nxt]['last_tooth_period_s']
    out[nxt:]['edge_count'] -= 1
    out[nxt]['last_tooth_period_s'] = double
    out[nxt]['speed_radps'] = PITCH_RAD / double
    return out


def doubled_edge(samples, at_index):
    """A spurious edge halfway through the tooth period after ``at_index``."""
    out = samples.copy()
    j = at_index
    while samples[j]['time_since_last_edge_s'] < 0.5 * samples[j]['last_tooth_period_s']:
        j += 1
    nxt = j + int(np.flatnonzero(np.diff(samples['edge_count'][j:]) > 0)[0]) + 1
    first_part = samples[j]['time_since_last_edge_s']
    out[j:]['edge_count'] += 1
    for m in range(j, nxt):
        out[m]['last_tooth_period_s'] = first_part
        out[m]['time_since_last_edge_s'] = samples[m]['time_since_last_edge_s'] - first_part
        out[m]['speed_radps'] = PITCH_RAD / max(first_part, out[m]['time_since_last_edge_s'])
    rest = samples[nxt]['last_tooth_period_s'] - first_part
    out[nxt]['last_tooth_period_s'] = rest
    out[nxt]['speed_radps'] = PITCH_RAD / rest
    return out


@pytest.mark.parametrize('glitch', [missing_tooth, doubled_edge])
def test_edge_glitches_never_reach_the_fit(glitch):
    params = bike_params()
    times, clean = edge_train(19.75, -20.0, 0.2, jitter_s=2e-6)
    glitched = glitch(clean, 100)
    clean_out, _ = run_estimator(times, clean, params)
    out, est = run_estimator(times, glitched, params)
    assert est['glitch_count'] == 1
    # the acceleration estimate stays within 2 m/s^2 (rim) of the clean one throughout
    assert np.nanmax(np.abs(out[:, 1] - clean_out[:, 1])) * RADIUS_M < 2.0


def test_a_real_speed_change_is_followed_after_one_tooth_at_most():
    params = bike_params()
    # 40 rad/s, then 211 m/s^2 at the rim from 20 ms on: a wheel running away
    times, steady = edge_train(40.0, 0.0, 0.02)
    _, braking = edge_train(40.0, -600.0, 0.04)
    edges_before = steady[-1]['edge_count']
    offset_s = steady[-1]['time_since_last_edge_s']
    samples = np.concatenate([steady, braking])
    samples[steady.size :]['edge_count'] += edges_before
    first = steady.size + int(np.argmax(braking['edge_count'] > 0))
    samples[steady.size : first]['time_since_last_edge_s'] += offset_s + 1e-3
    times = np.arange(samples.size) * PERIOD_S
    out, est = run_estimator(times, samples, params)
    assert est['glitch_count'] == 0
    assert -out[-1, 1] * RADIUS_M > 0.7 * 600.0 * RADIUS_M


# --- plausibility gate ------------------------------------------------------------------------


@functools.cache
def gate_params():
    """The default gate thresholds (built once: the settings take ~0.1 s to load)."""
    return bike_params().as_array()['gate'][()]


@pytest.mark.parametrize('spike', [66.0, 90.0, 1e300, 54.0, 30.0, math.inf])
def test_a_single_spike_is_rejected_and_counted(spike):
    state = initial_gate_state(1)
    results = [
        gate(state[0], k * PERIOD_S, 60.0, True, True, RADIUS_M, gate_params()) for k in range(5)
    ]
    results.append(gate(state[0], 5 * PERIOD_S, spike, True, True, RADIUS_M, gate_params()))
    results.append(gate(state[0], 6 * PERIOD_S, 60.0, True, True, RADIUS_M, gate_params()))
    assert results[:5] == [SAMPLE_ACCEPTED] * 5
    assert results[5] == SAMPLE_REJECTED and results[6] == SAMPLE_ACCEPTED
    assert state[0]['rejected_count'] == 1 and not state[0]['fault']


def test_a_locking_wheel_passes_the_gate():
    state = initial_gate_state(1)
    speed = 20.0
    for k in range(200):  # 300 m/s^2 at the rim until 0
        speed = max(speed - 300.0 / RADIUS_M * PERIOD_S, 0.0)
        assert gate(state[0], k * PERIOD_S, speed, True, True, RADIUS_M, gate_params()) == 0
    assert state[0]['rejected_count'] == 0


def test_a_stream_that_stays_implausible_raises_a_fault_that_clears():
    params = gate_params()
    state = initial_gate_state(1)
    for k in range(5):
        gate(state[0], k * PERIOD_S, 60.0, True, True, RADIUS_M, params)
    # samples that contradict their own tone-wheel fields, one after another
    k = 5
    while not state[0]['fault'] and k < 1000:
        gate(state[0], k * PERIOD_S, 61.0, True, False, RADIUS_M, params)
        k += 1
    assert (k - 5) * PERIOD_S == pytest.approx(params['fault_after_s'], abs=1.5e-3)
    # consistent again: re-anchored, it clears after recovery_s of plausible samples
    for _ in range(int(round(params['recovery_s'] / PERIOD_S)) + 2):
        gate(state[0], k * PERIOD_S, 61.0, True, True, RADIUS_M, params)
        k += 1
    assert not state[0]['fault']
    # above the maximum speed (40 m/s) nothing re-anchors: the fault stays
    start = k
    while not state[0]['fault'] and k < start + 1000:
        gate(state[0], k * PERIOD_S, 200.0, True, True, RADIUS_M, params)
        k += 1
    for _ in range(50):
        gate(state[0], k * PERIOD_S, 200.0, True, True, RADIUS_M, params)
        k += 1
    assert state[0]['fault']
    # a jump a wheel can make is accepted once the wheel could have got there: no fault
    state = initial_gate_state(1)
    for k in range(40):
        gate(state[0], k * PERIOD_S, 60.0 if k < 5 else 80.0, True, True, RADIUS_M, params)
    assert not state[0]['fault'] and state[0]['last_speed_radps'] == 80.0


@pytest.mark.parametrize('spike', [66.0, 90.0, 1e300])
def test_one_glitch_in_a_steady_stream_never_releases(spike):
    ctrl = Controller(bike_params(mode='bike'))
    commands = [ctrl.step(k * PERIOD_S, wheel_sample(60.0)) for k in range(50)]
    commands.append(ctrl.step(0.05, wheel_sample(spike)))
    commands += [ctrl.step(0.051 + k * PERIOD_S, wheel_sample(60.0)) for k in range(60)]
    assert COMMAND_RELEASE not in commands
    assert ctrl.implausible_sample_count == 1
    assert abs(ctrl.wheel_deceleration_mps2) < 1.0


# --- gain schedule, friction estimate, supervisor ---------------------------------------------


def test_the_schedule_interpolates_between_the_entries_by_peak_friction():
    params = bike_params()
    schedule = params.as_array()['schedule'][()]
    table, tyres = load_gain_table(), load_tyre_table()
    for surface in ('dry', 'wet', 'snow', 'ice'):
        k1, k3, delay = scheduled_gains(schedule, tyres[surface].D)
        assert (k1, k3, delay) == pytest.approx(
            (table[surface].k1_mps2, table[surface].k3_mps2, table[surface].release_delay_s)
        )
        assert scheduled_peak_slip(schedule, tyres[surface].D) == pytest.approx(
            tyres[surface].peak()[0]
        )
    mid = 0.5 * (tyres['wet'].D + tyres['snow'].D)
    k1_mid = scheduled_gains(schedule, mid)[0]
    assert k1_mid == pytest.approx(0.5 * (table['wet'].k1_mps2 + table['snow'].k1_mps2))
    assert scheduled_gains(schedule, 5.0)[0] == table['dry'].k1_mps2  # clamped


def test_friction_at_inverts_the_load_transfer_of_table_2_3():
    record = bike_params().as_array()['friction'][()]
    # mu = a / (g lambda + a h / L): a = mu g lambda / (1 - mu h / L)
    for mu in (0.1, 0.3, 0.82):
        a = mu * 9.8 * 0.375 / (1.0 - mu * 1.0 / 1.2)
        assert friction_at(a, record) == pytest.approx(mu)


def test_friction_estimate_drops_at_a_run_away_and_probes_upward_while_holding():
    record = bike_params().as_array()['friction'][()]
    state = np.zeros(1, dtype=Controller(bike_params()).state.dtype['friction'])
    fr = state[0]
    wet_decel = 0.82 * 9.8 * 0.375 / (1.0 - 0.82 / 1.2)
    ice_decel = 0.1 * 9.8 * 0.375 / (1.0 - 0.1 / 1.2)
    t = 0.0
    for k in range(300):  # the pressure rises (APPLY): the estimate follows, never runs ahead
        update_friction(fr, t, wet_decel * k / 299, False, False, False, record)
        t += PERIOD_S
    assert fr['mu_hat'] == pytest.approx(0.82, rel=0.01)
    # an ice patch: the (lagging) deceleration is still wet's when the wheel runs away ...
    update_friction(fr, t, wet_decel, True, False, False, record)
    for _ in range(40):  # ... and the ice's within the evaluation delay
        t += PERIOD_S
        update_friction(fr, t, ice_decel, False, False, False, record)
    assert fr['mu_hat'] == pytest.approx(1.05 * 0.1, rel=0.01)
    for _ in range(1000):  # applying for 1 s without a run-away: no probing
        t += PERIOD_S
        update_friction(fr, t, ice_decel, False, False, False, record)
    assert fr['mu_hat'] == pytest.approx(1.05 * 0.1, rel=0.01)
    for _ in range(1000):  # holding the pressure for 1 s without a run-away: probes upward
        t += PERIOD_S
        update_friction(fr, t, ice_decel, False, False, True, record)
    assert fr['mu_hat'] > 0.5
    update_friction(fr, t, ice_decel, False, True, True, record)  # held at the peak slip: ice
    assert fr['mu_hat'] == pytest.approx(0.1, rel=0.01)


def supervisor_run(slips, decels, rear_accels, speeds=None, **overrides):
    record = bike_params(**overrides).as_array()['supervisor'][()]
    state = initial_supervisor_state(1)
    speeds = np.full(len(slips), 10.0) if speeds is None else speeds
    out = []
    rows = zip(slips, decels, rear_accels, speeds, strict=True)
    for k, (slip, decel, rear_accel, speed) in enumerate(rows):
        out.append(
            supervise(
                state[0],
                k * PERIOD_S,
                COMMAND_APPLY,
                True,
                slip,
                -0.31,
                decel,
                rear_accel,
                record,
                False,
                speed,
                0,
                False,
                False,
            )
        )
    return out


def test_safety_net_releases_a_slow_slide_into_lock():
    # snow: the slip creeps to -0.8 at 2 /s; no P boundary (the CBM says APPLY throughout)
    slips = np.concatenate([-2.0 * np.arange(400) * PERIOD_S, np.full(100, -0.1)])
    out = supervisor_run(slips, np.ones(500), -np.ones(500))
    commands = np.array([c for c, _ in out])
    causes = np.array([c for _, c in out])
    threshold = 1.5 * -0.31  # slip_safety_net_factor x peak slip
    crossing = int(np.argmax(slips < threshold))
    first_release = int(np.argmax(commands == COMMAND_RELEASE))
    assert first_release - crossing == pytest.approx(10, abs=1)  # slip_safety_net_time_s
    assert causes[first_release] == CAUSE_SLIP_SAFETY_NET
    assert np.all(commands[400:] != COMMAND_RELEASE)  # recovered
    assert np.all(commands[: int(np.argmax(slips < 0.7 * -0.31))] == COMMAND_APPLY)
    off = supervisor_run(slips, np.ones(500), -np.ones(500), slip_safety_net=False)
    assert all(c == COMMAND_APPLY for c, _ in off)


def test_below_the_low_speed_the_slip_hold_keeps_a_margin_below_the_peak():
    settings = bike_settings()
    low_mps = settings.slip_hold_low_speed_mps
    low_factor = settings.slip_hold_low_speed_factor
    assert 0.0 < low_factor < settings.slip_safety_net_hold_factor  # the shipped defaults
    # the slip sits between the low-speed and the normal hold threshold, the bike slows down
    slip = 0.5 * (low_factor + settings.slip_safety_net_hold_factor) * -0.31
    speeds = np.linspace(low_mps + 2.0, low_mps - 2.0, 400)
    # a dry road: the tyre never limited the pressure, the margin would only cost
    out = supervisor_run(np.full(400, slip), np.ones(400), -np.ones(400), speeds)
    assert all(c == COMMAND_APPLY for c, _ in out)
    # after a hold at the peak (the first 20 ms) the tyre is known to limit: below the low
    # speed the pressure is held short of the peak
    slips = np.full(400, slip)
    slips[:20] = (settings.slip_safety_net_hold_factor + 0.1) * -0.31
    out = supervisor_run(slips, np.ones(400), -np.ones(400), speeds)
    commands = np.array([c for c, _ in out])
    assert np.all(commands[:20] == COMMAND_HOLD)
    assert np.all(commands[20:][speeds[20:] >= low_mps] == COMMAND_APPLY)
    assert np.all(commands[speeds < low_mps] == COMMAND_HOLD)
    # factor = hold factor: no low-speed margin
    same = supervisor_run(
        slips,
        np.ones(400),
        -np.ones(400),
        speeds,
        slip_hold_low_speed_factor=settings.slip_safety_net_hold_factor,
    )
    assert all(c == COMMAND_APPLY for c, _ in same[20:])


def test_lift_off_protection_holds_and_releases_at_the_pitch_limit():
    limit = 9.8 * 0.625 * 1.2 / 1.0
    settings = bike_settings()
    hold_fraction, release_fraction = (
        settings.lift_off_hold_fraction,
        settings.lift_off_release_fraction,
    )
    assert 1.0 < release_fraction < 1.05
    decels = np.concatenate([np.linspace(0.0, 1.05 * limit, 300), np.full(50, 1.05 * limit)])
    out = supervisor_run(np.full(350, -0.02), decels, -decels)
    commands = np.array([c for c, _ in out])
    hold_from = int(np.argmax(decels >= hold_fraction * limit))
    release_from = int(np.argmax(decels >= release_fraction * limit))
    assert np.all(commands[:hold_from] == COMMAND_APPLY)
    assert np.all(commands[hold_from:release_from] == COMMAND_HOLD)
    assert np.all(commands[release_from:] == COMMAND_RELEASE)
    assert out[release_from][1] == CAUSE_LIFT_OFF
    # a rear wheel that stops decelerating with the bike near the limit: lifting, released once
    # it decelerates rear_drop_mps2 less than the bike (4 m/s^2, the hand-set value)
    lifted = supervisor_run(
        np.full(10, -0.02), np.full(10, 0.95 * limit), np.zeros(10), lift_off_rear_drop_mps2=4.0
    )
    assert lifted[0] == (COMMAND_RELEASE, CAUSE_LIFT_OFF)
    # the GA's rear drop (config/cbm.params.yaml, 7.50 m/s^2) exceeds the pitch limit: the rear
    # cue no longer releases below the limit, it extends a release the limit began
    assert settings.lift_off_rear_drop_mps2 > limit
    shipped = supervisor_run(np.full(10, -0.02), np.full(10, 0.95 * limit), np.zeros(10))
    assert shipped[0] == (COMMAND_HOLD, CAUSE_NONE)
    above = release_fraction * limit + 0.5
    ended = supervisor_run(
        np.full(20, -0.02), np.r_[np.full(10, above), np.full(10, 0.95 * limit)], np.zeros(20)
    )
    assert ended[10] == (COMMAND_RELEASE, CAUSE_LIFT_OFF)  # the rear did not follow: still lifting
    expert = supervisor_run(np.full(350, -0.02), decels, -decels, lift_off_protection=False)
    assert all(result == (COMMAND_APPLY, CAUSE_NONE) for result in expert)


# --- closed loop on the plant's sensor model --------------------------------------------------


def closed_loop(surface, params, glitch=None, road='flat', duration_s=4.0, rear=True):
    """One episode driven sample by sample through the same cores as the batch runner.

    ``glitch(k, sample)`` may alter the front sample of step k (the controller's input only).
    Returns a dict of per-step arrays: command, true slip, estimated slip, true and estimated
    speeds.
    """
    model = PlantModel.load(sensor=load_sensor_params(mode='tone_wheel'))
    # the single-wheel model (the harness advances the plant with its single-wheel parameters)
    scenario = model.simulation.default_scenario.with_changes(
        surface=surface, road_class=road, model='single_wheel'
    )
    runner = BatchRunner(model)
    road_profile = runner._profile(scenario)[None, :]
    surfaces = segment_table([(scenario.surface, scenario.mu_jumps)], model.tyres)
    state = bd.initial_state(
        np.array([scenario.initial_speed_mps]),
        model.bike.vehicle.wheel_radius_m,
        road_height_m=road_profile[:, 0],
        rear_wheel_radius_m=model.bike.vehicle.rear_wheel_radius_m,
    )
    outputs = np.zeros((1, bd.OUTPUT_COUNT))
    bike = model.bike.as_array(two_wheel=False)
    spacing = model.road_settings.spacing_m
    bd.update_outputs(0, state, outputs, surfaces, road_profile, spacing, bike)
    front_sensor, rear_sensor = initial_sensor_state(1), initial_sensor_state(1)
    front_params = model.sensor.as_array(seed=scenario.seed)
    rear_params = model.sensor.as_array(seed=rear_sensor_seed(scenario.seed))
    valves = initial_valve_state(1)
    ctrl = Controller(params)
    front = np.zeros(1, dtype=WHEEL_SAMPLE_DTYPE)
    rear_sample = np.zeros(1, dtype=WHEEL_SAMPLE_DTYPE)
    period = model.simulation.control_period_s
    substeps = model.simulation.substeps_for(scenario)
    log = {name: [] for name in ('command', 'slip', 'slip_estimate', 'speed', 'reference')}
    row = state[0]
    for k in range(int(duration_s / period)):
        time_s = k * period
        if rear:
            speed, valid = sample_sensor(
                0,
                rear_sensor,
                row[bd.S_REAR_WHEEL_SPEED],
                row[bd.S_REAR_WHEEL_ANGLE],
                time_s,
                rear_params,
            )
            fill_sample(rear_sample[0], rear_sensor[0], speed, valid, rear_params)
        speed, valid = sample_sensor(
            0, front_sensor, row[bd.S_WHEEL_SPEED], row[bd.S_WHEEL_ANGLE], time_s, front_params
        )
        fill_sample(front[0], front_sensor[0], speed, valid, front_params)
        sample = front.copy()
        if glitch is not None:
            glitch(k, sample[0])
        command = ctrl.step(time_s, sample, rear_sample if rear else None)
        hold_open, release_open = update_valves(0, valves, command, time_s, model.valves.as_array())
        lever = lever_pressure_at(time_s, scenario.lever_pressure_bar, scenario.lever_rise_time_s)
        log['command'].append(command)
        log['slip'].append(row[bd.S_RELAXED_SLIP])
        log['slip_estimate'].append(ctrl.slip_estimate)
        log['speed'].append(row[bd.S_SPEED])
        log['reference'].append(ctrl.reference_speed_mps)
        bd.advance_episode(
            0,
            state,
            outputs,
            lever,
            hold_open,
            release_open,
            surfaces,
            road_profile,
            spacing,
            bike,
            period,
            substeps,
        )
        if row[bd.S_SPEED] <= scenario.stop_speed_mps:
            break
    return {name: np.array(values) for name, values in log.items()} | {'controller': ctrl}


def release_starts(commands):
    release = commands == COMMAND_RELEASE
    return np.flatnonzero(release[1:] & ~release[:-1]) + 1


def test_reference_speed_and_slip_estimate_follow_the_plant_on_wet():
    run = closed_loop('wet', bike_params(), duration_s=1.0)
    settled = slice(30, None)
    speed_error = run['reference'][settled] - run['speed'][settled]
    assert np.max(np.abs(speed_error)) < 0.05  # m/s, from the rear wheel's tone wheel
    slip_error = run['slip_estimate'][settled] - run['slip'][settled]
    assert np.sqrt(np.mean(slip_error**2)) < 0.02
    assert run['controller'].rear_reference


@pytest.mark.parametrize('surface', ['dry', 'wet', 'snow', 'ice'])
def test_friction_estimate_converges_on_each_surface(surface):
    run = closed_loop(surface, bike_params(), duration_s=1.5)
    mu = load_tyre_table()[surface].D
    assert run['controller'].friction_estimate == pytest.approx(mu, abs=max(0.25 * mu, 0.08))


def spike(value, at):
    def glitch(k, sample):
        if k == at:
            sample['speed_radps'] = value

    return glitch


def noise_burst(at, length=10):
    rng = np.random.default_rng(7)

    def glitch(k, sample):
        if at <= k < at + length:
            sample['speed_radps'] *= 1.0 + rng.uniform(-0.3, 0.3)

    return glitch


def tooth_fault(at, speed_factor, edges_after):
    """Issue 14's tooth faults on the sensor driver's fields, for one tooth period from ``at``.

    Missing tooth (``speed_factor`` 0.5, ``edges_after`` 0): the edge count stalls and the
    speed halves until the next edge would have come. Doubled edge (2.0, +1): a spurious edge,
    the speed doubles for one tooth period and the count stays one ahead afterwards.
    """
    window = {}

    def glitch(k, sample):
        if k == at:
            window['end'] = k + max(1, round(sample['last_tooth_period_s'] / PERIOD_S))
            window['count'] = sample['edge_count']
        if 'end' not in window:
            return
        if k < window['end']:
            sample['speed_radps'] *= speed_factor
            sample['last_tooth_period_s'] /= speed_factor
            sample['edge_count'] = window['count'] + (1.0 if speed_factor > 1.0 else 0.0)
        else:
            sample['edge_count'] += edges_after

    return glitch


@pytest.mark.parametrize('surface', ['dry', 'wet', 'ice'])
@pytest.mark.parametrize(
    'pattern',
    [
        spike(66.0, 150),
        spike(90.0, 150),
        spike(1e300, 150),
        spike(0.0, 150),
        noise_burst(150),
    ],
    ids=['spike66', 'spike90', 'spike1e300', 'drop0', 'noise-burst'],
)
def test_a_glitch_in_a_closed_loop_stop_adds_no_release_and_no_lock(surface, pattern):
    assert_glitch_harmless(surface, pattern)


@pytest.mark.parametrize(
    ('surface', 'fault'),
    [
        pytest.param(surface, fault, id=f'{name}-{surface}')
        for name, fault in (('missing-tooth', (0.5, 0)), ('doubled-edge', (2.0, 1)))
        for surface in ('dry', 'wet', 'ice')
    ],
)
def test_a_tooth_fault_in_a_closed_loop_stop_adds_no_release_and_no_lock(surface, fault):
    # a fresh fault per run: its closure remembers where its tooth period ends
    assert_glitch_harmless(surface, tooth_fault(150, *fault))


def assert_glitch_harmless(surface, pattern):
    """The glitched stop releases no more than the clean one and locks no deeper."""
    params = bike_params()
    clean = closed_loop(surface, params, duration_s=0.6)
    glitched = closed_loop(surface, params, glitch=pattern, duration_s=0.6)
    window = slice(150, 250)  # the glitch and the 100 ms after it
    clean_releases = release_starts(clean['command'][window])
    glitched_releases = release_starts(glitched['command'][window])
    assert len(glitched_releases) <= len(clean_releases)
    assert np.min(glitched['slip']) >= min(np.min(clean['slip']), -0.9) - 0.05
    assert glitched['controller'].implausible_sample_count >= 1


def test_thesis_mode_with_the_ideal_sensor_reproduces_round_1():
    # README "What make demo does", round 1: ABS on to 8 km/h, class A road seed 0, ideal sensor
    runner = BatchRunner(PlantModel.load(sensor=load_sensor_params(mode='ideal')))
    base = runner.model.simulation.default_scenario.with_changes(
        rear_sensor=False, model='single_wheel'
    )
    round1 = {'wet': 4.150, 'snow': 15.545, 'ice': 57.794}
    scenarios = [base.with_changes(surface=surface) for surface in round1]
    controllers = [
        load_controller_settings(mode='thesis', surface=surface).controller_params('cbm')
        for surface in round1
    ]
    result = runner.run(scenarios, controllers)
    for k, (surface, distance_m) in enumerate(round1.items()):
        assert result.braking_distance_m[k] == pytest.approx(distance_m, abs=5e-4), surface
        assert not result.locked[k]
