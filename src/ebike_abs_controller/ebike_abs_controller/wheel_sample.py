"""One wheel-speed sample as the controller receives it: the fields of ebike_abs_msgs/WheelSpeed.

The controller kernel (:func:`ebike_abs_controller.controller.controller_step`) takes one record of
:data:`WHEEL_SAMPLE_DTYPE` per wheel and sample. The fields are those a bike's sensor driver fills
in a WheelSpeed message (speed, validity and the raw tone-wheel fields), plus ``present``: False
where a wheel has no sensor stream at all (a bike without a rear sensor). The batch runner keeps
one (N,) array of them per wheel; a node converts each message with :func:`sample_from_message`.
"""

from __future__ import annotations

import numpy as np

WHEEL_SAMPLE_DTYPE = np.dtype(
    [
        ('speed_radps', np.float64),  # measured wheel angular speed
        ('valid', np.bool_),  # the sensor vouches for the speed
        ('present', np.bool_),  # the wheel has a sensor stream
        ('teeth_per_revolution', np.float64),  # tone-wheel teeth (0: not a tone wheel)
        ('edge_count', np.float64),  # tooth edges since the sensor started
        ('last_tooth_period_s', np.float64),  # time between the last two edges
        ('time_since_last_edge_s', np.float64),  # from the last edge to the sample
    ]
)


def empty_samples(count: int) -> np.ndarray:
    """(count,) samples of wheels without a sensor stream (``present`` False, speed NaN)."""
    samples = np.zeros(count, dtype=WHEEL_SAMPLE_DTYPE)
    samples['speed_radps'] = np.nan
    return samples


def wheel_sample(
    speed_radps: float,
    valid: bool = True,
    *,
    teeth_per_revolution: int = 0,
    edge_count: int = 0,
    last_tooth_period_s: float = 0.0,
    time_since_last_edge_s: float = 0.0,
) -> np.ndarray:
    """A (1,) sample array of a present wheel (fields as in ``ebike_abs_msgs/WheelSpeed``)."""
    sample = np.zeros(1, dtype=WHEEL_SAMPLE_DTYPE)
    row = sample[0]
    row['speed_radps'] = speed_radps
    row['valid'] = valid
    row['present'] = True
    row['teeth_per_revolution'] = teeth_per_revolution
    row['edge_count'] = edge_count
    row['last_tooth_period_s'] = last_tooth_period_s
    row['time_since_last_edge_s'] = time_since_last_edge_s
    return sample


def sample_from_message(message, out: np.ndarray) -> None:
    """Copy a ``WheelSpeed`` message into the (1,) sample array ``out`` (no allocation)."""
    row = out[0]
    row['speed_radps'] = message.wheel_speed_radps
    row['valid'] = message.valid
    row['present'] = True
    row['teeth_per_revolution'] = message.teeth_per_revolution
    row['edge_count'] = message.edge_count
    row['last_tooth_period_s'] = message.last_tooth_period_s
    row['time_since_last_edge_s'] = message.time_since_last_edge_s
