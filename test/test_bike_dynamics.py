"""Bike dynamics core (thesis chapter 2): loads, braking distance, lock-up, convergence, standstill.

``brake()`` is the in-process reference loop of one episode, in the batch runner's order per period
(sensor -> controller -> valve timing at t_k -> plant k -> k+1 with the lever at t_k); the graph
test compares the node graph with it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pytest

from ebike_abs_controller.bike_parameters import BikeParams, load_bike_params
from ebike_abs_controller.commands import (
    COMMAND_APPLY,
    COMMAND_RELEASE,
)
from ebike_abs_controller.tyre import SURFACES, TyreCoefficients, load_tyre_table
from ebike_abs_plant import bike_dynamics as bd
from ebike_abs_plant import valve_timing as vt
from ebike_abs_plant.road import RoadSettings, generate_profile, load_road_config
from ebike_abs_plant.road_surface import segment_table
from ebike_abs_plant.scenario import (
    KMH_PER_MPS,
    SimulationSettings,
    lever_pressure_at,
    load_simulation_settings,
)

# a valve command pattern: (control period k, state row k) -> ValveCommand code
Pattern = Callable[[int, np.ndarray], int]
TRACE_NAMES = (
    'time_s',
    'speed_mps',
    'wheel_speed_radps',
    'relaxed_slip',
    'pressure_bar',
    'fz_n',
    'fx_n',
    'rear_fz_n',
    'pitch_rad',
)


@dataclass(frozen=True)
class Models:
    bike: BikeParams
    tyres: dict[str, TyreCoefficients]
    road: RoadSettings
    road_psd_m3: dict[str, float]
    simulation: SimulationSettings
    valves: np.ndarray


def load_models() -> Models:
    road, psd = load_road_config()
    return Models(
        load_bike_params(),
        load_tyre_table(),
        road,
        psd,
        load_simulation_settings(),
        vt.load_valve_params().as_array(),
    )


@dataclass(frozen=True)
class BrakingRun:
    distance_m: float  # position where the speed crossed the stop speed (interpolated)
    final_position_m: float  # position of the first state at or below the stop speed
    steps: int  # control periods advanced
    stopped: bool
    min_slip: float  # lowest relaxed slip
    peak_fx_n: float  # largest |F_x|
    trace: dict[str, np.ndarray]  # per state k: time_s, speed_mps, pressure_bar, fz_n, ...
    commands: tuple[int, ...]  # valve command of each period


def brake(
    models: Models,
    surface: str,
    *,
    road_class: str = 'flat',
    seed: int = 0,
    substeps: int | None = None,
    initial_speed_kmh: float = 25.0,
    stop_speed_kmh: float = 8.0,
    lever_pressure_bar: float = 70.0,
    lever_rise_time_s: float = 0.0,
    max_duration_s: float = 20.0,
    pattern: Pattern | None = None,
    two_wheel: bool = False,
) -> BrakingRun:
    """One episode on the cores; ``pattern`` None is plain braking (APPLY, no ABS).

    ``two_wheel``: the pitch model (default: the thesis's single wheel).
    """
    period = models.simulation.control_period_s
    substeps = substeps or models.simulation.substeps(surface)
    profile = generate_profile(road_class, seed, models.road, models.road_psd_m3)[None, :]
    tyre = segment_table([(surface, ())], models.tyres)
    params = models.bike.as_array(two_wheel=two_wheel)
    state = bd.initial_state(
        np.array([initial_speed_kmh / KMH_PER_MPS]),
        models.bike.vehicle.wheel_radius_m,
        profile[:, 0],
    )
    outputs = np.zeros((1, bd.OUTPUT_COUNT))
    bd.update_outputs(0, state, outputs, tyre, profile, models.road.spacing_m, params)
    valves = vt.initial_valve_state(1)
    stop_mps = stop_speed_kmh / KMH_PER_MPS
    max_steps = math.ceil(max_duration_s / period - 1e-9)
    rows = []
    commands = []
    row = state[0]

    def sample(time_s: float) -> tuple[float, ...]:
        values = (row[bd.S_SPEED], row[bd.S_WHEEL_SPEED], row[bd.S_RELAXED_SLIP])
        forces = (outputs[0, bd.O_FZ], outputs[0, bd.O_FX], outputs[0, bd.O_REAR_FZ])
        return (time_s, *values, row[bd.S_PRESSURE], *forces, row[bd.S_PITCH])

    k = 0
    distance = row[bd.S_POSITION]
    stopped = False
    while k < max_steps:
        time_s = k * period
        rows.append(sample(time_s))
        command = COMMAND_APPLY if pattern is None else pattern(k, row)
        commands.append(command)
        hold, release = vt.update_valves(0, valves, command, time_s, models.valves)
        lever = lever_pressure_at(time_s, lever_pressure_bar, lever_rise_time_s)
        previous_position, previous_speed = row[bd.S_POSITION], row[bd.S_SPEED]
        bd.advance_episode(
            0,
            state,
            outputs,
            lever,
            hold,
            release,
            tyre,
            profile,
            models.road.spacing_m,
            params,
            period,
            substeps,
        )
        k += 1
        if bd.pitched_over(row, params):
            break
        if stopped:
            if not bd.rear_lifted(row):
                break
            continue  # two-wheel: stopped with the rear in the air: until it lands or goes over
        distance = row[bd.S_POSITION]
        if row[bd.S_SPEED] <= stop_mps:
            fraction = (previous_speed - stop_mps) / max(previous_speed - row[bd.S_SPEED], 1e-12)
            distance = previous_position + fraction * (row[bd.S_POSITION] - previous_position)
            stopped = True
            if not bd.rear_lifted(row):
                break
    rows.append(sample(k * period))
    trace = dict(zip(TRACE_NAMES, np.array(rows).T, strict=True))
    return BrakingRun(
        distance_m=float(distance),
        final_position_m=float(row[bd.S_POSITION]),
        steps=k,
        stopped=stopped,
        min_slip=float(trace['relaxed_slip'].min()),
        peak_fx_n=float(np.max(np.abs(trace['fx_n']))),
        trace=trace,
        commands=tuple(commands),
    )


def near_peak_pattern(models: Models, surface: str) -> Pattern:
    """Release below 0.6x the peak slip, apply above 0.3x (hold in between): keeps the wheel
    near the friction peak within the valves' own timing limits."""
    peak_slip = models.tyres[surface].peak()[0]
    memory = {'command': COMMAND_APPLY}

    def pattern(step: int, row: np.ndarray) -> int:
        slip = row[bd.S_RELAXED_SLIP]
        if slip < 0.6 * peak_slip:
            memory['command'] = COMMAND_RELEASE
        elif slip > 0.3 * peak_slip:
            memory['command'] = COMMAND_APPLY
        return memory['command']

    return pattern


def near_peak_conditions(surface: str) -> dict[str, float]:
    """A stop that drives the wheel past the peak slip: the thesis's 70 bar from 25 km/h, but on
    dry, where that stays well below the peak (-0.08 against -0.18), 150 bar from 50 km/h (the
    caliper's 110 bar/s then has time to pass the lock-up pressure)."""
    if surface == 'dry':
        return {'lever_pressure_bar': 150.0, 'initial_speed_kmh': 50.0}
    return {}


def replay(commands: tuple[int, ...]) -> Pattern:
    """The recorded command sequence, open loop (the last command holds after its end)."""
    return lambda step, row: commands[min(step, len(commands) - 1)]


@pytest.fixture(scope='module')
def models() -> Models:
    return load_models()


def test_static_front_load(models):
    assert models.bike.static_front_load_n == pytest.approx(399.84, abs=1e-9)
    run = brake(models, 'dry', lever_pressure_bar=0.0, max_duration_s=0.01)
    assert run.trace['fz_n'][0] == pytest.approx(399.84, abs=1e-9)


def test_brake_torque_at_70_bar(models):
    # eq. 2.16: 1e5 mu pi B_a^2 R_m N_pads / 4 per bar
    assert models.bike.brake.torque_per_bar_nm * 70.0 == pytest.approx(437.25, abs=0.01)


def test_load_transfer_reaches_the_tyre_through_the_suspension(models):
    # steady braking well below the friction limit: 30 bar on dry from 50 km/h
    run = brake(models, 'dry', initial_speed_kmh=50.0, lever_pressure_bar=30.0, stop_speed_kmh=5.0)
    trace, vehicle = run.trace, models.bike.vehicle
    accel = np.gradient(trace['speed_mps'], trace['time_s'])
    expected = vehicle.cog_height_m * vehicle.total_mass_kg * (-accel) / vehicle.wheelbase_m
    transfer = trace['fz_n'] - models.bike.static_front_load_n
    steady = (trace['time_s'] > 1.2) & (trace['time_s'] < trace['time_s'][-1] - 0.05)
    assert steady.sum() > 500
    assert expected[steady].min() > 300.0  # a real deceleration, ~5 m/s^2
    np.testing.assert_allclose(transfer[steady], expected[steady], rtol=0.03)
    # not added to F_z directly: right after the pressure starts building the tyre has not seen it
    onset = np.searchsorted(trace['time_s'], 0.05)
    assert transfer[onset] < 0.5 * expected[onset]


def test_dry_stop_reproduces_the_thesis(models):
    run = brake(models, 'dry')
    assert run.stopped
    assert run.distance_m == pytest.approx(3.94, rel=0.02)  # thesis table 3.3
    assert run.peak_fx_n == pytest.approx(1200.0, rel=0.05)  # thesis section 3.3.1
    assert run.min_slip > -0.2  # no lock-up on dry


def test_rear_wheel_rolls_with_the_bike_in_the_single_wheel_model(models):
    # thesis scenario: only the front brake acts, the rear wheel rolls unbraked without slip
    vehicle, params = models.bike.vehicle, models.bike.as_array()
    assert vehicle.rear_wheel_radius_m == vehicle.wheel_radius_m  # config default: the front's
    profile = np.zeros((1, 8))
    tyre = segment_table([('wet', ())], models.tyres)
    state = bd.initial_state(
        np.array([10.0]), vehicle.wheel_radius_m, rear_wheel_radius_m=vehicle.rear_wheel_radius_m
    )
    outputs = np.zeros((1, bd.OUTPUT_COUNT))
    for _ in range(800):  # 0.8 s of a 70 bar step from 36 km/h on wet
        bd.advance_episode(
            0, state, outputs, 70.0, True, False, tyre, profile, 1.0, params, 1e-3, 10
        )
    row = state[0]
    rear_radius = vehicle.rear_wheel_radius_m
    assert row[bd.S_REAR_WHEEL_SPEED] == pytest.approx(row[bd.S_SPEED] / rear_radius, rel=1e-12)
    assert row[bd.S_REAR_WHEEL_ANGLE] == pytest.approx(row[bd.S_POSITION] / rear_radius, rel=1e-12)
    # the wet wheel is locked by now; the rear still turns at the bike's speed
    assert row[bd.S_WHEEL_SPEED] * vehicle.wheel_radius_m < 0.2 * row[bd.S_SPEED]
    # quasi-static rear load: m g (1 - lambda) - dF_z of eq. 2.8
    static_rear = models.bike.static_rear_load_n
    assert static_rear == pytest.approx(108.8 * 9.8 * 0.625, abs=1e-9)
    assert outputs[0, bd.O_REAR_FZ] == pytest.approx(
        static_rear - outputs[0, bd.O_LOAD_TRANSFER], abs=1e-9
    )
    assert 0.0 < outputs[0, bd.O_REAR_FZ] < static_rear


def test_pitch_limit_of_table_2_3(models):
    # g (1 - lambda) L / h_G = 9.8 * 0.625 * 1.2 / 1.0 (issue 11)
    assert models.bike.pitch_limit_mps2 == pytest.approx(7.35, abs=1e-12)
    # the centre of mass 0.75 m behind and 1.0 m above the front contact: over it at 36.87 deg
    assert math.degrees(models.bike.pitch_over_angle_rad) == pytest.approx(36.8699, abs=1e-4)


def test_two_wheel_static_loads_of_table_2_3(models):
    run = brake(models, 'dry', lever_pressure_bar=0.0, max_duration_s=0.05, two_wheel=True)
    weight = 108.8 * 9.8
    assert run.trace['fz_n'][0] == pytest.approx(weight * 0.375, abs=1e-9)  # 399.84 N
    assert run.trace['rear_fz_n'][0] == pytest.approx(weight * 0.625, abs=1e-9)  # 666.40 N
    np.testing.assert_allclose(run.trace['fz_n'] + run.trace['rear_fz_n'], weight, rtol=1e-4)
    assert np.all(run.trace['pitch_rad'] == 0.0)


def test_two_wheel_steady_braking_below_the_limit_keeps_the_rear_down(models):
    # 30 bar on dry from 50 km/h: ~5 m/s^2, below the 7.35 m/s^2 pitch limit
    run = brake(
        models,
        'dry',
        initial_speed_kmh=50.0,
        lever_pressure_bar=30.0,
        stop_speed_kmh=5.0,
        two_wheel=True,
    )
    trace, vehicle = run.trace, models.bike.vehicle
    assert run.stopped and np.all(trace['pitch_rad'] == 0.0)
    accel = np.gradient(trace['speed_mps'], trace['time_s'])
    steady = (trace['time_s'] > 1.2) & (trace['time_s'] < trace['time_s'][-1] - 0.05)
    assert steady.sum() > 500 and (-accel[steady]).min() > 4.0
    quasi_static = models.bike.static_rear_load_n - (
        vehicle.cog_height_m * vehicle.total_mass_kg * (-accel) / vehicle.wheelbase_m
    )
    np.testing.assert_allclose(trace['rear_fz_n'][steady], quasi_static[steady], rtol=1e-6)
    assert trace['rear_fz_n'][steady].min() > 200.0
    # below the limit the two-wheel model is the single-wheel one, bit for bit
    single = brake(
        models, 'dry', initial_speed_kmh=50.0, lever_pressure_bar=30.0, stop_speed_kmh=5.0
    )
    assert single.distance_m == run.distance_m
    np.testing.assert_array_equal(single.trace['speed_mps'], trace['speed_mps'])


def test_two_wheel_step_above_the_limit_lifts_the_rear_and_pitches_over(models):
    # a 70 bar step on dry without ABS: the front brake alone decelerates beyond 7.35 m/s^2;
    # the rider keeps braking below 8 km/h (stop_speed 0) and goes over the handlebars
    run = brake(models, 'dry', stop_speed_kmh=0.0, max_duration_s=3.0, two_wheel=True)
    trace = run.trace
    lifted = trace['pitch_rad'] > 0.0
    first = int(np.argmax(lifted))
    accel = np.gradient(trace['speed_mps'], trace['time_s'])
    # the rear lifts when its quasi-static load reaches zero, at the pitch limit
    assert trace['rear_fz_n'][first - 1] < 10.0 and np.all(trace['rear_fz_n'][lifted] == 0.0)
    assert -accel[first - 5] == pytest.approx(models.bike.pitch_limit_mps2, rel=0.03)
    assert trace['pitch_rad'][-1] >= models.bike.pitch_over_angle_rad
    assert np.all(np.diff(trace['pitch_rad'][first:]) > 0.0)  # it never came back
    assert trace['time_s'][-1] < 2.0  # it ended there, long before the 3 s
    # the single-wheel model cannot see it
    single = brake(models, 'dry', stop_speed_kmh=0.0, max_duration_s=3.0)
    assert np.all(single.trace['pitch_rad'] == 0.0)


@pytest.mark.parametrize('surface', ['snow', 'ice'])
def test_two_wheel_equals_single_wheel_where_the_tyre_limits(models, surface):
    two = brake(models, surface, two_wheel=True)
    single = brake(models, surface)
    assert two.distance_m == single.distance_m
    assert np.all(two.trace['pitch_rad'] == 0.0)


def test_free_rolling_keeps_speed(models):
    run = brake(models, 'wet', lever_pressure_bar=0.0, max_duration_s=2.0)
    assert not run.stopped and run.steps == 2000
    speed = run.trace['speed_mps']
    assert speed[-1] == pytest.approx(speed[0], rel=1e-3)
    assert np.abs(run.trace['relaxed_slip']).max() < 1e-4
    assert np.all(run.trace['pressure_bar'] == 0.0)


@pytest.mark.parametrize('surface', SURFACES)
def test_lock_up_without_abs(models, surface):
    run = brake(models, surface)
    assert run.stopped
    if surface == 'dry':
        assert run.min_slip > -0.9
    else:
        assert run.min_slip < -0.9, f'{surface}: the wheel should lock at 70 bar without ABS'


def test_pressure_ramp(models):
    run = brake(models, 'dry')
    time_s, pressure = run.trace['time_s'], run.trace['pressure_bar']
    rate = models.bike.brake.pressure_rate_barps
    np.testing.assert_allclose(pressure, np.minimum(rate * time_s, 70.0), atol=1e-9)
    reached = time_s[np.argmax(pressure >= 70.0 - 1e-9)]
    assert reached == pytest.approx(70.0 / 110.0, abs=models.simulation.control_period_s)


@pytest.mark.parametrize('surface', SURFACES)
def test_step_halving_converges_without_abs(models, surface):
    substeps = models.simulation.substeps(surface)
    runs = [brake(models, surface, road_class='A', substeps=n) for n in (substeps, 2 * substeps)]
    assert all(run.stopped for run in runs)
    change = abs(runs[1].distance_m - runs[0].distance_m) / runs[1].distance_m
    assert change < 1e-3, f'{surface}: {substeps} vs {2 * substeps} substeps differ {change:.3%}'


@pytest.mark.parametrize('surface', SURFACES)
def test_step_halving_converges_near_the_peak(models, surface):
    # a feedback pattern moves its switching instants by whole periods as the step changes;
    # replaying one recorded sequence measures the integration error alone
    substeps = models.simulation.substeps(surface)
    recorded = brake(
        models,
        surface,
        road_class='A',
        substeps=4 * substeps,
        pattern=near_peak_pattern(models, surface),
        **near_peak_conditions(surface),
    )
    assert COMMAND_RELEASE in recorded.commands
    runs = [
        brake(
            models,
            surface,
            road_class='A',
            substeps=n,
            pattern=replay(recorded.commands),
            **near_peak_conditions(surface),
        )
        for n in (substeps, 2 * substeps)
    ]
    assert all(run.stopped and run.min_slip > -0.5 for run in runs)
    change = abs(runs[1].distance_m - runs[0].distance_m) / runs[1].distance_m
    assert change < 1e-3, f'{surface}: {substeps} vs {2 * substeps} substeps differ {change:.3%}'


@pytest.mark.parametrize('surface', SURFACES)
def test_near_peak_pattern_keeps_the_wheel_turning(models, surface):
    run = brake(
        models,
        surface,
        road_class='A',
        pattern=near_peak_pattern(models, surface),
        **near_peak_conditions(surface),
    )
    assert run.stopped and run.min_slip > -0.5
    assert run.commands.count(COMMAND_RELEASE) > 0


@pytest.mark.parametrize('surface', SURFACES)
def test_runs_to_rest_without_nan(models, surface):
    run = brake(models, surface, road_class='A', stop_speed_kmh=0.0, max_duration_s=60.0)
    assert run.stopped
    for name, values in run.trace.items():
        assert np.all(np.isfinite(values)), name
    assert run.trace['speed_mps'][-1] == 0.0
    assert np.all(run.trace['speed_mps'] >= 0.0)
    assert np.all(run.trace['fz_n'] >= 0.0)
