"""``analyze`` CLI: KPIs, plots and a report of recorded braking runs (rosbag2 files).

    analyze BAG [BAG ...] [--output DIR] [--stop-speed-kmh 8] [--window-s 0.85] [--oracle BAG]
            [--k1-mps2 K1] [--k3-mps2 K3] [--json]

Reads each bag's PlantState, ValveCommand and AbsStatus topics (found by type, so episode bags
with canonical names and older namespaced ones read alike), computes the KPIs of
:mod:`ebike_abs_tuner.kpis`, writes ``summary.json``, ``report.md`` and PNG plots into the output
directory (default: the directory holding the first bag, i.e. ``runs/<name>/`` for
``runs/<name>/bag``) and prints one table of the runs side by side (or the summary as JSON with
``--json``). A bag without PlantState (a bike's log, ``import_csv``) is read from its wheel-speed
streams (:func:`ebike_abs_tuner.wheel_streams.wheel_speed_trace`): its bike speed is the rear
wheel's, and the KPIs that need what it does not hold (pressure, forces; slip without a rear
wheel) are left empty.

Any number of runs compare in ``overlay.png``: speed, slip and caliper pressure of every run on
shared axes, each run's time measured from its brake onset (the first sample with caliper
pressure, or, for wheel-speed-only runs, the first at 1 % below the initial speed), so runs that
braked at different moments line up. A bag an episode wrote holds its scenario
(``ebike_abs.scenario`` in its metadata): its run is measured against the supply bound of that
scenario to the same stop speed (``supply_bound_m``, ``epsilon`` = distance / bound, see
:mod:`ebike_abs_tuner.supply_bound`); other bags leave both empty. Any error (missing or
corrupt bag, absent topic, bad data) is one line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ebike_abs_controller.bike_parameters import load_bike_params
from ebike_abs_controller.config import ConfigError
from ebike_abs_plant.scenario import Scenario
from ebike_abs_tuner.bag_io import BagError, RunTrace, read_custom_data, read_run_trace, run_label
from ebike_abs_tuner.graph_episode import METADATA_SCENARIO
from ebike_abs_tuner.kpis import DEFAULT_WINDOW_S, KMH_PER_MPS, compute_kpis, pitch_kpis
from ebike_abs_tuner.plots import plot_comparison, plot_overlay, plot_run
from ebike_abs_tuner.report import (
    kpi_table,
    load_thesis_table,
    thesis_comparison_table,
    write_report,
)
from ebike_abs_tuner.supply_bound import with_supply_bounds
from ebike_abs_tuner.wheel_streams import NO_COMMANDS_SOURCE, read_ride, wheel_speed_trace

EXIT_ERROR = 2
DEFAULT_STOP_SPEED_KMH = 8.0  # thesis runs end at 8 km/h
ONSET_SPEED_FRACTION = 0.99  # wheel-speed-only runs: braking has begun 1 % below v0
#: KPIs that need a signal a wheel-speed-only run lacks (NaN in its trace)
KPIS_OF_SIGNAL = {
    'relaxed_slip': ('min_slip', 'mean_slip', 'deep_slip_fraction', 'longest_lock_s', 'locked'),
    'caliper_pressure_bar': ('brake_onset_s', 'max_caliper_pressure_bar', 'pressure_modulation_hz'),
    'fx_n': ('peak_fx_n', 'adhesion_utilisation', 'adhesion_utilisation_ratio_to_oracle'),
}
COMMAND_KPIS = ('release_cycles', 'abs_active_s')  # None for a log without valve commands
PITCH_KPIS = ('pitch_over', 'max_pitch_deg', 'max_rear_lift_m', 'rear_lift_time_s')
# placeholders for the missing signals: pressure from the first sample, no force, unit load
PLACEHOLDERS = {'relaxed_slip': 0.0, 'caliper_pressure_bar': 1.0, 'fx_n': 0.0, 'fz_n': 1.0}


def _non_negative(text: str) -> float:
    value = _finite(text)
    if value < 0.0:
        raise argparse.ArgumentTypeError(f'{text!r} is negative')
    return value


def _positive(text: str) -> float:
    value = _finite(text)
    if value <= 0.0:
        raise argparse.ArgumentTypeError(f'{text!r} is not positive')
    return value


def _finite(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'{text!r} is not a number') from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f'{text!r} is not finite')
    return value


def build_parser() -> argparse.ArgumentParser:
    """Command-line interface of ``analyze``."""
    parser = argparse.ArgumentParser(
        prog='analyze', description='KPIs, plots and report of recorded braking runs (rosbag2).'
    )
    parser.add_argument('bags', nargs='+', type=Path, metavar='BAG', help='rosbag2 directories')
    parser.add_argument(
        '--output', type=Path, help='output directory (default: the directory of the first BAG)'
    )
    parser.add_argument(
        '--stop-speed-kmh',
        type=_non_negative,
        default=DEFAULT_STOP_SPEED_KMH,
        help='speed that ends the braking distance (default: %(default)s km/h)',
    )
    parser.add_argument(
        '--window-s',
        type=_positive,
        default=DEFAULT_WINDOW_S,
        help='window of the "distance within T" KPI (default: %(default)s s, thesis table 3.3)',
    )
    parser.add_argument(
        '--oracle', type=Path, metavar='BAG', help='reference run for the adhesion ratio'
    )
    parser.add_argument('--k1-mps2', type=_positive, help='CBM P1 threshold to draw')
    parser.add_argument('--k3-mps2', type=_finite, help='CBM R3 threshold to draw')
    parser.add_argument('--json', action='store_true', help='print the summary as JSON')
    return parser


def run_kpis(
    trace: RunTrace,
    *,
    stop_speed_mps: float,
    window_s: float,
    oracle_adhesion_utilisation: float | None = None,
) -> dict[str, object]:
    """KPIs of one run (the relaxed slip kappa is the slip of every slip KPI).

    Signals the run does not hold (NaN: wheel-speed-only runs) leave their KPIs
    (:data:`KPIS_OF_SIGNAL`) None.
    """
    signals = {name: getattr(trace, name) for name in PLACEHOLDERS}
    unknown = [name for name, values in signals.items() if np.isnan(values).all()]
    for name in unknown:
        signals[name] = np.full(trace.t_s.size, PLACEHOLDERS[name])
    kpis = compute_kpis(
        trace.t_s,
        trace.speed_mps,
        trace.position_m,
        signals['relaxed_slip'],
        signals['caliper_pressure_bar'],
        signals['fx_n'],
        signals['fz_n'],
        trace.valve_command,
        stop_speed_mps=stop_speed_mps,
        window_s=window_s,
        oracle_adhesion_utilisation=oracle_adhesion_utilisation,
    )
    for name in unknown:
        kpis.update(dict.fromkeys(KPIS_OF_SIGNAL.get(name, ()), None))
    if trace.valve_command_source == NO_COMMANDS_SOURCE:
        kpis.update(dict.fromkeys(COMMAND_KPIS, None))
    if trace.pitch_angle_rad is not None:
        kpis.update(
            pitch_kpis(trace.t_s, trace.pitch_angle_rad, trace.rear_lift_m, trace.pitched_over)
        )
    else:  # no pitch in the bag: not measured, not "no lift-off"
        kpis.update(dict.fromkeys(PITCH_KPIS, None))
    return kpis


def read_trace(bag: Path) -> RunTrace:
    """The run of ``bag``: from its PlantState, or else from its wheel-speed streams.

    Raises the PlantState reader's BagError when the bag has neither.
    """
    try:
        return read_run_trace(bag)
    except BagError as plant_error:
        try:
            ride = read_ride(bag)
        except BagError:
            raise plant_error from None
        radius_m = load_bike_params().vehicle.wheel_radius_m
        return wheel_speed_trace(ride, wheel_radius_m=radius_m, label=run_label(bag))


def recorded_scenario(bag: Path, stop_speed_kmh: float) -> Scenario | None:
    """The scenario an episode recorded in ``bag``'s metadata, ending at ``stop_speed_kmh``.

    None for a bag without one (a bike's log, an imported CSV, another writer's bag) or with one
    this version cannot rebuild (older or newer fields): its run then has no supply bound.
    """
    text = read_custom_data(bag).get(METADATA_SCENARIO)
    if text is None:
        return None
    try:
        fields = json.loads(text)
        known = {f.name for f in dataclasses.fields(Scenario)}
        scenario = Scenario(**{k: v for k, v in fields.items() if k in known})
        return scenario.with_changes(stop_speed_kmh=stop_speed_kmh)
    except (json.JSONDecodeError, AttributeError, TypeError, ValueError, ConfigError):
        return None


def brake_onset_s(trace: RunTrace, kpis: dict[str, object]) -> float:
    """Alignment instant of a run: the KPIs' brake onset, else the speed 1 % below v0."""
    onset = kpis.get('brake_onset_s')
    if onset is not None:
        return float(onset)
    slower = np.flatnonzero(trace.speed_mps <= ONSET_SPEED_FRACTION * trace.speed_mps[0])
    return float(trace.t_s[slower[0]]) if slower.size else 0.0


