"""The bike without a rear wheel-speed sensor: sync-point reference and front-only safety net.

Issue 9's front-only rows: from the front wheel alone the bike speed is measured only when the
wheel has spun up after a release (a sync point, ``reference_speed.py``); the front-only safety
net releases a wheel whose slip against that reference goes deep (``brake_supervisor.py``).
"""

import numpy as np
import pytest

from ebike_abs_controller.brake_supervisor import (
    CAUSE_SLIP_SAFETY_NET,
    initial_supervisor_state,
    supervise,
)
from ebike_abs_controller.commands import COMMAND_APPLY, COMMAND_HOLD, COMMAND_RELEASE
from ebike_abs_controller.config import ConfigError
from ebike_abs_controller.controller import load_controller_settings
from ebike_abs_controller.reference_speed import REFERENCE_STATE_DTYPE, update_reference
from ebike_abs_tuner.batch_runner import LOCK_SLIP, BatchRunner

PERIOD_S = 1e-3
BIKE_DECEL_MPS2 = 0.4  # ice
START_MPS = 7.0
SPIN_UP_MPS2 = 50.0  # the released wheel's rim acceleration while its slip is beyond the peak
PEAK_SLIP = -0.39  # ice


def settings(**overrides):
    return load_controller_settings(**overrides)


def spin_up_accel(slip):
    """Rim acceleration of a released wheel on ice: the tyre force's shape, ``F(s)`` of eq. 2.10."""
    return SPIN_UP_MPS2 * np.sin(0.5 * np.pi * min(slip / PEAK_SLIP, 1.0))


def ice_cycles(cycles=4, lock_s=0.2):
    """A wheel on ice, front-only: locked for ``lock_s``, released and spun up, re-applied.

    Returns per-sample arrays: time, bike speed, wheel speed, wheel acceleration (exact) and
    whether the valves release.
    """
    rows = []
    t = 0.0
    wheel = START_MPS
    for _ in range(cycles):
        while wheel > 0.0:  # slides into lock at 60 m/s^2 and stays locked
            rows.append((t, wheel, -60.0, False))
            wheel = max(wheel - 60.0 * PERIOD_S, 0.0)
            t += PERIOD_S
        for _ in range(int(lock_s / PERIOD_S)):
            rows.append((t, 0.0, 0.0, False))
            t += PERIOD_S
        for _ in range(250):  # released for 0.25 s: the wheel spins up to the bike
            bike = START_MPS - BIKE_DECEL_MPS2 * t
            accel = spin_up_accel((wheel - bike) / bike) - BIKE_DECEL_MPS2
            rows.append((t, wheel, accel, True))
            wheel += accel * PERIOD_S
            t += PERIOD_S
    time_s, wheel_mps, accel_mps2, releasing = (np.array(c) for c in zip(*rows, strict=True))
    return time_s, START_MPS - BIKE_DECEL_MPS2 * time_s, wheel_mps, accel_mps2, releasing


def run_reference(time_s, wheel_mps, accel_mps2, releasing, **overrides):
    params = settings(**overrides).controller_params('cbm').bike.reference.record()[()]
    ref = np.zeros(1, dtype=REFERENCE_STATE_DTYPE)
    speed = np.empty_like(time_s)
    for k, t in enumerate(time_s):
        speed[k] = update_reference(
            ref[0], t, wheel_mps[k], accel_mps2[k], False, 0.0, 0.0, releasing[k], params
        )
    return speed, ref[0]


