"""Wheel angular acceleration and jerk from the measured wheel speed (input of the CBM, table 3.1).

The CBM boundaries need ``omega_dot`` (P1-P3, R3, R5) and ``omega_ddot`` (R4, R5), but the
controller only gets stamped wheel-speed samples ``(t_k, omega_k, valid_k)``. This estimator fits a
parabola ``omega(t) ~ a + b tau + c tau^2`` by least squares to the last ``M`` valid samples, with
``tau = t - t_bar`` measured from the samples' mean time ``t_bar``, and reports

* ``omega_hat = a``, ``omega_dot = b``, ``omega_ddot = 2 c``, all at the instant ``t_bar``.

Why this filter
---------------
* For equally spaced samples it is the centred Savitzky-Golay filter: a symmetric FIR filter, so
  it has linear phase and one exact group delay, ``(M - 1) / 2`` sample periods, for every
  frequency. Its output is exact, only delayed, for any quadratic ``omega(t)``. Evaluating the
  parabola at the newest sample instead would remove that delay for quadratics, but it is not
  linear phase and its white-noise gain on ``omega_dot`` is 3.5 (M = 5) to 3.8 (M = 21) times
  larger, so the centred estimate is used.
* It uses the samples' own time stamps, so jittered or missing samples (wall-clock operation,
  rejected samples) are fitted correctly; only ``valid`` samples enter the window.
* Robust to tone-wheel quantisation when the window spans a few tooth periods. The tone-wheel
  signal is a staircase that only changes at tooth edges (~150 edges/s at 25 km/h with 48 teeth,
  one step every ~6.6 samples at 1 kHz): a window shorter than a step sees a flat line between
  edges and a jump at each edge; a least-squares fit over ``M >= 3`` tooth periods averages the
  steps out. Measured on :func:`ebike_abs_plant.wheel_speed_sensor.sample_sensor` (48 teeth,
  1 kHz, 1 us edge timer, 19.75 rad/s = 25 km/h decelerating at 45 rad/s^2, i.e. 15.8 m/s^2 at
  R = 0.3517 m): RMS error of ``-omega_dot R`` 19 m/s^2 with ``M = 5``, 6.5 m/s^2 with
  ``M = 11``, 1.4 m/s^2 with ``M = 21``.
* Cheap and bounded: ``O(M)`` scalar operations per sample on a ring buffer in the state row.

Lag (group delay)
-----------------
Ideal sensor: exactly ``(M - 1) / 2`` samples, i.e. 2 samples = 2 ms at 1 kHz with the default
``M = 5`` (10 ms with ``M = 21``); the tests check it to 1e-9 s on a quadratic ``omega(t)``.
Column ``E_ESTIMATE_TIME_S`` holds the instant ``t_bar`` the estimates refer to, so the lag
``t_k - t_bar`` is also known at run time. The tone wheel adds its own delay: each value is the
mean speed over the last tooth period, published at the first sample after the edge and held
until the next one, roughly one tooth period behind. Measured as the best-fit shift against the
true ``omega_dot`` (48 teeth, 1 kHz, 20 -> 10 rad/s with an 8 Hz, 50 rad/s^2 oscillation): 12 ms
with ``M = 5`` (RMS error 17 m/s^2 after the shift), 19 ms with ``M = 21`` (1.8 m/s^2).

State of episode ``i``: one row of shape (ESTIMATOR_STATE_COUNT,), columns ``E_*``; parameters: a
vector built by :meth:`EstimatorParams.as_array`, indices ``EP_*``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ebike_abs_controller.config import bounded
from ebike_abs_controller.gain_table import check_fields
from ebike_abs_controller.jit import njit

MAX_WINDOW_SAMPLES = 64

# parameter vector indices
EP_WINDOW_SAMPLES = 0
ESTIMATOR_PARAM_COUNT = 1

# state columns
E_OMEGA_HAT = 0  # fitted wheel speed at E_ESTIMATE_TIME_S [rad/s]
E_OMEGA_DOT = 1  # fitted wheel angular acceleration [rad/s^2]
E_OMEGA_DDOT = 2  # fitted wheel angular jerk [rad/s^3]
E_ESTIMATE_TIME_S = 3  # instant the estimates refer to (mean time of the window)
E_LATEST_TIME_S = 4  # time of the newest valid sample
E_SAMPLE_COUNT = 5  # valid samples in the ring buffer (at most MAX_WINDOW_SAMPLES)
E_HEAD = 6  # ring-buffer slot the next sample goes to
E_TIMES = 7  # MAX_WINDOW_SAMPLES sample times follow, then as many speeds
E_SPEEDS = E_TIMES + MAX_WINDOW_SAMPLES
ESTIMATOR_STATE_COUNT = E_SPEEDS + MAX_WINDOW_SAMPLES

_SINGULAR_RATIO = 1e-9  # below this the 3x3 normal equations count as singular


@dataclass(frozen=True)
class EstimatorParams:
    """Settings of the least-squares wheel-acceleration estimator.

    Attributes
    ----------
    window_samples : int
        Number ``M`` of most recent valid samples fitted (3 ... MAX_WINDOW_SAMPLES). Group delay
        ``(M - 1) / 2`` sample periods. 5 (2 ms lag at 1 kHz) suits the ideal sensor; a tone
        wheel needs a window of a few tooth periods (e.g. 21 at 1 kHz, 48 teeth).
    """

    window_samples: int = bounded(3, MAX_WINDOW_SAMPLES)

    def __post_init__(self) -> None:
        check_fields(self, 'estimator')

    def as_array(self) -> np.ndarray:
        """Parameter vector of shape (ESTIMATOR_PARAM_COUNT,) for the kernels."""
        values = np.zeros(ESTIMATOR_PARAM_COUNT)
        values[EP_WINDOW_SAMPLES] = self.window_samples
        return values

    def group_delay_samples(self) -> float:
        """Group delay of the estimates for equally spaced samples, ``(M - 1) / 2`` samples."""
        return 0.5 * (self.window_samples - 1)


def initial_estimator_state(count: int) -> np.ndarray:
    """Estimator state of shape (count, ESTIMATOR_STATE_COUNT): no sample yet, estimates 0."""
    return np.zeros((count, ESTIMATOR_STATE_COUNT))


@njit
def _fit_window(row, count):
    """Least-squares parabola through the newest ``count`` samples of ``row``'s ring buffer."""
    newest = (int(row[E_HEAD]) - 1) % MAX_WINDOW_SAMPLES
    latest_s = row[E_TIMES + newest]
    mean_offset_s = 0.0
    for k in range(count):
        slot = (newest - k) % MAX_WINDOW_SAMPLES
        mean_offset_s += row[E_TIMES + slot] - latest_s
    mean_offset_s /= count
    s2 = 0.0
    s3 = 0.0
    s4 = 0.0
    y0 = 0.0
    y1 = 0.0
    y2 = 0.0
    for k in range(count):
        slot = (newest - k) % MAX_WINDOW_SAMPLES
        tau = row[E_TIMES + slot] - latest_s - mean_offset_s
        y = row[E_SPEEDS + slot]
        tau2 = tau * tau
        s2 += tau2
        s3 += tau2 * tau
        s4 += tau2 * tau2
        y0 += y
        y1 += y * tau
        y2 += y * tau2
    # normal equations [n 0 s2; 0 s2 s3; s2 s3 s4] (a, b, c) = (y0, y1, y2), by Cramer's rule
    n = float(count)
    det = n * (s2 * s4 - s3 * s3) - s2 * s2 * s2
    if count >= 3 and det > _SINGULAR_RATIO * n * s2 * s4:
        a = (y0 * (s2 * s4 - s3 * s3) + s2 * (y1 * s3 - s2 * y2)) / det
        b = (n * (y1 * s4 - s3 * y2) + y0 * s2 * s3 - s2 * s2 * y1) / det
        c = (n * (s2 * y2 - y1 * s3) - y0 * s2 * s2) / det
    elif s2 > 0.0:  # two distinct instants: a straight line
        a = y0 / n
        b = y1 / s2
        c = 0.0
    else:
        a = y0 / n
        b = 0.0
        c = 0.0
    row[E_OMEGA_HAT] = a
    row[E_OMEGA_DOT] = b
    row[E_OMEGA_DDOT] = 2.0 * c
    row[E_ESTIMATE_TIME_S] = latest_s + mean_offset_s
    row[E_LATEST_TIME_S] = latest_s