def analyze(args: argparse.Namespace) -> dict[str, object]:
    """Read the bags, compute KPIs, write plots, summary.json and report.md.

    Returns
    -------
    dict[str, object]
        The summary written to summary.json.

    Raises
    ------
    BagError, ConfigError, ValueError, OSError
        On a bad bag, missing configuration, bad data or an unwritable output directory.
    """
    stop_speed_mps = args.stop_speed_kmh / KMH_PER_MPS
    wheel_radius_m = load_bike_params().vehicle.wheel_radius_m
    thesis_m = load_thesis_table()
    output = args.output if args.output is not None else args.bags[0].resolve().parent
    traces = _unique_labels([read_trace(bag) for bag in args.bags])
    for trace in traces:
        if not trace.speed_mps[0] > stop_speed_mps:
            raise ConfigError(
                f'--stop-speed-kmh {args.stop_speed_kmh:g} is not below the initial speed of '
                f'{trace.label} ({trace.speed_mps[0] * KMH_PER_MPS:.1f} km/h): no stop to measure'
            )
    oracle_adhesion = None
    if args.oracle is not None:
        oracle = run_kpis(
            read_trace(args.oracle), stop_speed_mps=stop_speed_mps, window_s=args.window_s
        )
        oracle_adhesion = oracle['adhesion_utilisation']
    runs = {
        trace.label: run_kpis(
            trace,
            stop_speed_mps=stop_speed_mps,
            window_s=args.window_s,
            oracle_adhesion_utilisation=oracle_adhesion,
        )
        for trace in traces
    }
    with_supply_bounds(
        [runs[trace.label] for trace in traces],
        [recorded_scenario(trace.bag_path, args.stop_speed_kmh) for trace in traces],
    )
    plots = {
        trace.label: plot_run(
            trace,
            output / f'{trace.label}.png',
            wheel_radius_m=wheel_radius_m,
            k1_mps2=args.k1_mps2,
            k3_mps2=args.k3_mps2,
        ).name
        for trace in traces
    }
    onsets = {trace.label: brake_onset_s(trace, runs[trace.label]) for trace in traces}
    if len(traces) > 1:
        plots['comparison'] = plot_comparison(
            traces, output / 'comparison.png', wheel_radius_m=wheel_radius_m
        ).name
        plots['overlay'] = plot_overlay(
            traces, [onsets[trace.label] for trace in traces], output / 'overlay.png'
        ).name
    notes = {
        trace.label: f'{trace.bag_path}, {trace.t_s.size} states, valve commands from '
        f'{trace.valve_command_source}'
        for trace in traces
    }
    summary = {
        'settings': {
            'stop_speed_mps': stop_speed_mps,
            'window_s': args.window_s,
            'oracle_bag': str(args.oracle) if args.oracle is not None else None,
        },
        'runs': {
            trace.label: {
                'bag': str(trace.bag_path),
                'valve_command_source': trace.valve_command_source,
                'aligned_at_s': onsets[trace.label],
                'kpis': runs[trace.label],
            }
            for trace in traces
        },
        'thesis_table_3_3_m': thesis_m,
    }
    output.mkdir(parents=True, exist_ok=True)
    (output / 'summary.json').write_text(json.dumps(summary, indent=2, allow_nan=False) + '\n')
    write_report(output / 'report.md', runs, thesis_m=thesis_m, notes=notes, plots=plots)
    summary['output'] = str(output)
    return summary