def test_sync_points_measure_the_bike_and_keep_the_reference_through_a_lock():
    time_s, bike, wheel, accel, releasing = ice_cycles()
    # (the valves release longer than the net would; no settled sync point after the spin-up's)
    speed, ref = run_reference(time_s, wheel, accel, releasing, sync_settle_s=1.0)
    assert ref['sync_count'] == 4  # one per spin-up
    # taken where the acceleration has fallen to sync_end_fraction of its peak: sin(x pi/2) = 0.5
    # at a third of the peak slip, the same slip at every sync point
    sync_slip = (ref['sync_speed_mps'] - bike[time_s == ref['sync_time_s']][0]) / START_MPS
    assert sync_slip == pytest.approx(PEAK_SLIP / 3.0, abs=0.03)
    assert ref['sync_decel_mps2'] == pytest.approx(BIKE_DECEL_MPS2, abs=0.1)
    assert abs(ref['decel_mps2'] - BIKE_DECEL_MPS2) < 0.1  # what the friction estimate reads
    # a lower bound of the bike all along (the sync points are taken at a slip short of 0) ...
    assert np.all(speed <= bike + 1e-9)
    # ... that falls at a_s + margin, not at a_ref = 12 m/s^2, once two sync points are in
    margin = settings().sync_decel_margin_mps2
    spin_ups = np.flatnonzero(np.diff(releasing.astype(int)) == 1) + 1
    later = slice(spin_ups[2], None)
    lag_mps = (BIKE_DECEL_MPS2 + margin) * 0.5 + 0.2 * START_MPS  # a cycle's drift + sync slip
    assert np.all(bike[later] - speed[later] < lag_mps)
    # the slip of the locked wheel reads -1 instead of the reference reaching the wheel's 0
    locked = later.start + np.flatnonzero(wheel[later] == 0.0)
    assert np.all(speed[locked] > 0.75 * bike[locked])
    # without sync points (no spin-up ever arms one): round 1's bound, falling at 12 m/s^2
    # (2.4 m/s in the 0.2 s lock) towards the wheel's 0
    old, old_ref = run_reference(
        time_s, wheel, accel, releasing, sync_spin_up_mps2=1000.0, sync_settle_s=1.0
    )
    assert old_ref['sync_count'] == 0
    assert np.min(old[locked] / bike[locked]) < 0.5


def test_a_spin_up_cut_short_by_a_re_apply_is_no_sync_point():
    time_s, _, wheel, accel, releasing = ice_cycles(cycles=3)
    cut = releasing.copy()
    spin_ups = np.flatnonzero(np.diff(releasing.astype(int)) == 1) + 1
    cut[spin_ups[1] + 20 :] = False  # the second spin-up re-applied after 20 ms, and so on
    _, ref = run_reference(time_s, wheel, accel, cut, sync_settle_s=1.0)
    assert ref['sync_count'] == 1
    # a sync point that would mean braking harder than a_ref is no sync point either
    params = settings().controller_params('cbm').bike.reference.record()[()]
    state = np.zeros(1, dtype=REFERENCE_STATE_DTYPE)
    for t, speed_mps, accel_mps2 in ((0.0, 7.0, 50.0), (0.01, 7.0, 0.0)):
        update_reference(state[0], t, speed_mps, accel_mps2, False, 0, 0, True, params)
    for t, speed_mps, accel_mps2 in ((0.1, 3.0, 50.0), (0.11, 3.0, 0.0)):  # 40 m/s^2
        update_reference(state[0], t, speed_mps, accel_mps2, False, 0, 0, True, params)
    assert state[0]['sync_count'] == 1 and state[0]['sync_speed_mps'] == 7.0


