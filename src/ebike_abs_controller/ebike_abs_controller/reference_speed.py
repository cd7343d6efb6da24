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

**Sync points** (front-only; the reference-speed logic of motorcycle ABS). After a release the
front wheel spins up towards the bike speed, and once its acceleration falls back (the tyre
force is small again) it turns nearly at the bike speed: the one instant the front wheel alone
measures the bike. A spin-up is armed when the rim acceleration exceeds ``sync_spin_up_mps2``;
the sample at which it falls to ``sync_end_fraction`` of the spin-up's peak acceleration (at
least to ``sync_end_mps2``) is a sync point ``(t_s, v_s)``, with ``v_s = omega_f R_f`` (the
wheel nears the bike's speed exponentially, its acceleration falling with its slip: waiting
for 0 would keep a release going long after the wheel is back). A spin-up counts only if the
valves release at its end and did not apply again after they began to (a re-apply ends a
spin-up early, the wheel still slow; one that began before the release, a wheel freed by a
bump, counts), and a sync point that would mean a deceleration beyond ``a_ref`` is not one.
A release that has gone on for ``sync_settle_s`` without a spin-up leaves the wheel rolling
with the bike: that is a sync point too, if the wheel turns at least half as fast as ``v_ref``
(not a wheel held locked while a full caliper empties). Two sync points at least
``sync_min_interval_s`` apart measure the bike's mean deceleration between them,
``a_s = (v_s,prev - v_s) / (t_s - t_s,prev)``, unless negative (a braked bike does not speed
up: the earlier point was taken short of the bike; on a rough road this happens, and ``a_s = 0``
then let ``v_ref`` run above a snow stop until the controller held 0 bar). Once ``a_s`` is
measured, the front-only reference re-anchors at each sync point and falls in between at
``a_s + sync_decel_margin_mps2`` instead of ``a_ref``::

    v_ref(t_k) = max(omega_f R_f, v_ref(t_k-1) - (a_s + margin) (t_k - t_k-1)),   v_ref(t_s) = v_s

and its deceleration is ``a_s``. While the valves release, ``v_ref`` falls at no more than the
margin: the brake is let off, and a wheel still locked then is on a road that cannot spin it up
against what is left in the caliper, a low one (measured: after a wet -> ice jump a reference
still falling at the wet road's deceleration, or at ``a_ref`` before any sync point, reached the
CBM's active speed while the caliper emptied, and the wheel stayed locked to the stop; on a high
road the released wheel spins up within 0.1 s and the next sync point re-anchors ``v_ref``).
Without it a wheel locked on ice leaves ``v_ref`` falling at
12 m/s^2 (the bike does 0.3-0.5) to the CBM's active speed within half a second, and a wheel
that slides slowly into lock looks gripping (it slows no faster than ``a_ref``). The margin
keeps ``v_ref`` from drifting above the bike between sync points (a slip estimate too deep);
a sync point taken at a slip short of 0 (the tyre still pulling) lowers ``v_ref``, the safe
side. Sync points are tracked with the rear reference too (nothing there uses them), so a rear
stream that drops out leaves a sync history behind.

The slip estimate is eq. 2.9 on the estimates: ``(omega_f R_f - v_ref) / max(v_ref, 0.1 m/s)``,
negative when braking.

State: one record of :data:`REFERENCE_STATE_DTYPE` per episode; parameters: a record of
:data:`REFERENCE_PARAMS_DTYPE` (:meth:`ReferenceParams.record`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ebike_abs_controller.config import ConfigError, bounded
from ebike_abs_controller.gain_table import check_fields
from ebike_abs_controller.jit import njit

SLIP_SPEED_FLOOR_MPS = 0.1  # slip denominators are floored here (as the plant's)
# a settled release is a sync point only where the wheel turns at least this fraction of v_ref
# (not a wheel still locked by a caliper emptying from high pressure)
SETTLED_MIN_FRACTION = 0.5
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
        ('spinning_up', np.bool_),  # the front wheel spins up (a sync point follows)
        ('spin_up_peak_mps2', np.float64),  # its highest rim acceleration so far
        ('spin_up_released', np.bool_),  # the valves have released during it
        ('spin_up_cut', np.bool_),  # ... and applied again after that
        ('spin_up_done', np.bool_),  # its sync point is taken (no other until it is over)
        ('sync_count', np.int64),  # sync points so far
        ('sync_speed_mps', np.float64),  # v_s of the last sync point
        ('sync_time_s', np.float64),  # t_s of the last sync point
        ('sync_decel_mps2', np.float64),  # a_s: bike deceleration between the last two
        ('sync_decel_count', np.int64),  # a_s measured so many times
        ('released_since_s', np.float64),  # the current release started then (inf: none)
    ]
)

