"""``braking_test``: the project's main job (``make demo``), thesis section 3.3 on the node graph.

    braking_test [--name NAME] [--surfaces dry,wet,snow,ice] [--no-oracle] [--runs-dir runs]
                 [--max-duration-s S] [--jobs N]

Runs the scenario matrix of ``config/scenarios.yaml`` (``braking_test``: every surface with ABS on
and off, plus the reference controller, the peak-slip oracle, per surface), each as one episode of
:func:`ebike_abs_tuner.graph_episode.run_graph_episode`: plant, wheel-speed sensor, valve actuator
and controller as separate processes over DDS, recorded by the ``recorder`` node. Every run uses
the scenario defaults of ``config/simulation.yaml`` with its surface (tone-wheel sensors, two-wheel
model); ABS-on runs are the bike controller with ``surface: auto``: it is not told the surface and
schedules the entries of ``config/cbm_gains.yaml`` on its friction estimate. Progress as it goes
(:mod:`ebike_abs_tuner.progress`): a line when a run starts, one ``[done/total]`` line when it
ends, and every 15 s a line with the running runs' simulated time and speed; each with the time
elapsed and the expected time left.

Outputs under ``<runs-dir>/<name>/`` (``<name>`` defaults to the UTC time):

* ``<surface>-abs/``, ``<surface>-off/``, ``<surface>-oracle/``: ``bag/`` (rosbag2) and
  ``logs/`` (each process's output);
* ``summary.json``: settings, gains, the KPIs of every run (read back from its bag,
  :mod:`ebike_abs_tuner.kpis`), its wall time and real-time factor, and a note for a bag that
  lacks some plant states (a bag without the first or last state fails its run);
* one PNG per run (thesis figures 3.4-3.11) and one comparison per surface
  (:mod:`ebike_abs_tuner.plots`);
* ``report.md``: braking distance within 0.85 s and to 8 km/h, ABS on vs off, next to thesis
  table 3.3 (:mod:`ebike_abs_tuner.report`), the oracle reference, and every KPI.

The tables are printed at the end. Exit code 0 when every run succeeded, 1 when a run failed (the
others are still analysed), 2 on bad arguments or configuration (one line on stderr), 130 when
interrupted (Ctrl-C, SIGTERM or SIGHUP: every episode stops its processes first; a braking_test
killed with SIGKILL takes them along, see :func:`ebike_abs_tuner.graph_episode.die_with_parent`).
The configuration is checked before anything starts: every distinct node of the matrix is built
once with ``--check-config`` (the same parameters and config files as in its episodes), and the
first refusal is the one line of exit code 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import re
import signal
import sys
import threading
import time
from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import NoReturn

import numpy as np

from ebike_abs_controller.bike_parameters import load_bike_params
from ebike_abs_controller.config import ConfigError, config_path, load_yaml
from ebike_abs_controller.gain_table import SurfaceGains, gains_for_surface, load_gain_table
from ebike_abs_controller.tyre import SURFACES
from ebike_abs_plant.scenario import Scenario, load_simulation_settings
from ebike_abs_tuner.analyze import run_kpis
from ebike_abs_tuner.bag_io import BagError, RunTrace, read_run_trace
from ebike_abs_tuner.graph_episode import (
    EpisodeCancelledError,
    EpisodeRequest,
    EpisodeResult,
    GraphEpisodeError,
    check_configuration,
    run_graph_episode,
)
from ebike_abs_tuner.plots import plot_comparison, plot_run
from ebike_abs_tuner.progress import RunProgress
from ebike_abs_tuner.report import (
    kpi_table,
    markdown_table,
    parse_run_label,
    thesis_comparison_table,
)
from ebike_abs_tuner.supply_bound import with_supply_bounds

PROG = 'braking_test'
PACKAGE = 'ebike_abs_tuner'
DEFAULT_JOBS = 2
MAX_JOBS = 16
EXIT_RUN_FAILED = 1
EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130
STOP_SIGNALS = (signal.SIGTERM, signal.SIGHUP)
MODE_TITLES = {'abs': 'ABS on (CBM)', 'off': 'ABS off', 'oracle': 'oracle reference'}
# labels of the analysis: report.parse_run_label reads surface and ABS mode from them
MODE_LABELS = {'abs': 'abs_on', 'off': 'abs_off', 'oracle': 'oracle'}
NAME_PATTERN = re.compile(r'[A-Za-z0-9][A-Za-z0-9_.-]*')
# longest runs first, so that parallel jobs end together (an ice stop lasts ~12 s simulated)
SURFACE_ORDER = ('ice', 'snow', 'wet', 'dry')


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (exit code 2)."""

    def error(self, message: str) -> NoReturn:
        """Print ``braking_test: error: message`` and exit 2."""
        self.exit(EXIT_BAD_INPUT, f'{self.prog}: error: {message}\n')


