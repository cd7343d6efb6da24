"""Supply bound: the shortest stop any valve controller could reach with the bike's hydraulics.

A valve controller can only shape the caliper pressure the hydraulic supply gives it: the
pressure never exceeds the rider's lever pressure and never rises faster than the supply rate
(110 bar/s, table 2.3, ``brake.pressure_rate_barps``). So at any time ``t`` its pressure lies in
``[0, P_sup(t)]``, where the *supply envelope* ``P_sup`` is the pressure with the hold valve open
from the start (the ABS-off caliper pressure: a ramp at the supply rate up to the lever
pressure). Within that envelope the best a controller could do is hold the front tyre at its
force peak (eq. 2.13, slip ``s*`` of :meth:`~ebike_abs_controller.tyre.TyreCoefficients.peak`) at
every instant. The supply bound is exactly that, given the plant's true state and perfect pressure
authority:

every control period ``T`` it takes the largest caliper pressure ``p`` in ``[0, P_sup]`` for which
the relaxed slip (eq. 2.10) at the end of the period stays at or above ``s*`` (not past the
peak), found by regula falsi on a copy of the plant state advanced with the plant's own
:func:`ebike_abs_plant.bike_dynamics.advance_episode`. Falling is immediate, and within the
period the pressure rises toward ``p`` at the supply rate (the plant's hydraulics, with ``p`` as
its lever input). When the full supply (the ABS-off input) keeps the slip at or above ``s*`` the
bound takes it, so where the hydraulics and not the tyre limit (dry, 70 bar, smooth roads) the
bound *is* the ABS-off stop.

Why the envelope and not "rising at most 110 bar/s from the bound's own last pressure": on rough
roads (ISO 8608 class C) the tyre unloads for a few milliseconds over a bump; holding the slip at
the peak then means dropping the pressure almost to zero, and rebuilding it at 110 bar/s costs
more than the bump. That stricter construction was beaten by up to 17 % there (ABS off on dry and
snow, the CBM on wet), so it bounds nothing; with the envelope the bound may re-apply at once
after such a drop.

Why also the full supply: peak holding is greedy, one period at a time. On a rough dry road a
wheel that slides deep into the flat part of the dry tyre curve while the tyre is unloaded has
its force at once when the tyre lands hard, while a wheel held at the peak slip has to be braked
down to it first; there the plain full supply (ABS off) stops up to 1.2 % shorter. The bound of a
scenario is therefore the shorter stop of the two policies (``full_supply_binds`` says which).
No controller of the test matrix (ABS off, bang-bang, oracle, shipped, thesis and random CBM
gains, on dry to ice, flat to class C roads, 45-100 bar, 25-40 km/h) beats it
(``test/test_supply_bound.py``).

Pitch-safe variant (the default in the two-wheel model, issue 11): there a stop that
decelerates beyond the tip-over limit ``g (1 - lambda) L / h`` (7.35 m/s^2, table 2.3) lifts
the rear wheel and can throw the rider over the bar, so the bound also keeps the deceleration at
the end of every period at or below that limit (the rear wheel on the ground): the reference for
dry and wet, where the pitch, not the tyre, limits. A policy run that lifts the rear or pitches
over does not count.

It is a reference, not a controller: it reads the true slip and bypasses the valves' switching
limits and delays. The slip-through-valves ``oracle`` controller (:mod:`ebike_abs_controller.
baselines`) is a second, different reference: the same peak-slip target reached through the real
valves, which is why it can lock and be beaten.

Episodes end as the batch runner's do (:mod:`ebike_abs_tuner.batch_runner`): at the stop speed
(the crossing interpolated between two periods), at the end of a window or at the maximum
duration. Per-episode inputs and results are structured arrays (:data:`BOUND_EPISODE_DTYPE`,
:data:`BOUND_RESULT_DTYPE`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ebike_abs_controller.controller import ControllerParams
from ebike_abs_controller.jit import njit, njit_parallel, prange
from ebike_abs_controller.tyre import TyreCoefficients
from ebike_abs_plant import bike_dynamics as bd
from ebike_abs_plant.road_surface import segment_index
from ebike_abs_plant.scenario import Scenario, lever_pressure_at
from ebike_abs_tuner.batch_runner import BatchRunner, stop_crossing

PRESSURE_TOLERANCE_BAR = 1e-5  # the peak-holding pressure is found to within this,
SLIP_TOLERANCE = 1e-7  # or until its end-of-period slip is this close above the peak slip
MAX_ROOT_STEPS = 60  # regula falsi steps at most (a handful are needed)
PITCH_MARGIN_WEIGHT = 0.01  # slip units per m/s^2 of deceleration margin (pitch-safe bound)

BOUND_EPISODE_DTYPE = np.dtype(
    [
        ('lever_pressure_bar', np.float64),  # rider's lever pressure (ramp target)
        ('lever_rise_time_s', np.float64),  # lever ramp duration (0: step)
        ('rear_lever_pressure_bar', np.float64),  # rider's rear lever (two-wheel; 0: none)
        ('rear_lever_rise_time_s', np.float64),  # its ramp duration
        ('stop_speed_mps', np.float64),  # episode ends below this speed
        ('pressure_rate_barps', np.float64),  # supply rate: fastest pressure rise
        ('max_steps', np.int64),  # control periods at most (duration or window)
        ('substeps', np.int64),  # plant integration steps per period
        ('peak_holding', np.bool_),  # policy: hold the peak slip (else: the full supply)
        ('pitch_limit_mps2', np.float64),  # pitch-safe: deceleration limit (else inf)
    ]
)

BOUND_RESULT_DTYPE = np.dtype(
    [
        ('braking_distance_m', np.float64),  # to the stop speed (or in the window / duration)
        ('stop_time_s', np.float64),  # NaN when the stop speed was not reached
        ('stopped', np.bool_),
        ('pitch_over', np.bool_),  # the bike pitched over (not pitch-safe, two-wheel model)
        ('rear_lift_time_s', np.float64),  # time with the rear wheel off the ground
        ('peak_fx_n', np.float64),  # largest |F_x|
        ('mean_decel_mps2', np.float64),  # (v0 - v_end) / t_end
        ('min_slip', np.float64),  # most negative relaxed slip
        ('tyre_limited_time_s', np.float64),  # time the tyre (not the supply) set the pressure
        ('end_time_s', np.float64),
        ('end_speed_mps', np.float64),
        ('peak_hold_distance_m', np.float64),  # the distance of each policy
        ('full_supply_distance_m', np.float64),  # (the ABS-off stop)
        ('full_supply_binds', np.bool_),  # the full supply gave the shorter stop
    ]
)


@dataclass(frozen=True)
class SupplyBoundResult:
    """Supply-bound stops of N scenarios: :data:`BOUND_RESULT_DTYPE` records and traces."""

    episodes: np.ndarray  # (N,) BOUND_RESULT_DTYPE
    traces: np.ndarray | None  # (N, T, 4): time_s, speed_mps, pressure_bar, relaxed_slip
    scenarios: tuple[Scenario, ...]

    @property
    def braking_distance_m(self) -> np.ndarray:
        """Distance of each scenario's bound stop, (N,)."""
        return self.episodes['braking_distance_m']

    def episode(self, i: int) -> dict[str, float | bool | None]:
        """Result ``i`` as a JSON-ready dict with units in the keys."""
        record = self.episodes[i]
        values: dict[str, float | bool | None] = {
            name: float(record[name])
            for name in BOUND_RESULT_DTYPE.names
            if name not in ('stopped', 'full_supply_binds', 'pitch_over')
        }
        values['stopped'] = bool(record['stopped'])
        values['full_supply_binds'] = bool(record['full_supply_binds'])
        values['pitch_over'] = bool(record['pitch_over'])
        if not values['stopped']:
            values['stop_time_s'] = None
        return values