REFERENCE_PARAMS_DTYPE = np.dtype(
    [
        ('fallback_decel_mps2', np.float64),
        ('decel_filter_s', np.float64),
        ('grip_fraction', np.float64),
        ('sync_spin_up_mps2', np.float64),
        ('sync_end_mps2', np.float64),
        ('sync_end_fraction', np.float64),
        ('sync_min_interval_s', np.float64),
        ('sync_settle_s', np.float64),
        ('sync_decel_margin_mps2', np.float64),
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
    sync_spin_up_mps2 : float
        Rim acceleration that arms a sync point (a spin-up after a release).
    sync_end_mps2, sync_end_fraction : float
        The spin-up ends (sync point) when the rim acceleration falls to the larger of
        ``sync_end_mps2`` and ``sync_end_fraction`` times the spin-up's peak acceleration.
    sync_min_interval_s : float
        Two sync points closer than this do not measure the deceleration.
    sync_settle_s : float
        Released this long without a spin-up, the wheel rolls with the bike: a sync point.
    sync_decel_margin_mps2 : float
        The synced front-only reference falls this much faster than the measured ``a_s``.
    """

    fallback_decel_mps2: float = bounded(0.0, 100.0, strict_min=True)
    decel_filter_s: float = bounded(0.0, 1.0)
    grip_fraction: float = bounded(0.0, 1.0)
    sync_spin_up_mps2: float = bounded(0.0, 1000.0, strict_min=True)
    sync_end_mps2: float = bounded(-1000.0, 1000.0)
    sync_end_fraction: float = bounded(0.0, 1.0)
    sync_min_interval_s: float = bounded(0.0, 10.0)
    sync_settle_s: float = bounded(0.0, 10.0, strict_min=True)
    sync_decel_margin_mps2: float = bounded(0.0, 100.0)

    def __post_init__(self) -> None:
        check_fields(self, 'reference speed')
        if self.sync_end_mps2 >= self.sync_spin_up_mps2:
            raise ConfigError(
                f'sync_end_mps2 {self.sync_end_mps2} must be below sync_spin_up_mps2 '
                f'{self.sync_spin_up_mps2} (a spin-up ends below the acceleration that armed it)'
            )

    def record(self) -> np.ndarray:
        """0-d record of :data:`REFERENCE_PARAMS_DTYPE`."""
        values = np.zeros((), dtype=REFERENCE_PARAMS_DTYPE)
        for name in REFERENCE_PARAMS_DTYPE.names:
            values[name] = getattr(self, name)
        return values


@njit
def _track_sync_points(ref, time_s, front_speed_mps, front_accel_mps2, releasing, params):
    """Arm a spin-up, take its end as a sync point (module docstring); True at a sync point."""
    if not releasing:
        ref.released_since_s = np.inf
    elif not np.isfinite(ref.released_since_s):
        ref.released_since_s = time_s
    if front_accel_mps2 <= params.sync_spin_up_mps2:
        ref.spin_up_done = False  # the spin-up is over: the next one may arm
    elif not ref.spin_up_done:
        if not ref.spinning_up:
            ref.spin_up_peak_mps2 = 0.0
            ref.spin_up_released = False
            ref.spin_up_cut = False
        ref.spinning_up = True
        ref.spin_up_peak_mps2 = max(ref.spin_up_peak_mps2, front_accel_mps2)
    if not ref.spinning_up:
        # released this long without a spin-up: the wheel is free and rolls with the bike
        settled = (
            time_s - ref.released_since_s + 1e-9 >= params.sync_settle_s
            and front_speed_mps >= SETTLED_MIN_FRACTION * ref.speed_mps
        )
        if not settled:
            return False
        ref.released_since_s = time_s
        return _take_sync_point(ref, time_s, front_speed_mps, params)
    # a re-apply after the release began cuts the spin-up short
    ref.spin_up_cut = ref.spin_up_cut or (ref.spin_up_released and not releasing)
    ref.spin_up_released = ref.spin_up_released or releasing
    end_mps2 = max(params.sync_end_mps2, params.sync_end_fraction * ref.spin_up_peak_mps2)
    if front_accel_mps2 > end_mps2:
        return False
    ref.spinning_up = False
    ref.spin_up_done = True  # one sync point per spin-up
    if ref.spin_up_cut or not releasing:
        return False  # the pressure came back before the wheel was up to speed
    return _take_sync_point(ref, time_s, front_speed_mps, params)


@njit
def _take_sync_point(ref, time_s, front_speed_mps, params):
    """Anchor at ``(time_s, front_speed_mps)``; measure ``a_s`` if plausible. True if taken."""
    interval_s = time_s - ref.sync_time_s
    if ref.sync_count > 0 and interval_s < params.sync_min_interval_s:
        return False
    if ref.sync_count > 0:
        decel = (ref.sync_speed_mps - front_speed_mps) / interval_s
        if decel > params.fallback_decel_mps2:
            return False  # faster than any bike brakes: the wheel was not up to speed
        if decel >= 0.0:  # (a braked bike does not speed up: the earlier point was low)
            ref.sync_decel_mps2 = decel
            ref.sync_decel_count += 1
    ref.sync_count += 1
    ref.sync_speed_mps = front_speed_mps
    ref.sync_time_s = time_s
    return True


@njit
def update_reference(
    ref,
    time_s,
    front_speed_mps,
    front_accel_mps2,
    rear_ok,
    rear_speed_mps,
    rear_accel_mps2,
    releasing,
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
    releasing : bool
        The valves release the front brake (the last command was RELEASE): a spin-up is a sync
        point only if released at its end (and not re-applied after its release began), a
        release that settles is one, and the front-only ``v_ref`` falls at most at the margin.
    params : record of REFERENCE_PARAMS_DTYPE
    """
    elapsed_s = time_s - ref.time_s if ref.started else 0.0
    sync_point = _track_sync_points(
        ref, time_s, front_speed_mps, front_accel_mps2, releasing, params
    )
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
        synced = ref.sync_decel_count >= 1
        slope = params.fallback_decel_mps2
        if synced:
            slope = min(ref.sync_decel_mps2 + params.sync_decel_margin_mps2, slope)
        if releasing:  # the brake is let off: the bike hardly slows (module docstring)
            slope = min(slope, params.sync_decel_margin_mps2)
        bound = ref.speed_mps - slope * elapsed_s
        speed = max(front_speed_mps, bound) if ref.started else front_speed_mps
        if synced and sync_point:
            speed = front_speed_mps
        decel = ref.decel_mps2
        wheel_decel = -front_accel_mps2
        gripping = front_speed_mps >= params.grip_fraction * speed
        if synced:
            decel = ref.sync_decel_mps2
        elif gripping and 0.0 <= wheel_decel <= params.fallback_decel_mps2:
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
