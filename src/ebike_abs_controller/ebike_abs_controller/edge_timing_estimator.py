"""Wheel speed and acceleration from the tooth-edge timing of a tone wheel (or from clean samples).

A tone-wheel sensor (``ebike_abs_msgs/WheelSpeed`` with ``teeth_per_revolution`` > 0) knows the
wheel speed only at its tooth edges: each new edge ``k`` (``edge_count`` grew) measures the mean
speed over the last tooth period ``P_k`` (``last_tooth_period_s``),

    omega_k = (2 pi / n_teeth) / P_k    at the middle of that period,
    t_k = t_sample - time_since_last_edge_s - P_k / 2,

which is exact (up to the edge timer) for any speed that varies linearly within the period. The
1 kHz speed the sensor also reports is this value held from edge to edge, a staircase whose steps
a derivative of the samples turns into spikes of ``-omega_dot R`` of tens of m/s^2 (round 1's
spurious releases). This estimator works on the edges instead: it keeps the edge measurements
``(t_k, omega_k)`` and fits a straight line by least squares to those of the last ``window_s``
(at least ``min_points`` of them), which gives ``omega_dot`` (the slope) and ``omega_hat`` (the
line at the points' mean time); ``omega_now`` is the line extrapolated to the sample instant.

Between edges nothing is measured, but one bound is: while no edge has come for a time ``tau``
the wheel has turned less than one tooth, so its mean speed over ``tau`` is below
``pitch / tau``. ``omega_now`` is capped by it as soon as ``tau`` exceeds the last period (a
locking wheel's speed falls to 0 although no edge comes any more), and once ``tau`` exceeds
``overdue_factor`` periods the bound enters the fit as one more point, so the acceleration of a
locking wheel is seen too. (Up to ``overdue_factor`` = 2.5 periods a missing tooth explains the
silence, so that is the default.)

Edge glitches (a missing tooth doubles one period, a doubled edge splits one into two short ones)
are caught here, before they reach the fit: an edge measurement that departs from the line's
prediction by more than ``consistency_fraction omega + (consistency_accel_mps2 / R) P`` is held
back for one edge. If the next one is back on the line, the held one was a glitch and is dropped;
if the two held periods add up to one that is on the line, they were one period split by a doubled
edge and enter as that one; if the next one departs too, the wheel really changed speed and both
enter. Glitches come alone: a second glitch decision right after one (no consistent edge between
them) means the line is out of date (a wheel spinning up after a lock changes speed faster than the
line follows), and the line restarts from the two newest measurements. A real change is thus seen at
most one tooth period later, a single glitch never. A held edge is also released into the fit when
no further edge comes for ``overdue_factor`` periods.

Ideal sensor (``teeth_per_revolution`` = 0, the thesis's clean signal): every valid sample is a
point ``(t_sample, omega)`` and the line is fitted to those of the last ``ideal_window_s``.

Measured lag and noise (``test/test_edge_timing_estimator.py`` measures them; numbers for the
defaults, 48 teeth, 1 us edge timer, R = 0.3517 m, 1 kHz samples):

* synthetic edge train, 25 km/h decelerating at 15.8 m/s^2 with 2 us edge jitter: error of
  ``-omega_dot R`` 0.11 m/s^2 RMS; ``omega_hat`` lags the truth by half the window plus half a
  tooth period (13 ms at 25 km/h), ``omega_now`` by less than 1 ms;
* the plant's sensor model (``wheel_speed_sensor``, tone wheel) on a closed-loop wet stop:
  see the README section "Running cbm on a bike" for the lag and RMS numbers against the plant's
  true wheel acceleration.

Each wheel has one state record of :data:`EDGE_STATE_DTYPE`; the parameters are a record of
:data:`EDGE_PARAMS_DTYPE` (:meth:`EdgeEstimatorParams.record`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ebike_abs_controller.config import bounded
from ebike_abs_controller.gain_table import check_fields
from ebike_abs_controller.jit import njit

MAX_POINTS = 32  # edge (or sample) measurements kept per wheel

EDGE_STATE_DTYPE = np.dtype(
    [
        ('times_s', np.float64, (MAX_POINTS,)),  # measurement instants (ring buffer)
        ('speeds_radps', np.float64, (MAX_POINTS,)),  # measured speeds
        ('count', np.int64),  # points in the ring (at most MAX_POINTS)
        ('head', np.int64),  # slot the next point goes to
        ('last_edge_count', np.float64),  # edge_count of the last edge taken (0: none)
        ('last_edge_s', np.float64),  # instant of the last edge
        ('last_period_s', np.float64),  # last accepted tooth period (0: none yet)
        ('pending', np.bool_),  # an edge measurement is held back (module docstring)
        ('pending_time_s', np.float64),
        ('pending_speed_radps', np.float64),
        ('pending_period_s', np.float64),
        ('pending_edge_s', np.float64),
        ('valid', np.bool_),  # the estimates below rest on at least one point
        ('omega_hat_radps', np.float64),  # fitted line at estimate_time_s
        ('omega_dot_radps2', np.float64),  # its slope
        ('omega_ddot_radps3', np.float64),  # filtered change of the slope
        ('omega_now_radps', np.float64),  # the line at the newest sample, capped by pitch / tau
        ('estimate_time_s', np.float64),  # instant omega_hat refers to (mean time of the points)
        ('latest_time_s', np.float64),  # newest sample seen
        ('glitch_count', np.int64),  # edge measurements dropped or merged as glitches
        ('glitch_streak', np.int64),  # consecutive glitch decisions (2: the line is wrong)
    ]
)

EDGE_PARAMS_DTYPE = np.dtype(
    [
        ('window_s', np.float64),
        ('ideal_window_s', np.float64),
        ('min_points', np.float64),
        ('consistency_fraction', np.float64),
        ('consistency_accel_mps2', np.float64),
        ('overdue_factor', np.float64),
    ]
)


@dataclass(frozen=True)
class EdgeEstimatorParams:
    """Settings of the edge-timing estimator (module docstring).

    Attributes
    ----------
    window_s : float
        Tone wheel: edge measurements of this last stretch of time are fitted.
    ideal_window_s : float
        Ideal sensor: samples of this last stretch of time are fitted.
    min_points : int
        At least this many measurements are fitted, however old (low speeds: few edges).
    consistency_fraction : float
        Relative departure from the line an edge measurement may have without being held back.
    consistency_accel_mps2 : float
        Plus this rim acceleration times its tooth period.
    overdue_factor : float
        Tooth periods without an edge after which the pitch / tau bound enters the fit.
    """

    window_s: float = bounded(0.0, 0.5, strict_min=True)
    ideal_window_s: float = bounded(0.0, 0.5, strict_min=True)
    min_points: int = bounded(2, MAX_POINTS)
    consistency_fraction: float = bounded(0.0, 1.0)
    consistency_accel_mps2: float = bounded(0.0, 1e4)
    overdue_factor: float = bounded(1.0, 100.0)

    def __post_init__(self) -> None:
        check_fields(self, 'edge estimator')

    def record(self) -> np.ndarray:
        """0-d record of :data:`EDGE_PARAMS_DTYPE`."""
        values = np.zeros((), dtype=EDGE_PARAMS_DTYPE)
        for name in EDGE_PARAMS_DTYPE.names:
            values[name] = getattr(self, name)
        return values


def initial_edge_state(count: int) -> np.ndarray:
    """(count,) estimator states: nothing measured."""
    return np.zeros(count, dtype=EDGE_STATE_DTYPE)


@njit
def reset_estimate(est):
    """Forget every measurement (after a fault or a new sensor session)."""
    est.count = 0
    est.head = 0
    est.last_edge_count = 0.0
    est.last_edge_s = 0.0
    est.last_period_s = 0.0
    est.pending = False
    est.glitch_streak = 0
    est.valid = False
    est.omega_dot_radps2 = 0.0
    est.omega_ddot_radps3 = 0.0


@njit
def _push(est, time_s, speed_radps):
    est.times_s[est.head] = time_s
    est.speeds_radps[est.head] = speed_radps
    est.head = (est.head + 1) % MAX_POINTS
    est.count = min(est.count + 1, MAX_POINTS)


@njit
def _line_at(est, time_s):
    """The current line at ``time_s``."""
    return est.omega_hat_radps + est.omega_dot_radps2 * (time_s - est.estimate_time_s)


@njit
def _fit(est, window_s, min_points, extra_time_s, extra_speed_radps):
    """Least-squares line through the newest points (plus one extra point if its time is finite)."""
    newest = (est.head - 1) % MAX_POINTS
    newest_s = est.times_s[newest]
    if math.isfinite(extra_time_s):
        newest_s = max(newest_s, extra_time_s)
    n = 0
    sum_t = 0.0
    sum_w = 0.0
    if math.isfinite(extra_time_s):
        n = 1
        sum_t = extra_time_s - newest_s
        sum_w = extra_speed_radps
    used = 0
    for k in range(est.count):
        slot = (newest - k) % MAX_POINTS
        age_s = newest_s - est.times_s[slot]
        if age_s > window_s and used >= min_points:
            break
        sum_t += est.times_s[slot] - newest_s
        sum_w += est.speeds_radps[slot]
        n += 1
        used += 1
    if n == 0:
        return
    mean_t = sum_t / n
    mean_w = sum_w / n
    sxx = 0.0
    sxy = 0.0
    if math.isfinite(extra_time_s):
        dt = extra_time_s - newest_s - mean_t
        sxx += dt * dt
        sxy += dt * (extra_speed_radps - mean_w)
    for k in range(used):
        slot = (newest - k) % MAX_POINTS
        dt = est.times_s[slot] - newest_s - mean_t
        sxx += dt * dt
        sxy += dt * (est.speeds_radps[slot] - mean_w)
    slope = sxy / sxx if sxx > 1e-12 else 0.0
    previous_slope = est.omega_dot_radps2
    previous_time_s = est.estimate_time_s
    time_s = newest_s + mean_t
    if est.valid and time_s > previous_time_s + 1e-9:
        raw_jerk = (slope - previous_slope) / (time_s - previous_time_s)
        weight = min((time_s - previous_time_s) / max(window_s, 1e-6), 1.0)
        est.omega_ddot_radps3 += weight * (raw_jerk - est.omega_ddot_radps3)
    est.omega_hat_radps = mean_w
    est.omega_dot_radps2 = slope
    est.estimate_time_s = time_s
    est.valid = True


@njit
def _departs(est, time_s, speed_radps, period_s, radius_m, params):
    predicted = _line_at(est, time_s)
    allowed = params.consistency_fraction * abs(predicted)
    allowed += params.consistency_accel_mps2 / radius_m * period_s
    return abs(speed_radps - predicted) > allowed


@njit
def _take_edge(est, pitch_rad, edge_s, period_s, radius_m, params):
    """Judge and store one edge measurement (module docstring: glitches)."""
    speed = pitch_rad / period_s
    mid_s = edge_s - 0.5 * period_s
    if est.count < 2 or not est.valid:
        _push(est, mid_s, speed)
        est.last_period_s = period_s
        return
    departs = _departs(est, mid_s, speed, period_s, radius_m, params)
    if not est.pending:
        if departs:
            est.pending = True
            est.pending_time_s = mid_s
            est.pending_speed_radps = speed
            est.pending_period_s = period_s
            est.pending_edge_s = edge_s
        else:
            est.glitch_streak = max(est.glitch_streak - 1, 0)
            _push(est, mid_s, speed)
            est.last_period_s = period_s
        return
    est.pending = False
    merged_period_s = est.pending_period_s + period_s
    merged_mid_s = edge_s - 0.5 * merged_period_s
    merged_speed = pitch_rad / merged_period_s
    both_fast = speed > _line_at(est, mid_s) and est.pending_speed_radps > _line_at(
        est, est.pending_time_s
    )
    doubled = (
        departs
        and both_fast
        and not _departs(est, merged_mid_s, merged_speed, merged_period_s, radius_m, params)
    )
    if (doubled or not departs) and est.glitch_streak > 0:
        # glitches come alone: a second one in a row means the line itself is out of date (the
        # wheel changed speed faster than it followed, e.g. spinning up after a lock), so the
        # line restarts from the held and the new measurement
        est.glitch_streak = 0
        est.count = 0
        _push(est, est.pending_time_s, est.pending_speed_radps)
        _push(est, mid_s, speed)
        est.last_period_s = period_s
    elif doubled:
        est.glitch_count += 1  # a doubled edge split one period in two
        est.glitch_streak += 1
        _push(est, merged_mid_s, merged_speed)
        est.last_period_s = merged_period_s
    elif not departs:
        est.glitch_count += 1  # the held measurement was a glitch (e.g. a missing tooth)
        est.glitch_streak += 1
        _push(est, mid_s, speed)
        est.last_period_s = period_s
    else:  # both depart: the wheel really changed speed
        est.glitch_streak = 0
        _push(est, est.pending_time_s, est.pending_speed_radps)
        _push(est, mid_s, speed)
        est.last_period_s = period_s


@njit
def update_estimate(est, time_s, sample, radius_m, params):
    """Take one (plausible) sample of one wheel and refresh its estimates.

    Parameters
    ----------
    est : record of EDGE_STATE_DTYPE
        Updated in place.
    time_s : float
        Sample stamp (increasing).
    sample : record of WHEEL_SAMPLE_DTYPE
        The sample; tone-wheel fields used when ``teeth_per_revolution`` > 0.
    radius_m : float
        Wheel radius (the consistency allowance is a rim acceleration).
    params : record of EDGE_PARAMS_DTYPE
    """
    est.latest_time_s = time_s
    teeth = sample.teeth_per_revolution
    if teeth <= 0.0:
        if not sample.valid:
            return
        _push(est, time_s, sample.speed_radps)
        _fit(est, params.ideal_window_s, 2, np.inf, 0.0)
        est.omega_now_radps = max(_line_at(est, time_s), 0.0)
        return
    pitch_rad = 2.0 * math.pi / teeth
    if sample.edge_count < est.last_edge_count:
        reset_estimate(est)  # a new sensor session counts its edges from 0
    refit = False
    if sample.edge_count > est.last_edge_count:
        edge_s = time_s - sample.time_since_last_edge_s
        if sample.last_tooth_period_s > 0.0 and est.last_edge_count > 0.0:
            _take_edge(est, pitch_rad, edge_s, sample.last_tooth_period_s, radius_m, params)
            refit = True
        est.last_edge_count = sample.edge_count
        est.last_edge_s = edge_s
    if est.count == 0:
        est.omega_now_radps = 0.0
        return
    silent_s = time_s - est.last_edge_s
    if est.pending and silent_s > params.overdue_factor * est.pending_period_s:
        est.pending = False  # no edge came to contradict it: the slowing was real
        _push(est, est.pending_time_s, est.pending_speed_radps)
        est.last_period_s = est.pending_period_s
        refit = True
    overdue = est.last_period_s > 0.0 and silent_s > params.overdue_factor * est.last_period_s
    if overdue:
        _fit(
            est,
            params.window_s,
            params.min_points,
            est.last_edge_s + 0.5 * silent_s,
            pitch_rad / silent_s,
        )
    elif refit:
        _fit(est, params.window_s, params.min_points, np.inf, 0.0)
    omega_now = max(_line_at(est, time_s), 0.0)
    if est.last_period_s > 0.0 and silent_s > est.last_period_s:
        omega_now = min(omega_now, pitch_rad / silent_s)
    est.omega_now_radps = omega_now
