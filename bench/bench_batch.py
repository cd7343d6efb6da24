"""Benchmark of the batch runner (not a test: prints numbers measured side by side in one run).

* one GA generation (50 episodes, wet, 25 -> 8 km/h) and a full 30-generation GA for wet, snow
  and ice together (stop-distance fitness, thesis table 3.2): plain (``--robust none``) and
  robust (the training scenarios of ``config/ga.yaml``), and how a robust generation's cost grows
  with the number of scenarios;
* per-episode speed-up of the batch runner over a plain per-episode Python loop of the same cores
  and over ``scipy.integrate.solve_ivp`` (LSODA) on the same right-hand side;
* cost against population size N and against the plant step (substeps per control period).

Run: ``make bench`` or ``python bench/bench_batch.py`` in a sourced workspace.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
from scipy.integrate import solve_ivp

from ebike_abs_controller.controller import (
    controller_step,
    initial_controller_state,
    load_controller_settings,
)
from ebike_abs_controller.wheel_sample import empty_samples
from ebike_abs_plant import bike_dynamics as bd
from ebike_abs_plant.road_surface import segment_table
from ebike_abs_plant.scenario import lever_pressure_at
from ebike_abs_plant.valve_timing import initial_valve_state, update_valves
from ebike_abs_plant.wheel_speed_sensor import (
    fill_sample,
    initial_sensor_state,
    rear_sensor_seed,
    sample_sensor,
)
from ebike_abs_tuner.batch_runner import BatchRunner, _run_episode
from ebike_abs_tuner.scenario_distribution import sample_split
from ebike_abs_tuner.tuning import ScenarioScorer, load_tuning_config, tune_surface


def best_of(repeats: int, function) -> float:
    """Smallest wall time of ``repeats`` calls of ``function`` [s]."""
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        function()
        times.append(time.perf_counter() - started)
    return min(times)


def population(runner: BatchRunner, surface: str, count: int, seed: int = 1):
    """``count`` CBM controllers with random gains inside the GA bounds."""
    rng = np.random.default_rng(seed)
    base = load_controller_settings(surface=surface).controller_params('cbm')
    controllers = []
    for _ in range(count):
        k1 = float(rng.uniform(1.0, 100.0))
        cbm = dataclasses.replace(
            base.cbm, k1_mps2=k1, k3_mps2=k1, release_delay_s=float(rng.uniform(0.001, 0.2))
        )
        controllers.append(dataclasses.replace(base, cbm=cbm))
    return controllers


def python_loop(runner: BatchRunner, scenario, controller) -> float:
    """One episode by the batch kernel's own loop run as plain Python (cores still compiled)."""
    model = runner.model
    result = runner.run([scenario], [controller])  # reference, and warms the kernels
    roads = model.road_profile(scenario)[None, :]
    state = bd.initial_state(
        np.array([scenario.initial_speed_mps]),
        model.bike.vehicle.wheel_radius_m,
        roads[:, 0],
        model.bike.vehicle.rear_wheel_radius_m,
    )
    outputs = np.zeros((1, bd.OUTPUT_COUNT))
    tyres = segment_table([(scenario.surface, scenario.mu_jumps)], model.tyres)
    bike = model.bike.as_array(two_wheel=scenario.two_wheel)
    bd.update_outputs(0, state, outputs, tyres, roads, model.road_settings.spacing_m, bike)
    kpis = np.zeros_like(result.kpis)
    _run_episode.py_func(
        0,
        state,
        outputs,
        initial_sensor_state(1),
        initial_sensor_state(1),
        empty_samples(1),
        empty_samples(1),
        initial_controller_state(1),
        initial_valve_state(1),
        tyres,
        roads,
        model.road_settings.spacing_m,
        bike[None, :],
        model.sensor.as_array(seed=scenario.seed)[None, :],
        model.sensor.as_array(seed=rear_sensor_seed(scenario.seed))[None, :],
        np.array([scenario.rear_sensor]),
        controller.as_array()[None],
        model.valves.as_array(),
        np.array(
            [
                [
                    scenario.lever_pressure_bar,
                    scenario.lever_rise_time_s,
                    scenario.stop_speed_mps,
                    0.0,
                ]
            ]
        ),
        np.array([int(scenario.max_duration_s / model.simulation.control_period_s)]),
        np.array([model.simulation.substeps_for(scenario)]),
        model.simulation.control_period_s,
        np.inf,
        np.inf,
        kpis,
        np.zeros((0, 0, 0)),
        False,
    )
    assert abs(kpis[0, 0] - result.kpis[0, 0]) < 1e-9 * result.kpis[0, 0]
    return float(kpis[0, 0])