def _surfaces(text: str) -> tuple[str, ...]:
    names = [name.strip() for name in text.split(',') if name.strip()]
    if not names:
        raise argparse.ArgumentTypeError('give at least one surface, e.g. wet or dry,wet')
    unknown = [name for name in names if name not in SURFACES]
    if unknown:
        raise argparse.ArgumentTypeError(
            f'unknown surface(s) {", ".join(unknown)}; known: {", ".join(SURFACES)}'
        )
    return tuple(dict.fromkeys(names))


def _duration(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'{text!r} is not a number') from None
    if not (math.isfinite(value) and 0.0 < value <= 600.0):
        raise argparse.ArgumentTypeError(f'{text!r} is not within (0, 600] s')
    return value


def _jobs(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'{text!r} is not a whole number') from None
    if not 1 <= value <= MAX_JOBS:
        raise argparse.ArgumentTypeError(f'{value} is not within 1-{MAX_JOBS}')
    return value


def _name(text: str) -> str:
    if not NAME_PATTERN.fullmatch(text):
        raise argparse.ArgumentTypeError(
            f'{text!r} is not a directory name of letters, digits, "_", "." and "-"'
        )
    return text


def build_parser() -> argparse.ArgumentParser:
    """Command-line interface of ``braking_test``."""
    parser = _Parser(
        prog=PROG,
        description='Braking test of thesis section 3.3 on the ROS 2 node graph: every surface '
        'with ABS on and off (and the oracle reference), recorded, analysed and reported.',
    )
    parser.add_argument(
        '--name', type=_name, help='run name: output in RUNS_DIR/NAME (default: the UTC time)'
    )
    parser.add_argument(
        '--surfaces', type=_surfaces, help='comma-separated (default: those of scenarios.yaml)'
    )
    parser.add_argument('--no-oracle', action='store_true', help='skip the oracle reference runs')
    parser.add_argument('--runs-dir', type=Path, default=Path('runs'), help='default: runs')
    parser.add_argument(
        '--max-duration-s', type=_duration, help='end each run after this simulated time'
    )
    parser.add_argument(
        '--jobs', type=_jobs, default=DEFAULT_JOBS,
        help=f'episodes run in parallel, each in its own namespace (default: {DEFAULT_JOBS})',
    )  # fmt: skip
    return parser


@dataclass(frozen=True)
class MatrixRun:
    """One run of the matrix."""

    surface: str
    mode: str  # 'abs', 'off' or 'oracle' (the directory suffix)
    scenario: Scenario
    gains: SurfaceGains | None  # ABS on only
    directory: Path
    case: str = ''  # an extra scenario's name (scenarios.yaml braking_test.extra); '': surface

    @property
    def group(self) -> str:
        """What the run is compared within: its surface, or its extra scenario's name."""
        return self.case or self.surface

    @property
    def name(self) -> str:
        """Directory name, e.g. ``wet-abs``."""
        return f'{self.group}-{self.mode}'

    @property
    def label(self) -> str:
        """Label of the analysis, e.g. ``wet_abs_on``."""
        return f'{self.group}_{MODE_LABELS[self.mode]}'

    @property
    def controller(self) -> str:
        """Controller kind of the graph episode."""
        return {'abs': 'cbm', 'off': 'none', 'oracle': 'oracle'}[self.mode]

    def request(self, window_s: float) -> EpisodeRequest:
        """The graph episode of this run, recorded to ``<directory>/bag``.

        ABS on is the bike controller as a bike runs it: it is not told the surface
        (``surface: auto``), it schedules the gain table's entries on its friction estimate.
        """
        controller_parameters = {'surface': 'auto'} if self.mode == 'abs' else {}
        return EpisodeRequest(
            scenario=self.scenario,
            controller=self.controller,
            controller_parameters=controller_parameters,
            bag_path=self.directory / 'bag',
            log_dir=self.directory / 'logs',
            window_s=window_s,
        )


