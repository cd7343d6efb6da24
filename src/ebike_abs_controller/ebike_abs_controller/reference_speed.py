"""Bike reference speed, front-wheel slip estimate and bike deceleration.

In the thesis scenario only the front brake acts, so the **rear wheel rolls with the bike**: its
speed ``omega_r R_r`` is the bike speed (as production e-bike ABS uses it), and its deceleration
``-omega_dot_r R_r`` is the bike's. A rider who also pulls the rear lever (no ABS on the rear)
makes the rear wheel slip: it then turns slower than the bike, and once it is evidently slower
than the front wheel (by more than :data:`FASTER_FRONT_FRACTION` of its speed plus
:data:`FASTER_FRONT_MARGIN_MPS`) while the front is not spinning up, the front wheel, the faster
of the two and so the closer to the bike, is the reference, with its deceleration (the slip
estimate is then 0: the front slips less than the rear, by how much is unknown). Unbraked, the
rear reads that much below the front only while a released front wheel spins up (its estimate,
extrapolated at 50-80 m/s^2, overshoots the bike speed for a few milliseconds), which is
excluded, so without a rear brake nothing changes. When the rear stream is absent, stale or
implausible (a rear wheel locked by its brake, or lifted), the reference falls back to the
front-only bound of round 1 (:mod:`ebike_abs_controller.cbm`)::

    v_ref(t_k) = max(omega_f R_f, v_ref(t_k-1) - a_ref (t_k - t_k-1))

a lower bound of the bike speed, and the bike deceleration is then taken from the front wheel
while it grips (its speed within ``grip_fraction`` of ``v_ref`` and its deceleration within
``[0, a_ref]``), held otherwise. The deceleration is low-passed with ``decel_filter_s``.

The slip estimate is eq. 2.9 on the estimates: ``(omega_f R_f - v_ref) / max(v_ref, 0.1 m/s)``,
negative when braking.

State: one record of :data:`REFERENCE_STATE_DTYPE` per episode; parameters: a record of
:data:`REFERENCE_PARAMS_DTYPE` (:meth:`ReferenceParams.record`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ebike_abs_controller.config import bounded
from ebike_abs_controller.gain_table import check_fields
from ebike_abs_controller.jit import njit

SLIP_SPEED_FLOOR_MPS = 0.1  # slip denominators are floored here (as the plant's)
# the front wheel is the reference when it turns faster than the rear by more than this fraction
# of the rear's speed plus this margin (a rear wheel slipping under the rider's rear brake)
FASTER_FRONT_FRACTION = 0.02
FASTER_FRONT_MARGIN_MPS = 0.1

REFERENCE_STATE_DTYPE = np.dtype(
    [
        ('started', np.bool_),
        ('speed_mps', np.float64),  # v_ref
        ('time_s', np.float64),  # stamp v_ref refers to
        ('decel_mps2', np.float64),  # filtered bike deceleration (positive when braking)
        ('slip', np.float64),  # front-wheel slip estimate
        ('rear_used', np.bool_),  # v_ref came from the rear wheel at the last sample
        ('front_faster', np.bool_),  # rear_ok, but the front was evidently faster: its reference
    ]
)

REFERENCE_PARAMS_DTYPE = np.dtype(
    [
        ('fallback_decel_mps2', np.float64),
        ('decel_filter_s', np.float64),
        ('grip_fraction', np.float64),
    ]
)


@dataclass(frozen=True)
class ReferenceParams:
    """Settings of the reference speed (module docstring).

    Attributes
    ----------
    fallback_decel_mps2 : float
        ``a_ref`` of the front-only bound (the CBM's ``reference_decel_mps2``).
    decel_filter_s : float
        Time constant of the bike-deceleration low-pass.
    grip_fraction : float
        Front-only: the front wheel counts as gripping above this fraction of ``v_ref``.
    """

    fallback_decel_mps2: float = bounded(0.0, 100.0, strict_min=True)
    decel_filter_s: float = bounded(0.0, 1.0)
    grip_fraction: float = bounded(0.0, 1.0)

    def __post_init__(self) -> None:
        check_fields(self, 'reference speed')

    def record(self) -> np.ndarray:
        """0-d record of :data:`REFERENCE_PARAMS_DTYPE`."""
        values = np.zeros((), dtype=REFERENCE_PARAMS_DTYPE)
        for name in REFERENCE_PARAMS_DTYPE.names:
            values[name] = getattr(self, name)
        return values


@njit
def update_reference(
    ref,
    time_s,
    front_speed_mps,
    front_accel_mps2,
    rear_ok,
    rear_speed_mps,
    rear_accel_mps2,
    params,
):
    """Update ``v_ref``, the bike deceleration and the slip estimate; returns ``v_ref``.

    Parameters
    ----------
    ref : record of REFERENCE_STATE_DTYPE
        Updated in place.
    time_s : float
        Sample stamp.
    front_speed_mps, front_accel_mps2 : float
        Front-wheel rim speed and acceleration estimates.
    rear_ok : bool
        The rear estimate is present, plausible and valid: it is the reference, unless the
        front wheel is evidently faster (module docstring).
    rear_speed_mps, rear_accel_mps2 : float
        Rear-wheel rim speed and acceleration estimates (ignored unless ``rear_ok``).
    params : record of REFERENCE_PARAMS_DTYPE
    """
    elapsed_s = time_s - ref.time_s if ref.started else 0.0
    # (not while the front spins up: its estimate then overshoots the bike speed)
    front_faster = (
        rear_ok
        and front_accel_mps2 <= 0.0
        and front_speed_mps
        > (1.0 + FASTER_FRONT_FRACTION) * rear_speed_mps + FASTER_FRONT_MARGIN_MPS
    )
    if front_faster:
        speed = front_speed_mps
        decel = -front_accel_mps2
    elif rear_ok:
        speed = rear_speed_mps
        decel = -rear_accel_mps2
    else:
        bound = ref.speed_mps - params.fallback_decel_mps2 * elapsed_s
        speed = max(front_speed_mps, bound) if ref.started else front_speed_mps
        decel = ref.decel_mps2
        wheel_decel = -front_accel_mps2
        gripping = front_speed_mps >= params.grip_fraction * speed
        if gripping and 0.0 <= wheel_decel <= params.fallback_decel_mps2:
            decel = wheel_decel
    if not ref.started or params.decel_filter_s <= 0.0:
        ref.decel_mps2 = decel
    else:
        weight = min(elapsed_s / params.decel_filter_s, 1.0)
        ref.decel_mps2 += weight * (decel - ref.decel_mps2)
    ref.speed_mps = speed
    ref.time_s = time_s
    ref.started = True
    ref.rear_used = rear_ok and not front_faster
    ref.front_faster = front_faster
    slip = (front_speed_mps - speed) / max(speed, SLIP_SPEED_FLOOR_MPS)
    ref.slip = min(max(slip, -1.0), 1.0)
    return speed
