"""Tests of the braking KPIs on synthetic traces with known answers."""

import json

import numpy as np
import pytest

from ebike_abs_tuner.kpis import (
    APPLY,
    HOLD,
    RELEASE,
    compute_kpis,
    longest_lock_s,
    mean_fully_developed_deceleration,
    release_cycles,
    speed_crossing,
    window_distance,
)

V0_MPS = 25.0 / 3.6
DECEL_MPS2 = 6.0
STOP_MPS = 8.0 / 3.6
DT_S = 0.001
MASS_KG = 108.8
FZ_N = 700.0


def constant_deceleration(v0_mps=V0_MPS, decel_mps2=DECEL_MPS2, duration_s=2.0, dt_s=DT_S):
    """Trace of a bike braking at constant deceleration until rest, then standing still."""
    t_s = np.arange(0.0, duration_s + dt_s / 2, dt_s)
    t_rest_s = v0_mps / decel_mps2
    moving = np.minimum(t_s, t_rest_s)
    speed_mps = v0_mps - decel_mps2 * moving
    position_m = v0_mps * moving - 0.5 * decel_mps2 * moving**2
    return t_s, speed_mps, position_m


def trace_kpis(t_s, speed_mps, position_m, **overrides):
    """compute_kpis with plain defaults for the signals a test does not care about."""
    n = t_s.size
    signals = {
        'slip': np.full(n, -0.05),
        'caliper_pressure_bar': np.full(n, 50.0),
        'fx_n': np.full(n, -MASS_KG * DECEL_MPS2),
        'fz_n': np.full(n, FZ_N),
        'valve_command': np.zeros(n),
    }
    options = {k: overrides.pop(k) for k in list(overrides) if k not in signals}
    signals.update(overrides)
    return compute_kpis(t_s, speed_mps, position_m, **signals, **options)


def test_constant_deceleration_distance_and_time_to_stop_speed():
    t_s, v, x = constant_deceleration()
    kpis = trace_kpis(t_s, v, x)
    assert kpis['stopped'] is True
    assert kpis['braking_distance_m'] == pytest.approx(
        (V0_MPS**2 - STOP_MPS**2) / (2 * DECEL_MPS2), rel=1e-6
    )
    assert kpis['stop_time_s'] == pytest.approx((V0_MPS - STOP_MPS) / DECEL_MPS2, rel=1e-9)
    assert kpis['mean_decel_mps2'] == pytest.approx(DECEL_MPS2, rel=1e-9)
    assert kpis['at_rest'] is True
    rest_mps = 0.01  # default "at rest" speed
    assert kpis['time_to_rest_s'] == pytest.approx((V0_MPS - rest_mps) / DECEL_MPS2, rel=1e-9)
    assert kpis['distance_to_rest_m'] == pytest.approx(
        (V0_MPS**2 - rest_mps**2) / (2 * DECEL_MPS2), rel=1e-6
    )


def test_crossing_is_interpolated_between_samples():
    t_s = np.array([0.0, 1.0, 2.0])
    v = np.array([10.0, 6.0, 2.0])
    x = np.array([0.0, 8.0, 12.0])
    crossing = speed_crossing(t_s, v, x, 5.0)
    assert crossing.index == 2
    assert crossing.time_s == pytest.approx(1.25)
    assert crossing.position_m == pytest.approx(9.0)
    assert speed_crossing(t_s, v, x, 1.0) is None
    assert speed_crossing(t_s, v, x, 10.0).time_s == 0.0


def test_run_ending_at_stop_speed_has_no_rest_kpis():
    t_s, v, x = constant_deceleration()
    keep = v >= STOP_MPS - DECEL_MPS2 * DT_S  # the episode ends at 8 km/h
    kpis = trace_kpis(t_s[keep], v[keep], x[keep])
    assert kpis['stopped'] is True
    assert kpis['at_rest'] is False
    assert kpis['distance_to_rest_m'] is None
    assert kpis['time_to_rest_s'] is None


def test_run_that_never_reaches_stop_speed():
    t_s, v, x = constant_deceleration(duration_s=0.5)
    kpis = trace_kpis(t_s, v, x)
    assert kpis['stopped'] is False
    assert kpis['braking_distance_m'] is None
    assert kpis['stop_time_s'] is None
    assert kpis['mean_decel_mps2'] == pytest.approx(DECEL_MPS2, rel=1e-9)
    assert kpis['distance_m'] == pytest.approx(V0_MPS * 0.5 - 0.5 * DECEL_MPS2 * 0.25)