@dataclass(frozen=True)
class Matrix:
    """The runs of one braking test and their common settings."""

    runs: tuple[MatrixRun, ...]
    window_s: float
    thesis_m: dict[str, dict[str, float]]
    gains: dict[str, SurfaceGains]


def load_matrix(args: argparse.Namespace, output: Path) -> Matrix:
    """The runs ``args`` select from ``config/scenarios.yaml``; ConfigError when it is invalid."""
    path = config_path(PACKAGE, 'scenarios.yaml')
    data = load_yaml(path)
    settings = data.get('braking_test')
    thesis = data.get('thesis_table_3_3_m')
    if not isinstance(settings, dict) or not isinstance(thesis, dict):
        raise ConfigError(f'{path}: expected mappings braking_test and thesis_table_3_3_m')
    surfaces = args.surfaces or tuple(settings.get('surfaces', ()))
    for surface in surfaces:
        if surface not in SURFACES:
            raise ConfigError(f'{path}: braking_test.surfaces: unknown surface {surface!r}')
    # YAML 1.1 reads a bare on / off as true / false
    abs_modes = settings.get('abs_modes', ['on', 'off'])
    if not isinstance(abs_modes, list):
        raise ConfigError(f'{path}: braking_test.abs_modes must be a list of on, off')
    abs_modes = [{True: 'on', False: 'off'}.get(mode, mode) for mode in abs_modes]
    if not set(abs_modes) <= {'on', 'off'}:
        raise ConfigError(f'{path}: braking_test.abs_modes {abs_modes} is not a list of on, off')
    reference = settings.get('reference_controller', 'oracle')
    if reference not in ('oracle', None):
        raise ConfigError(f'{path}: braking_test.reference_controller must be oracle or null')
    window_s = settings.get('window_s', 0.85)
    if isinstance(window_s, bool) or not isinstance(window_s, (int, float)) or window_s <= 0.0:
        raise ConfigError(f'{path}: braking_test.window_s = {window_s!r} must be > 0')
    modes = [mode for mode, key in (('abs', 'on'), ('off', 'off')) if key in abs_modes]
    if reference == 'oracle' and not args.no_oracle:
        modes.append('oracle')
    if not modes:
        raise ConfigError('nothing to run: no ABS mode and no oracle')
    defaults = load_simulation_settings().default_scenario
    if args.max_duration_s is not None:
        defaults = defaults.with_changes(max_duration_s=args.max_duration_s)
    table = load_gain_table()
    gains = {surface: gains_for_surface(surface, table) for surface in surfaces if 'abs' in modes}
    model = settings.get('model', defaults.model)
    defaults = defaults.with_changes(model=model)
    runs = tuple(
        MatrixRun(
            surface=surface,
            mode=mode,
            scenario=defaults.with_changes(surface=surface),
            gains=gains[surface] if mode == 'abs' else None,
            directory=output / f'{surface}-{mode}',
        )
        for surface in surfaces
        for mode in modes
    )
    if not args.surfaces:  # a --surfaces selection runs those surfaces only
        runs += _extra_runs(settings.get('extra', []), path, defaults, modes, table, output)
    thesis_m = {
        str(surface): {str(k): float(v) for k, v in values.items()}
        for surface, values in thesis.items()
    }
    return Matrix(runs=runs, window_s=float(window_s), thesis_m=thesis_m, gains=gains)


def _print_line(line: str) -> None:
    print(line, flush=True)


def _result_text(run: MatrixRun, result: EpisodeResult) -> str:
    """The progress line's account of a finished run."""
    distance = (
        f'{result.braking_distance_m:.3f} m to {run.scenario.stop_speed_kmh:g} km/h'
        if result.kpis['stopped']
        else f'{result.braking_distance_m:.3f} m, stop speed not reached'
    )
    return (
        f'{distance}, {result.sim_time_s:.3f} s sim in {result.total_wall_time_s:.1f} s wall '
        f'(RTF {result.real_time_factor:.2f})'
    )