def supply_bound(
    runner: BatchRunner,
    scenarios: Sequence[Scenario],
    *,
    window_s: float = 0.0,
    record: bool = False,
    pitch_safe: bool | None = None,
) -> SupplyBoundResult:
    """Supply-bound stop of each scenario on ``runner``'s plant model (see the module docstring).

    Both policies, peak holding and the full supply, run as one batch of 2N episodes; each
    scenario's bound is the shorter of its two.

    Parameters
    ----------
    runner : the batch runner whose plant model (bike, tyres, roads, integration steps) is used
    scenarios : N scenarios
    window_s : > 0: distance covered within this time instead of to the stop speed
    record : keep per-period traces of time, speed, caliper pressure and relaxed slip
    pitch_safe : keep the deceleration at or below the tip-over limit (the rear wheel on the
        ground); default: in the two-wheel model, where a stop beyond it pitches the rider over
    """
    scenarios = tuple(scenarios)
    if not scenarios:
        raise ValueError('need at least one scenario')
    if window_s < 0.0 or not math.isfinite(window_s):
        raise ValueError(f'window_s must be a finite number >= 0, got {window_s!r}')
    model = runner.model
    period = model.simulation.control_period_s
    count = len(scenarios)
    inputs = runner.plant_inputs(scenarios + scenarios)
    episodes = np.zeros(2 * count, dtype=BOUND_EPISODE_DTYPE)
    for i, scenario in enumerate(scenarios + scenarios):
        row = episodes[i]
        row['lever_pressure_bar'] = scenario.lever_pressure_bar
        row['lever_rise_time_s'] = scenario.lever_rise_time_s
        row['rear_lever_pressure_bar'] = scenario.rear_lever_pressure_bar
        row['rear_lever_rise_time_s'] = scenario.rear_lever_rise_time_s
        row['stop_speed_mps'] = scenario.stop_speed_mps
        row['pressure_rate_barps'] = model.bike.brake.pressure_rate_barps
        duration = min(scenario.max_duration_s, window_s or math.inf)
        row['max_steps'] = int(math.ceil(duration / period - 1e-9))
        row['peak_holding'] = i < count
        safe = scenario.two_wheel if pitch_safe is None else pitch_safe
        row['pitch_limit_mps2'] = model.bike.pitch_limit_mps2 if safe else math.inf
    episodes['substeps'] = inputs.substeps
    steps = int(episodes['max_steps'].max())
    traces = np.full((2 * count, steps, 4), np.nan) if record else np.zeros((0, 0, 4))
    runs = np.zeros(2 * count, dtype=BOUND_RESULT_DTYPE)
    plant = (
        inputs.surfaces,
        inputs.roads,
        model.road_settings.spacing_m,
        inputs.bike_params,
        peak_slip_table(inputs.surfaces),
    )
    scratch = (np.empty_like(inputs.state), np.empty_like(inputs.outputs))
    _bound_batch(inputs.state, inputs.outputs, scratch, plant, episodes, period, runs, traces)
    peak_hold, full_supply = runs[:count], runs[count:]
    # a policy that pitches over (or, pitch-safe, lifts the rear) does not count
    full_valid = ~full_supply['pitch_over'] & ~(
        (episodes['pitch_limit_mps2'][count:] < math.inf) & (full_supply['rear_lift_time_s'] > 0)
    )
    full_binds = full_valid & (full_supply['braking_distance_m'] < peak_hold['braking_distance_m'])
    results = np.where(full_binds, full_supply, peak_hold)
    results['peak_hold_distance_m'] = peak_hold['braking_distance_m']
    results['full_supply_distance_m'] = full_supply['braking_distance_m']
    results['full_supply_binds'] = full_binds
    chosen = np.arange(count) + np.where(full_binds, count, 0)
    return SupplyBoundResult(results, traces[chosen] if record else None, scenarios)


