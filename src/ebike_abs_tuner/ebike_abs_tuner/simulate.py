"""``simulate``: one braking episode on the batch runner, for scripts and CI (no ROS graph).

Examples::

    simulate --surface wet --json                       # bike controller, tone wheels, auto gains
    simulate --surface wet --mu-jump 2:ice --json       # wet road with ice from 2 m on
    simulate --surface wet --no-rear-sensor             # a bike without a rear wheel-speed sensor
    simulate --surface wet --mode thesis --sensor ideal --gains wet   # thesis/ideal: round 1
    simulate --surface ice --abs on --controller oracle --road flat
    simulate --surface wet --mode thesis --gains wet --k1 16.38 --k2 0.001 --window-s 0.85
    simulate --surface dry --rear-brake-bar 30 --rear-brake-rise-s 0.2   # with the rear brake
    simulate --surface ice --road flat --mu-jump 1:wet --model single_wheel --no-lift-off-protection

Defaults are the realistic setting: tone-wheel sensors on both wheels (``--sensor``), the bike
controller (``--mode bike``) that is not told the surface (``--gains auto``: the gains follow its
friction estimate). ``--gains SURFACE`` fixes the gain-table entry; ``--k1/--k2/--k3`` override
the gains (``--k2`` is the thesis's k2, the R2 fixed delay after a release [s]).
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from ebike_abs_controller.config import ConfigError
from ebike_abs_controller.controller import AUTO_SURFACE, MODES, load_controller_settings
from ebike_abs_controller.tyre import SURFACES
from ebike_abs_plant.road import FLAT, ROAD_CLASSES
from ebike_abs_plant.road_surface import parse_mu_jump
from ebike_abs_plant.scenario import MODELS
from ebike_abs_plant.wheel_speed_sensor import MODES as SENSOR_MODES
from ebike_abs_plant.wheel_speed_sensor import load_sensor_params
from ebike_abs_tuner.batch_runner import LOCK_SLIP, BatchRunner, PlantModel
from ebike_abs_tuner.supply_bound import references

CONTROLLERS = ('cbm', 'bangbang', 'oracle')


def build_parser() -> argparse.ArgumentParser:
    """Command-line interface of ``simulate``."""
    parser = argparse.ArgumentParser(
        prog='simulate', description='Simulate one e-bike emergency stop (batch runner).'
    )
    parser.add_argument('--surface', choices=SURFACES, default=None, help='default: wet')
    parser.add_argument('--abs', choices=('on', 'off'), default='on')
    parser.add_argument('--controller', choices=CONTROLLERS, default='cbm', help='with --abs on')
    parser.add_argument(
        '--mode', choices=MODES, default=None, help='cbm: bike (default) or thesis (table 3.1)'
    )
    parser.add_argument(
        '--gains',
        choices=(AUTO_SURFACE, *SURFACES),
        default=None,
        help='gain-table entry: auto (default: the controller is not told the surface) or one',
    )
    parser.add_argument(
        '--sensor',
        choices=SENSOR_MODES,
        default=None,
        help='wheel-speed sensors: tone_wheel (default) or ideal (thesis comparison)',
    )
    parser.add_argument(
        '--no-rear-sensor', action='store_true', help='no rear wheel-speed sensor (front only)'
    )
    parser.add_argument(
        '--mu-jump',
        action='append',
        default=[],
        metavar='X_M:SURFACE',
        help='the road changes to SURFACE at X_M metres (repeatable)',
    )
    parser.add_argument('--road', choices=(FLAT, *ROAD_CLASSES), default=None, help='ISO 8608')
    parser.add_argument('--seed', type=int, default=None, help='road and sensor-noise seed')
    parser.add_argument('--k1', type=float, default=None, help='P1 threshold k1 [m/s^2]')
    parser.add_argument('--k2', type=float, default=None, help='R2 delay, the thesis k2 [s]')
    parser.add_argument('--k3', type=float, default=None, help='R3 threshold k3 [m/s^2]')
    parser.add_argument('--initial-speed-kmh', type=float, default=None)
    parser.add_argument('--lever-pressure-bar', type=float, default=None)
    parser.add_argument(
        '--lever-rise-time-s',
        type=float,
        default=None,
        help='front lever ramp time from 0 to its pressure [s] (default 0: a step)',
    )
    parser.add_argument(
        '--rear-brake-bar',
        type=float,
        default=None,
        help='rear lever pressure [bar] on the rear caliper, no ABS valves on the rear (model '
        'two_wheel; default 0: no rear brake)',
    )
    parser.add_argument(
        '--rear-brake-rise-s',
        type=float,
        default=None,
        help='rear lever ramp time from 0 to --rear-brake-bar [s] (default 0: a step)',
    )
    parser.add_argument('--stop-speed-kmh', type=float, default=None, help='default 8')
    parser.add_argument(
        '--window-s',
        type=float,
        default=0.0,
        help='distance covered within this time (thesis table 3.3: 0.85), or to the stop speed',
    )
    parser.add_argument(
        '--model',
        choices=MODELS,
        default=None,
        help='plant model (default two_wheel: rear lift-off and pitch-over; single_wheel: the '
        "thesis's front wheel)",
    )
    parser.add_argument(
        '--no-lift-off-protection',
        action='store_true',
        help="the bike controller without its lift-off protection (issue 9's acceptance setting, "
        'with --model single_wheel)',
    )
    parser.add_argument('--json', action='store_true', help='print the KPIs as one JSON object')
    return parser


def run(args: argparse.Namespace) -> dict[str, object]:
    """Run the episode ``args`` describes; returns the KPIs and the scenario."""
    sensor = load_sensor_params(**({'mode': args.sensor} if args.sensor else {}))
    runner = BatchRunner(PlantModel.load(sensor=sensor))
    changes = {
        'surface': args.surface,
        'road_class': args.road,
        'seed': args.seed,
        'initial_speed_kmh': args.initial_speed_kmh,
        'lever_pressure_bar': args.lever_pressure_bar,
        'lever_rise_time_s': args.lever_rise_time_s,
        'rear_lever_pressure_bar': args.rear_brake_bar,
        'rear_lever_rise_time_s': args.rear_brake_rise_s,
        'stop_speed_kmh': args.stop_speed_kmh,
        'model': args.model,
    }
    changes = {key: value for key, value in changes.items() if value is not None}
    if args.no_rear_sensor:
        changes['rear_sensor'] = False
    if args.mu_jump:
        changes['mu_jumps'] = tuple(parse_mu_jump(text) for text in args.mu_jump)
    scenario = runner.model.simulation.default_scenario.with_changes(**changes)
    gains = {'k1_mps2': args.k1, 'release_delay_s': args.k2, 'k3_mps2': args.k3}
    if args.k1 is not None and args.k3 is None:
        gains['k3_mps2'] = args.k1  # k1 = k3 as in the thesis unless both are given
    gains = {key: value for key, value in gains.items() if value is not None}
    kind = args.controller if args.abs == 'on' else 'none'
    given = [
        flag
        for flag, value in (('--k1', args.k1), ('--k2', args.k2), ('--k3', args.k3))
        if value is not None
    ]
    if given and kind != 'cbm':
        what = 'ABS off (--abs off)' if kind == 'none' else f'--controller {kind}'
        raise ConfigError(f'{" ".join(given)}: CBM gains, unused with {what}; drop them')
    overrides: dict[str, object] = dict(gains)
    if args.mode is not None:
        overrides['mode'] = args.mode
    if args.no_lift_off_protection:
        overrides['lift_off_protection'] = False
    if args.gains is not None:
        overrides['surface'] = args.gains
    elif kind == 'oracle' or args.mode == 'thesis':
        overrides['surface'] = scenario.surface  # these need a fixed surface: the road's
    settings = load_controller_settings(**overrides)
    controller = settings.controller_params(kind)
    if args.window_s < 0.0:
        raise ConfigError(f'--window-s must be >= 0, got {args.window_s}')
    result = runner.run([scenario], [controller], window_s=args.window_s, record=True)
    episode = result.episode(0)
    abs_off = settings.controller_params('none')
    yardsticks = references(
        runner, scenario, abs_off, episode['braking_distance_m'], window_s=args.window_s
    )
    trace = result.trace(0)
    period_s = runner.model.simulation.control_period_s
    locked_time_s = float(np.count_nonzero(trace['relaxed_slip'] < LOCK_SLIP) * period_s)
    final = result.controller_states[0]
    friction = (
        float(final['friction']['mu_hat'])
        if controller.bike is not None and kind == 'cbm' and final['friction']['started']
        else None
    )
    return {
        **episode,
        **yardsticks,
        'locked_time_s': locked_time_s,
        'friction_estimate_final': friction,
        'scenario': {
            'surface': scenario.surface,
            'mu_jumps': [list(jump) for jump in scenario.mu_jumps],
            'road_class': scenario.road_class,
            'seed': scenario.seed,
            'initial_speed_kmh': scenario.initial_speed_kmh,
            'lever_pressure_bar': scenario.lever_pressure_bar,
            'lever_rise_time_s': scenario.lever_rise_time_s,
            'rear_lever_pressure_bar': scenario.rear_lever_pressure_bar,
            'rear_lever_rise_time_s': scenario.rear_lever_rise_time_s,
            'stop_speed_kmh': scenario.stop_speed_kmh,
            'model': scenario.model,
            'window_s': args.window_s,
            'sensor': sensor.mode,
            'rear_sensor': scenario.rear_sensor,
            'abs': args.abs,
            'controller': kind,
            'mode': settings.mode if kind == 'cbm' else None,
            'gains': settings.surface if kind == 'cbm' else None,
            'k1_mps2': controller.cbm.k1_mps2,
            'release_delay_s': controller.cbm.release_delay_s,
            'k3_mps2': controller.cbm.k3_mps2,
        },
    }


def format_table(result: dict[str, object]) -> str:
    """Readable two-column table of ``result``."""
    lines = []
    for key, value in {**result['scenario'], **result}.items():
        if key == 'scenario':
            continue
        shown = f'{value:.4g}' if isinstance(value, float) else str(value)
        lines.append(f'{key:<24} {shown}')
    return '\n'.join(lines)


def main(argv: list[str] | None = None) -> int:
    """Entry point; exit code 2 with one clear line on bad input."""
    args = build_parser().parse_args(argv)
    try:
        result = run(args)
    except (ConfigError, ValueError) as error:
        print(f'simulate: error: {error}', file=sys.stderr)
        return 2
    print(json.dumps(result, indent=2) if args.json else format_table(result))
    return 0


if __name__ == '__main__':
    sys.exit(main())
