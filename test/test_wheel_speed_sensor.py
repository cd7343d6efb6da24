"""Wheel-speed sensor core: ideal mode, tone-wheel quantisation and staleness, latency, noise."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ebike_abs_controller.config import ConfigError
from ebike_abs_plant.wheel_speed_sensor import (
    initial_sensor_state,
    load_sensor_params,
    sample_sensor,
    sensor_fields,
)

PERIOD_S = 0.001
TEETH = 48
PITCH_RAD = 2.0 * math.pi / TEETH


def measure(speeds_radps: np.ndarray, seed: int = 0, **overrides) -> dict[str, np.ndarray]:
    """Sample a wheel whose speed per period is ``speeds_radps`` (angle integrated exactly)."""
    params = load_sensor_params(**overrides).as_array(seed)
    state = initial_sensor_state(1)
    angles = np.concatenate(([0.0], np.cumsum(0.5 * (speeds_radps[1:] + speeds_radps[:-1]))))
    angles *= PERIOD_S
    result = {'speed': [], 'valid': [], 'edges': [], 'period': [], 'since': []}
    for k, (speed, angle) in enumerate(zip(speeds_radps, angles, strict=True)):
        measured, valid = sample_sensor(0, state, speed, angle, k * PERIOD_S, params)
        fields = sensor_fields(state[0])
        result['speed'].append(measured)
        result['valid'].append(valid)
        result['edges'].append(fields['edge_count'])
        result['period'].append(fields['last_tooth_period_s'])
        result['since'].append(fields['time_since_last_edge_s'])
    return {name: np.array(values) for name, values in result.items()}


def tone_wheel(**overrides) -> dict:
    return {
        'mode': 'tone_wheel',
        'teeth_per_revolution': TEETH,
        'edge_timer_resolution_s': 0.0,
        'edge_jitter_s': 0.0,
        'latency_s': 0.0,
        **overrides,
    }


def test_ideal_mode_is_the_true_speed():
    speeds = np.random.default_rng(3).uniform(0.0, 80.0, 500)
    out = measure(speeds, mode='ideal', speed_noise_radps=0.0, latency_s=0.0)
    np.testing.assert_array_equal(out['speed'], speeds)
    assert out['valid'].all()
    assert not out['edges'].any() and not out['period'].any() and not out['since'].any()


def test_ideal_noise_is_seeded_white_noise():
    speeds = np.full(20000, 30.0)
    first = measure(speeds, seed=1, mode='ideal', speed_noise_radps=0.5, latency_s=0.0)
    error = first['speed'] - speeds
    assert abs(error.mean()) < 0.02 and error.std() == pytest.approx(0.5, rel=0.03)
    assert abs(np.corrcoef(error[1:], error[:-1])[0, 1]) < 0.03  # white
    again = measure(speeds, seed=1, mode='ideal', speed_noise_radps=0.5, latency_s=0.0)
    np.testing.assert_array_equal(first['speed'], again['speed'])
    other = measure(speeds, seed=2, mode='ideal', speed_noise_radps=0.5, latency_s=0.0)
    assert not np.allclose(first['speed'], other['speed'])


def test_tone_wheel_at_constant_speed_is_exact():
    speeds = np.full(400, 19.0)  # a tooth every 6.9 ms, not a whole number of samples
    out = measure(speeds, **tone_wheel())
    assert not out['valid'][:5].any()  # no speed before two edges
    assert out['valid'][-300:].all()
    np.testing.assert_allclose(out['speed'][out['valid']], 19.0, rtol=1e-9)
    assert out['edges'][-1] == math.floor(19.0 * 0.399 / PITCH_RAD)


def test_tone_wheel_changes_only_at_edges():
    speeds = np.linspace(10.0, 40.0, 400)  # speeding up: never stale
    out = measure(speeds, **tone_wheel(edge_timer_resolution_s=1e-6))
    valid = out['valid'][1:] & out['valid'][:-1]
    changed = (np.diff(out['speed']) != 0.0) & valid
    new_edge = np.diff(out['edges']) > 0
    assert changed.sum() > 30
    assert np.all(new_edge[changed])


def test_tone_wheel_quantised_by_the_timer():
    resolution = 1e-4
    speeds = np.full(2000, 33.0)
    out = measure(speeds, **tone_wheel(edge_timer_resolution_s=resolution))
    valid = out['valid'] & (out['since'] <= out['period'])
    assert valid.sum() > 1500
    ticks = PITCH_RAD / (out['speed'][valid] * resolution)  # tooth period in timer ticks
    np.testing.assert_allclose(ticks, np.round(ticks), atol=1e-6)
    # the error is bounded by one timer tick in the tooth period
    period = PITCH_RAD / 33.0
    bound = 33.0 * resolution / (period - resolution)
    assert np.abs(out['speed'][valid] - 33.0).max() <= bound * (1 + 1e-9)


def test_tone_wheel_error_grows_as_the_wheel_slows():
    time_s = np.arange(2000) * PERIOD_S
    speeds = 80.0 - 39.0 * time_s  # 80 -> 2 rad/s in 2 s
    out = measure(speeds, **tone_wheel(edge_timer_resolution_s=1e-6))
    valid = out['valid']
    error = np.abs(out['speed'] - speeds)
    fast = valid & (speeds > 50.0)
    slow = valid & (speeds < 10.0)
    assert error[slow].mean() > 5.0 * error[fast].mean()
    assert out['period'][slow].mean() > 5.0 * out['period'][fast].mean()  # staler as it slows


def test_tone_wheel_falls_to_zero_when_the_wheel_locks():
    speeds = np.concatenate((np.full(200, 20.0), np.zeros(800)))
    out = measure(speeds, **tone_wheel())
    after = out['speed'][300:]
    assert np.all(np.diff(after) <= 0.0)
    assert after[-1] < 0.2
    since = out['since'][300:]
    np.testing.assert_allclose(after, PITCH_RAD / since, rtol=1e-9)


@pytest.mark.parametrize('latency_samples', [1, 5, 32])
@pytest.mark.parametrize('mode', ['ideal', 'tone_wheel'])
def test_latency_delays_by_whole_samples(mode, latency_samples):
    speeds = 40.0 + 10.0 * np.sin(np.arange(600) * 0.02)
    extra = tone_wheel() if mode == 'tone_wheel' else {'mode': 'ideal', 'speed_noise_radps': 0.0}
    prompt = measure(speeds, **{**extra, 'latency_s': 0.0})
    late = measure(speeds, **{**extra, 'latency_s': latency_samples * PERIOD_S})
    n = latency_samples
    assert not late['valid'][:n].any() and np.all(late['speed'][:n] == 0.0)
    np.testing.assert_array_equal(late['speed'][n:], prompt['speed'][:-n])
    np.testing.assert_array_equal(late['valid'][n:], prompt['valid'][:-n])


def test_bad_settings_are_refused():
    with pytest.raises(ConfigError, match="'laser'"):
        load_sensor_params(mode='laser')
    with pytest.raises(ConfigError, match='latency_s 0.5 exceeds 32 sample periods'):
        load_sensor_params(latency_s=0.5)
    with pytest.raises(ConfigError, match='teeth_per_revolution: 0 must be at least 1'):
        load_sensor_params(teeth_per_revolution=0)