def test_a_release_that_settles_without_a_spin_up_is_a_sync_point():
    # a wheel freed by a bump before the release began: released, it rolls with the bike (slip
    # -0.02) without spinning up; after sync_settle_s that is a sync point
    settle_s = settings().sync_settle_s
    time_s = np.arange(400) * PERIOD_S
    bike = START_MPS - 2.0 * time_s
    wheel = 0.98 * bike
    accel = np.full(400, -2.0 * 0.98)
    releasing = time_s >= 0.1
    speed, ref = run_reference(time_s, wheel, accel, releasing)
    # one sync point every sync_settle_s of release, the first at 0.1 s + sync_settle_s ...
    assert ref['sync_count'] == int((time_s[-1] - 0.1 + 1e-9) // settle_s)
    assert ref['sync_time_s'] == pytest.approx(0.1 + ref['sync_count'] * settle_s, abs=2e-3)
    # ... and from the second on the deceleration between them (the wheel's: 0.98 x 2 m/s^2)
    assert ref['sync_decel_mps2'] == pytest.approx(2.0 * 0.98, abs=0.05)
    # re-anchored at the last one, and falling at the margin since (the valves release)
    last = int(round(ref['sync_time_s'] / PERIOD_S))
    margin = settings().sync_decel_margin_mps2
    expected = wheel[last] - margin * (time_s[-1] - time_s[last])
    assert speed[-1] == pytest.approx(expected, abs=0.01)
    # a wheel held locked while the caliper empties is no sync point
    _, locked = run_reference(time_s, np.where(releasing, 0.0, wheel), accel * 0, releasing)
    assert locked['sync_count'] == 0


def test_while_the_valves_release_the_reference_falls_no_faster_than_the_margin():
    # wet -> ice: the wheel locks at 6 m/s and stays locked while the caliper empties (0.4 s)
    time_s = np.arange(500) * PERIOD_S
    wheel = np.where(time_s < 0.05, 6.0, 0.0)
    releasing = time_s >= 0.05
    margin = settings().sync_decel_margin_mps2
    speed, _ = run_reference(time_s, wheel, np.zeros(500), releasing)
    assert speed[-1] == pytest.approx(6.0 - margin * (time_s[-1] - 0.05), abs=0.01)
    # not released (the CBM applying on a locked wheel): a_ref, 12 m/s^2, below the active speed
    applied, _ = run_reference(time_s, wheel, np.zeros(500), np.zeros(500, dtype=bool))
    locked_s = time_s - time_s[49]  # the last sample at 6 m/s
    assert applied[100] == pytest.approx(6.0 - 12.0 * locked_s[100], abs=1e-6)
    assert applied[-1] < settings().min_active_speed_mps


def test_a_spin_up_must_end_below_the_acceleration_that_armed_it():
    with pytest.raises(ConfigError, match='sync_end_mps2 6.0 must be below sync_spin_up_mps2 5'):
        settings(sync_end_mps2=6.0).controller_params('cbm')


def front_only_commands(slips, sync_counts, spinning_up=True, measured=True, **overrides):
    """The supervisor's commands front-only, the CBM saying APPLY; the wheel spinning up or not."""
    params = settings(**overrides).controller_params('cbm').as_array()['supervisor'][()]
    state = initial_supervisor_state(1)
    out = []
    for k, (slip, syncs) in enumerate(zip(slips, sync_counts, strict=True)):
        out.append(
            supervise(
                state[0],
                k * PERIOD_S,
                COMMAND_APPLY,
                False,
                slip,
                -0.39,
                1.0,
                0.0,
                params,
                False,
                5.0,
                syncs,
                spinning_up,
                measured,
            )  # fmt: skip
        )
    return np.array([c for c, _ in out]), np.array([c for _, c in out])


def test_the_front_only_safety_net_releases_until_the_wheel_is_back_at_a_sync_point():
    defaults = settings()
    threshold = defaults.front_only_safety_net_factor * -0.39
    hold_threshold = defaults.front_only_safety_net_hold_factor * -0.39
    # the slip slides past the threshold, recovers at once while the wheel spins up (the
    # reference still old), and the sync point comes 80 ms into the release
    slips = np.concatenate([np.linspace(0.0, 1.2 * threshold, 100), np.full(200, -0.01)])
    syncs = np.zeros(300, dtype=np.int64)
    syncs[190:] = 1
    commands, causes = front_only_commands(slips, syncs)
    crossing = int(np.argmax(slips < threshold))
    first = int(np.argmax(commands == COMMAND_RELEASE))
    assert first - crossing == pytest.approx(defaults.slip_safety_net_time_s / PERIOD_S, abs=1)
    assert causes[first] == CAUSE_SLIP_SAFETY_NET
    assert np.all(commands[first:190] == COMMAND_RELEASE)  # not ended by the slip recovering
    assert np.all(commands[190:] == COMMAND_APPLY)
    # before the net: the pressure is held beyond the hold threshold
    assert np.all(commands[: int(np.argmax(slips < hold_threshold))] == COMMAND_APPLY)
    assert commands[int(np.argmax(slips < hold_threshold)) + 1] == COMMAND_HOLD
    # ... but only once the reference falls at a measured deceleration
    commands, _ = front_only_commands(slips, syncs, measured=False)
    assert np.all(commands[:first] == COMMAND_APPLY)
    # a wheel that is not spinning up (it recovered before the release began: a bump): the
    # release ends with the slip recovered, after slip_safety_net_min_release_s
    commands, _ = front_only_commands(slips, np.zeros(300, dtype=np.int64), spinning_up=False)
    released_ms = int(np.sum(commands == COMMAND_RELEASE))
    assert released_ms == pytest.approx(defaults.slip_safety_net_min_release_s * 1e3, abs=1)
    # no sync point ever while it spins up: the release ends after the longest one
    slips = np.concatenate([slips, np.full(300, -0.01)])
    commands, _ = front_only_commands(slips, np.zeros(600, dtype=np.int64))
    released_ms = int(np.sum(commands == COMMAND_RELEASE))
    assert released_ms == pytest.approx(defaults.front_only_safety_net_max_release_s * 1e3, abs=2)
    # switched off: the CBM's command passes
    commands, _ = front_only_commands(slips[:300], syncs, front_only_safety_net=False)
    assert np.all(commands == COMMAND_APPLY)


@pytest.fixture(scope='module')
def front_only_stops():
    """Flat-road front-only stops (single wheel, 25 -> 8 km/h, 70 bar), net on and off."""
    runner = BatchRunner()
    default = runner.model.simulation.default_scenario
    scenarios = [
        default.with_changes(
            surface=surface, road_class='flat', rear_sensor=False, model='single_wheel'
        )
        for surface in ('ice', 'snow', 'dry')
    ]
    controllers = {
        'on': settings().controller_params('cbm'),
        'off': settings(front_only_safety_net=False).controller_params('cbm'),
        'none': settings().controller_params('none'),
    }
    results = {}
    for name, controller in controllers.items():
        result = runner.run(scenarios, [controller], record=True)
        locked = result.sampled_time_below_slip_s(
            LOCK_SLIP, runner.model.simulation.control_period_s
        )
        results[name] = {
            surface: (result.braking_distance_m[i], locked[i] / result.episode(i)['stop_time_s'])
            for i, surface in enumerate(('ice', 'snow', 'dry'))
        }
    return results


@pytest.mark.parametrize('surface', ['ice', 'snow'])
def test_front_only_the_wheel_no_longer_stays_locked_on_low_friction(front_only_stops, surface):
    distance_on, locked_on = front_only_stops['on'][surface]
    _, locked_off = front_only_stops['off'][surface]
    off_m, _ = front_only_stops['none'][surface]
    assert locked_off > 0.25  # the front-only controller of before: locked much of the stop
    assert locked_on < 0.05  # issue 9's front-only target: at most 20 %
    # the price, measured: 11-21 % longer than ABS off here (README "Running cbm on a bike")
    assert distance_on < 1.25 * off_m


def test_front_only_on_dry_the_safety_net_changes_nothing(front_only_stops):
    assert front_only_stops['on']['dry'][0] == pytest.approx(front_only_stops['off']['dry'][0])
    assert front_only_stops['on']['dry'][0] <= 1.01 * front_only_stops['none']['dry'][0]
