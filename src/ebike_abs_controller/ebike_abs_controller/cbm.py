"""Conjugate Boundary Method (CBM) state machine: thesis section 3.1.1, table 3.1.

The CBM switches the modulator between pressure increase and release from the wheel's angular
acceleration alone. A Prediction boundary (P) ends a pressure increase, a Reselection boundary (R)
ends a pressure release (table 3.1, ``omega_dot`` and ``omega_ddot`` from
:mod:`ebike_abs_controller.acceleration_estimator`, ``R`` the wheel radius):

====  ==============================================  ===========================
P1    ``-omega_dot R > k1``                           ``k1_mps2``
P2    ``-omega_dot / omega > k2``                     ``k2_per_s``
P3    P1 and P2
R1    the selected P boundary no longer holds
R2    a fixed time ``release_delay_s`` after the release started
R3    ``omega_dot R > k3``                            ``k3_mps2``
R4    ``omega_ddot < 0`` (see *recovery* below)
R5    ``omega_ddot < 0`` and ``omega_dot R < k5``     ``k5_mps2``
====  ==============================================  ===========================

The thesis calls both the P2 ratio threshold and the R2 delay "k2"; here they are two separately
named parameters. One P boundary is selected; any set of R boundaries can be combined, and the
release ends when *any* of them holds (the thesis's choice, P1 with R2 or R3, is the default).

Recovery (R4, R5): when a release starts, the wheel is still decelerating harder and harder, so
``omega_ddot < 0`` holds already at that instant and a literal R4 would end every release at once.
R4 and R5 therefore only count after ``omega_ddot > 0`` has been seen in the current release,
i.e. once the wheel has started to recover; they then end the release when that recovery passes
its peak acceleration (R4), optionally only once the acceleration has fallen below k5 (R5).

Reference speed (passive check): the CBM is active only above ``min_active_speed_mps``, but
that speed must be the *bike's*, not the wheel's: a wheel locking at speed has ``omega R`` near 0
exactly when the CBM must release. As production ABS does, the bike speed is estimated from the
wheel speed alone, at every sample ``t_k``::

    v_ref(t_k) = max(omega_hat(t_k) R, v_ref(t_k-1) - a_ref (t_k - t_k-1))

with ``a_ref = reference_decel_mps2`` an upper bound of the bike's deceleration. While braking
the wheel turns no faster than the bike rolls (slip <= 0, eq. 2.9) and the bike slows by at most
``a_ref``, so (up to the errors of ``omega_hat``) ``v_ref`` is a lower bound of the bike speed:
the wheel speed while the tyre grips, and a ramp falling at ``a_ref`` from the last gripping
speed while the wheel is locked or slipping deeply. The default, 12 m/s^2 (about 1.2 g), is
above anything this bike can do: it pitches over at ``(1 - lambda) L / h_G g`` = 0.75 g
(table 2.3) and the dry tyre peaks at ``D = 1.0`` (table 2.2). A larger ``a_ref`` makes the CBM
go passive sooner after a lock-up (the limit: the wheel speed itself), a smaller one keeps it
active longer after a genuine stop.

State machine, one transition per evaluation::

    PASSIVE --(v_ref >= min_active_speed_mps)--> APPLY
    APPLY   --(P)--> RELEASE                      (release count + 1)
    RELEASE --(R)--> HOLD if hold_time_s > 0, else APPLY
    HOLD    --(P)--> RELEASE; --(hold_time_s elapsed)--> APPLY
    any     --(v_ref < min_active_speed_mps)--> PASSIVE

Commands: PASSIVE and APPLY -> APPLY, RELEASE -> RELEASE, HOLD -> HOLD (constants of
:mod:`ebike_abs_controller.commands`, from ``ebike_abs_msgs/ValveCommand``). Phases equal the
``PHASE_*`` constants of ``ebike_abs_msgs/AbsStatus``; PHASE_FAULT is set by the node's fail-safe,
never by this kernel. With ``evaluation_period_s > 0`` the boundaries are evaluated only when at
least that long has passed since the last evaluation; in between the last command is repeated
(``v_ref`` is still updated at every sample).

State of episode ``i``: one row of shape (CBM_STATE_COUNT,), columns ``B_*``; parameters: a vector
built by :meth:`CbmParams.as_array`, indices ``BP_*``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ebike_abs_controller.commands import (
    COMMAND_APPLY,
    COMMAND_HOLD,
    COMMAND_RELEASE,
    PHASE_APPLY,
    PHASE_HOLD,
    PHASE_PASSIVE,
    PHASE_RELEASE,
)
from ebike_abs_controller.config import ConfigError, bounded
from ebike_abs_controller.gain_table import check_fields
from ebike_abs_controller.jit import njit

P_BOUNDARIES = ('P1', 'P2', 'P3')
R_BOUNDARIES = ('R1', 'R2', 'R3', 'R4', 'R5')

# bits of the R-boundary mask (BP_R_MASK): R<n> is bit n - 1
R1_BIT = 1
R2_BIT = 2
R3_BIT = 4
R4_BIT = 8
R5_BIT = 16

# parameter vector indices
BP_P_BOUNDARY = 0  # 1, 2 or 3 for P1, P2, P3
BP_R_MASK = 1
BP_K1_MPS2 = 2
BP_K2_PER_S = 3
BP_K3_MPS2 = 4
BP_K5_MPS2 = 5
BP_RELEASE_DELAY_S = 6
BP_HOLD_TIME_S = 7
BP_MIN_ACTIVE_SPEED_MPS = 8
BP_EVALUATION_PERIOD_S = 9
BP_WHEEL_RADIUS_M = 10
BP_REFERENCE_DECEL_MPS2 = 11
CBM_PARAM_COUNT = 12

# state columns
B_PHASE = 0
B_COMMAND = 1
B_PHASE_START_S = 2  # when the current phase was entered
B_RELEASE_COUNT = 3  # RELEASE phases entered
B_LAST_EVALUATION_S = 4
B_RECOVERING = 5  # 1.0 once omega_ddot > 0 was seen in the current release (arms R4, R5)
B_REFERENCE_SPEED_MPS = 6  # v_ref, the bike-speed estimate of the passive check
B_REFERENCE_TIME_S = 7  # sample time v_ref refers to (-inf: no sample yet)
CBM_STATE_COUNT = 8

_TIME_EPS_S = 1e-9


@dataclass(frozen=True)
class CbmParams:
    """Thresholds and boundary selection of the CBM (table 3.1; gains of table 3.4).

    Attributes
    ----------
    k1_mps2 : float
        P1/P3 wheel-deceleration threshold ``-omega_dot R`` [m/s^2].
    k2_per_s : float
        P2/P3 threshold of the relative deceleration ``-omega_dot / omega`` [1/s].
    k3_mps2 : float
        R3 wheel-acceleration threshold ``omega_dot R`` [m/s^2].
    k5_mps2 : float
        R5 wheel-acceleration bound ``omega_dot R < k5`` [m/s^2].
    release_delay_s : float
        R2 fixed delay from the start of a release (the thesis's "fixed time delay k2").
    hold_time_s : float
        HOLD phase after a release ends (0: straight back to APPLY).
    min_active_speed_mps : float
        Below this reference speed ``v_ref`` the CBM is PASSIVE (APPLY).
    reference_decel_mps2 : float
        ``a_ref``: the bound of the bike's deceleration ``v_ref`` falls at while the wheel is
        slower than it (module docstring) [m/s^2].
    evaluation_period_s : float
        Boundaries are evaluated at most this often (0: every sample).
    wheel_radius_m : float
        ``R``, converts ``omega`` to circumferential speed and acceleration.
    p_boundary : str
        'P1', 'P2' or 'P3'.
    r_boundaries : tuple of str
        Non-empty set of 'R1' ... 'R5'; a release ends when any of them holds.
    """

    k1_mps2: float = bounded(0.0, 1000.0, strict_min=True)
    k2_per_s: float = bounded(0.0, 1000.0, strict_min=True)
    k3_mps2: float = bounded(-1000.0, 1000.0)
    k5_mps2: float = bounded(-1000.0, 1000.0)
    release_delay_s: float = bounded(0.0, 10.0)
    hold_time_s: float = bounded(0.0, 10.0)
    min_active_speed_mps: float = bounded(0.0, 100.0)
    reference_decel_mps2: float = bounded(0.0, 100.0, strict_min=True)
    evaluation_period_s: float = bounded(0.0, 1.0)
    wheel_radius_m: float = bounded(0.0, 10.0, strict_min=True)
    p_boundary: str = 'P1'
    r_boundaries: tuple[str, ...] = ('R2', 'R3')

    def __post_init__(self) -> None:
        check_fields(self, 'cbm')
        if self.p_boundary not in P_BOUNDARIES:
            raise ConfigError(
                f'cbm.p_boundary {self.p_boundary!r} is not one of {list(P_BOUNDARIES)}'
            )
        boundaries = self.r_boundaries
        if isinstance(boundaries, str) or not all(isinstance(b, str) for b in boundaries):
            raise ConfigError(f'cbm.r_boundaries must be a list of names, got {boundaries!r}')
        unknown = [b for b in boundaries if b not in R_BOUNDARIES]
        if unknown or not boundaries or len(set(boundaries)) != len(boundaries):
            raise ConfigError(
                f'cbm.r_boundaries {list(boundaries)!r} must be a non-empty list of distinct '
                f'names from {list(R_BOUNDARIES)}'
            )
        object.__setattr__(self, 'r_boundaries', tuple(boundaries))

    @property
    def r_mask(self) -> int:
        """Bit mask of the selected R boundaries (R<n> is bit n - 1)."""
        return sum(1 << R_BOUNDARIES.index(name) for name in self.r_boundaries)

    def as_array(self) -> np.ndarray:
        """Parameter vector of shape (CBM_PARAM_COUNT,) for :func:`cbm_update`."""
        values = np.zeros(CBM_PARAM_COUNT)
        values[BP_P_BOUNDARY] = P_BOUNDARIES.index(self.p_boundary) + 1
        values[BP_R_MASK] = self.r_mask
        values[BP_K1_MPS2] = self.k1_mps2
        values[BP_K2_PER_S] = self.k2_per_s
        values[BP_K3_MPS2] = self.k3_mps2
        values[BP_K5_MPS2] = self.k5_mps2
        values[BP_RELEASE_DELAY_S] = self.release_delay_s
        values[BP_HOLD_TIME_S] = self.hold_time_s
        values[BP_MIN_ACTIVE_SPEED_MPS] = self.min_active_speed_mps
        values[BP_REFERENCE_DECEL_MPS2] = self.reference_decel_mps2
        values[BP_EVALUATION_PERIOD_S] = self.evaluation_period_s
        values[BP_WHEEL_RADIUS_M] = self.wheel_radius_m
        return values


def initial_cbm_state(count: int) -> np.ndarray:
    """CBM state of shape (count, CBM_STATE_COUNT): PASSIVE, APPLY, nothing evaluated yet.

    ``v_ref`` is 0 and refers to ``t = -inf``, so the first sample sets it to ``omega_hat R``.
    """
    state = np.zeros((count, CBM_STATE_COUNT))
    state[:, B_PHASE] = PHASE_PASSIVE
    state[:, B_COMMAND] = COMMAND_APPLY
    state[:, B_LAST_EVALUATION_S] = -np.inf
    state[:, B_REFERENCE_TIME_S] = -np.inf
    return state


@njit
def reset_cbm_row(row):
    """One episode's state row back to :func:`initial_cbm_state` (PASSIVE, nothing evaluated)."""
    row[:] = 0.0
    row[B_PHASE] = PHASE_PASSIVE
    row[B_COMMAND] = COMMAND_APPLY
    row[B_LAST_EVALUATION_S] = -np.inf
    row[B_REFERENCE_TIME_S] = -np.inf


@njit
def update_reference_speed(row, time_s, omega_hat, params):
    """Update the reference speed ``v_ref`` of the passive check (see the module docstring).

    Parameters
    ----------
    row : (CBM_STATE_COUNT,) float64
        CBM state of one episode; ``B_REFERENCE_SPEED_MPS`` and ``B_REFERENCE_TIME_S`` updated.
    time_s : float
        Sample time; ``v_ref - a_ref (time_s - t_prev)`` decays from the previous sample's.
    omega_hat : float
        Estimated wheel speed [rad/s].
    params : (CBM_PARAM_COUNT,) float64
        From :meth:`CbmParams.as_array` (``a_ref``, ``R``).

    Returns
    -------
    float
        ``v_ref = max(omega_hat R, v_ref(t_prev) - a_ref (time_s - t_prev))`` [m/s]. On the
        first sample ``t_prev = -inf`` and ``a_ref > 0``: ``v_ref = omega_hat R``.
    """
    elapsed_s = time_s - row[B_REFERENCE_TIME_S]
    decayed_mps = row[B_REFERENCE_SPEED_MPS] - params[BP_REFERENCE_DECEL_MPS2] * elapsed_s
    reference_mps = max(omega_hat * params[BP_WHEEL_RADIUS_M], decayed_mps)
    row[B_REFERENCE_SPEED_MPS] = reference_mps
    row[B_REFERENCE_TIME_S] = time_s
    return reference_mps


@njit
def prediction_holds(omega_hat, omega_dot, params):
    """Whether the selected P boundary (P1, P2 or P3 of table 3.1) holds."""
    p1 = -omega_dot * params[BP_WHEEL_RADIUS_M] > params[BP_K1_MPS2]
    p2 = omega_hat > 0.0 and -omega_dot / omega_hat > params[BP_K2_PER_S]
    boundary = int(params[BP_P_BOUNDARY])
    if boundary == 1:
        return p1
    if boundary == 2:
        return p2
    return p1 and p2


@njit
def reselection_holds(row, time_s, omega_hat, omega_dot, omega_ddot, params):
    """Whether any selected R boundary (R1-R5 of table 3.1) holds in the current release."""
    mask = int(params[BP_R_MASK])
    acceleration = omega_dot * params[BP_WHEEL_RADIUS_M]
    recovering = row[B_RECOVERING] > 0.5
    if mask & R1_BIT and not prediction_holds(omega_hat, omega_dot, params):
        return True
    if mask & R2_BIT and time_s - row[B_PHASE_START_S] + _TIME_EPS_S >= params[BP_RELEASE_DELAY_S]:
        return True
    if mask & R3_BIT and acceleration > params[BP_K3_MPS2]:
        return True
    if mask & R4_BIT and recovering and omega_ddot < 0.0:
        return True
    return bool(
        mask & R5_BIT and recovering and omega_ddot < 0.0 and acceleration < params[BP_K5_MPS2]
    )


@njit
def _enter(row, phase, time_s):
    row[B_PHASE] = phase
    row[B_PHASE_START_S] = time_s
    if phase == PHASE_RELEASE:
        row[B_RELEASE_COUNT] += 1.0
        row[B_RECOVERING] = 0.0


@njit
def cbm_update(i, state, time_s, omega_hat, omega_dot, omega_ddot, params):
    """Evaluate the CBM of episode ``i`` at ``time_s``; returns the valve command.

    Parameters
    ----------
    i : int
        Episode (row of ``state``).
    state : (N, CBM_STATE_COUNT) float64
        CBM states, updated in place (columns ``B_*``).
    time_s : float
        Time of the wheel-speed sample being answered (increasing from call to call).
    omega_hat, omega_dot, omega_ddot : float
        Estimated wheel speed [rad/s], acceleration [rad/s^2] and jerk [rad/s^3].
    params : (CBM_PARAM_COUNT,) float64
        From :meth:`CbmParams.as_array`.

    Returns
    -------
    int
        COMMAND_APPLY, COMMAND_HOLD or COMMAND_RELEASE.
    """
    return cbm_update_row(state[i], time_s, omega_hat, omega_dot, omega_ddot, params)


@njit
def cbm_update_row(row, time_s, omega_hat, omega_dot, omega_ddot, params):
    """:func:`cbm_update` on one episode's state row (CBM_STATE_COUNT,)."""
    reference_mps = update_reference_speed(row, time_s, omega_hat, params)
    period = params[BP_EVALUATION_PERIOD_S]
    if period > 0.0 and time_s - row[B_LAST_EVALUATION_S] + _TIME_EPS_S < period:
        return int(row[B_COMMAND])
    row[B_LAST_EVALUATION_S] = time_s
    phase = int(row[B_PHASE])
    if reference_mps < params[BP_MIN_ACTIVE_SPEED_MPS]:
        if phase != PHASE_PASSIVE:
            _enter(row, PHASE_PASSIVE, time_s)
    elif phase == PHASE_PASSIVE:
        _enter(row, PHASE_APPLY, time_s)
    elif phase == PHASE_APPLY:
        if prediction_holds(omega_hat, omega_dot, params):
            _enter(row, PHASE_RELEASE, time_s)
    elif phase == PHASE_RELEASE:
        if reselection_holds(row, time_s, omega_hat, omega_dot, omega_ddot, params):
            _enter(row, PHASE_HOLD if params[BP_HOLD_TIME_S] > 0.0 else PHASE_APPLY, time_s)
        elif omega_ddot > 0.0:
            row[B_RECOVERING] = 1.0
    elif prediction_holds(omega_hat, omega_dot, params):  # HOLD
        _enter(row, PHASE_RELEASE, time_s)
    elif time_s - row[B_PHASE_START_S] + _TIME_EPS_S >= params[BP_HOLD_TIME_S]:
        _enter(row, PHASE_APPLY, time_s)
    phase = int(row[B_PHASE])
    if phase == PHASE_RELEASE:
        command = COMMAND_RELEASE
    elif phase == PHASE_HOLD:
        command = COMMAND_HOLD
    else:
        command = COMMAND_APPLY
    row[B_COMMAND] = command
    return command
