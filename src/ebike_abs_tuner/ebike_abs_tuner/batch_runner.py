"""Batch runner: N braking episodes at once, in-process, on the very cores the nodes run.

Per control period ``k`` (time ``t_k = k T``) every episode does, in this order, exactly what the
node graph does in lock-step:

1. the rear wheel-speed sensor, then the front one, sample plant state k
   (:func:`wheel_speed_sensor.sample_sensor`; the rear sensor has its own state and the seed
   :func:`wheel_speed_sensor.rear_sensor_seed`; a scenario with ``rear_sensor`` False passes the
   controller a rear record with ``present`` False);
2. the controller turns the sample into a valve command (:func:`controller.controller_step`);
3. the valve actuator updates the valve states at t_k (:func:`valve_timing.update_valves`);
4. the plant advances from t_k to t_k+1 with those valve states and the lever pressures (front
   and, two-wheel, rear) at t_k (:func:`bike_dynamics.advance_episode`).

The whole loop is one numba kernel whose outer loop over episodes runs on all cores
(``prange``); each episode runs to its end independently. Episodes end at the stop speed (the
crossing is interpolated linearly between two periods), at the end of an optional fixed window
(thesis table 3.3: distance covered in 0.85 s), at the maximum duration, when the bike pitches
over (two-wheel model: the centre of mass passes over the front contact; the distance is that
covered until then, ``pitch_over`` is set and ``stopped`` is not), or earlier when the caller asks
to cut hopeless ones short (locked for too long, or already beyond a distance no winner can have);
a cut episode's distance is extrapolated at its mean deceleration so far. A two-wheel episode
that reaches the stop speed with its rear wheel in the air goes on (same lever, same controller)
until the rear lands or the bike pitches over: the distance and ``stop_time_s`` are those at the
stop speed, ``end_time_s`` where it ended, and ``pitch_over`` says whether the rider went over.

Each scenario selects its plant model (``Scenario.model``: ``two_wheel`` by default,
``single_wheel`` for the thesis); :meth:`PlantModel.thesis` is the thesis's idealised setting
(ideal sensor, single-wheel default scenario) for thesis comparisons.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numba
import numpy as np

from ebike_abs_controller.bike_parameters import BikeParams, load_bike_params
from ebike_abs_controller.controller import (
    CONTROLLER_PARAMS_DTYPE,
    ControllerParams,
    controller_step,
    initial_controller_state,
)
from ebike_abs_controller.jit import njit, njit_parallel, prange
from ebike_abs_controller.tyre import TyreCoefficients, load_tyre_table
from ebike_abs_controller.wheel_sample import empty_samples
from ebike_abs_plant import bike_dynamics as bd
from ebike_abs_plant.road import RoadSettings, generate_profile, load_road_config
from ebike_abs_plant.road_surface import segment_table
from ebike_abs_plant.scenario import (
    Scenario,
    SimulationSettings,
    lever_pressure_at,
    load_simulation_settings,
)
from ebike_abs_plant.valve_timing import (
    COMMAND_RELEASE,
    ValveParams,
    initial_valve_state,
    load_valve_params,
    update_valves,
)
from ebike_abs_plant.wheel_speed_sensor import (
    SensorParams,
    fill_sample,
    initial_sensor_state,
    load_sensor_params,
    rear_sensor_seed,
    sample_sensor,
)

LOCK_SLIP = -0.9  # relaxed slip below which the wheel counts as locked
LOCK_MIN_DURATION_S = 0.05  # locked for longer than this: the episode "locked"
NEAR_LOCK_SLIP = -0.5

# KPI columns of the kernel's output
K_DISTANCE_M = 0
K_STOP_TIME_S = 1
K_STOPPED = 2
K_LOCKED = 3
K_MIN_SLIP = 4
K_RELEASE_CYCLES = 5
K_PEAK_FX_N = 6
K_MEAN_DECEL_MPS2 = 7
K_NEAR_LOCK_TIME_S = 8
K_CUT_SHORT = 9
K_END_TIME_S = 10
K_END_SPEED_MPS = 11
K_PITCH_OVER = 12
K_MAX_PITCH_DEG = 13
K_MAX_REAR_LIFT_M = 14
K_REAR_LIFT_TIME_S = 15
K_LOCKED_TIME_S = 16
K_REAR_LOCKED_TIME_S = 17
KPI_COUNT = 18

# trace channels (record=True)
TRACE_CHANNELS = (
    'time_s',
    'position_m',
    'speed_mps',
    'wheel_speed_radps',
    'measured_wheel_speed_radps',
    'rear_wheel_speed_radps',
    'measured_rear_wheel_speed_radps',
    'relaxed_slip',
    'kinematic_slip',
    'caliper_pressure_bar',
    'lever_pressure_bar',
    'longitudinal_force_n',
    'normal_force_n',
    'command',
    'hold_valve_open',
    'release_valve_open',
    'peak_friction',
    'rear_normal_force_n',
    'pitch_angle_rad',
    'rear_lift_m',
    'rear_brake_pressure_bar',
    'rear_relaxed_slip',
    'rear_longitudinal_force_n',
)
TRACE_COUNT = len(TRACE_CHANNELS)


@dataclass(frozen=True)
class PlantModel:
    """Everything on the plant side of an episode, loaded once from ``config/``."""

    bike: BikeParams
    tyres: dict[str, TyreCoefficients]
    valves: ValveParams
    sensor: SensorParams
    simulation: SimulationSettings
    road_settings: RoadSettings
    road_psd_m3: dict[str, float]

    @classmethod
    def load(cls, sensor: SensorParams | None = None) -> PlantModel:
        """The model of the installed configuration files (sensor optionally replaced)."""
        road_settings, road_psd = load_road_config()
        return cls(
            bike=load_bike_params(),
            tyres=load_tyre_table(),
            valves=load_valve_params(),
            sensor=sensor if sensor is not None else load_sensor_params(),
            simulation=load_simulation_settings(),
            road_settings=road_settings,
            road_psd_m3=road_psd,
        )

    @classmethod
    def thesis(cls) -> PlantModel:
        """Thesis comparison: the ideal sensor and a single-wheel default scenario."""
        model = cls.load(sensor=load_sensor_params(mode='ideal'))
        simulation = dataclasses.replace(
            model.simulation,
            default_scenario=model.simulation.default_scenario.with_changes(model='single_wheel'),
        )
        return dataclasses.replace(model, simulation=simulation)

    def with_substeps_factor(self, factor: int) -> PlantModel:
        """The same model with ``factor`` times every surface's integration substeps.

        For checks of how much a result owes to the plant step (``bench/``); ``factor`` >= 1.
        """
        if not isinstance(factor, int) or factor < 1:
            raise ValueError(f'substeps factor must be a whole number >= 1, got {factor!r}')
        steps = {name: n * factor for name, n in self.simulation.substeps_per_period.items()}
        simulation = dataclasses.replace(self.simulation, substeps_per_period=steps)
        return dataclasses.replace(self, simulation=simulation)

    def road_profile(self, scenario: Scenario) -> np.ndarray:
        """Road heights (M,) of ``scenario`` (its class and seed)."""
        return generate_profile(
            scenario.road_class, scenario.seed, self.road_settings, self.road_psd_m3
        )


@dataclass(frozen=True)
class BatchResult:
    """KPIs of N episodes (arrays of shape (N,)) and, if recorded, their traces."""

    kpis: np.ndarray  # (N, KPI_COUNT)
    traces: np.ndarray | None  # (N, T, TRACE_COUNT), rows past an episode's end are NaN
    scenarios: tuple[Scenario, ...]
    controller_states: np.ndarray | None = None  # (N,) CONTROLLER_STATE_DTYPE at the end

    @property
    def braking_distance_m(self) -> np.ndarray:
        """Distance to the stop speed (or covered in the window / max duration), (N,)."""
        return self.kpis[:, K_DISTANCE_M]

    @property
    def locked(self) -> np.ndarray:
        """True where the wheel locked for more than LOCK_MIN_DURATION_S, (N,)."""
        return self.kpis[:, K_LOCKED] > 0.5

    @property
    def pitch_over(self) -> np.ndarray:
        """True where the bike pitched over (two-wheel model), (N,)."""
        return self.kpis[:, K_PITCH_OVER] > 0.5

    @property
    def stopped(self) -> np.ndarray:
        """True where the stop speed was reached, (N,)."""
        return self.kpis[:, K_STOPPED] > 0.5

    def episode(self, i: int) -> dict[str, float | int | bool | None]:
        """KPIs of episode ``i`` as a JSON-ready dict with units in the keys.

        ``stop_time_s`` is None when the stop speed was not reached. ``pitch_over``: the centre of
        mass passed over the front contact (the episode ended there, ``end_time_s``);
        ``max_pitch_deg``, ``max_rear_lift_m``: the largest forward pitch and rear contact height;
        ``rear_lift_time_s``: how long the rear wheel was off the ground (all 0 single-wheel);
        ``rear_locked_time_s``: how long the braked rear wheel's relaxed slip was below LOCK_SLIP
        (0 without a rear brake).
        """
        row = self.kpis[i]
        return {
            'braking_distance_m': float(row[K_DISTANCE_M]),
            'stop_time_s': float(row[K_STOP_TIME_S]) if row[K_STOPPED] > 0.5 else None,
            'stopped': bool(row[K_STOPPED] > 0.5),
            'locked': bool(row[K_LOCKED] > 0.5),
            'min_slip': float(row[K_MIN_SLIP]),
            'release_cycles': int(row[K_RELEASE_CYCLES]),
            'peak_fx_n': float(row[K_PEAK_FX_N]),
            'mean_decel_mps2': float(row[K_MEAN_DECEL_MPS2]),
            'near_lock_time_s': float(row[K_NEAR_LOCK_TIME_S]),
            'locked_time_s': float(row[K_LOCKED_TIME_S]),
            'cut_short': bool(row[K_CUT_SHORT] > 0.5),
            'end_time_s': float(row[K_END_TIME_S]),
            'end_speed_mps': float(row[K_END_SPEED_MPS]),
            'pitch_over': bool(row[K_PITCH_OVER] > 0.5),
            'max_pitch_deg': float(row[K_MAX_PITCH_DEG]),
            'max_rear_lift_m': float(row[K_MAX_REAR_LIFT_M]),
            'rear_lift_time_s': float(row[K_REAR_LIFT_TIME_S]),
            'rear_locked_time_s': float(row[K_REAR_LOCKED_TIME_S]),
        }

    def sampled_time_below_slip_s(self, slip: float, period_s: float) -> np.ndarray:
        """Time (N,) each recorded episode spent with its relaxed slip below ``slip``.

        Counted at the recorded instants (every ``period_s``), as the acceptance tables count
        it; the ``near_lock_time_s`` and ``locked_time_s`` KPIs count the states after each
        period instead.
        """
        return np.array(
            [
                np.count_nonzero(self.trace(i)['relaxed_slip'] < slip) * period_s
                for i in range(self.kpis.shape[0])
            ]
        )

    def trace(self, i: int) -> dict[str, np.ndarray]:
        """Trace of episode ``i``: channel name to array (T_i,), up to the episode's end."""
        if self.traces is None:
            raise ValueError('the batch was run without record=True')
        rows = self.traces[i]
        rows = rows[~np.isnan(rows[:, 0])]
        return {name: rows[:, c] for c, name in enumerate(TRACE_CHANNELS)}


