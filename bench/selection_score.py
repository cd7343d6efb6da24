"""The score the bike controller's hand-set settings are chosen by, on training or held-out roads.

Sessions 6-7 chose the shared settings of the bike pipeline (low-speed slip hold, safety net) by
this score, on the training roads only, and then reported the held-out roads beside it (README
"Running `cbm` on a bike"). The controller runs as a bike runs it: tone wheels, surface auto,
lift-off protection on, two-wheel model, 25 -> 8 km/h, 70 bar step, on dry, wet, snow and ice.
Per surface: the mean over the roads of epsilon (distance / supply bound) plus 0.5 x the mean
share of the stop time at deep slip (relaxed slip below -0.5 on dry and wet, below -0.9 on snow
and ice, counted at the sampled instants); the score is the sum over the four surfaces (smaller
is better; 4 would be the supply bound everywhere without deep slip).

    python bench/selection_score.py                          # training roads, the defaults
    python bench/selection_score.py --roads held-out --set slip_safety_net_recover_factor=0.8
    python bench/selection_score.py --substeps-factor 2      # half the plant step
    python bench/selection_score.py --sensor-seeds 3         # each road with 3 sensor seeds
    python bench/selection_score.py --front-only             # no rear sensor (single wheel)

``--front-only`` scores the bike without a rear wheel-speed sensor, as issue 9's front-only rows
do: the single-wheel model, because without the rear sensor there is no lift-off protection and
a two-wheel dry stop pitches over (its distance would be the pitch-over's, not a stop's).

Training roads: the flat road and classes A and B seeds 0-5; held out: classes A and B seeds
100-104 (those of ``bench/acceptance_bike.py``). A closed-loop stop on one road moves by 1-3 %
when the plant step or the sensor's edge noise changes (its switching instants move by whole
periods, README "How precise these rows are"); ``--sensor-seeds N`` runs every road with N
edge-noise seeds (the road's own, then ``seed + 100000 k``) and averages over all of them. Not a
test: it prints what it measures.
"""

from __future__ import annotations

import argparse

import numpy as np

from acceptance_bike import (
    add_model_arguments,
    held_out_roads,
    parse_overrides,
    road_scenarios,
)  # bench/, beside this script
from ebike_abs_controller.config import ConfigError
from ebike_abs_controller.controller import load_controller_settings
from ebike_abs_tuner.batch_runner import K_END_TIME_S, LOCK_SLIP, BatchRunner, PlantModel
from ebike_abs_tuner.supply_bound import supply_bound

SURFACES = ('dry', 'wet', 'snow', 'ice')
ROADS = {
    'train': (('flat', 0),) + tuple((c, seed) for c in 'AB' for seed in range(6)),
    'held-out': held_out_roads(list(range(100, 105))),
}
DEEP_SLIP = {'dry': -0.5, 'wet': -0.5, 'snow': LOCK_SLIP, 'ice': LOCK_SLIP}
DEEP_SLIP_WEIGHT = 0.5


SENSOR_SEED_STRIDE = 100000  # above every road seed the project draws (< 20000)


def surface_score(
    runner: BatchRunner,
    surface: str,
    roads,
    controller,
    sensor_seeds: int = 1,
    front_only: bool = False,
) -> dict[str, float]:
    """Epsilon and deep-slip shares of ``controller`` on ``roads`` of ``surface``.

    Each road runs with ``sensor_seeds`` edge-noise seeds: its own (as every other table), then
    ``seed + SENSOR_SEED_STRIDE k``. ``front_only``: no rear sensor, single-wheel model.
    """
    if front_only:
        on_roads = road_scenarios(runner, surface, roads, model='single_wheel', rear_sensor=False)
    else:
        on_roads = road_scenarios(runner, surface, roads, model='two_wheel')
    scenarios = [
        scenario.with_changes(sensor_seed=scenario.seed + SENSOR_SEED_STRIDE * k if k else -1)
        for scenario in on_roads
        for k in range(sensor_seeds)
    ]
    # the bound is the plant's alone (no sensor): once per road, beside each of its seeds
    bound_m = np.repeat(supply_bound(runner, on_roads).braking_distance_m, sensor_seeds)
    result = runner.run(scenarios, [controller], record=True)
    deep_s = result.sampled_time_below_slip_s(
        DEEP_SLIP[surface], runner.model.simulation.control_period_s
    )
    epsilon = result.braking_distance_m / bound_m
    deep_share = deep_s / result.kpis[:, K_END_TIME_S]
    return {
        'epsilon_mean': float(epsilon.mean()),
        'epsilon_worst': float(epsilon.max()),
        'deep_share_mean': float(deep_share.mean()),
        'deep_share_worst': float(deep_share.max()),
        'distance_mean_m': float(result.braking_distance_m.mean()),
        'score': float(epsilon.mean() + DEEP_SLIP_WEIGHT * deep_share.mean()),
    }


def main() -> int:
    """Print the per-surface rows and the score."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--roads', choices=tuple(ROADS), default='train')
    add_model_arguments(parser)
    parser.add_argument('--sensor-seeds', type=int, default=1, choices=range(1, 11), metavar='N')
    parser.add_argument(
        '--front-only', action='store_true', help='no rear sensor (single-wheel model)'
    )
    args = parser.parse_args()
    overrides = parse_overrides(parser, args.set)
    try:
        settings = load_controller_settings(**overrides)
        controller = settings.controller_params('cbm')
    except ConfigError as error:
        parser.exit(2, f'selection_score: {error}\n')
    runner = BatchRunner(PlantModel.load().with_substeps_factor(args.substeps_factor))
    roads = ROADS[args.roads]
    print(
        f'{args.roads} roads ({len(roads)} per surface, {args.sensor_seeds} sensor seeds each), '
        f'{"front-only, single-wheel" if args.front_only else "two-wheel, protection on"}, '
        f'substeps x {args.substeps_factor}, '
        f'overrides {overrides or "none"}'
    )
    print('| surface | eps mean | eps worst | deep share mean | deep share worst | mean [m] |')
    print('|:--|--:|--:|--:|--:|--:|')
    total = 0.0
    for surface in SURFACES:
        row = surface_score(runner, surface, roads, controller, args.sensor_seeds, args.front_only)
        total += row['score']
        print(
            f'| {surface} | {row["epsilon_mean"]:.4f} | {row["epsilon_worst"]:.4f} | '
            f'{row["deep_share_mean"]:.2%} | {row["deep_share_worst"]:.2%} | '
            f'{row["distance_mean_m"]:.3f} |'
        )
    print(f'score {total:.4f}')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
