"""Plausibility gate of the wheel-speed stream: a glitch never reaches the estimator.

A real wheel-speed sensor glitches: electromagnetic interference, a missing or doubled tooth edge,
a corrupted frame. Every sample therefore passes this gate before it may enter the estimate
(:mod:`~ebike_abs_controller.edge_timing_estimator`). A sample is **implausible** when

* its speed is not finite, negative or above ``max_speed_mps / R`` (144 km/h by default), or
* it contradicts itself (a tone-wheel sample whose speed is not the tooth pitch over the tooth
  period it reports), or
* it differs from the last accepted sample by more than a wheel can change its speed in the time
  between them: ``|omega - omega_last| > (a_max / R) (t - t_last) + tolerance / R``.

``a_max`` is the largest circumferential (rim) acceleration of a real wheel. A locking wheel
decelerates at 100-300 m/s^2 at the rim (the brake torque minus the tyre torque over the wheel
inertia: (437 N m - 0.1 x 480 N x 0.35 m) / 0.157 kg m^2 x 0.35 m = 940 m/s^2 is the bound of this
bike at 70 bar on ice, reached only with a step of the full pressure onto a free wheel), and a
released wheel spins up at no more than the tyre force allows (mu F_z R^2 / J: 1.0 x 1200 N x
0.124 m^2 / 0.157 kg m^2 = 950 m/s^2 on dry). The default, 1500 m/s^2, is above both with margin,
so a real lock-up passes unchanged (and is caught as fast as without the gate), while a spike of
+10 % at 60 rad/s (6 rad/s in 1 ms: 2100 m/s^2 at R = 0.35 m) or more does not. The tolerance
covers the quantisation of a tone-wheel speed, which changes by one tooth-to-tooth step at once.

An implausible sample is counted (``rejected_count``) and skipped; the last accepted one stays
the anchor, so the allowance grows with the time since it (a true jump is accepted once the wheel
could have got there). A stream that stays implausible for ``fault_after_s`` raises
``fault``: the controller commands APPLY (plain rider braking), the gate re-anchors at the newest
sample and the fault clears after ``recovery_s`` of consecutive plausible samples.

State: one record of :data:`GATE_STATE_DTYPE` per wheel and episode; parameters: a record of
:data:`GATE_PARAMS_DTYPE` (:meth:`GateParams.record`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ebike_abs_controller.config import bounded
from ebike_abs_controller.gain_table import check_fields
from ebike_abs_controller.jit import njit

GATE_STATE_DTYPE = np.dtype(
    [
        ('anchored', np.bool_),  # a sample was accepted since the start or the last re-anchor
        ('last_speed_radps', np.float64),  # last accepted speed
        ('last_time_s', np.float64),  # its time stamp
        ('rejected_since_s', np.float64),  # time of the first of the current run of rejections
        ('rejecting', np.bool_),  # the last sample was rejected
        ('fault', np.bool_),  # persistent implausibility: APPLY until recovered
        ('recovering_since_s', np.float64),  # first plausible sample after the re-anchor
        ('rejected_count', np.int64),  # implausible samples since the start
    ]
)

GATE_PARAMS_DTYPE = np.dtype(
    [
        ('max_rim_accel_mps2', np.float64),
        ('max_speed_mps', np.float64),
        ('tolerance_mps', np.float64),
        ('fault_after_s', np.float64),
        ('recovery_s', np.float64),
    ]
)

# gate_sample results
SAMPLE_ACCEPTED = 0
SAMPLE_REJECTED = 1
SAMPLE_SKIPPED = 2  # not valid (the sensor has no speed): neither accepted nor counted


@dataclass(frozen=True)
class GateParams:
    """Settings of the plausibility gate (module docstring).

    Attributes
    ----------
    max_rim_accel_mps2 : float
        ``a_max``: the largest rim acceleration or deceleration a real wheel reaches.
    max_speed_mps : float
        Rim speeds above this are implausible.
    tolerance_mps : float
        Allowance for quantisation and noise on top of ``a_max`` times the elapsed time.
    fault_after_s : float
        Implausible for this long without a break: fault (APPLY).
    recovery_s : float
        Plausible for this long after the re-anchor: the fault clears.
    """

    max_rim_accel_mps2: float = bounded(10.0, 1e5)
    max_speed_mps: float = bounded(1.0, 200.0)
    tolerance_mps: float = bounded(0.0, 10.0)
    fault_after_s: float = bounded(0.0, 10.0, strict_min=True)
    recovery_s: float = bounded(0.0, 10.0)

    def __post_init__(self) -> None:
        check_fields(self, 'plausibility gate')

    def record(self) -> np.ndarray:
        """0-d record of :data:`GATE_PARAMS_DTYPE`."""
        values = np.zeros((), dtype=GATE_PARAMS_DTYPE)
        for name in GATE_PARAMS_DTYPE.names:
            values[name] = getattr(self, name)
        return values


def initial_gate_state(count: int) -> np.ndarray:
    """(count,) gate states: nothing accepted yet."""
    return np.zeros(count, dtype=GATE_STATE_DTYPE)


@njit
def reset_gate(gate):
    """Forget the anchor and any fault (the rejected count is kept)."""
    gate.anchored = False
    gate.rejecting = False
    gate.fault = False


@njit
def gate_sample(gate, time_s, speed_radps, valid, consistent, radius_m, params):
    """Judge one sample of one wheel; returns SAMPLE_ACCEPTED, SAMPLE_REJECTED or SAMPLE_SKIPPED.

    Parameters
    ----------
    gate : record of GATE_STATE_DTYPE
        Updated in place.
    time_s : float
        Sample stamp (increasing).
    speed_radps : float
        Measured wheel speed.
    valid : bool
        The sensor vouches for the speed; an invalid sample is skipped, not judged.
    consistent : bool
        False when the sample contradicts itself (a tone-wheel speed that is not the tooth pitch
        over its own tooth period): implausible whatever its value.
    radius_m : float
        Wheel radius: converts the rim limits to angular ones.
    params : record of GATE_PARAMS_DTYPE
    """
    if not valid:
        return SAMPLE_SKIPPED
    rim_mps = speed_radps * radius_m
    plausible = consistent and np.isfinite(speed_radps) and speed_radps >= 0.0
    plausible = plausible and rim_mps <= params.max_speed_mps
    if plausible and gate.anchored:
        elapsed_s = max(time_s - gate.last_time_s, 0.0)
        allowed_mps = params.max_rim_accel_mps2 * elapsed_s + params.tolerance_mps
        plausible = abs(rim_mps - gate.last_speed_radps * radius_m) <= allowed_mps
    if plausible:
        if not gate.anchored or (gate.fault and gate.recovering_since_s > time_s):
            gate.recovering_since_s = time_s
        gate.anchored = True
        gate.last_speed_radps = speed_radps
        gate.last_time_s = time_s
        gate.rejecting = False
        if gate.fault and time_s - gate.recovering_since_s + 1e-9 >= params.recovery_s:
            gate.fault = False
        return SAMPLE_ACCEPTED
    gate.rejected_count += 1
    if not gate.rejecting:
        gate.rejecting = True
        gate.rejected_since_s = time_s
    if gate.fault:
        gate.recovering_since_s = np.inf
    if time_s - gate.rejected_since_s + 1e-9 >= params.fault_after_s:
        # the stream stays implausible: fault, and anchor again at the newest finite sample
        gate.fault = True
        gate.rejecting = False
        gate.recovering_since_s = np.inf
        gate.anchored = False
        if np.isfinite(speed_radps) and speed_radps >= 0.0 and rim_mps <= params.max_speed_mps:
            gate.anchored = True
            gate.last_speed_radps = speed_radps
            gate.last_time_s = time_s
            gate.recovering_since_s = time_s
    return SAMPLE_REJECTED