def with_mass_scale(bike: BikeParams, scale: float) -> BikeParams:
    """``bike`` with the bike + rider mass scaled by ``scale`` (``Scenario.mass_scale``).

    The total and sprung mass and the pitch inertia (same radius of gyration) scale; the
    unsprung mass (wheel, fork lowers) and the geometry stay.
    """
    if scale == 1.0:
        return bike
    vehicle = dataclasses.replace(
        bike.vehicle,
        total_mass_kg=bike.vehicle.total_mass_kg * scale,
        sprung_mass_kg=bike.vehicle.sprung_mass_kg * scale,
        pitch_inertia_kgm2=bike.vehicle.pitch_inertia_kgm2 * scale,
    )
    return dataclasses.replace(bike, vehicle=vehicle)


@dataclass(frozen=True)
class PlantInputs:
    """Per-episode plant set-up of N scenarios (:meth:`BatchRunner.plant_inputs`)."""

    surfaces: np.ndarray  # (N, S) surface segments (road_surface.SURFACE_SEGMENT_DTYPE)
    roads: np.ndarray  # (N, M) road heights
    state: np.ndarray  # (N, STATE_COUNT) initial state
    outputs: np.ndarray  # (N, OUTPUT_COUNT) derived outputs of the initial state
    substeps: np.ndarray  # (N,) integration steps per control period
    bike_params: np.ndarray  # (N, BIKE_PARAM_COUNT) plant parameters (each episode's model)


