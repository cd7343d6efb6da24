"""Issue 9's acceptance table for the bike controller, on training and held-out roads.

Tone-wheel sensors on both wheels, the surface not given (``surface: auto``), 25 -> 8 km/h,
70 bar step. Training roads: the flat road and ISO 8608 class A seeds 0-2 (what the defaults were
hand-tuned on, ``tools/grid_bike_gains.py``); held-out roads: classes A and B, seeds 100-104
(``--held-out-seeds`` to change). Each row prints the bike controller against ABS off on the same
roads: mean and worst distance, the worst ratio to ABS off, the mean supply bound (issue 10: the
shortest stop the hydraulics allow), and the largest share of the stop time spent at slip < -0.5
and < -0.9, with the issue's target and whether it is met.

Issue 9's targets are for the single-wheel model (no pitch; ``--model two_wheel`` to change), so
this table runs with ``lift_off_protection: false`` (issue 11: its pitch-safe bound replaces the
wet target when the protection is on); ``--lift-off-protection`` runs it with the protection
instead. A second table (issue 11) runs dry and wet on the two-wheel model, flat road, 25 km/h 70
bar and 45 km/h 100 bar, with the protection on (``--set`` applies: e.g. tuned lift-off thresholds)
and off and ABS off: distance against the pitch-safe supply bound, pitch-over, largest rear lift
(``--rows lift-off``: this table alone). ``--substeps-factor 2`` runs everything with half the
plant step of ``config/simulation.yaml``: how much of a row is the integration step.

    python bench/acceptance_bike.py                # about 40 s on 2 idle cores
"""

from __future__ import annotations

import argparse

import yaml

from ebike_abs_controller.config import ConfigError
from ebike_abs_controller.controller import load_controller_settings
from ebike_abs_tuner.batch_runner import (
    K_DISTANCE_M,
    K_END_TIME_S,
    K_MAX_REAR_LIFT_M,
    K_NEAR_LOCK_TIME_S,
    K_PITCH_OVER,
    LOCK_SLIP,
    BatchRunner,
    PlantModel,
)
from ebike_abs_tuner.supply_bound import supply_bound

TRAIN_ROADS = (('flat', 0), ('A', 0), ('A', 1), ('A', 2))
LIFT_OFF_ROWS = 'lift-off'  # --rows lift-off: only issue 11's table


def held_out_roads(seeds: list[int]) -> tuple[tuple[str, int], ...]:
    """Classes A and B on ``seeds``."""
    return tuple((road, seed) for road in ('A', 'B') for seed in seeds)


# (row name, surface, mu jumps, rear sensor, target text, check(bike, off) -> bool)
def _rows():
    def within(limit_m=None, near=None, locked=None, ratio=1.0):
        def check(result, flat_distance):
            ok = result['worst_ratio'] <= ratio + 1e-9
            if limit_m is not None and flat_distance is not None:
                ok = ok and flat_distance <= limit_m
            if near is not None:
                ok = ok and result['near_share'] <= near
            if locked is not None:
                ok = ok and result['locked_share'] <= locked
            return ok

        return check

    rows = [
        ('wet', 'wet', (), True, '<= 4.20 m flat, <= off, t(<-0.5) <= 5 %', within(4.20, 0.05)),
        ('snow', 'snow', (), True, '<= 15.7 m flat, <= off, t(<-0.5) <= 10 %', within(15.7, 0.10)),
        ('ice', 'ice', (), True, '<= off, t(<-0.9) <= 5 %', within(locked=0.05)),
        ('dry', 'dry', (), True, 'within 1 % of off', within(ratio=1.01)),
    ]
    for first, second in (('wet', 'ice'), ('ice', 'wet')):
        for at_m in (1.0, 2.0, 4.0):
            rows.append(
                (
                    f'{first}->{second} at {at_m:g} m',
                    first,
                    ((at_m, second),),
                    True,
                    '<= off, t(<-0.9) <= 5 %',
                    within(locked=0.05),
                )
            )
    for surface in ('wet', 'snow', 'ice', 'dry'):
        rows.append(
            (
                f'{surface} front-only',
                surface,
                (),
                False,
                '<= 1.01 x off, t(<-0.9) <= 20 %',
                within(locked=0.20, ratio=1.01),
            )
        )
    return rows