def solve_ivp_episode(runner: BatchRunner, scenario, controller) -> float:
    """One episode with LSODA integrating :func:`bike_dynamics.state_derivative` per period."""
    model = runner.model
    period = model.simulation.control_period_s
    bike = model.bike.as_array(two_wheel=scenario.two_wheel)
    tyre = model.tyres[scenario.surface].as_array()
    road = model.road_profile(scenario)
    spacing = model.road_settings.spacing_m
    state = bd.initial_state(
        np.array([scenario.initial_speed_mps]), model.bike.vehicle.wheel_radius_m, road[:1]
    )
    sensor_state, valve_state = initial_sensor_state(1), initial_valve_state(1)
    control_state = initial_controller_state(1)
    front, rear = empty_samples(1), empty_samples(1)
    sensor_params = model.sensor.as_array(seed=scenario.seed)
    control_params = controller.as_array().reshape(1)[0]
    valve_params = model.valves.as_array()
    derivative = np.empty(bd.STATE_COUNT)
    for k in range(int(scenario.max_duration_s / period)):
        t = k * period
        row = state[0]
        measured, valid = sample_sensor(0, sensor_state, row[2], row[9], t, sensor_params)
        fill_sample(front[0], sensor_state[0], measured, valid, sensor_params)
        command = controller_step(0, control_state, t, front[0], rear[0], row[7], control_params)
        hold, release = update_valves(0, valve_state, command, t, valve_params)
        lever = lever_pressure_at(t, scenario.lever_pressure_bar, scenario.lever_rise_time_s)

        def rhs(_t, x, lever=lever, hold=hold, release=release):
            bd.state_derivative(
                x, lever, hold, release, tyre, road, spacing, bike, derivative, 0.0, tyre
            )
            return derivative.copy()

        previous = row.copy()
        solution = solve_ivp(rhs, (0.0, period), row, method='LSODA', rtol=1e-6, atol=1e-9)
        state[0] = solution.y[:, -1]
        state[0, bd.S_PRESSURE] = min(max(state[0, bd.S_PRESSURE], 0.0), lever)
        if state[0, bd.S_SPEED] <= scenario.stop_speed_mps:
            f = (previous[1] - scenario.stop_speed_mps) / (previous[1] - state[0, 1])
            return float(previous[0] + f * (state[0, 0] - previous[0]))
    return float(state[0, 0])


def full_ga(runner: BatchRunner, config) -> float:
    """Wall time of the GA of ``config`` for wet, snow and ice [s]."""
    started = time.perf_counter()
    for surface in ('wet', 'snow', 'ice'):
        base = load_controller_settings(surface=surface).controller_params('cbm')
        tune_surface(surface, config, runner, base, runner.model.simulation.default_scenario)
    return time.perf_counter() - started


def main() -> None:
    """Run every measurement and print it."""
    runner = BatchRunner()
    wet = runner.model.simulation.default_scenario.with_changes(surface='wet')
    candidates = population(runner, 'wet', 50)
    runner.run([wet], candidates)  # compile / load the cache
    generation_s = best_of(3, lambda: runner.run([wet], candidates))
    print(f'one generation (N=50, wet, 25->8 km/h): {generation_s:.3f} s  (target <= 0.3 s)')

    config = load_tuning_config()
    plain = dataclasses.replace(config, fitness=dataclasses.replace(config.fitness, robust='none'))
    full_s = full_ga(runner, plain)
    print(f'plain GA (--robust none), wet+snow+ice, 50 x 30: {full_s:.1f} s  (target <= 10 s)')
    robust_s = full_ga(runner, config)
    print(
        f'robust GA (--robust {config.fitness.robust}, {config.train.per_surface} training '
        f'scenarios per surface), wet+snow+ice, 50 x 30: {robust_s:.1f} s  (target <= 120 s)'
    )
    print('cost of one robust generation (N=50) against the number of scenarios S (wet):')
    for count in (5, 10, 20, 40):
        split = dataclasses.replace(config.train, per_surface=count)
        scenarios = sample_split(split, ['wet'], runner.model.simulation.default_scenario)['wet']
        base = load_controller_settings(surface='wet').controller_params('cbm')
        started = time.perf_counter()
        scorer = ScenarioScorer(
            runner, scenarios, dataclasses.replace(base, kind='none'), config.fitness
        )
        setup_s = time.perf_counter() - started
        elapsed = best_of(2, lambda sc=scorer: sc.scores(sc.run(candidates)))
        print(
            f'  S={count:>3}: {elapsed:.3f} s per generation ({elapsed / count:.3f} s per '
            f'scenario), once per tune: supply bounds and ABS off {setup_s:.2f} s'
        )

    single = candidates[:1]
    batch_per_episode = generation_s / 50
    # the ODE check integrates the thesis's single-wheel model, without a rear sensor stream
    ode_wet = wet.with_changes(model='single_wheel', rear_sensor=False)
    loop_s = best_of(1, lambda: python_loop(runner, ode_wet, single[0]))
    ivp_s = best_of(1, lambda: solve_ivp_episode(runner, ode_wet, single[0]))
    batch_d = runner.run([ode_wet], single).braking_distance_m[0]
    ivp_d = solve_ivp_episode(runner, ode_wet, single[0])
    print(
        f'per wet episode: batch {batch_per_episode * 1e3:.2f} ms, python loop of the same '
        f'cores {loop_s * 1e3:.0f} ms (x{loop_s / batch_per_episode:.0f}), solve_ivp LSODA '
        f'{ivp_s * 1e3:.0f} ms (x{ivp_s / batch_per_episode:.0f}); distance batch '
        f'{batch_d:.4f} m, solve_ivp {ivp_d:.4f} m'
    )

    print('cost against population size (wet):')
    for count in (10, 50, 200, 1000):
        controllers = population(runner, 'wet', count)
        elapsed = best_of(2, lambda c=controllers: runner.run([wet], c))
        print(
            f'  N={count:>5}: {elapsed:.3f} s, {elapsed / count * 1e3:.2f} ms/episode, '
            f'{count / elapsed:.0f} episodes/s'
        )
    print('cost against the plant step (wet, N=50):')
    for scale in (1, 2, 4):
        elapsed = best_of(2, lambda s=scale: runner.run([wet], candidates, substeps_scale=s))
        substeps = runner.model.simulation.substeps('wet') * scale
        print(
            f'  step {1e3 * runner.model.simulation.control_period_s / substeps:.4f} ms '
            f'({substeps} per period): {elapsed:.3f} s'
        )


if __name__ == '__main__':
    main()