class BatchRunner:
    """Runs many episodes at once (see the module docstring)."""

    def __init__(self, model: PlantModel | None = None, threads: int | None = None) -> None:
        self.model = model if model is not None else PlantModel.load()
        if threads is not None:
            numba.set_num_threads(max(1, min(threads, numba.config.NUMBA_NUM_THREADS)))
        self._profiles: dict[tuple[str, int], np.ndarray] = {}

    def _profile(self, scenario: Scenario) -> np.ndarray:
        key = (scenario.road_class, scenario.seed)
        if key not in self._profiles:
            self._profiles[key] = self.model.road_profile(scenario)
        return self._profiles[key]

    def plant_inputs(self, scenarios: Sequence[Scenario], substeps_scale: int = 1) -> PlantInputs:
        """Initial plant state and per-episode plant inputs of ``scenarios`` (N,).

        The same set-up for every runner of the plant (episodes here, the supply bound).
        """
        model = self.model
        vehicle = model.bike.vehicle
        surfaces = segment_table([(s.surface, s.mu_jumps) for s in scenarios], model.tyres)
        roads = np.stack([self._profile(s) for s in scenarios])
        speeds = np.array([s.initial_speed_mps for s in scenarios])
        state = bd.initial_state(
            speeds,
            vehicle.wheel_radius_m,
            road_height_m=roads[:, 0],
            rear_wheel_radius_m=vehicle.rear_wheel_radius_m,
        )
        state[:, bd.S_WHEEL_ANGLE] = [s.front_wheel_phase_rad for s in scenarios]
        state[:, bd.S_REAR_WHEEL_ANGLE] = [s.rear_wheel_phase_rad for s in scenarios]
        outputs = np.zeros((len(scenarios), bd.OUTPUT_COUNT))
        bike_params = np.stack(
            [
                with_mass_scale(model.bike, s.mass_scale).as_array(two_wheel=s.two_wheel)
                for s in scenarios
            ]
        )
        for i in range(len(scenarios)):
            bd.update_outputs(
                i, state, outputs, surfaces, roads, model.road_settings.spacing_m, bike_params[i]
            )
        substeps = np.array(
            [model.simulation.substeps_for(s) * substeps_scale for s in scenarios],
            dtype=np.int64,
        )
        return PlantInputs(surfaces, roads, state, outputs, substeps, bike_params)

    def run(
        self,
        scenarios: Sequence[Scenario],
        controllers: Sequence[ControllerParams],
        *,
        window_s: float = 0.0,
        lock_abort_s: float = math.inf,
        distance_cap_m: float | Sequence[float] | np.ndarray = math.inf,
        record: bool = False,
        substeps_scale: int = 1,
    ) -> BatchResult:
        """Run one episode per (scenario, controller) pair.

        Parameters
        ----------
        scenarios : N scenarios (or 1, shared by every controller)
        controllers : N controller settings (or 1, shared by every scenario)
        window_s : > 0: end each episode after this long (thesis table 3.3 uses 0.85 s)
        lock_abort_s : cut an episode short once its wheel has been locked this long
        distance_cap_m : cut an episode short once it has travelled this far: one distance for
            all, or one per (scenario, controller) pair (N,), e.g. a multiple of each scenario's
            own bound, so that a long scenario in the batch does not keep the short ones running
        record : keep per-period traces (memory: N x steps x TRACE_COUNT floats)
        substeps_scale : multiply every surface's integration substeps (convergence checks)
        """
        scenarios, controllers = _pair(scenarios, controllers)
        count = len(scenarios)
        caps_m = np.asarray(distance_cap_m, dtype=np.float64)
        if caps_m.ndim > 1 or caps_m.size not in (1, count):
            raise ValueError(
                f'distance_cap_m must be one number or {count} (one per episode), '
                f'got shape {caps_m.shape}'
            )
        caps_m = np.broadcast_to(caps_m.reshape(-1), (count,)).copy()
        model = self.model
        period = model.simulation.control_period_s
        if window_s < 0.0 or not math.isfinite(window_s):
            raise ValueError(f'window_s must be a finite number >= 0, got {window_s!r}')
        if substeps_scale < 1:
            raise ValueError(f'substeps_scale must be >= 1, got {substeps_scale!r}')
        plant = self.plant_inputs(scenarios, substeps_scale)
        surfaces, roads, state, outputs = plant.surfaces, plant.roads, plant.state, plant.outputs
        substeps, bike_params = plant.substeps, plant.bike_params
        sensor_params = np.stack([model.sensor.as_array(seed=s.noise_seed) for s in scenarios])
        rear_sensor_params = np.stack(
            [model.sensor.as_array(seed=rear_sensor_seed(s.noise_seed)) for s in scenarios]
        )
        rear_present = np.array([s.rear_sensor for s in scenarios], dtype=np.bool_)
        controller_params = _controller_records(controllers)
        max_steps = np.array(
            [
                int(math.ceil(min(s.max_duration_s, window_s or math.inf) / period - 1e-9))
                for s in scenarios
            ],
            dtype=np.int64,
        )
        scenario_values = np.array(
            [
                [
                    s.lever_pressure_bar,
                    s.lever_rise_time_s,
                    s.stop_speed_mps,
                    window_s,
                    s.rear_lever_pressure_bar,
                    s.rear_lever_rise_time_s,
                ]
                for s in scenarios
            ]
        )
        steps = int(max_steps.max()) if record else 0
        traces = np.full((count, steps, TRACE_COUNT), np.nan) if record else np.zeros((0, 0, 0))
        kpis = np.zeros((count, KPI_COUNT))
        controller_states = initial_controller_state(count)
        _run_batch(
            state,
            outputs,
            initial_sensor_state(count),
            initial_sensor_state(count),
            empty_samples(count),
            empty_samples(count),
            controller_states,
            initial_valve_state(count),
            surfaces,
            roads,
            model.road_settings.spacing_m,
            bike_params,
            sensor_params,
            rear_sensor_params,
            rear_present,
            controller_params,
            model.valves.as_array(),
            scenario_values,
            max_steps,
            substeps,
            period,
            lock_abort_s,
            caps_m,
            kpis,
            traces,
            record,
        )
        return BatchResult(kpis, traces if record else None, tuple(scenarios), controller_states)


