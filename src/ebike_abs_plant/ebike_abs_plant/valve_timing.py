"""Hold/release valve timing of the hydraulic modulator (thesis section 2.5).

A valve command (APPLY, HOLD, RELEASE; the constants of ``ebike_abs_msgs/ValveCommand``) asks for
a pair of valve states:

========  ==========  =============
command   hold valve  release valve
========  ==========  =============
APPLY     open        closed
HOLD      closed      closed
RELEASE   closed      open
========  ==========  =============

Each valve then changes state within two limits:

* switching rate: a valve changes state at most ``max_switch_rate_hz`` times per second, i.e. a
  change starts no sooner than ``1 / max_switch_rate_hz`` after the previous one started (50 Hz:
  20 ms); a request that comes sooner waits (and is counted as refused);
* switching delay: a change takes effect ``delay`` after it starts (hold valve closes in 3 ms,
  release valve opens in 1 ms; the opposite moves have their own, by default 0).

Times are those of the caller's clock at each update (the control period in simulation).
State of episode i: one row of shape (VALVE_STATE_COUNT,), columns ``V_*``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ebike_abs_controller.commands import (
    COMMAND_APPLY,
    COMMAND_RELEASE,
)  # noqa: F401 (re-exported)
from ebike_abs_controller.config import bounded, config_path, from_mapping, load_yaml
from ebike_abs_controller.jit import njit

PACKAGE = 'ebike_abs_plant'


# state columns
V_HOLD_OPEN = 0  # 1.0 open, 0.0 closed (physical state)
V_RELEASE_OPEN = 1
V_HOLD_PENDING = 2  # -1 none, else the state the hold valve is moving to
V_RELEASE_PENDING = 3
V_HOLD_SWITCH_START_S = 4  # when the last change of the hold valve started
V_RELEASE_SWITCH_START_S = 5
V_HOLD_SWITCHED_S = 6  # when the hold valve last took a new state
V_RELEASE_SWITCHED_S = 7
V_SWITCH_COUNT = 8
V_REFUSED_COUNT = 9
VALVE_STATE_COUNT = 10

# parameter vector indices
VP_MIN_INTERVAL_S = 0
VP_HOLD_CLOSE_DELAY_S = 1
VP_HOLD_OPEN_DELAY_S = 2
VP_RELEASE_OPEN_DELAY_S = 3
VP_RELEASE_CLOSE_DELAY_S = 4
VALVE_PARAM_COUNT = 5

_TIME_EPS_S = 1e-9


@dataclass(frozen=True)
class ValveParams:
    """Switching limits of the two solenoid valves (``config/valves.yaml``)."""

    max_switch_rate_hz: float = bounded(0.0, strict_min=True)
    hold_close_delay_s: float = bounded(0.0, 1.0)
    hold_open_delay_s: float = bounded(0.0, 1.0)
    release_open_delay_s: float = bounded(0.0, 1.0)
    release_close_delay_s: float = bounded(0.0, 1.0)

    def as_array(self) -> np.ndarray:
        """Parameter vector of shape (VALVE_PARAM_COUNT,) for the kernels."""
        values = np.zeros(VALVE_PARAM_COUNT)
        values[VP_MIN_INTERVAL_S] = 1.0 / self.max_switch_rate_hz
        values[VP_HOLD_CLOSE_DELAY_S] = self.hold_close_delay_s
        values[VP_HOLD_OPEN_DELAY_S] = self.hold_open_delay_s
        values[VP_RELEASE_OPEN_DELAY_S] = self.release_open_delay_s
        values[VP_RELEASE_CLOSE_DELAY_S] = self.release_close_delay_s
        return values


def load_valve_params(path: str | Path | None = None) -> ValveParams:
    """Load :class:`ValveParams` (default: the installed ``config/valves.yaml``)."""
    path = Path(path) if path is not None else config_path(PACKAGE, 'valves.yaml')
    return from_mapping(ValveParams, load_yaml(path), str(path))


def initial_valve_state(count: int) -> np.ndarray:
    """Valve state of shape (count, VALVE_STATE_COUNT): APPLY (hold open), nothing pending."""
    state = np.zeros((count, VALVE_STATE_COUNT))
    state[:, V_HOLD_OPEN] = 1.0
    state[:, V_HOLD_PENDING] = -1.0
    state[:, V_RELEASE_PENDING] = -1.0
    state[:, V_HOLD_SWITCH_START_S] = -np.inf
    state[:, V_RELEASE_SWITCH_START_S] = -np.inf
    state[:, V_HOLD_SWITCHED_S] = -np.inf
    state[:, V_RELEASE_SWITCHED_S] = -np.inf
    return state


@njit
def _update_valve(
    row,
    open_col,
    pending_col,
    start_col,
    switched_col,
    wanted,
    time_s,
    params,
    open_delay_s,
    close_delay_s,
):
    """Move one valve toward ``wanted`` (1.0 open / 0.0 closed) under the timing limits."""
    if row[pending_col] < 0.0 and wanted != row[open_col]:
        if time_s - row[start_col] + _TIME_EPS_S >= params[VP_MIN_INTERVAL_S]:
            row[pending_col] = wanted
            row[start_col] = time_s
        else:
            row[V_REFUSED_COUNT] += 1.0
    if row[pending_col] >= 0.0:
        delay = open_delay_s if row[pending_col] > 0.5 else close_delay_s
        if time_s - row[start_col] + _TIME_EPS_S >= delay:
            row[open_col] = row[pending_col]
            row[pending_col] = -1.0
            row[switched_col] = time_s
            row[V_SWITCH_COUNT] += 1.0


@njit
def update_valves(i, state, command, time_s, params):
    """Apply ``command`` to the valves of episode ``i`` at ``time_s``.

    Returns the (hold_open, release_open) pair that holds from ``time_s`` on.
    """
    row = state[i]
    hold_wanted = 1.0 if command == COMMAND_APPLY else 0.0
    release_wanted = 1.0 if command == COMMAND_RELEASE else 0.0
    _update_valve(
        row,
        V_HOLD_OPEN,
        V_HOLD_PENDING,
        V_HOLD_SWITCH_START_S,
        V_HOLD_SWITCHED_S,
        hold_wanted,
        time_s,
        params,
        params[VP_HOLD_OPEN_DELAY_S],
        params[VP_HOLD_CLOSE_DELAY_S],
    )
    _update_valve(
        row,
        V_RELEASE_OPEN,
        V_RELEASE_PENDING,
        V_RELEASE_SWITCH_START_S,
        V_RELEASE_SWITCHED_S,
        release_wanted,
        time_s,
        params,
        params[VP_RELEASE_OPEN_DELAY_S],
        params[VP_RELEASE_CLOSE_DELAY_S],
    )
    return row[V_HOLD_OPEN] > 0.5, row[V_RELEASE_OPEN] > 0.5


def de_energise_valves(i: int, state: np.ndarray, time_s: float) -> tuple[bool, bool]:
    """Put the valves of episode ``i`` in their de-energised state at once, at ``time_s``.

    A solenoid without current returns to its rest position: the normally open hold valve opens
    and the normally closed release valve closes (plain rider braking, the APPLY pair). It is the
    modulator driver's fail-safe, so neither the switching-rate limit nor a pending change holds
    it back; a valve that moves counts as a switch started and finished at ``time_s``. Not
    compiled: it runs once per fault, not per period.

    Returns the (hold_open, release_open) pair, i.e. (True, False).
    """
    row = state[i]
    for open_col, pending_col, start_col, switched_col, rest in (
        (V_HOLD_OPEN, V_HOLD_PENDING, V_HOLD_SWITCH_START_S, V_HOLD_SWITCHED_S, 1.0),
        (V_RELEASE_OPEN, V_RELEASE_PENDING, V_RELEASE_SWITCH_START_S, V_RELEASE_SWITCHED_S, 0.0),
    ):
        row[pending_col] = -1.0
        if row[open_col] != rest:
            row[open_col] = rest
            row[start_col] = time_s
            row[switched_col] = time_s
            row[V_SWITCH_COUNT] += 1.0
    return True, False
