"""Tests of the least-squares wheel-acceleration estimator (input of the CBM, table 3.1)."""

import math

import numpy as np
import pytest

from ebike_abs_controller.acceleration_estimator import (
    E_ESTIMATE_TIME_S,
    E_LATEST_TIME_S,
    E_OMEGA_DDOT,
    E_OMEGA_DOT,
    E_OMEGA_HAT,
    MAX_WINDOW_SAMPLES,
    EstimatorParams,
    estimator_update,
    initial_estimator_state,
)
from ebike_abs_controller.config import ConfigError
from ebike_abs_plant.wheel_speed_sensor import SensorParams, initial_sensor_state, sample_sensor

PERIOD_S = 1e-3
RADIUS_M = 0.3517
OMEGA0_RADPS = 19.75  # 25 km/h
OSCILLATION_HZ = 8.0
OSCILLATION_RADPS = 1.0  # 8 Hz: +-50 rad/s^2, +-17.7 m/s^2 at the rim


def run_estimator(times_s, speeds_radps, window, valid=None):
    """Feed samples through the estimator; returns (omega_hat, omega_dot, omega_ddot, t_est)."""
    state = initial_estimator_state(1)
    params = EstimatorParams(window_samples=window).as_array()
    valid = np.ones(len(times_s), dtype=bool) if valid is None else valid
    out = np.zeros((len(times_s), 4))
    for k, (t, w, ok) in enumerate(zip(times_s, speeds_radps, valid, strict=True)):
        estimator_update(0, state, t, w, bool(ok), params)
        out[k] = state[0, [E_OMEGA_HAT, E_OMEGA_DOT, E_OMEGA_DDOT, E_ESTIMATE_TIME_S]]
    return out.T


def tone_wheel_trace(angle_rad, speed_radps, duration_s, teeth=48):
    """Tone-wheel staircase of sample_sensor for a wheel with the given angle(t) and speed(t)."""
    params = SensorParams('tone_wheel', 1.0 / PERIOD_S, teeth, 1e-6, 0.0, 0.0, 0.0).as_array()
    state = initial_sensor_state(1)
    times = np.arange(int(round(duration_s / PERIOD_S)) + 1) * PERIOD_S
    measured = np.zeros(times.size)
    valid = np.zeros(times.size, dtype=bool)
    for k, t in enumerate(times):
        measured[k], valid[k] = sample_sensor(0, state, speed_radps(t), angle_rad(t), t, params)
    return times, measured, valid


def best_shift(estimate, truth, mask):
    """Shift (in samples) of ``estimate`` that best matches ``truth``, and the RMS error there."""
    best = (0, math.inf)
    for shift in range(40):
        keep = mask[shift:]
        error = estimate[shift:][keep] - truth[: truth.size - shift][keep]
        rms = math.sqrt(float(np.mean(error**2)))
        if rms < best[1]:
            best = (shift, rms)
    return best


@pytest.mark.parametrize('window', [3, 5, 21])
def test_quadratic_speed_is_exact_with_a_lag_of_half_the_window(window):
    # omega(t) = w0 + a t + b t^2: the centred parabola fit is exact at the window's centre
    w0, a, b = 19.75, -45.0, -300.0
    times = np.arange(100) * PERIOD_S
    omega_hat, omega_dot, omega_ddot, t_est = run_estimator(
        times, w0 + a * times + b * times**2, window
    )
    lag_s = 0.5 * (window - 1) * PERIOD_S
    full = slice(window - 1, None)
    np.testing.assert_allclose(times[full] - t_est[full], lag_s, atol=1e-9)
    centre = times[full] - lag_s
    np.testing.assert_allclose(omega_dot[full], a + 2.0 * b * centre, rtol=1e-7, atol=1e-6)
    np.testing.assert_allclose(omega_ddot[full], 2.0 * b, rtol=1e-6)
    np.testing.assert_allclose(omega_hat[full], w0 + a * centre + b * centre**2, rtol=1e-9)
    assert EstimatorParams(window).group_delay_samples() == pytest.approx(0.5 * (window - 1))


def test_jittered_stamps_are_fitted_at_their_own_times():
    rng = np.random.default_rng(3)
    times = np.arange(60) * PERIOD_S + rng.uniform(-0.3, 0.3, 60) * PERIOD_S
    a, b = -30.0, 150.0
    omega_hat, omega_dot, omega_ddot, t_est = run_estimator(
        times, 15.0 + a * times + b * times**2, 7
    )
    # the fit refers to the mean time of the window, whatever the spacing
    window_mean = np.convolve(times, np.ones(7) / 7, mode='valid')
    np.testing.assert_allclose(t_est[6:], window_mean, atol=1e-12)
    np.testing.assert_allclose(omega_dot[6:], a + 2.0 * b * t_est[6:], rtol=1e-6)
    np.testing.assert_allclose(omega_ddot[6:], 2.0 * b, rtol=1e-5)