def _controller_records(controllers: Sequence[ControllerParams]) -> np.ndarray:
    """(N,) CONTROLLER_PARAMS_DTYPE records, each distinct settings object converted once.

    A robust generation pairs each candidate with every scenario; ``np.stack`` of nested
    structured records spent more time promoting their dtypes than converting them.
    """
    records = np.empty(len(controllers), dtype=CONTROLLER_PARAMS_DTYPE)
    converted: dict[int, np.ndarray] = {}
    for k, controller in enumerate(controllers):
        key = id(controller)
        if key not in converted:
            converted[key] = controller.as_array()
        records[k] = converted[key]
    return records


def _pair(scenarios, controllers):
    scenarios, controllers = list(scenarios), list(controllers)
    if not scenarios or not controllers:
        raise ValueError('need at least one scenario and one controller')
    if len(scenarios) == 1:
        scenarios = scenarios * len(controllers)
    if len(controllers) == 1:
        controllers = controllers * len(scenarios)
    if len(scenarios) != len(controllers):
        raise ValueError(
            f'{len(scenarios)} scenarios and {len(controllers)} controllers do not pair up'
        )
    return scenarios, controllers


@njit_parallel
def _run_batch(
    state,
    outputs,
    sensor_state,
    rear_sensor_state,
    front_samples,
    rear_samples,
    controller_state,
    valve_state,
    surfaces,
    roads,
    spacing,
    bike_params,
    sensor_params,
    rear_sensor_params,
    rear_present,
    controller_params,
    valve_params,
    scenario_values,
    max_steps,
    substeps,
    period,
    lock_abort_s,
    distance_cap_m,
    kpis,
    traces,
    record,
):
    for i in prange(state.shape[0]):
        _run_episode(
            i,
            state,
            outputs,
            sensor_state,
            rear_sensor_state,
            front_samples,
            rear_samples,
            controller_state,
            valve_state,
            surfaces,
            roads,
            spacing,
            bike_params,
            sensor_params,
            rear_sensor_params,
            rear_present,
            controller_params,
            valve_params,
            scenario_values,
            max_steps,
            substeps,
            period,
            lock_abort_s,
            distance_cap_m[i],
            kpis,
            traces,
            record,
        )