@njit_parallel
def _bound_batch(state, outputs, scratch, plant, episodes, period, results, traces):
    for i in prange(state.shape[0]):
        _bound_episode(i, state, outputs, scratch, plant, episodes[i], period, results[i], traces)


@njit
def _trial_margin(i, state, scratch, plant, start_bar, target_bar, rear_bar, episode, period):
    """Feasibility margin (>= 0: feasible) of a period simulated on the trial copy of ``state[i]``.

    The caliper starts at ``start_bar`` and the plant's hydraulics raise it toward ``target_bar``
    at the supply rate (hold valve open, ``target_bar`` as the lever input; the rear lever at
    ``rear_bar``, the rider's, which no valve controller changes). The margin is the
    relaxed slip's distance above the peak slip of the surface under the front contact at the
    period's end and, pitch-safe, :data:`PITCH_MARGIN_WEIGHT` times the deceleration's distance
    below the tip-over limit, whichever is smaller. ``scratch`` is ``(trial state, trial
    outputs)``, ``plant`` ``(surfaces, roads, road spacing, bike parameters, peak slips)``.
    """
    trial, trial_outputs = scratch
    surfaces, roads, spacing, bike, peak_slips = plant
    trial[i, :] = state[i, :]
    trial[i, bd.S_PRESSURE] = start_bar
    bd.advance_episode(
        i,
        trial,
        trial_outputs,
        target_bar,
        True,
        False,
        surfaces,
        roads,
        spacing,
        bike[i],
        period,
        episode.substeps,
        rear_bar,
    )
    peak_slip = peak_slips[i, segment_index(surfaces[i], trial[i, bd.S_POSITION])]
    margin = trial[i, bd.S_RELAXED_SLIP] - peak_slip
    if episode.pitch_limit_mps2 < math.inf:
        deceleration = -trial_outputs[i, bd.O_ACCELERATION]
        margin = min(margin, PITCH_MARGIN_WEIGHT * (episode.pitch_limit_mps2 - deceleration))
        if bd.rear_lifted(trial[i]):
            margin = min(margin, -PITCH_MARGIN_WEIGHT * period)
    return margin