def run_matrix(matrix: Matrix, jobs: int, stop: threading.Event) -> dict[str, EpisodeResult | str]:
    """Run every episode (``jobs`` at once); returns run name -> result or error text.

    Each worker reports its run's start and end itself (:class:`RunProgress`), so the end of a
    run is written before the start of the run that takes its place.
    """
    ordered = sorted(matrix.runs, key=lambda run: SURFACE_ORDER.index(run.surface))
    outcomes: dict[str, EpisodeResult | str] = {}
    progress = RunProgress(len(ordered), jobs, _print_line)

    def run_one(run: MatrixRun) -> None:
        if stop.is_set():
            return  # cancelled before it started
        title = MODE_TITLES[run.mode]
        progress.started(run.name, title)
        try:
            result = run_graph_episode(
                run.request(matrix.window_s),
                should_stop=stop.is_set,
                on_feedback=lambda sim_time_s, speed_mps: progress.feedback(
                    run.name, sim_time_s, speed_mps
                ),
            )
        except EpisodeCancelledError:
            return
        except (GraphEpisodeError, ConfigError, OSError, ValueError) as error:
            outcomes[run.name] = str(error)
            progress.finished(run.name, title, f'FAILED: {error}')
            return
        outcomes[run.name] = result
        progress.finished(run.name, title, _result_text(run, result))

    with ThreadPoolExecutor(max_workers=jobs, thread_name_prefix='episode') as pool:
        pending = {pool.submit(run_one, run) for run in ordered}
        try:
            while pending:
                done, pending = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
                progress.tick()
                for future in done:
                    future.result()  # re-raise what the worker did not expect
        except BaseException:
            stop.set()  # every episode stops its processes; the pool then finishes at once
            for future in pending:
                future.cancel()
            raise
    return outcomes


def analyse(
    matrix: Matrix, outcomes: dict[str, EpisodeResult | str], output: Path
) -> tuple[dict[str, object], str]:
    """KPIs from the bags, plots, summary.json and report.md; returns the summary and tables."""
    wheel_radius_m = load_bike_params().vehicle.wheel_radius_m
    traces: dict[str, RunTrace] = {}
    errors = {name: outcome for name, outcome in outcomes.items() if isinstance(outcome, str)}
    lost: dict[str, int] = {}
    for run in matrix.runs:
        outcome = outcomes.get(run.name)
        if not isinstance(outcome, EpisodeResult):
            continue
        try:
            trace = read_run_trace(run.directory / 'bag', label=run.label)
        except BagError as error:
            errors[run.name] = str(error)
            continue
        steps = outcome.trace['step']
        if trace.step[0] != steps[0] or trace.step[-1] != steps[-1]:
            # distances count from the first state and end at the last: they would be wrong
            errors[run.name] = (
                f"the bag holds steps {trace.step[0]}-{trace.step[-1]} of the episode's "
                f'{steps[0]}-{steps[-1]}: the recorder lost its first or last states'
            )
            continue
        lost[run.name] = int(np.setdiff1d(steps, trace.step).size)
        traces[run.name] = trace
    warnings = {
        name: f'the bag lacks {count} of the {outcomes[name].trace["step"].size} plant states '
        '(the recorder lost them); positions are exact at the states it '
        'has, so distances interpolate over the gaps'
        for name, count in lost.items()
        if count
    }
    ok_runs = [run for run in matrix.runs if run.name in traces]
    oracle_adhesion: dict[str, float | None] = {}
    kpis: dict[str, dict[str, object]] = {}
    for run in sorted(ok_runs, key=lambda r: r.mode != 'oracle'):  # oracles first
        stop_speed_mps = run.scenario.stop_speed_mps
        kpis[run.name] = run_kpis(
            traces[run.name],
            stop_speed_mps=stop_speed_mps,
            window_s=matrix.window_s,
            oracle_adhesion_utilisation=oracle_adhesion.get(run.group),
        )
        if run.mode == 'oracle':
            oracle_adhesion[run.group] = kpis[run.name]['adhesion_utilisation']
    # every run beside what physics allows its scenario (one batch for the whole matrix)
    with_supply_bounds([kpis[run.name] for run in ok_runs], [run.scenario for run in ok_runs])
    plots: dict[str, str] = {}
    for run in ok_runs:
        # no k1/k3 lines: with surface auto the boundaries move with the friction estimate
        plots[run.label] = plot_run(
            traces[run.name], output / f'{run.label}.png', wheel_radius_m=wheel_radius_m
        ).name
    for surface in dict.fromkeys(run.group for run in ok_runs):
        surface_traces = [traces[run.name] for run in ok_runs if run.group == surface]
        plots[f'{surface}: comparison'] = plot_comparison(
            surface_traces, output / f'{surface}_comparison.png', wheel_radius_m=wheel_radius_m
        ).name
    by_label = {run.label: kpis[run.name] for run in ok_runs}
    tables = _tables(matrix, ok_runs, kpis, by_label)
    summary = {
        'name': output.name,
        'created_utc': datetime.now(UTC).isoformat(timespec='seconds'),
        'settings': {
            'scenario': _scenario_dict(matrix.runs[0].scenario),
            'window_s': matrix.window_s,
            'surfaces': list(dict.fromkeys(run.surface for run in matrix.runs)),
            'modes': list(dict.fromkeys(run.mode for run in matrix.runs)),
        },
        'gains': {surface: gains.as_mapping() for surface, gains in matrix.gains.items()},
        'runs': {
            run.name: _run_summary(run, outcomes.get(run.name), kpis.get(run.name), output)
            for run in matrix.runs
        },
        'errors': errors,
        'warnings': warnings,
        'thesis_table_3_3_m': matrix.thesis_m,
    }
    for name, count in lost.items():
        summary['runs'][name]['bag_missing_states'] = count
    (output / 'summary.json').write_text(json.dumps(summary, indent=2) + '\n')
    _write_report(output / 'report.md', matrix, ok_runs, by_label, tables, plots, errors, warnings)
    return summary, tables