def test_start_up_with_one_and_two_samples():
    omega_hat, omega_dot, omega_ddot, _ = run_estimator([0.0, 0.001], [10.0, 9.99], 5)
    assert (omega_hat[0], omega_dot[0], omega_ddot[0]) == (10.0, 0.0, 0.0)
    assert omega_dot[1] == pytest.approx(-10.0)  # a finite difference
    assert omega_ddot[1] == 0.0


def test_invalid_samples_are_skipped_and_keep_the_estimate():
    times = np.arange(12) * PERIOD_S
    speeds = 20.0 - 40.0 * times
    valid = np.ones(12, dtype=bool)
    valid[8] = False
    speeds[8] = 0.0  # what the tone-wheel sensor reports without an edge
    _, omega_dot, _, t_est = run_estimator(times, speeds, 5, valid)
    assert omega_dot[8] == omega_dot[7]
    assert t_est[8] == t_est[7]
    np.testing.assert_allclose(omega_dot[9:], -40.0, rtol=1e-9)


def test_window_can_shrink_at_run_time():
    state = initial_estimator_state(1)
    times = np.arange(30) * PERIOD_S
    for t in times[:20]:
        estimator_update(0, state, t, 20.0 - 40.0 * t, True, EstimatorParams(21).as_array())
    for t in times[20:]:
        estimator_update(0, state, t, 20.0 - 40.0 * t, True, EstimatorParams(5).as_array())
    assert state[0, E_LATEST_TIME_S] - state[0, E_ESTIMATE_TIME_S] == pytest.approx(0.002)
    assert state[0, E_OMEGA_DOT] == pytest.approx(-40.0)


def test_tone_wheel_ramp_needs_a_window_of_a_few_tooth_periods():
    # 25 km/h, decelerating at 45 rad/s^2 (15.8 m/s^2 at the rim): one tooth step every ~7 samples
    decel = 45.0
    times, measured, valid = tone_wheel_trace(
        lambda t: OMEGA0_RADPS * t - 0.5 * decel * t * t,
        lambda t: OMEGA0_RADPS - decel * t,
        0.25,
    )
    steps = np.count_nonzero(np.diff(measured[valid]))
    assert 25 < steps < 40  # a staircase: ~1 change per tooth, not one per sample
    keep = times > 0.05
    errors = {}
    for window in (5, 21):
        _, omega_dot, _, _ = run_estimator(times, measured, window, valid)
        errors[window] = math.sqrt(float(np.mean(((omega_dot[keep] + decel) * RADIUS_M) ** 2)))
    print(f'tone-wheel ramp: RMS error of -omega_dot R: {errors} m/s^2 (true 15.8)')
    assert errors[21] < 2.5
    assert errors[5] > 4.0 * errors[21]


def test_tone_wheel_lag_is_measured():
    # 8 Hz oscillation on a slow deceleration, like an ABS cycle
    w = 2.0 * math.pi * OSCILLATION_HZ
    times, measured, valid = tone_wheel_trace(
        lambda t: OMEGA0_RADPS * t - 10.0 * t * t - OSCILLATION_RADPS / w * (math.cos(w * t) - 1),
        lambda t: OMEGA0_RADPS - 20.0 * t + OSCILLATION_RADPS * math.sin(w * t),
        0.5,
    )
    truth = (-20.0 + OSCILLATION_RADPS * w * np.cos(w * times)) * RADIUS_M
    keep = times > 0.08
    lags = {}
    for window in (5, 21):
        _, omega_dot, _, _ = run_estimator(times, measured, window, valid)
        lags[window] = best_shift(omega_dot * RADIUS_M, truth, keep)
        # the ideal sensor's lag is the filter's group delay alone
        _, ideal_dot, _, _ = run_estimator(
            times, OMEGA0_RADPS - 20.0 * times + OSCILLATION_RADPS * np.sin(w * times), window
        )
        assert best_shift(ideal_dot * RADIUS_M, truth, keep)[0] == (window - 1) // 2
    print(f'tone-wheel lag [samples = ms at 1 kHz, RMS m/s^2 after the shift]: {lags}')
    assert 8 <= lags[5][0] <= 16
    assert 15 <= lags[21][0] <= 23
    assert lags[21][1] < 3.0


@pytest.mark.parametrize('window', [2, MAX_WINDOW_SAMPLES + 1, 5.5, True, math.nan])
def test_bad_window_is_refused_naming_the_value(window):
    with pytest.raises(ConfigError, match='window_samples'):
        EstimatorParams(window_samples=window)
