"""Slip safety net and rear-wheel lift-off protection: the last word on the valve command.

The CBM (:mod:`~ebike_abs_controller.cbm`) acts on the front wheel's acceleration alone. Two
situations it cannot see are watched here, each needing the rear wheel's reference (without it
only the front-only safety net below acts):

**Slip safety net.** On snow and ice the wheel can slide into lock at a deceleration below ``k1``,
so no P boundary ever fires, and once locked its acceleration is 0 (round 1's README). With the
rear reference the slip is measured: a slip estimate beyond ``net_slip_factor`` times the slip
of the tyre's force peak (scheduled on the friction estimate like the gains: wet -0.12, snow
-0.31, ice -0.39) for ``net_time_s`` commands RELEASE (cause ``SLIP_SAFETY_NET``) until the slip
has recovered above ``net_recover_factor`` times the peak slip and at least ``net_min_release_s``
has passed. Before that, a slip beyond ``net_hold_factor`` times the peak slip turns APPLY into
HOLD: the pressure stops rising where the tyre is at its peak, which matters where the wheel's
deceleration grows too slowly for a P boundary (snow and ice: a flat, wide force peak). And a CBM
release while the slip is still within ``release_gate_factor`` times the peak slip (the tyre on the
stable side of its peak: a road bump or sensor noise moved the wheel, not a run-away) becomes HOLD
(mixed slip-deceleration logic).

**Front-only safety net.** Without the rear reference the slip estimate comes from the
front-only reference, which re-anchors at the sync points of the front wheel's spin-ups
(:mod:`~ebike_abs_controller.reference_speed`). A slip estimate beyond ``front_net_slip_factor``
times the peak slip for ``net_time_s`` releases (cause ``SLIP_SAFETY_NET``) until the wheel has
spun up to the next sync point (the reference then measures the bike again), or its slip has
recovered above ``net_recover_factor`` times the peak slip while it does not spin up (a wheel
that had recovered before the release began: a bump), and at least ``net_min_release_s`` has
passed; at most for ``front_net_max_release_s``. Ending the release at the slip recovery alone,
as with the rear reference, re-applies before the wheel is back at the bike's speed: on ice each
cycle then starts deeper (measured: slips -0.07, -0.14, -0.19, -0.24 at re-apply) until the
wheel locks, and a locked wheel fires no P boundary.

Once the reference falls at a measured deceleration (two sync points), a slip beyond
``front_net_hold_factor`` times the peak slip turns APPLY into HOLD. Before that the reference
falls at ``a_ref`` with the wheel, and a hold on its slip estimate could keep a pressure the ice
tyre cannot take while the wheel slid slowly into lock, unseen (measured: one of 39 training
stops locked 95 % of the time). Not kept (training roads): a hold limited in time (0.1-0.5 s,
then APPLY until the next run-away, to measure the reference afresh), a hold that is no
friction evidence, and holding only once the net has released in this stop. The release gate,
the low-speed margin and the lift-off protection stay with the rear reference.

**Low-speed slip hold.** Below ``low_speed_mps`` of reference speed the slip hold acts at
``low_speed_hold_factor`` x the peak slip instead of ``net_hold_factor``: a margin below the
force peak. At low speed a tone wheel's edges come far apart (48 teeth at 4 m/s: one every
11 ms), while a wheel held near its peak through a load dip of a rough road (measured: the front
load falling 24 % in 25 ms on a class B road) runs from the peak into lock before the edges tell
(37 ms, the first edge that shows it 20 ms in, at a slip of -0.23); the release then needs
0.2-0.3 s at 110 bar/s, because the sliding tyre and the load it has lost with the deceleration
free the wheel only far below the pressure that locked it.
It acts once the tyre has limited the pressure in this stop (a slip hold at the peak or a
safety-net release; not a CBM release, which a bump fires too): on a dry road whose tyre takes
the whole supply the margin would only cost distance. This hold is short of the peak, so it is
no friction evidence (``slip_hold`` stays False).

**Lift-off protection** (Bosch eBike ABS's rear-wheel lift-off detection). With the front brake
alone the rear wheel unloads completely at the deceleration

    a_pitch = g (1 - lambda) L / h_G        (table 2.3: 9.8 x 0.625 x 1.2 / 1.0 = 7.35 m/s^2,
                                             bike_parameters.pitch_limit_deceleration)

and above it the bike pitches over the front wheel. From what the bike measures:

* the bike deceleration estimate (from the rear wheel) against the limit: at ``hold_fraction``
  of it the pressure is held (APPLY becomes HOLD), at ``release_fraction`` it is released;
* the rear wheel departing from the bike: a lifted, unbraked rear wheel loses its road contact
  and only its bearing friction slows it, so its deceleration drops away from the bike's (and so
  does the deceleration estimate, which comes from it). A rear-wheel deceleration more than
  ``rear_drop_mps2`` below the recent peak of the bike deceleration (which decays by
  ``rear_drop_mps2`` per ``lift_release_s``) while that peak was above ``hold_fraction`` of the
  limit releases for ``lift_release_s``.

Either action counts as the lift-off protection being active (``AbsStatus``); a release it
commands has the cause ``LIFT_OFF``. ``enabled`` false (``lift_off_protection: false``) is the
expert mode: no limit on the front pressure.

**Rear wheel departed.** A rear wheel whose stream is there but no longer turns with the bike
(the controller falls back to the front-only bound) has been locked by the rider's rear brake,
or lifted while braked: both stop it within milliseconds, and from its speed alone the bike
cannot tell which. Since it may be the dangerous one, the deceleration part of the lift-off
protection stays on
(``rear_departed``): HOLD at ``hold_fraction`` of the limit, RELEASE at ``release_fraction``,
on the front-only deceleration estimate (from the front wheel while it grips). The slip safety
net and the rear-wheel cue need the rear reference and stay off. The total deceleration, rear
tyre force included, is what unloads the rear (the rear load is ``m g d / L - m |a| h / L``),
so the limit is the same with a rear brake.

State: one record of :data:`SUPERVISOR_STATE_DTYPE` per episode; parameters: a record of
:data:`SUPERVISOR_PARAMS_DTYPE` (:meth:`SupervisorParams.record`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ebike_abs_controller.commands import COMMAND_APPLY, COMMAND_HOLD, COMMAND_RELEASE
from ebike_abs_controller.config import bounded
from ebike_abs_controller.gain_table import check_fields
from ebike_abs_controller.jit import njit

# release causes: the AbsStatus RELEASE_CAUSE_* values
CAUSE_NONE = 0
CAUSE_P_BOUNDARY = 1
CAUSE_SLIP_SAFETY_NET = 2
CAUSE_LIFT_OFF = 3

SUPERVISOR_STATE_DTYPE = np.dtype(
    [
        ('slip_below_since_s', np.float64),  # first sample of the current run below net_slip
        ('net_active', np.bool_),
        ('net_since_s', np.float64),
        ('lift_release_until_s', np.float64),
        ('lift_active', np.bool_),  # the lift-off protection limits the pressure now
        ('slip_hold', np.bool_),  # the pressure is held at the tyre's peak slip now
        ('limit_seen', np.bool_),  # the tyre, not the supply, limited the pressure in this stop
        ('decel_peak_mps2', np.float64),  # recent peak of the bike deceleration (decaying)
        ('net_sync_count', np.int64),  # front-only: the reference's sync points at the release
        ('time_s', np.float64),
    ]
)

SUPERVISOR_PARAMS_DTYPE = np.dtype(
    [
        ('net_enabled', np.bool_),
        ('net_slip_factor', np.float64),
        ('net_time_s', np.float64),
        ('net_recover_factor', np.float64),
        ('net_hold_factor', np.float64),
        ('release_gate_factor', np.float64),
        ('net_min_release_s', np.float64),
        ('front_net_enabled', np.bool_),
        ('front_net_slip_factor', np.float64),
        ('front_net_max_release_s', np.float64),
        ('front_net_hold_factor', np.float64),
        ('low_speed_mps', np.float64),
        ('low_speed_hold_factor', np.float64),
        ('lift_enabled', np.bool_),
        ('pitch_limit_mps2', np.float64),
        ('hold_fraction', np.float64),
        ('release_fraction', np.float64),
        ('rear_drop_mps2', np.float64),
        ('lift_release_s', np.float64),
    ]
)


@dataclass(frozen=True)
class SupervisorParams:
    """Settings of the slip safety net and the lift-off protection (module docstring)."""

    net_enabled: bool
    net_slip_factor: float = bounded(0.0, 10.0)
    net_time_s: float = bounded(0.0, 1.0)
    net_recover_factor: float = bounded(0.0, 10.0)
    net_hold_factor: float = bounded(0.0, 10.0)
    release_gate_factor: float = bounded(0.0, 10.0)
    net_min_release_s: float = bounded(0.0, 1.0)
    front_net_enabled: bool
    front_net_slip_factor: float = bounded(0.0, 10.0)
    front_net_max_release_s: float = bounded(0.0, 10.0)
    front_net_hold_factor: float = bounded(0.0, 10.0)
    low_speed_mps: float = bounded(0.0, 100.0)
    low_speed_hold_factor: float = bounded(0.0, 10.0)
    lift_enabled: bool
    pitch_limit_mps2: float = bounded(0.0, 100.0, strict_min=True)
    hold_fraction: float = bounded(0.0, 2.0)
    release_fraction: float = bounded(0.0, 2.0)
    rear_drop_mps2: float = bounded(0.0, 100.0)
    lift_release_s: float = bounded(0.0, 1.0)

    def __post_init__(self) -> None:
        check_fields(self, 'brake supervisor')

    def record(self) -> np.ndarray:
        """0-d record of :data:`SUPERVISOR_PARAMS_DTYPE`."""
        values = np.zeros((), dtype=SUPERVISOR_PARAMS_DTYPE)
        for name in SUPERVISOR_PARAMS_DTYPE.names:
            values[name] = getattr(self, name)
        return values


def initial_supervisor_state(count: int) -> np.ndarray:
    """(count,) supervisor states: nothing active."""
    state = np.zeros(count, dtype=SUPERVISOR_STATE_DTYPE)
    state['slip_below_since_s'] = np.inf
    state['lift_release_until_s'] = -np.inf
    return state


@njit
def reset_supervisor(sup):
    """Nothing active (after a fault or below the active speed)."""
    _reset_net(sup)
    _reset_rear_functions(sup)


@njit
def _reset_net(sup):
    """The slip safety net idle (either reference's)."""
    sup.slip_below_since_s = np.inf
    sup.net_active = False


@njit
def _reset_rear_functions(sup):
    """What only the rear reference drives, idle: slip hold, low-speed margin, lift-off."""
    sup.lift_release_until_s = -np.inf
    sup.lift_active = False
    sup.slip_hold = False
    sup.limit_seen = False
    sup.decel_peak_mps2 = 0.0


@njit
def _arm_net(sup, time_s, beyond, params):
    """Time the slip ``beyond`` the net's threshold; True at the sample the net fires."""
    if not beyond:
        sup.slip_below_since_s = np.inf
        return False
    if not np.isfinite(sup.slip_below_since_s):
        sup.slip_below_since_s = time_s
    if sup.net_active or time_s - sup.slip_below_since_s + 1e-9 < params.net_time_s:
        return False
    sup.net_active = True
    sup.net_since_s = time_s
    return True


@njit
def supervise(
    sup,
    time_s,
    command,
    rear_ok,
    slip,
    peak_slip,
    decel_mps2,
    rear_accel_mps2,
    params,
    rear_departed,
    reference_mps,
    sync_count,
    spinning_up,
    reference_measured,
):
    """Final valve command and the cause of a RELEASE it commands itself.

    Parameters
    ----------
    sup : record of SUPERVISOR_STATE_DTYPE
        Updated in place.
    time_s : float
        Sample stamp.
    command : int
        The CBM's command.
    rear_ok : bool
        The reference comes from the rear wheel (else the front-only safety net acts, and the
        deceleration limit of a departed rear wheel).
    slip : float
        Front-wheel slip estimate.
    peak_slip : float
        Slip of the tyre's force peak (negative) the thresholds are multiples of.
    decel_mps2 : float
        Filtered bike deceleration (positive when braking).
    rear_accel_mps2 : float
        Rear-wheel rim acceleration estimate (negative when slowing).
    params : record of SUPERVISOR_PARAMS_DTYPE
    rear_departed : bool
        Not ``rear_ok`` although the rear stream is there and sound: the rear wheel stopped
        turning with the bike (locked by the rear brake, or lifted; module docstring).
    reference_mps : float
        Reference (bike) speed; below ``low_speed_mps`` the low-speed slip hold applies.
    sync_count : int
        Sync points of the front-only reference so far (the front-only safety net's release
        ends at the next one).
    spinning_up : bool
        The front wheel spins up (the front-only reference's spin-up detection).
    reference_measured : bool
        The front-only reference falls at a measured deceleration (not at ``a_ref``): its slip
        estimate may hold the pressure.

    Returns
    -------
    (int, int)
        The command and CAUSE_SLIP_SAFETY_NET / CAUSE_LIFT_OFF when this stage commands the
        release, else CAUSE_NONE (a CBM release keeps its P-boundary cause).
    """
    if not rear_ok:
        return _front_only(
            sup,
            time_s,
            command,
            slip,
            peak_slip,
            decel_mps2,
            params,
            rear_departed,
            sync_count,
            spinning_up,
            reference_measured,
        )
    if params.net_enabled:
        _arm_net(sup, time_s, slip < params.net_slip_factor * peak_slip, params)
        if (
            sup.net_active
            and slip > params.net_recover_factor * peak_slip
            and time_s - sup.net_since_s + 1e-9 >= params.net_min_release_s
        ):
            sup.net_active = False
        # held at the peak (friction evidence), or short of it with the low-speed margin
        sup.slip_hold = command == COMMAND_APPLY and slip < params.net_hold_factor * peak_slip
        sup.limit_seen = sup.limit_seen or sup.slip_hold or sup.net_active
        margin_hold = (
            sup.limit_seen
            and command == COMMAND_APPLY
            and reference_mps < params.low_speed_mps
            and slip < params.low_speed_hold_factor * peak_slip
        )
        if sup.slip_hold or margin_hold:
            command = COMMAND_HOLD
        elif command == COMMAND_RELEASE and slip > params.release_gate_factor * peak_slip:
            command = COMMAND_HOLD
    sup.lift_active = False
    if params.lift_enabled:
        limit = params.pitch_limit_mps2
        near_limit = decel_mps2 >= params.hold_fraction * limit
        # the recent peak decays by rear_drop_mps2 per lift_release_s: a rear wheel whose
        # deceleration falls faster than that from near the limit has lost its load
        elapsed_s = max(time_s - sup.time_s, 0.0)
        decay = params.rear_drop_mps2 * elapsed_s / max(params.lift_release_s, 1e-3)
        sup.decel_peak_mps2 = max(decel_mps2, sup.decel_peak_mps2 - decay)
        lifting = sup.decel_peak_mps2 >= params.hold_fraction * limit
        if lifting and -rear_accel_mps2 < sup.decel_peak_mps2 - params.rear_drop_mps2:
            sup.lift_release_until_s = time_s + params.lift_release_s
        if decel_mps2 >= params.release_fraction * limit or time_s < sup.lift_release_until_s:
            sup.lift_active = True
            if not sup.net_active:
                sup.time_s = time_s
                return COMMAND_RELEASE, CAUSE_LIFT_OFF
        elif near_limit and command == COMMAND_APPLY:
            sup.lift_active = True
            command = COMMAND_HOLD
    sup.time_s = time_s
    if sup.net_active:
        return COMMAND_RELEASE, CAUSE_SLIP_SAFETY_NET
    return command, CAUSE_NONE


@njit
def _front_only(
    sup,
    time_s,
    command,
    slip,
    peak_slip,
    decel_mps2,
    params,
    rear_departed,
    sync_count,
    spinning_up,
    reference_measured,
):
    """Without the rear reference: the front-only safety net, a departed rear's limit."""
    _reset_rear_functions(sup)
    sup.time_s = time_s
    if not params.front_net_enabled:
        _reset_net(sup)
    else:
        if _arm_net(sup, time_s, slip < params.front_net_slip_factor * peak_slip, params):
            sup.net_sync_count = sync_count
        released_s = time_s - sup.net_since_s + 1e-9
        # back at the bike: a new sync point, or the slip recovered with the wheel not spinning
        # up (it had recovered before the release began: a bump, not a run-away)
        back = sync_count > sup.net_sync_count or (
            slip > params.net_recover_factor * peak_slip and not spinning_up
        )
        if sup.net_active and (
            (back and released_s >= params.net_min_release_s)
            or released_s >= params.front_net_max_release_s
        ):
            _reset_net(sup)
        if sup.net_active:
            return COMMAND_RELEASE, CAUSE_SLIP_SAFETY_NET
        hold_factor = params.front_net_hold_factor
        if (
            reference_measured
            and command == COMMAND_APPLY
            and hold_factor > 0.0
            and slip < hold_factor * peak_slip
        ):
            sup.slip_hold = True
            command = COMMAND_HOLD
    if rear_departed and params.lift_enabled:
        return _deceleration_limit(sup, command, decel_mps2, params)
    return command, CAUSE_NONE


@njit
def _deceleration_limit(sup, command, decel_mps2, params):
    """The lift-off protection on the deceleration alone (a departed rear wheel)."""
    limit = params.pitch_limit_mps2
    if decel_mps2 >= params.release_fraction * limit:
        sup.lift_active = True
        return COMMAND_RELEASE, CAUSE_LIFT_OFF
    if decel_mps2 >= params.hold_fraction * limit and command == COMMAND_APPLY:
        sup.lift_active = True
        return COMMAND_HOLD, CAUSE_NONE
    return command, CAUSE_NONE