def road_scenarios(runner: BatchRunner, surface: str, roads, **changes) -> list:
    """The default scenario on ``surface`` and each (class, seed) of ``roads``, with ``changes``."""
    base = runner.model.simulation.default_scenario
    return [
        base.with_changes(surface=surface, road_class=road, seed=seed, **changes)
        for road, seed in roads
    ]


def evaluate(runner, roads, surface, jumps, rear, bike, off, model):
    """Distances and lock shares of the bike controller and ABS off on ``roads``."""
    scenarios = road_scenarios(
        runner, surface, roads, mu_jumps=jumps, rear_sensor=rear, model=model
    )
    on = runner.run(scenarios, [bike], record=True)
    ref = runner.run(scenarios, [off])
    bound = supply_bound(runner, scenarios)
    locked = on.sampled_time_below_slip_s(LOCK_SLIP, runner.model.simulation.control_period_s)
    stop_time = on.kpis[:, K_END_TIME_S]
    ratio = on.braking_distance_m / ref.braking_distance_m
    flat = [i for i, (road, _) in enumerate(roads) if road == 'flat']
    return {
        'mean_m': float(on.braking_distance_m.mean()),
        'worst_m': float(on.braking_distance_m.max()),
        'off_mean_m': float(ref.braking_distance_m.mean()),
        'bound_mean_m': float(bound.braking_distance_m.mean()),
        'worst_ratio': float(ratio.max()),
        'near_share': float((on.kpis[:, K_NEAR_LOCK_TIME_S] / stop_time).max()),
        'locked_share': float((locked / stop_time).max()),
        'flat_m': float(on.braking_distance_m[flat[0]]) if flat else None,
    }


def add_model_arguments(parser: argparse.ArgumentParser) -> None:
    """``--set NAME=VALUE`` (controller settings) and ``--substeps-factor`` (the plant step)."""
    parser.add_argument(
        '--set',
        action='append',
        default=[],
        metavar='NAME=VALUE',
        help='override a controller setting of config/cbm.params.yaml (repeatable)',
    )
    parser.add_argument(
        '--substeps-factor',
        type=int,
        default=1,
        choices=(1, 2, 4),
        help="plant integration substeps x this factor on every surface (the step's share)",
    )


def parse_overrides(parser: argparse.ArgumentParser, items: list[str]) -> dict[str, object]:
    """``NAME=VALUE`` strings as controller-setting overrides (VALUE read as YAML)."""
    overrides = {}
    for item in items:
        name, sep, value = item.partition('=')
        if not sep or not name:
            parser.error(f'--set {item!r}: expected NAME=VALUE')
        overrides[name] = yaml.safe_load(value)
    return overrides