def _unique_labels(traces: list[RunTrace]) -> list[RunTrace]:
    """Make run labels unique by appending -2, -3, ... to repeats."""
    seen: dict[str, int] = {}
    unique = []
    for trace in traces:
        count = seen.get(trace.label, 0) + 1
        seen[trace.label] = count
        if count > 1:
            trace = RunTrace(**{**trace.__dict__, 'label': f'{trace.label}-{count}'})
        unique.append(trace)
    return unique


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``analyze`` executable; returns the exit code."""
    args = build_parser().parse_args(argv)
    try:
        summary = analyze(args)
    except (BagError, ConfigError, ValueError, OSError) as err:
        print(f'analyze: error: {err}', file=sys.stderr)
        return EXIT_ERROR
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    runs = {label: run['kpis'] for label, run in summary['runs'].items()}
    print(kpi_table(runs))
    comparison = thesis_comparison_table(runs, summary['thesis_table_3_3_m'])
    if comparison is not None:
        print('\nthesis table 3.3 (distance within the window):')
        print(comparison)
    if len(runs) > 1:
        onsets = ', '.join(
            f'{label} {run["aligned_at_s"]:.3f} s' for label, run in summary['runs'].items()
        )
        print(f'\noverlay.png aligned at brake onset: {onsets}')
    print(f'\nwrote summary.json, report.md and plots to {summary["output"]}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