def test_window_distance_thesis_0_85_s():
    t_s, _, x = constant_deceleration(decel_mps2=2.0)
    distance_m, complete = window_distance(t_s, x, 0.85)
    assert complete is True
    assert distance_m == pytest.approx(V0_MPS * 0.85 - 0.5 * 2.0 * 0.85**2, rel=1e-9)
    short_m, short_complete = window_distance(t_s[:500], x[:500], 0.85)
    assert short_complete is False
    assert short_m == pytest.approx(x[499])


def test_mfdd_between_0_8_and_0_1_v0_equals_constant_deceleration():
    t_s, v, x = constant_deceleration()
    mfdd = mean_fully_developed_deceleration(t_s, v, x)
    assert mfdd.end_speed_is_lowest_reached is False
    assert mfdd.start_speed_kmh == pytest.approx(20.0)
    assert mfdd.end_speed_kmh == pytest.approx(2.5)
    assert mfdd.mfdd_mps2 == pytest.approx(DECEL_MPS2, rel=1e-5)


def test_mfdd_of_run_ending_at_8_kmh_uses_lowest_speed_and_says_so():
    t_s, v, x = constant_deceleration()
    keep = v >= STOP_MPS
    kpis = trace_kpis(t_s[keep], v[keep], x[keep])
    assert kpis['mfdd_end_speed_is_lowest_reached'] is True
    assert 'lowest speed reached' in kpis['mfdd_note']
    assert kpis['mfdd_end_speed_kmh'] == pytest.approx(v[keep].min() * 3.6)
    assert kpis['mfdd_mps2'] == pytest.approx(DECEL_MPS2, rel=1e-5)


def test_mfdd_hand_computed_two_phase_trace():
    # 10 m/s -> 8 m/s over the first 9 m (not part of the MFDD), then 8 m/s -> 1 m/s over
    # 10.5 m: MFDD = (28.8^2 - 3.6^2) / (25.92 * 10.5) = (64 - 1) / (2 * 10.5) = 3.0 m/s^2.
    t_s = np.array([0.0, 1.0, 2.0, 3.0])
    v = np.array([10.0, 8.0, 1.0, 0.5])
    x = np.array([0.0, 9.0, 19.5, 20.0])
    assert mean_fully_developed_deceleration(t_s, v, x).mfdd_mps2 == pytest.approx(3.0)


def test_mfdd_undefined_when_speed_never_falls_below_0_8_v0():
    t_s, v, x = constant_deceleration(duration_s=0.1)
    assert mean_fully_developed_deceleration(t_s, v, x).mfdd_mps2 is None


def test_adhesion_utilisation_and_oracle_ratio():
    t_s, v, x = constant_deceleration()
    kpis = trace_kpis(t_s, v, x, oracle_adhesion_utilisation=1.25)
    expected = MASS_KG * DECEL_MPS2 / FZ_N
    assert kpis['adhesion_utilisation'] == pytest.approx(expected)
    assert kpis['adhesion_utilisation_ratio_to_oracle'] == pytest.approx(expected / 1.25)
    assert kpis['peak_fx_n'] == pytest.approx(MASS_KG * DECEL_MPS2)


def test_braking_phase_starts_at_pressure_onset_and_ends_at_stop_speed():
    t_s, v, x = constant_deceleration()
    n = t_s.size
    pressure = np.where(t_s >= 0.1, 40.0, 0.0)
    slip = np.full(n, -0.2)
    slip[t_s < 0.1] = 0.0  # before the brake: rolling freely
    slip[speed_crossing(t_s, v, x, STOP_MPS).index :] = -1.0  # after the stop speed: ignored
    fx = np.where(t_s >= 0.1, -600.0, 0.0)
    kpis = trace_kpis(t_s, v, x, caliper_pressure_bar=pressure, slip=slip, fx_n=fx)
    assert kpis['brake_onset_s'] == pytest.approx(0.1)
    assert kpis['min_slip'] == pytest.approx(-0.2)
    assert kpis['mean_slip'] == pytest.approx(-0.2)
    assert kpis['adhesion_utilisation'] == pytest.approx(600.0 / FZ_N)
    assert kpis['max_caliper_pressure_bar'] == 40.0


def test_slip_statistics_and_deep_slip_fraction():
    t_s = np.arange(0.0, 1.0, DT_S)
    v = np.full(t_s.size, 10.0)
    x = 10.0 * t_s
    slip = np.full(t_s.size, -0.1)
    slip[:250] = -0.6  # a quarter of the run beyond the friction peak
    slip[100] = -0.8
    kpis = trace_kpis(t_s, v, x, slip=slip)
    assert kpis['deep_slip_fraction'] == pytest.approx(0.25)
    assert kpis['min_slip'] == pytest.approx(-0.8)
    assert kpis['mean_slip'] == pytest.approx((249 * -0.6 - 0.8 + 750 * -0.1) / 1000)
    assert kpis['locked'] is False


