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
import yaml

from ebike_abs_controller.config import ConfigError
from ebike_abs_controller.controller import load_controller_settings
from ebike_abs_tuner.batch_runner import K_END_TIME_S, LOCK_SLIP, BatchRunner, PlantModel
from ebike_abs_tuner.supply_bound import supply_bound

SURFACES = ('dry', 'wet', 'snow', 'ice')
ROADS = {
    'train': (('flat', 0),) + tuple((c, seed) for c in 'AB' for seed in range(6)),
    'held-out': tuple((c, seed) for c in 'AB' for seed in range(100, 105)),
}
DEEP_SLIP = {'dry': -0.5, 'wet': -0.5, 'snow': LOCK_SLIP, 'ice': LOCK_SLIP}
DEEP_SLIP_WEIGHT = 0.5


SENSOR_SEED_STRIDE = 100000  # above every road seed the project draws (< 20000)


def surface_score(
    runner: BatchRunner, surface: str, roads, controller, sensor_seeds: int = 1
) -> dict[str, float]:
    """Epsilon and deep-slip shares of ``controller`` on ``roads`` of ``surface``.

    Each road runs with ``sensor_seeds`` edge-noise seeds: its own (as every other table), then
    ``seed + SENSOR_SEED_STRIDE k``.
    """
    base = runner.model.simulation.default_scenario
    scenarios = [
        base.with_changes(
            surface=surface,
            road_class=road,
            seed=seed,
            model='two_wheel',
            sensor_seed=seed + SENSOR_SEED_STRIDE * k if k else -1,
        )
        for road, seed in roads
        for k in range(sensor_seeds)
    ]
    bound_m = supply_bound(runner, scenarios).braking_distance_m
    result = runner.run(scenarios, [controller], record=True)
    period_s = runner.model.simulation.control_period_s
    deep_s = np.array(
        [
            np.count_nonzero(result.trace(i)['relaxed_slip'] < DEEP_SLIP[surface]) * period_s
            for i in range(len(scenarios))
        ]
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


def parse_overrides(items: list[str]) -> dict[str, object]:
    """``NAME=VALUE`` strings as controller-setting overrides (VALUE read as YAML)."""
    overrides = {}
    for item in items:
        name, sep, value = item.partition('=')
        if not sep or not name:
            raise ConfigError(f'--set {item!r}: expected NAME=VALUE')
        overrides[name] = yaml.safe_load(value)
    return overrides


def main() -> int:
    """Print the per-surface rows and the score."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--roads', choices=tuple(ROADS), default='train')
    parser.add_argument(
        '--set',
        action='append',
        default=[],
        metavar='NAME=VALUE',
        help='override a controller setting of config/cbm.params.yaml (repeatable)',
    )
    parser.add_argument('--substeps-factor', type=int, default=1, choices=(1, 2, 4))
    parser.add_argument('--sensor-seeds', type=int, default=1, choices=range(1, 11), metavar='N')
    args = parser.parse_args()
    try:
        settings = load_controller_settings(**parse_overrides(args.set))
        controller = settings.controller_params('cbm')
    except ConfigError as error:
        parser.exit(2, f'selection_score: {error}\n')
    runner = BatchRunner(PlantModel.load().with_substeps_factor(args.substeps_factor))
    roads = ROADS[args.roads]
    print(
        f'{args.roads} roads ({len(roads)} per surface, {args.sensor_seeds} sensor seeds each), '
        f'two-wheel, protection on, substeps x {args.substeps_factor}, '
        f'overrides {parse_overrides(args.set) or "none"}'
    )
    print('| surface | eps mean | eps worst | deep share mean | deep share worst | mean [m] |')
    print('|:--|--:|--:|--:|--:|--:|')
    total = 0.0
    for surface in SURFACES:
        row = surface_score(runner, surface, roads, controller, args.sensor_seeds)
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
