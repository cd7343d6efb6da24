"""Wheel-speed sensor model: the only measurement the ABS controller gets.

Two modes (``config/sensor.yaml``):

``ideal``
    the thesis's clean signal: the true wheel speed at the sample instant, plus optional white
    noise of standard deviation ``speed_noise_radps``.
``tone_wheel``
    a real sensor: a toothed wheel with ``teeth_per_revolution`` teeth passes a pick-up; each
    tooth edge is time-stamped (to ``edge_timer_resolution_s``, with Gaussian timing jitter
    ``edge_jitter_s``) and the speed is the tooth pitch over the time between the last two edges,
    ``omega = (2 pi / n_teeth) / (t_k - t_{k-1})``. It only changes when an edge arrives, so its
    resolution and staleness grow as the wheel slows. While no edge arrives for longer than the
    last tooth period, the speed is bounded by ``pitch / (t - t_last_edge)`` and so falls toward
    zero when the wheel locks. Edge instants are interpolated linearly in the wheel angle between
    two samples.

Both modes can delay their output by ``latency_s`` (rounded to whole sample periods).
The noise is a deterministic function of (seed, sample or edge index), so a batch of episodes and
a single node produce the same measurement for the same seed. The tone wheel is the default
(``config/sensor.yaml``); ``ideal`` is the thesis-comparison mode.

Front and rear wheel each have a sensor of these settings with their own state; the rear one's
noise seed is :func:`rear_sensor_seed` of the episode's seed, so that the two wheels' edge noise
is independent and still reproducible.
State of episode i: one row of shape (SENSOR_STATE_COUNT,), columns ``W_*``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ebike_abs_controller.config import ConfigError, bounded, config_path, from_mapping, load_yaml
from ebike_abs_controller.jit import njit

PACKAGE = 'ebike_abs_plant'
MODES = ('ideal', 'tone_wheel')
MODE_IDEAL = 0
MODE_TONE_WHEEL = 1
MAX_LATENCY_SAMPLES = 32

# parameter vector indices
WP_MODE = 0
WP_PERIOD_S = 1
WP_PITCH_RAD = 2
WP_TIMER_RESOLUTION_S = 3
WP_EDGE_JITTER_S = 4
WP_LATENCY_SAMPLES = 5
WP_SPEED_NOISE_RADPS = 6
WP_SEED = 7
SENSOR_PARAM_COUNT = 8

# state columns
W_STARTED = 0
W_LAST_ANGLE_RAD = 1
W_LAST_TIME_S = 2
W_EDGE_COUNT = 3
W_LAST_EDGE_S = 4
W_PREVIOUS_EDGE_S = 5
W_SAMPLE_COUNT = 6
W_LAST_PERIOD_S = 7
W_BUFFER = 8  # MAX_LATENCY_SAMPLES slots of (speed, valid) pairs follow
SENSOR_STATE_COUNT = W_BUFFER + 2 * MAX_LATENCY_SAMPLES


@dataclass(frozen=True)
class SensorParams:
    """Wheel-speed sensor settings (``config/sensor.yaml``)."""

    mode: str
    sample_rate_hz: float = bounded(0.0, strict_min=True)
    teeth_per_revolution: int = bounded(1, 10000)
    edge_timer_resolution_s: float = bounded(0.0, 0.01)
    edge_jitter_s: float = bounded(0.0, 0.01)
    latency_s: float = bounded(0.0, 1.0)
    speed_noise_radps: float = bounded(0.0, 100.0)

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f'sensor mode {self.mode!r} is not one of {list(MODES)}')
        if self.latency_samples > MAX_LATENCY_SAMPLES:
            raise ConfigError(
                f'sensor latency_s {self.latency_s} exceeds {MAX_LATENCY_SAMPLES} sample periods'
            )

    @property
    def period_s(self) -> float:
        """Sample period."""
        return 1.0 / self.sample_rate_hz

    @property
    def latency_samples(self) -> int:
        """Output delay in whole sample periods."""
        return int(round(self.latency_s * self.sample_rate_hz))

    def as_array(self, seed: int = 0) -> np.ndarray:
        """Parameter vector of shape (SENSOR_PARAM_COUNT,) for the kernels."""
        values = np.zeros(SENSOR_PARAM_COUNT)
        values[WP_MODE] = MODES.index(self.mode)
        values[WP_PERIOD_S] = self.period_s
        values[WP_PITCH_RAD] = 2.0 * math.pi / self.teeth_per_revolution
        values[WP_TIMER_RESOLUTION_S] = self.edge_timer_resolution_s
        values[WP_EDGE_JITTER_S] = self.edge_jitter_s
        values[WP_LATENCY_SAMPLES] = self.latency_samples
        values[WP_SPEED_NOISE_RADPS] = self.speed_noise_radps
        values[WP_SEED] = seed % 2**31
        return values


def load_sensor_params(path: str | Path | None = None, **overrides) -> SensorParams:
    """Load :class:`SensorParams` (default: the installed ``config/sensor.yaml``)."""
    path = Path(path) if path is not None else config_path(PACKAGE, 'sensor.yaml')
    data = load_yaml(path)
    data.update(overrides)
    return from_mapping(SensorParams, data, str(path))


def rear_sensor_seed(seed: int) -> int:
    """Noise seed of the rear wheel's sensor, derived from the episode (front sensor) seed.

    An odd multiplier and an offset mix the seed (mod 2^31), so the rear noise of seed ``s`` is
    not the front noise of a nearby seed; the batch runner and the sensor node both use this.
    """
    return (int(seed) * 2654435761 + 0x5EED) % 2**31


def initial_sensor_state(count: int) -> np.ndarray:
    """Sensor state of shape (count, SENSOR_STATE_COUNT): nothing measured yet."""
    return np.zeros((count, SENSOR_STATE_COUNT))


_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)


@njit
def _unit_uniform(seed: float, index: float) -> float:
    """Deterministic uniform number in (0, 1) from (seed, index): the splitmix64 finaliser."""
    z = np.uint64(int(seed)) * _GOLDEN + np.uint64(int(index)) + _GOLDEN
    z = (z ^ (z >> np.uint64(30))) * _MIX1
    z = (z ^ (z >> np.uint64(27))) * _MIX2
    z = z ^ (z >> np.uint64(31))
    return (float(z >> np.uint64(11)) + 0.5) / 9007199254740992.0


@njit
def standard_normal(seed: float, index: float) -> float:
    """Deterministic standard-normal number from (seed, index) by the Box-Muller transform."""
    u1 = _unit_uniform(seed, 2.0 * index)
    u2 = _unit_uniform(seed + 7919.0, 2.0 * index + 1.0)
    return math.sqrt(-2.0 * math.log(u1)) * math.cos(2.0 * math.pi * u2)


@njit
def _tone_wheel(row, angle_rad, time_s, params):
    """Register the tooth edges passed since the last sample; return (speed, valid)."""
    pitch = params[WP_PITCH_RAD]
    if row[W_STARTED] == 0.0:
        row[W_STARTED] = 1.0
        row[W_LAST_ANGLE_RAD] = angle_rad
        row[W_LAST_TIME_S] = time_s
        row[W_LAST_EDGE_S] = -1.0
        row[W_PREVIOUS_EDGE_S] = -1.0
        return 0.0, False
    first = math.floor(row[W_LAST_ANGLE_RAD] / pitch) + 1.0
    last = math.floor(angle_rad / pitch)
    swept = angle_rad - row[W_LAST_ANGLE_RAD]
    tooth = first
    while tooth <= last and swept > 0.0:
        fraction = (tooth * pitch - row[W_LAST_ANGLE_RAD]) / swept
        edge_s = row[W_LAST_TIME_S] + fraction * (time_s - row[W_LAST_TIME_S])
        if params[WP_EDGE_JITTER_S] > 0.0:
            edge_s += params[WP_EDGE_JITTER_S] * standard_normal(params[WP_SEED], tooth)
        resolution = params[WP_TIMER_RESOLUTION_S]
        if resolution > 0.0:
            edge_s = math.floor(edge_s / resolution) * resolution
        if edge_s > row[W_LAST_EDGE_S]:
            row[W_PREVIOUS_EDGE_S] = row[W_LAST_EDGE_S]
            row[W_LAST_EDGE_S] = edge_s
            row[W_EDGE_COUNT] += 1.0
            if row[W_PREVIOUS_EDGE_S] >= 0.0:
                row[W_LAST_PERIOD_S] = row[W_LAST_EDGE_S] - row[W_PREVIOUS_EDGE_S]
        tooth += 1.0
    row[W_LAST_ANGLE_RAD] = angle_rad
    row[W_LAST_TIME_S] = time_s
    if row[W_LAST_PERIOD_S] <= 0.0:
        return 0.0, False
    period = max(row[W_LAST_PERIOD_S], time_s - row[W_LAST_EDGE_S])
    return pitch / period, True


@njit
def sample_sensor(i, state, wheel_speed_radps, wheel_angle_rad, time_s, params):
    """Take sample of episode ``i`` at ``time_s``; returns (measured speed [rad/s], valid).

    ``wheel_speed_radps`` and ``wheel_angle_rad`` are the plant's true values at ``time_s``.
    """
    row = state[i]
    sample_index = row[W_SAMPLE_COUNT]
    if params[WP_MODE] == MODE_IDEAL:
        speed = wheel_speed_radps
        if params[WP_SPEED_NOISE_RADPS] > 0.0:
            speed += params[WP_SPEED_NOISE_RADPS] * standard_normal(params[WP_SEED], sample_index)
        valid = True
    else:
        speed, valid = _tone_wheel(row, wheel_angle_rad, time_s, params)
    row[W_SAMPLE_COUNT] = sample_index + 1.0
    latency = int(params[WP_LATENCY_SAMPLES])
    if latency == 0:
        return speed, valid
    # a ring of `latency` slots: the slot read now was written `latency` samples ago
    slot = W_BUFFER + 2 * (int(sample_index) % latency)
    delayed_speed, delayed_valid = row[slot], row[slot + 1] > 0.5
    row[slot] = speed
    row[slot + 1] = 1.0 if valid else 0.0
    if sample_index < latency:
        return 0.0, False
    return delayed_speed, delayed_valid


@njit
def fill_sample(out, state_row, speed_radps, valid, params):
    """Write one controller input record (``WHEEL_SAMPLE_DTYPE``) of this sensor.

    ``speed_radps`` and ``valid`` are what :func:`sample_sensor` returned; the raw tone-wheel
    fields come from the sensor state ``state_row`` (zero in the ideal mode), as in
    :func:`sensor_fields`.
    """
    out.speed_radps = speed_radps
    out.valid = valid
    out.present = True
    if params[WP_MODE] == MODE_TONE_WHEEL:
        out.teeth_per_revolution = round(2.0 * math.pi / params[WP_PITCH_RAD])
        out.edge_count = state_row[W_EDGE_COUNT]
        out.last_tooth_period_s = max(state_row[W_LAST_PERIOD_S], 0.0)
        if state_row[W_LAST_EDGE_S] >= 0.0:
            out.time_since_last_edge_s = max(
                state_row[W_LAST_TIME_S] - state_row[W_LAST_EDGE_S], 0.0
            )
        else:
            out.time_since_last_edge_s = 0.0


def sensor_fields(state_row: np.ndarray) -> dict[str, float]:
    """Raw tone-wheel fields of one episode for the WheelSpeed message."""
    return {
        'edge_count': int(state_row[W_EDGE_COUNT]),
        'last_tooth_period_s': float(max(state_row[W_LAST_PERIOD_S], 0.0)),
        'time_since_last_edge_s': float(
            max(state_row[W_LAST_TIME_S] - state_row[W_LAST_EDGE_S], 0.0)
            if state_row[W_LAST_EDGE_S] >= 0.0
            else 0.0
        ),
    }