EXTRA_KEYS = frozenset(
    {'surface', 'initial_speed_kmh', 'lever_pressure_bar', 'mu_jumps', 'model', 'road_class'}
)


def _extra_runs(
    extra: object,
    path: Path,
    defaults: Scenario,
    modes: list[str],
    table: dict[str, SurfaceGains],
    output: Path,
) -> tuple[MatrixRun, ...]:
    """The extra scenarios of ``braking_test.extra`` (μ-jumps, lift-off), ABS on and off.

    Each entry has a ``name`` (no bare surface word: the thesis table reads surfaces from run
    labels) and scenario changes (:data:`EXTRA_KEYS`); the oracle reference is not run for them.
    """
    if not isinstance(extra, list):
        raise ConfigError(f'{path}: braking_test.extra must be a list of scenarios')
    runs = []
    for index, entry in enumerate(extra):
        where = f'{path}: braking_test.extra[{index}]'
        if not isinstance(entry, dict) or not isinstance(entry.get('name'), str):
            raise ConfigError(f'{where}: expected a mapping with a name')
        changes = {key: value for key, value in entry.items() if key != 'name'}
        unknown = sorted(set(changes) - EXTRA_KEYS)
        if unknown:
            raise ConfigError(f'{where}: unknown key(s) {unknown}; expected {sorted(EXTRA_KEYS)}')
        case = entry['name']
        if not NAME_PATTERN.fullmatch(case) or parse_run_label(case)[0] is not None:
            raise ConfigError(f'{where}: name {case!r} must be a directory name without a surface')
        try:
            scenario = defaults.with_changes(**changes)
        except (ConfigError, TypeError, ValueError) as error:
            raise ConfigError(f'{where}: {error}') from None
        for mode in (mode for mode in modes if mode != 'oracle'):
            runs.append(
                MatrixRun(
                    surface=scenario.surface,
                    mode=mode,
                    scenario=scenario,
                    gains=gains_for_surface(scenario.surface, table) if mode == 'abs' else None,
                    directory=output / f'{case}-{mode}',
                    case=case,
                )
            )
    return tuple(runs)