@njit
def _run_episode(
    i,
    state,
    outputs,
    sensor_state,
    rear_sensor_state,
    front_samples,
    rear_samples,
    controller_state,
    valve_state,
    surfaces,
    roads,
    spacing,
    bike_params,
    sensor_params,
    rear_sensor_params,
    rear_present,
    controller_params,
    valve_params,
    scenario_values,
    max_steps,
    substeps,
    period,
    lock_abort_s,
    distance_cap_m,
    kpis,
    traces,
    record,
):
    lever_target = scenario_values[i, 0]
    lever_rise = scenario_values[i, 1]
    stop_speed = scenario_values[i, 2]
    rear_lever_target = scenario_values[i, 4]
    rear_lever_rise = scenario_values[i, 5]
    initial_speed = state[i, bd.S_SPEED]
    row = state[i]
    min_slip = row[bd.S_RELAXED_SLIP]
    peak_fx = 0.0
    releases = 0
    previous_command = -1
    locked_for = 0.0
    locked = False
    near_lock_time = 0.0
    locked_time = 0.0
    distance = 0.0
    end_time = 0.0
    stopped = False
    stop_time = 0.0
    cut = False
    pitch_over = False
    max_pitch = 0.0
    max_lift = 0.0
    lift_time = 0.0
    rear_locked_time = 0.0
    for k in range(max_steps[i]):
        time_s = k * period
        rear_measured = np.nan
        if rear_present[i]:
            rear_measured, rear_valid = sample_sensor(
                i,
                rear_sensor_state,
                row[bd.S_REAR_WHEEL_SPEED],
                row[bd.S_REAR_WHEEL_ANGLE],
                time_s,
                rear_sensor_params[i],
            )
            fill_sample(
                rear_samples[i],
                rear_sensor_state[i],
                rear_measured,
                rear_valid,
                rear_sensor_params[i],
            )
        measured, valid = sample_sensor(
            i,
            sensor_state,
            row[bd.S_WHEEL_SPEED],
            row[bd.S_WHEEL_ANGLE],
            time_s,
            sensor_params[i],
        )
        fill_sample(front_samples[i], sensor_state[i], measured, valid, sensor_params[i])
        command = controller_step(
            i,
            controller_state,
            time_s,
            front_samples[i],
            rear_samples[i],
            row[bd.S_RELAXED_SLIP],
            controller_params[i],
        )
        hold_open, release_open = update_valves(i, valve_state, command, time_s, valve_params)
        lever = lever_pressure_at(time_s, lever_target, lever_rise)
        rear_lever = lever_pressure_at(time_s, rear_lever_target, rear_lever_rise)
        if command == COMMAND_RELEASE and previous_command != COMMAND_RELEASE:
            releases += 1
        previous_command = command
        if record:
            _record(
                traces,
                i,
                k,
                time_s,
                row,
                outputs[i],
                measured,
                rear_measured,
                lever,
                command,
                hold_open,
                release_open,
            )
        previous_position = row[bd.S_POSITION]
        previous_speed = row[bd.S_SPEED]
        bd.advance_episode(
            i,
            state,
            outputs,
            lever,
            hold_open,
            release_open,
            surfaces,
            roads,
            spacing,
            bike_params[i],
            period,
            substeps[i],
            rear_lever,
            record,  # the KPIs below need only F_x and the rear lift
        )
        end_time = (k + 1) * period
        slip = row[bd.S_RELAXED_SLIP]
        min_slip = min(min_slip, slip)
        peak_fx = max(
            peak_fx, abs(bd.front_tyre_force(row, surfaces[i], roads[i], spacing, bike_params[i]))
        )
        if slip < NEAR_LOCK_SLIP:
            near_lock_time += period
        if slip < LOCK_SLIP:
            locked_time += period
        if row[bd.S_REAR_RELAXED_SLIP] < LOCK_SLIP:
            rear_locked_time += period
        max_pitch = max(max_pitch, row[bd.S_PITCH])
        max_lift = max(max_lift, bd.rear_lift_m(row, bike_params[i]))
        if bd.rear_lifted(row):
            lift_time += period
        locked_for = locked_for + period if slip < LOCK_SLIP else 0.0
        if locked_for > LOCK_MIN_DURATION_S:
            locked = True
        speed = row[bd.S_SPEED]
        if not stopped and speed <= stop_speed:
            distance, stop_time = stop_crossing(
                previous_position,
                row[bd.S_POSITION],
                previous_speed,
                speed,
                stop_speed,
                time_s,
                period,
            )
            end_time = stop_time
            stopped = True
            if not bd.rear_lifted(row):
                break
        if stopped:
            # two-wheel: the stop speed was reached with the rear wheel in the air; the rider
            # still brakes, so the episode goes on until the rear lands or the bike pitches over
            end_time = (k + 1) * period
            if bd.pitched_over(row, bike_params[i]):
                pitch_over = True
                break
            if not bd.rear_lifted(row):
                break
            continue
        distance = row[bd.S_POSITION]
        if bd.pitched_over(row, bike_params[i]):
            pitch_over = True
            break
        if locked_for >= lock_abort_s or distance >= distance_cap_m:
            mean_decel = max((initial_speed - speed) / end_time, 0.1)
            distance += max(speed * speed - stop_speed * stop_speed, 0.0) / (2.0 * mean_decel)
            cut = True
            break
    kpis[i, K_DISTANCE_M] = distance
    kpis[i, K_STOP_TIME_S] = stop_time if stopped else np.nan
    kpis[i, K_STOPPED] = 1.0 if stopped else 0.0
    kpis[i, K_LOCKED] = 1.0 if locked else 0.0
    kpis[i, K_MIN_SLIP] = min_slip
    kpis[i, K_RELEASE_CYCLES] = releases
    kpis[i, K_PEAK_FX_N] = peak_fx
    end_speed = stop_speed if stopped else row[bd.S_SPEED]
    braking_time = stop_time if stopped else end_time
    kpis[i, K_MEAN_DECEL_MPS2] = (
        (initial_speed - end_speed) / braking_time if braking_time > 0 else 0.0
    )
    kpis[i, K_NEAR_LOCK_TIME_S] = near_lock_time
    kpis[i, K_LOCKED_TIME_S] = locked_time
    kpis[i, K_CUT_SHORT] = 1.0 if cut else 0.0
    kpis[i, K_END_TIME_S] = end_time
    kpis[i, K_END_SPEED_MPS] = end_speed
    kpis[i, K_PITCH_OVER] = 1.0 if pitch_over else 0.0
    kpis[i, K_MAX_PITCH_DEG] = math.degrees(max_pitch)
    kpis[i, K_MAX_REAR_LIFT_M] = max_lift
    kpis[i, K_REAR_LIFT_TIME_S] = lift_time
    kpis[i, K_REAR_LOCKED_TIME_S] = rear_locked_time