@njit
def estimator_update(i, state, time_s, omega_radps, valid, params):
    """Take the wheel-speed sample of episode ``i`` and refresh its estimates.

    Parameters
    ----------
    i : int
        Episode (row of ``state``).
    state : (N, ESTIMATOR_STATE_COUNT) float64
        Estimator states, updated in place (columns ``E_*``).
    time_s : float
        Sample time stamp; must increase from sample to sample (the caller checks it).
    omega_radps : float
        Measured wheel angular speed.
    valid : bool
        False when the sensor has no speed (e.g. before the second tooth edge): the sample is
        skipped and the estimates keep their previous values.
    params : (ESTIMATOR_PARAM_COUNT,) float64
        From :meth:`EstimatorParams.as_array`.

    With one sample in the window the acceleration is 0; with two, a finite difference (jerk 0).
    """
    estimator_update_row(state[i], time_s, omega_radps, valid, params)


@njit
def estimator_update_row(row, time_s, omega_radps, valid, params):
    """:func:`estimator_update` on one episode's state row (ESTIMATOR_STATE_COUNT,)."""
    if not valid:
        return
    head = int(row[E_HEAD])
    row[E_TIMES + head] = time_s
    row[E_SPEEDS + head] = omega_radps
    row[E_HEAD] = (head + 1) % MAX_WINDOW_SAMPLES
    count = min(int(row[E_SAMPLE_COUNT]) + 1, MAX_WINDOW_SAMPLES)
    row[E_SAMPLE_COUNT] = count
    _fit_window(row, min(count, int(params[EP_WINDOW_SAMPLES])))