def _scenario_dict(scenario: Scenario) -> dict[str, object]:
    return {
        'road_class': scenario.road_class,
        'seed': scenario.seed,
        'initial_speed_kmh': scenario.initial_speed_kmh,
        'lever_pressure_bar': scenario.lever_pressure_bar,
        'lever_rise_time_s': scenario.lever_rise_time_s,
        'stop_speed_kmh': scenario.stop_speed_kmh,
        'max_duration_s': scenario.max_duration_s,
        'model': scenario.model,
        'mu_jumps': [list(jump) for jump in scenario.mu_jumps],
        'surface': scenario.surface,
    }


def _run_summary(
    run: MatrixRun,
    outcome: EpisodeResult | str | None,
    kpis: dict[str, object] | None,
    output: Path,
) -> dict[str, object]:
    entry: dict[str, object] = {
        'label': run.label,
        'surface': run.surface,
        **({'case': run.case, 'scenario': _scenario_dict(run.scenario)} if run.case else {}),
        'mode': run.mode,
        'controller': run.controller,
        'bag': str((run.directory / 'bag').relative_to(output)),
    }
    if isinstance(outcome, EpisodeResult):
        entry['graph'] = {
            'namespace': outcome.namespace,
            'braking_distance_m': outcome.braking_distance_m,
            'sim_time_s': outcome.sim_time_s,
            'wall_time_s': outcome.wall_time_s,
            'total_wall_time_s': outcome.total_wall_time_s,
            'real_time_factor': outcome.real_time_factor,
            'missing_states': outcome.missing_states,
        }
    else:
        entry['error'] = outcome if outcome is not None else 'not run (interrupted)'
    if kpis is not None:
        entry['kpis'] = kpis
    return entry


def _tables(
    matrix: Matrix,
    runs: list[MatrixRun],
    kpis: dict[str, dict[str, object]],
    by_label: dict[str, dict[str, object]],
) -> str:
    """The thesis comparison and the oracle reference tables (markdown)."""
    parts = []
    comparison = thesis_comparison_table(by_label, matrix.thesis_m)
    if comparison is not None:
        parts.append(comparison)
    oracles = [run for run in runs if run.mode == 'oracle']
    if oracles:
        rows = []
        for run in oracles:
            oracle = kpis[run.name]
            abs_run = next((r for r in runs if r.group == run.group and r.mode == 'abs'), None)
            ratio = '-'
            if abs_run is not None:
                on, best = kpis[abs_run.name]['braking_distance_m'], oracle['braking_distance_m']
                if on is not None and best:
                    ratio = f'{on / best:.3f}'
            rows.append(
                [
                    run.surface,
                    _metres(oracle['window_distance_m']),
                    _metres(oracle['braking_distance_m']),
                    ratio,
                    'yes' if oracle['locked'] else 'no',
                ]
            )
        stop_kmh = runs[0].scenario.stop_speed_kmh
        parts.append(
            markdown_table(
                [
                    'road',
                    f'oracle, {matrix.window_s:g} s [m]',
                    f'oracle, to {stop_kmh:g} km/h [m]',
                    'ABS on / oracle',
                    'oracle locked',
                ],
                rows,
            )
        )
    return '\n\n'.join(parts)


def _metres(value: object) -> str:
    return '-' if value is None else f'{value:.3f}'


