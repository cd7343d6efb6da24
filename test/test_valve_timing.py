"""Valve timing (thesis section 2.5): 50 Hz limit, hold closes in 3 ms, release opens in 1 ms."""

from __future__ import annotations

import numpy as np
import pytest

from ebike_abs_controller.commands import (
    COMMAND_APPLY,
    COMMAND_HOLD,
    COMMAND_RELEASE,
)
from ebike_abs_controller.config import ConfigError
from ebike_abs_plant import valve_timing as vt

PERIOD_S = 0.001


@pytest.fixture(scope='module')
def params() -> vt.ValveParams:
    return vt.load_valve_params()


def run(commands, params_array, period_s=PERIOD_S):
    """Valve states (K, 2) and the final state row for one command per period."""
    state = vt.initial_valve_state(1)
    states = []
    for k, command in enumerate(commands):
        states.append(vt.update_valves(0, state, command, k * period_s, params_array))
    return np.array(states, dtype=bool), state[0]


def change_times(states: np.ndarray, column: int) -> np.ndarray:
    changed = np.flatnonzero(np.diff(states[:, column].astype(int))) + 1
    return changed * PERIOD_S


def test_thesis_values(params):
    assert params.max_switch_rate_hz == 50.0
    assert params.hold_close_delay_s == 0.003
    assert params.release_open_delay_s == 0.001


def test_initial_state_is_apply(params):
    states, row = run([COMMAND_APPLY] * 5, params.as_array())
    assert states.tolist() == [[True, False]] * 5
    assert row[vt.V_SWITCH_COUNT] == 0 and row[vt.V_REFUSED_COUNT] == 0


def test_release_delays(params):
    # RELEASE at 10 ms: the release valve opens 1 ms later, the hold valve closes 3 ms later
    commands = [COMMAND_APPLY] * 10 + [COMMAND_RELEASE] * 30
    states, row = run(commands, params.as_array())
    hold, release = states[:, 0], states[:, 1]
    assert release[10] == False and release[11] == True  # noqa: E712
    assert hold[12] == True and hold[13] == False  # noqa: E712
    assert row[vt.V_HOLD_SWITCHED_S] == pytest.approx(0.013)
    assert row[vt.V_RELEASE_SWITCHED_S] == pytest.approx(0.011)
    assert row[vt.V_SWITCH_COUNT] == 2


def test_hold_command_closes_only_the_hold_valve(params):
    states, _ = run([COMMAND_HOLD] * 10, params.as_array())
    assert states[:3, 0].all() and not states[3:, 0].any()
    assert not states[:, 1].any()


def test_switching_rate_limit(params):
    # RELEASE at 0 ms (release opens at 1 ms, hold closes at 3 ms), APPLY already at 5 ms: each
    # valve may start its next change only 20 ms after it started the last one
    commands = [COMMAND_RELEASE] * 5 + [COMMAND_APPLY] * 40
    states, row = run(commands, params.as_array())
    hold, release = states[:, 0], states[:, 1]
    assert release[1] and release[19] and not release[20]  # closing takes 0 ms
    assert not hold[3] and not hold[19] and hold[20]  # opening takes 0 ms
    assert row[vt.V_REFUSED_COUNT] > 0  # the early APPLY was held back
    assert row[vt.V_SWITCH_COUNT] == 4


def delays(params: vt.ValveParams, column: int) -> tuple[float, float]:
    """(opening, closing) delay of the hold (0) or release (1) valve."""
    if column == 0:
        return params.hold_open_delay_s, params.hold_close_delay_s
    return params.release_open_delay_s, params.release_close_delay_s


def test_random_commands_respect_every_limit(params):
    rng = np.random.default_rng(7)
    commands = rng.integers(0, 3, size=3000)
    states, row = run(commands, params.as_array())
    interval = 1.0 / params.max_switch_rate_hz
    for column in (0, 1):
        times = change_times(states, column)
        assert times.size > 20
        # each change took effect its delay after it started; starts are >= 1 / f = 20 ms apart
        opening, closing = delays(params, column)
        now_open = states[np.round(times / PERIOD_S).astype(int), column]
        starts = times - np.where(now_open, opening, closing)
        assert np.diff(starts).min() >= interval - 1e-9, f'valve {column}'
        # so two state changes are never closer than 20 ms less the difference of the delays
        assert np.diff(times).min() >= interval - abs(opening - closing) - 1e-9
    assert row[vt.V_SWITCH_COUNT] == sum(change_times(states, c).size for c in (0, 1))


def test_state_follows_the_command_when_slow(params):
    # commands 40 ms apart: every one is honoured after its delay
    pattern = [COMMAND_APPLY] * 40 + [COMMAND_RELEASE] * 40 + [COMMAND_HOLD] * 40
    states, row = run(pattern * 3, params.as_array())
    assert row[vt.V_REFUSED_COUNT] == 0
    assert states[79].tolist() == [False, True]  # end of a RELEASE block
    assert states[119].tolist() == [False, False]  # end of a HOLD block
    assert states[159].tolist() == [True, False]  # end of the next APPLY block


def test_bad_parameters_are_refused(tmp_path):
    path = tmp_path / 'valves.yaml'
    path.write_text(
        'max_switch_rate_hz: 0.0\nhold_close_delay_s: 0.003\nhold_open_delay_s: 0.0\n'
        'release_open_delay_s: 0.001\nrelease_close_delay_s: 0.0\n'
    )
    with pytest.raises(ConfigError, match='max_switch_rate_hz: 0.0 must be greater than 0'):
        vt.load_valve_params(path)