@njit
def stop_crossing(
    previous_position_m, position_m, previous_speed_mps, speed_mps, stop_speed_mps, time_s, period_s
):
    """Distance and time at which the speed crossed the stop speed within the last period.

    Linear interpolation between the states at ``time_s`` and ``time_s + period_s``.
    """
    fraction = (previous_speed_mps - stop_speed_mps) / max(previous_speed_mps - speed_mps, 1e-12)
    distance = previous_position_m + fraction * (position_m - previous_position_m)
    return distance, time_s + fraction * period_s


@njit
def _record(
    traces,
    i,
    k,
    time_s,
    row,
    output_row,
    measured,
    rear_measured,
    lever,
    command,
    hold_open,
    release_open,
):
    trace = traces[i, k]
    trace[0] = time_s
    trace[1] = row[bd.S_POSITION]
    trace[2] = row[bd.S_SPEED]
    trace[3] = row[bd.S_WHEEL_SPEED]
    trace[4] = measured
    trace[5] = row[bd.S_REAR_WHEEL_SPEED]
    trace[6] = rear_measured
    trace[7] = row[bd.S_RELAXED_SLIP]
    trace[8] = output_row[bd.O_KINEMATIC_SLIP]
    trace[9] = row[bd.S_PRESSURE]
    trace[10] = lever
    trace[11] = output_row[bd.O_FX]
    trace[12] = output_row[bd.O_FZ]
    trace[13] = command
    trace[14] = 1.0 if hold_open else 0.0
    trace[15] = 1.0 if release_open else 0.0
    trace[16] = output_row[bd.O_PEAK_FRICTION]
    trace[17] = output_row[bd.O_REAR_FZ]
    trace[18] = row[bd.S_PITCH]
    trace[19] = output_row[bd.O_REAR_LIFT]
    trace[20] = row[bd.S_REAR_PRESSURE]
    trace[21] = row[bd.S_REAR_RELAXED_SLIP]
    trace[22] = output_row[bd.O_REAR_FX]