def _write_report(
    path: Path,
    matrix: Matrix,
    runs: list[MatrixRun],
    by_label: dict[str, dict[str, object]],
    tables: str,
    plots: dict[str, str],
    errors: dict[str, str],
    warnings: dict[str, str],
) -> None:
    scenario = matrix.runs[0].scenario
    lines = [
        f'# Braking test {path.parent.name}',
        '',
        f'Node graph (plant, wheel-speed sensor, valve actuator, controller, recorder as separate '
        f'ROS 2 processes, lock-step in simulated time). Scenario: {scenario.initial_speed_kmh:g} '
        f'-> {scenario.stop_speed_kmh:g} km/h, lever {scenario.lever_pressure_bar:g} bar '
        f'(rise {scenario.lever_rise_time_s:g} s), ISO 8608 road {scenario.road_class}, seed '
        f'{scenario.seed}, at most {scenario.max_duration_s:g} s.',
        '',
        '## Braking distance, thesis table 3.3',
        '',
        tables or '(no run succeeded)',
        '',
        "The oracle aims the slip at the tyre's force peak, reading the true slip (which a bike "
        'cannot), through the same valves: a reference, not a bound (the valve timing limits it '
        'too, and its band can let the wheel lock).',
        '',
    ]
    if any(not kpis['window_complete'] for kpis in by_label.values()):
        lines += ['`*`: the run ended before the window; distance up to its end.', '']
    if matrix.gains:
        rows = [
            [surface, f'{g.k1_mps2:g}', f'{g.k3_mps2:g}', f'{g.release_delay_s:g}', g.source]
            for surface, g in matrix.gains.items()
        ]
        lines += [
            '## CBM gain table (config/cbm_gains.yaml; scheduled on the friction estimate)',
            '',
            markdown_table(
                ['road', 'k1 [m/s^2]', 'k3 [m/s^2]', 'release delay [s]', 'source'], rows
            ),
            '',
        ]
    for surface in dict.fromkeys(run.group for run in runs):
        labels = {run.label: by_label[run.label] for run in runs if run.group == surface}
        lines += [f'## {surface}', '', kpi_table(labels), '']
    if errors:
        lines += ['## Failed runs', '', *(f'- `{name}`: {error}' for name, error in errors.items())]
        lines.append('')
    if warnings:
        lines += ['## Notes', '', *(f'- `{name}`: {text}' for name, text in warnings.items())]
        lines.append('')
    lines += ['## Plots', '']
    for caption, file_name in plots.items():
        lines += [f'![{caption}]({file_name})', '']
    path.write_text('\n'.join(lines))


def main(argv: list[str] | None = None) -> int:
    """Entry point; see the module docstring for the exit codes."""
    args = build_parser().parse_args(argv)
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    name = args.name or datetime.now(UTC).strftime('%Y%m%dT%H%M%SZ')
    output = (args.runs_dir / name).resolve()
    try:
        if output.exists():
            raise ConfigError(f'{output} exists already: choose another --name')
        matrix = load_matrix(args, output)
        check_configuration(_config_check_requests(matrix))
        output.mkdir(parents=True)
    except (ConfigError, GraphEpisodeError, OSError) as error:
        print(f'{PROG}: error: {error}', file=sys.stderr)
        return EXIT_BAD_INPUT
    print(
        f'{PROG}: {len(matrix.runs)} runs on the node graph ({args.jobs} at a time) -> {output}',
        flush=True,
    )
    stop = threading.Event()
    # SIGTERM, and SIGHUP of a closed terminal or a dropped ssh session, unwind like Ctrl-C
    previous = {sig: signal.signal(sig, _raise_interrupt) for sig in STOP_SIGNALS}
    started = time.monotonic()
    try:
        outcomes = run_matrix(matrix, args.jobs, stop)
    except KeyboardInterrupt:
        print(f'{PROG}: interrupted; every episode process was stopped', file=sys.stderr)
        return EXIT_INTERRUPTED
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    wall_s = time.monotonic() - started
    try:
        summary, tables = analyse(matrix, outcomes, output)
    except (BagError, ConfigError, OSError, ValueError) as error:
        print(f'{PROG}: error: analysis failed: {error}', file=sys.stderr)
        return EXIT_RUN_FAILED
    print(f'\n{tables}\n' if tables else '')
    print(
        f'{PROG}: {len(matrix.runs)} runs in {wall_s:.1f} s wall; summary.json, report.md and '
        f'plots in {output}'
    )
    for name, text in summary['warnings'].items():
        print(f'{PROG}: note: {name}: {text}')
    if summary['errors']:
        print(f'{PROG}: {len(summary["errors"])} run(s) failed: see {output / "report.md"}')
        return EXIT_RUN_FAILED
    return 0


def _config_check_requests(matrix: Matrix) -> list[EpisodeRequest]:
    """One episode per mode (the nodes differ by mode; by surface only in a checked name)."""
    runs = {run.mode: run for run in reversed(matrix.runs)}
    return [
        dataclasses.replace(run.request(matrix.window_s), bag_path=None, log_dir=None)
        for run in runs.values()
    ]


def _raise_interrupt(signum: int, frame: object) -> None:
    """SIGTERM / SIGHUP handler: unwind like Ctrl-C, so every episode stops its processes."""
    raise KeyboardInterrupt


if __name__ == '__main__':
    sys.exit(main())