@njit
def _best_pressure(
    i, state, scratch, plant, supply_bar, high, high_margin, rear_bar, episode, period
):
    """Largest pressure in ``[0, high]`` with a margin >= 0 (:func:`_trial_margin`).

    ``high`` (the supply envelope at the period's end) has the margin ``high_margin`` < 0. A
    trial at ``p`` starts at ``min(p, supply_bar)`` (the envelope at the period's start) and
    rises toward ``p``. The root of the margin (it falls with the pressure) is bracketed from the
    current pressure downward (it moves little from one period to the next) and found by the
    Illinois variant of regula falsi to :data:`PRESSURE_TOLERANCE_BAR` or :data:`SLIP_TOLERANCE`,
    always from the feasible side.
    """
    step = episode.pressure_rate_barps * period
    low = state[i, bd.S_PRESSURE]
    while True:
        low = min(max(low, 0.0), high)
        low_margin = _trial_margin(
            i, state, scratch, plant, min(low, supply_bar), low, rear_bar, episode, period
        )
        if low_margin >= 0.0:
            break
        high, high_margin = low, low_margin
        if low <= 0.0:
            return 0.0  # even an empty caliper cannot keep the slip at the peak this period
        low -= step
        step *= 2.0
    side = 0
    for _ in range(MAX_ROOT_STEPS):
        if high - low <= PRESSURE_TOLERANCE_BAR or low_margin <= SLIP_TOLERANCE:
            break
        middle = (low * high_margin - high * low_margin) / (high_margin - low_margin)
        middle = min(max(middle, low + 0.01 * (high - low)), high - 0.01 * (high - low))
        margin = _trial_margin(
            i, state, scratch, plant, min(middle, supply_bar), middle, rear_bar, episode, period
        )
        if margin >= 0.0:
            low, low_margin = middle, margin
            if side == 1:
                high_margin *= 0.5
            side = 1
        else:
            high, high_margin = middle, margin
            if side == -1:
                low_margin *= 0.5
            side = -1
    return low