@pytest.mark.parametrize(('locked_samples', 'locked'), [(40, False), (50, False), (60, True)])
def test_lock_flag_needs_more_than_50_ms_below_minus_0_9(locked_samples, locked):
    t_s = np.arange(0.0, 1.0, DT_S)
    slip = np.full(t_s.size, -0.1)
    slip[300 : 300 + locked_samples] = -0.95
    slip[600:630] = -1.0  # a second, shorter lock
    assert longest_lock_s(t_s, slip) == pytest.approx(locked_samples * DT_S)
    kpis = trace_kpis(t_s, np.full(t_s.size, 10.0), 10.0 * t_s, slip=slip)
    assert kpis['locked'] is locked


def test_lock_until_the_end_of_the_trace():
    t_s = np.arange(0.0, 1.0, DT_S)
    slip = np.where(t_s >= 0.5, -1.0, -0.1)
    assert longest_lock_s(t_s, slip) == pytest.approx(t_s[-1] - 0.5)


def test_release_cycles_count_entries_into_release():
    commands = np.array([APPLY, APPLY, RELEASE, RELEASE, HOLD, APPLY, RELEASE, APPLY, HOLD])
    assert release_cycles(commands) == 2
    assert release_cycles(np.array([RELEASE, RELEASE, APPLY, RELEASE])) == 2
    assert release_cycles(np.array([APPLY, HOLD, APPLY])) == 0


def test_pressure_modulation_frequency():
    # 1 s of braking, ABS starts at 0.2 s and releases every 0.1 s: 8 cycles over 0.8 s = 10 Hz.
    t_s = np.arange(0.0, 1.0 + DT_S / 2, DT_S)
    phase = (t_s - 0.2) % 0.1
    commands = np.where((t_s >= 0.2) & (t_s < 0.999) & (phase < 0.03), RELEASE, APPLY)
    kpis = trace_kpis(t_s, np.full(t_s.size, 10.0), 10.0 * t_s, valve_command=commands)
    assert kpis['release_cycles'] == 8
    assert kpis['abs_active_s'] == pytest.approx(0.8)
    assert kpis['pressure_modulation_hz'] == pytest.approx(10.0)


def test_no_abs_activity_gives_zero_frequency():
    t_s, v, x = constant_deceleration()
    kpis = trace_kpis(t_s, v, x)
    assert kpis['release_cycles'] == 0
    assert kpis['pressure_modulation_hz'] == 0.0
    assert kpis['abs_active_s'] == 0.0


def test_result_is_json_ready():
    t_s, v, x = constant_deceleration()
    kpis = trace_kpis(t_s, v, x)
    assert json.loads(json.dumps(kpis, allow_nan=False)) == kpis
    assert all(type(value) in (float, int, bool, str, type(None)) for value in kpis.values())


@pytest.mark.parametrize(
    ('override', 'message'),
    [
        ({'speed_mps': 'nan3'}, r'speed_mps\[3\]=nan is not finite'),
        ({'fz_n': 'short'}, 'fz_n has 9 samples, t_s has 10'),
        ({'valve_command': 'code5'}, r'valve_command\[2\]=5\.0 is not a ValveCommand code'),
        ({'t_s': 'repeat'}, r't_s must increase strictly: t_s\[4\]=0\.3'),
        ({'slip': '2d'}, r'slip must have shape \(T,\)'),
        ({'stop_speed_mps': -1.0}, 'stop_speed_mps=-1.0 must be'),
    ],
)
def test_bad_input_is_a_clear_value_error(override, message):
    n = 10
    inputs = {
        't_s': np.linspace(0.0, 0.9, n),
        'speed_mps': np.linspace(10.0, 5.0, n),
        'position_m': np.linspace(0.0, 7.0, n),
        'slip': np.zeros(n),
        'caliper_pressure_bar': np.ones(n),
        'fx_n': -np.ones(n),
        'fz_n': np.ones(n),
        'valve_command': np.zeros(n),
    }
    key, value = next(iter(override.items()))
    if value == 'nan3':
        inputs[key][3] = np.nan
    elif value == 'short':
        inputs[key] = inputs[key][:-1]
    elif value == 'code5':
        inputs[key][2] = 5
    elif value == 'repeat':
        inputs[key][4] = inputs[key][3]
    elif value == '2d':
        inputs[key] = inputs[key].reshape(2, 5)
    else:
        inputs[key] = value
    with pytest.raises(ValueError, match=message):
        compute_kpis(**inputs)
