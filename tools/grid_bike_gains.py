"""Coarse grid search of the bike controller's gain-table entries (hand-tuning aid).

For each surface, the bike controller (mode bike, tone wheels, rear reference, that surface fixed)
runs on the training roads for every (k1 = k3, release delay) of a grid; the score is the mean
braking distance 25 -> 8 km/h plus 20 m per second of slip below -0.5 (-0.9 on ice). Prints the
best entries as gain-table YAML. Training roads: flat and ISO 8608 class A seeds 0-2 (the
acceptance table holds out seeds 100-109 of classes A and B).

    python tools/grid_bike_gains.py --surfaces wet,snow,ice
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools

import numpy as np

from ebike_abs_controller.controller import load_controller_settings
from ebike_abs_tuner.batch_runner import BatchRunner

TRAIN_ROADS = (('flat', 0), ('A', 0), ('A', 1), ('A', 2))


def main() -> None:
    """Run the grid for each surface and print the five best entries."""
    parser = argparse.ArgumentParser()
    parser.add_argument('--surfaces', default='dry,wet,snow,ice')
    parser.add_argument('--k1', default='6,9,12,16,20,25,32,40,50,64')
    parser.add_argument('--delay', default='0.01,0.02,0.03,0.045,0.06,0.08,0.1,0.12,0.15')
    args = parser.parse_args()
    runner = BatchRunner()
    base = runner.model.simulation.default_scenario
    k1s = [float(v) for v in args.k1.split(',')]
    delays = [float(v) for v in args.delay.split(',')]
    for surface in args.surfaces.split(','):
        scenarios = [
            base.with_changes(surface=surface, road_class=r, seed=s) for r, s in TRAIN_ROADS
        ]
        params = load_controller_settings(surface=surface).controller_params('cbm')
        grid = list(itertools.product(k1s, delays))
        controllers = [
            dataclasses.replace(
                params,
                cbm=dataclasses.replace(params.cbm, k1_mps2=k1, k3_mps2=k1, release_delay_s=d),
            )
            for k1, d in grid
        ]
        pairs_s = [s for s in scenarios for _ in controllers]
        pairs_c = [c for _ in scenarios for c in controllers]
        result = runner.run(pairs_s, pairs_c)
        distance = result.braking_distance_m.reshape(len(scenarios), len(grid))
        near = result.kpis[:, 8].reshape(len(scenarios), len(grid))
        score = distance.mean(axis=0) + 20.0 * near.mean(axis=0)
        off = runner.run(
            scenarios, [load_controller_settings(surface=surface).controller_params('none')]
        )
        order = np.argsort(score)
        print(f'{surface}: ABS off mean {off.braking_distance_m.mean():.3f} m')
        for k in order[:5]:
            k1, d = grid[k]
            print(
                f'  k1 {k1:6.2f} delay {d:.3f}  score {score[k]:.3f}'
                f'  mean {distance[:, k].mean():.3f}'
                f'  worst {distance[:, k].max():.3f}  near-lock {near[:, k].mean():.3f} s'
            )


if __name__ == '__main__':
    main()