def main() -> None:
    """Print the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--held-out-seeds', default='100,101,102,103,104')
    parser.add_argument('--lift-off-protection', action='store_true')
    parser.add_argument('--model', default='single_wheel', choices=('single_wheel', 'two_wheel'))
    parser.add_argument(
        '--rows',
        default='',
        help=f"comma-separated row-name prefixes to run ({LIFT_OFF_ROWS}: issue 11's table)",
    )
    parser.add_argument('--gain-table', default='', help='gain table file (default: installed)')
    add_model_arguments(parser)
    args = parser.parse_args()
    overrides = parse_overrides(parser, args.set)
    if args.gain_table:
        overrides['gain_table_file'] = args.gain_table
    try:
        [int(seed) for seed in args.held_out_seeds.split(',')]
    except ValueError:
        parser.error(f'--held-out-seeds {args.held_out_seeds!r}: expected whole numbers, e.g. 1,2')
    try:
        load_controller_settings(**overrides).controller_params('cbm')  # a bad --set or table
    except ConfigError as error:
        parser.exit(2, f'acceptance_bike: {error}\n')
    runner = BatchRunner(PlantModel.load().with_substeps_factor(args.substeps_factor))
    wanted = [prefix for prefix in args.rows.split(',') if prefix]
    if not wanted or any(prefix != LIFT_OFF_ROWS for prefix in wanted):
        issue9_table(runner, args, overrides, wanted)
    if not wanted or LIFT_OFF_ROWS in wanted:
        lift_off_table(runner, overrides)


def issue9_table(
    runner: BatchRunner, args: argparse.Namespace, overrides: dict, wanted: list[str]
) -> None:
    """Issue 9's rows (those starting with a prefix of ``wanted``; all when it is empty)."""
    held_out = held_out_roads([int(s) for s in args.held_out_seeds.split(',')])
    settings = load_controller_settings(lift_off_protection=args.lift_off_protection, **overrides)
    bike = settings.controller_params('cbm')
    off = settings.controller_params('none')
    print(
        f'bike controller, tone wheels, surface auto, {args.model}, lift_off_protection '
        f'{args.lift_off_protection}; train: {len(TRAIN_ROADS)} roads, held out: '
        f'{len(held_out)} roads (A, B seeds {args.held_out_seeds})'
    )
    header = (
        f'| {"scenario":<22} | {"target":<40} | {"flat [m]":>8} | {"train mean/worst [m]":>20} | '
        f'{"off":>7} | {"bound":>7} | {"x off":>5} | {"<-0.5":>5} | {"<-0.9":>5} | ok | '
        f'{"held-out mean/worst [m]":>23} | {"off":>7} | {"bound":>7} | {"x off":>5} | '
        f'{"<-0.5":>5} | {"<-0.9":>5} | ok |'
    )
    print(header)
    print('|' + '|'.join('-' * (len(part)) for part in header.split('|')[1:-1]) + '|')
    for name, surface, jumps, rear, target, check in _rows():
        if wanted and not any(name.startswith(prefix) for prefix in wanted):
            continue
        cells = []
        for roads in (TRAIN_ROADS, held_out):
            r = evaluate(runner, roads, surface, jumps, rear, bike, off, args.model)
            flat = r['flat_m'] if roads is TRAIN_ROADS else None
            ok = check(r, flat)
            cells.append(
                (f'{flat:8.3f} | ' if roads is TRAIN_ROADS else '')
                + f'{r["mean_m"]:9.3f}/{r["worst_m"]:9.3f} | {r["off_mean_m"]:7.3f} | '
                f'{r["bound_mean_m"]:7.3f} | '
                f'{r["worst_ratio"]:5.3f} | {100 * r["near_share"]:4.1f}% | '
                f'{100 * r["locked_share"]:4.1f}% | {"yes" if ok else "NO ":<3}'
            )
        print(f'| {name:<22} | {target:<40} | ' + ' | '.join(cells) + ' |', flush=True)


def lift_off_table(runner: BatchRunner, overrides: dict) -> None:
    """Issue 11's acceptance: dry and wet, flat road, two-wheel model, 25 km/h 70 bar and 45 km/h
    100 bar steps; ABS off, the bike controller with the protection on (with ``--set``) and off,
    against the pitch-safe supply bound. Protection on: no pitch-over, rear lift <= 5 cm,
    <= 1.05 x the bound."""
    print('\nissue 11: two-wheel model, flat road, lever step, pitch-safe supply bound')
    print(
        '| surface | speed [km/h], lever [bar] | controller | distance [m] | x bound | pitch over '
        '| max rear lift [m] | ok |'
    )
    print('|---|---|---|---:|---:|---|---:|---|')
    base = runner.model.simulation.default_scenario
    protected = load_controller_settings(lift_off_protection=True, **overrides)
    expert = load_controller_settings(lift_off_protection=False, **overrides)
    controllers = (
        ('ABS off', protected.controller_params('none')),
        ('bike, protection on', protected.controller_params('cbm')),
        ('bike, protection off', expert.controller_params('cbm')),
    )
    for surface in ('dry', 'wet'):
        for speed_kmh, lever_bar in ((25.0, 70.0), (45.0, 100.0)):
            scenario = base.with_changes(
                surface=surface,
                road_class='flat',
                model='two_wheel',
                initial_speed_kmh=speed_kmh,
                lever_pressure_bar=lever_bar,
                lever_rise_time_s=0.0,
            )
            bound = supply_bound(runner, [scenario]).braking_distance_m[0]
            for label, params in controllers:
                kpis = runner.run([scenario], [params]).kpis[0]
                pitched = kpis[K_PITCH_OVER] > 0.5
                ratio = kpis[K_DISTANCE_M] / bound
                ok = not pitched and kpis[K_MAX_REAR_LIFT_M] <= 0.05 and ratio <= 1.05
                print(
                    f'| {surface} | {speed_kmh:g}, {lever_bar:g} | {label} | '
                    f'{kpis[K_DISTANCE_M]:.3f} | {ratio:.3f} | {"yes" if pitched else "no"} | '
                    f'{kpis[K_MAX_REAR_LIFT_M]:.3f} | '
                    f'{("yes" if ok else "NO") if label == "bike, protection on" else "-"} |',
                    flush=True,
                )


if __name__ == '__main__':
    main()