@njit
def _bound_episode(i, state, outputs, scratch, plant, episode, period, result, traces):
    """One bound episode (policy ``episode.peak_holding``); traces kept if ``traces`` has rows."""
    trial, trial_outputs = scratch
    bike = plant[3]
    record = traces.shape[0] > 0
    row = state[i]
    initial_speed = row[bd.S_SPEED]
    stop_speed = episode.stop_speed_mps
    supply = row[bd.S_PRESSURE]  # the supply envelope: the ABS-off caliper pressure
    min_slip = row[bd.S_RELAXED_SLIP]
    peak_fx = 0.0
    tyre_limited = 0.0
    lifted = 0.0
    distance = 0.0
    end_time = 0.0
    stopped = False
    pitch_over = False
    for k in range(episode.max_steps):
        time_s = k * period
        lever = lever_pressure_at(time_s, episode.lever_pressure_bar, episode.lever_rise_time_s)
        rear_lever = lever_pressure_at(
            time_s, episode.rear_lever_pressure_bar, episode.rear_lever_rise_time_s
        )
        if record:
            trace = traces[i, k]
            trace[0] = time_s
            trace[1] = row[bd.S_SPEED]
            trace[2] = row[bd.S_PRESSURE]
            trace[3] = row[bd.S_RELAXED_SLIP]
        margin = _trial_margin(i, state, scratch, plant, supply, lever, rear_lever, episode, period)
        next_supply = trial[i, bd.S_PRESSURE]
        if episode.peak_holding and margin < 0.0:
            # the tyre (or the pitch limit) limits: the largest pressure that keeps within it
            pressure = _best_pressure(
                i, state, scratch, plant, supply, next_supply, margin, rear_lever, episode, period
            )
            _trial_margin(
                i,
                state,
                scratch,
                plant,
                min(pressure, supply),
                pressure,
                rear_lever,
                episode,
                period,
            )
            tyre_limited += period
        supply = next_supply
        previous_position = row[bd.S_POSITION]
        previous_speed = row[bd.S_SPEED]
        state[i, :] = trial[i, :]
        outputs[i, :] = trial_outputs[i, :]
        end_time = (k + 1) * period
        min_slip = min(min_slip, row[bd.S_RELAXED_SLIP])
        peak_fx = max(peak_fx, abs(outputs[i, bd.O_FX]))
        if bd.rear_lifted(row):
            lifted += period
        if bd.pitched_over(row, bike[i]):
            pitch_over = True
            distance = row[bd.S_POSITION]
            break
        speed = row[bd.S_SPEED]
        if speed <= stop_speed:
            distance, end_time = stop_crossing(
                previous_position,
                row[bd.S_POSITION],
                previous_speed,
                speed,
                stop_speed,
                time_s,
                period,
            )
            stopped = True
            break
        distance = row[bd.S_POSITION]
    end_speed = stop_speed if stopped else row[bd.S_SPEED]
    result.braking_distance_m = distance
    result.stop_time_s = end_time if stopped else np.nan
    result.stopped = stopped
    result.pitch_over = pitch_over
    result.peak_fx_n = peak_fx
    result.mean_decel_mps2 = (initial_speed - end_speed) / end_time if end_time > 0 else 0.0
    result.min_slip = min_slip
    result.tyre_limited_time_s = tyre_limited
    result.rear_lift_time_s = lifted
    result.end_time_s = end_time
    result.end_speed_mps = end_speed


def peak_slip_table(surfaces: np.ndarray) -> np.ndarray:
    """(N, S) slip of the force peak of each surface segment (``road_surface`` segments)."""
    peaks: dict[tuple[float, ...], float] = {}
    table = np.empty(surfaces.shape)
    for index in np.ndindex(surfaces.shape):
        key = tuple(float(c) for c in surfaces[index]['tyre'])
        if key not in peaks:
            peaks[key] = TyreCoefficients(*key).peak()[0]
        table[index] = peaks[key]
    return table


def references(
    runner: BatchRunner,
    scenario: Scenario,
    abs_off: ControllerParams,
    distance_m: float,
    *,
    window_s: float = 0.0,
) -> dict[str, float | bool]:
    """The yardsticks of one stop of ``distance_m`` on ``scenario``, for reports.

    ``supply_bound_m`` (:func:`supply_bound`), ``epsilon`` = distance / supply bound (>= 1),
    ``abs_off_distance_m`` (``abs_off``: the scenario's controller with kind ``none``) and
    ``distance_to_abs_off`` = distance / ABS off (< 1: shorter than without ABS).
    """
    bound = supply_bound(runner, [scenario], window_s=window_s).episode(0)
    off = runner.run([scenario], [abs_off], window_s=window_s).episode(0)
    return {
        'supply_bound_m': bound['braking_distance_m'],
        'epsilon': distance_m / bound['braking_distance_m'],
        'supply_bound_full_supply_binds': bound['full_supply_binds'],
        'abs_off_distance_m': off['braking_distance_m'],
        'distance_to_abs_off': distance_m / off['braking_distance_m'],
    }


def with_supply_bounds(
    kpis: Sequence[dict[str, object]], scenarios: Sequence[Scenario | None]
) -> None:
    """Add ``supply_bound_m`` and ``epsilon`` (distance / bound) to each run's ``kpis``.

    One batch of :func:`supply_bound` on the default plant model, one episode per distinct
    scenario (runs of one scenario with other controllers share it); a run without a scenario (a
    bike's log) gets None for both, as does a run that did not reach its stop speed.
    """
    distinct = list(dict.fromkeys(scenario for scenario in scenarios if scenario is not None))
    bounds = {}
    if distinct:
        result = supply_bound(BatchRunner(), distinct)
        bounds = dict(zip(distinct, result.braking_distance_m, strict=True))
    for scenario, run in zip(scenarios, kpis, strict=True):
        bound = bounds.get(scenario)
        distance = run.get('braking_distance_m')
        run['supply_bound_m'] = None if bound is None else float(bound)
        run['epsilon'] = None if bound is None or distance is None else float(distance / bound)
