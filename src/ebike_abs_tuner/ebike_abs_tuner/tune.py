"""``tune``: find the CBM gains per surface with the genetic algorithm, on the batch runner.

Example::

    tune --surfaces wet,snow,ice --seed 0 --population 50 --generations 30 --output runs/tune-0

Writes into the output directory: ``cbm_gains.yaml`` (the gain table, loadable by the ``cbm``
node's ``gain_table_file`` parameter and by ``simulate``), ``ga_history.json`` (every generation's
best/mean fitness, best gains, population and fitness), ``summary.json`` and, unless
``--no-graph``, the re-check of each surface's best candidate on the node graph with its rosbag2
(``<surface>-best/``).

``--surfaces auto`` tunes the settings every surface shares (section ``shared`` of
``config/ga.yaml``: the bike pipeline's thresholds, the controller running with ``surface:
auto``) on the training scenarios of all the section's surfaces at once, and writes them as
``shared_settings.yaml`` (``ros__parameters`` for the ``cbm`` node's ``--params-file``).
``--surfaces lift_off`` does the same for the lift-off protection's thresholds (section
``lift_off``: dry and wet, where the pitch limit binds; two-wheel model) and writes
``lift_off_settings.yaml``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import signal
import sys
import time
from collections.abc import Callable
from pathlib import Path

import yaml

from ebike_abs_controller.config import ConfigError
from ebike_abs_controller.controller import load_controller_settings
from ebike_abs_controller.gain_table import save_gain_table
from ebike_abs_controller.tyre import SURFACES
from ebike_abs_plant.scenario import Scenario
from ebike_abs_tuner.batch_runner import BatchRunner
from ebike_abs_tuner.graph_episode import EpisodeRequest, GraphEpisodeError, run_graph_episode
from ebike_abs_tuner.supply_bound import supply_bound
from ebike_abs_tuner.tuning import (
    AUTO,
    GENE_SET_SECTIONS,
    LIFT_OFF,
    ROBUST_MODES,
    GenerationProgress,
    GeneSet,
    SurfaceTuning,
    TuningConfig,
    gain_table,
    load_tuning_config,
    tune_surface,
)

GAIN_TABLE_FILE = 'cbm_gains.yaml'
# the tuned gene sets of surface auto, as ros__parameters of the cbm node
SETTINGS_FILES = {AUTO: 'shared_settings.yaml', LIFT_OFF: 'lift_off_settings.yaml'}
HISTORY_FILE = 'ga_history.json'
SUMMARY_FILE = 'summary.json'
MAX_POPULATION = 10_000  # 200 times the thesis's 50: ~10 s per generation on 2 cores
MAX_GENERATIONS = 10_000
EXIT_INTERRUPTED = 130


class TuningInterruptedError(Exception):
    """Ctrl-C (or SIGTERM) during the GA; the surfaces tuned so far were written."""


def _count(flag: str, maximum: int) -> Callable[[str], int]:
    """Argparse type: a whole number within 1..maximum (a typo such as 1e8 is refused)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f'{text!r} is not a whole number') from None
        if not 1 <= value <= maximum:
            raise argparse.ArgumentTypeError(f'{value} is not within 1-{maximum}')
        return value

    parse.__name__ = flag
    return parse


def build_parser() -> argparse.ArgumentParser:
    """Command-line interface of ``tune``."""
    parser = argparse.ArgumentParser(
        prog='tune', description='Tune the CBM gains per surface with a genetic algorithm.'
    )
    parser.add_argument(
        '--surfaces',
        default='wet,snow,ice',
        help='comma-separated, of '
        + ','.join((*SURFACES, *GENE_SET_SECTIONS))
        + ' (auto: the shared settings, lift_off: the lift-off thresholds; both surface auto)',
    )
    parser.add_argument('--seed', type=int, default=0, help='GA seed (same seed, same result)')
    parser.add_argument(
        '--population',
        type=_count('--population', MAX_POPULATION),
        default=50,
        help=f'thesis table 3.2: 50 (at most {MAX_POPULATION})',
    )
    parser.add_argument(
        '--generations',
        type=_count('--generations', MAX_GENERATIONS),
        default=30,
        help=f'thesis table 3.2: 30 (at most {MAX_GENERATIONS})',
    )
    parser.add_argument(
        '--output',
        type=Path,
        default=Path('runs/tune-0'),
        help='directory to create (an existing one is refused)',
    )
    parser.add_argument(
        '--fitness',
        choices=('stop_distance', 'window_distance'),
        default=None,
        help='default: config/ga.yaml',
    )
    parser.add_argument('--untie-k3', action='store_true', help='tune k3 apart from k1')
    parser.add_argument(
        '--config',
        type=Path,
        default=None,
        help='a GA settings file like config/ga.yaml (default: the installed one), e.g. with '
        'fewer scenarios per split for a quick look',
    )
    parser.add_argument(
        '--robust',
        choices=ROBUST_MODES,
        default=None,
        help='none: the default scenario only; mean | worst | cvar over the training scenarios '
        'of config/ga.yaml (default: its fitness.robust)',
    )
    parser.add_argument(
        '--model',
        choices=('two_wheel', 'single_wheel'),
        default=None,
        help="plant model of every scenario (default: config/simulation.yaml's, two_wheel); "
        "issue 9's acceptance targets are stated for single_wheel",
    )
    parser.add_argument(
        '--no-lift-off-protection',
        action='store_true',
        help='tune the controller with lift_off_protection false (the expert setting issue 9 '
        'states its targets for)',
    )
    parser.add_argument(
        '--no-graph',
        action='store_true',
        help='skip the re-check of the best candidates on the node graph',
    )
    return parser


def parse_surfaces(text: str) -> list[str]:
    """Surfaces of a comma-separated list, each checked."""
    surfaces = [name.strip() for name in text.split(',') if name.strip()]
    known = (*SURFACES, *GENE_SET_SECTIONS)
    unknown = [name for name in surfaces if name not in known]
    if not surfaces or unknown:
        raise ConfigError(f'--surfaces {text!r}: unknown {unknown or "(empty)"}; known {known}')
    return surfaces


def configure(args: argparse.Namespace) -> TuningConfig:
    """``config/ga.yaml`` (or ``--config``) with the command line's overrides."""
    config = load_tuning_config(args.config)
    ga = dataclasses.replace(
        config.ga, seed=args.seed, population_size=args.population, generations=args.generations
    )
    search = dataclasses.replace(
        config.search, tie_k1_k3=config.search.tie_k1_k3 and not args.untie_k3
    )
    fitness = config.fitness
    if args.fitness is not None:
        fitness = dataclasses.replace(fitness, kind=args.fitness)
    if args.robust is not None:
        fitness = dataclasses.replace(fitness, robust=args.robust)
    return dataclasses.replace(config, ga=ga, search=search, fitness=fitness)


def progress_printer(surface: str, started: float) -> Callable[[GenerationProgress], None]:
    """A GA callback printing one line per generation: best, mean, test KPIs, time left."""

    def show(progress: GenerationProgress) -> None:
        generation = progress.result
        test = progress.test_kpis
        test_text = (
            f', test {progress.test_fitness:7.4f} (eps mean {test["epsilon_mean"]:.3f}, '
            f'{test["longer_than_abs_off"]} longer than ABS off)'
            if test
            else ''
        )
        print(
            f'[tune] {surface:<4} generation {generation.generation:>3}/'
            f'{progress.generations_total}: best {generation.best_fitness_so_far:8.4f}, '
            f'mean {generation.mean_fitness:8.4f}{test_text}, '
            f'{time.perf_counter() - started:6.1f} s, ~{progress.remaining_s:5.1f} s left',
            flush=True,
        )

    return show


def history_record(result: SurfaceTuning, gene_names: tuple[str, ...]) -> dict[str, object]:
    """JSON-ready GA history of one surface."""
    return {
        'surface': result.surface,
        'gene_names': list(gene_names),
        'best_gains': result.gains,
        'best_fitness': result.fitness,
        'generations': [
            {
                'generation': g.generation,
                'best_fitness': g.best_fitness,
                'mean_fitness': g.mean_fitness,
                'best_fitness_so_far': g.best_fitness_so_far,
                'best_genes_so_far': g.best_genes_so_far.tolist(),
                'population': g.population.tolist(),
                'fitness': [float(f) for f in g.fitness],
            }
            for g in result.ga.history
        ],
    }


def run(args: argparse.Namespace) -> dict[str, object]:
    """Tune every surface asked for and write the outputs; returns the summary."""
    surfaces = parse_surfaces(args.surfaces)
    config = configure(args)
    runner = BatchRunner()
    scenario = runner.model.simulation.default_scenario
    if args.model is not None:
        scenario = scenario.with_changes(model=args.model)
    overrides = {'lift_off_protection': False} if args.no_lift_off_protection else {}
    if LIFT_OFF in surfaces and args.no_lift_off_protection:
        raise ConfigError(
            '--surfaces lift_off tunes the lift-off protection: drop --no-lift-off-protection'
        )
    output: Path = args.output
    if output.exists():
        raise ConfigError(f'{output} exists already: choose another --output')
    output.mkdir(parents=True)
    results = []
    started = time.perf_counter()
    interrupted = None
    try:
        for surface in surfaces:
            if surface in GENE_SET_SECTIONS:  # as a bike runs it, the gain table scheduled
                base = load_controller_settings(**overrides).controller_params('cbm')
            else:
                base = load_controller_settings(surface=surface, **overrides).controller_params(
                    'cbm'
                )
            results.append(
                tune_surface(
                    surface, config, runner, base, scenario, progress_printer(surface, started)
                )
            )
    except KeyboardInterrupt:
        interrupted = surfaces[len(results)]
        if not results:
            raise TuningInterruptedError(
                f'interrupted while tuning {interrupted}: nothing to write'
            ) from None
        surfaces = [r.surface for r in results]
    table = gain_table(results, seed=config.ga.seed)
    options = (f' --model {args.model}' if args.model else '') + (
        ' --no-lift-off-protection' if args.no_lift_off_protection else ''
    )
    produced_by = (
        f'`tune --surfaces {",".join(surfaces)} --seed {config.ga.seed} '
        f'--population {config.ga.population_size} --generations {config.ga.generations}'
        f'{options}` '
        f'(fitness: {config.fitness.kind}, robust: {config.fitness.robust})'
    )
    if table:
        save_gain_table(output / GAIN_TABLE_FILE, table, header=f'CBM gains tuned by {produced_by}')
    for r in results:
        if r.surface in GENE_SET_SECTIONS:
            write_settings(
                output / SETTINGS_FILES[r.surface], r, produced_by, config.gene_set(r.surface)
            )
    history = [history_record(r, config.search_space(r.surface).gene_names) for r in results]
    (output / HISTORY_FILE).write_text(json.dumps(history, indent=1))
    summary: dict[str, object] = {
        'elapsed_s': time.perf_counter() - started,
        'surfaces': {
            r.surface: {
                'gains': r.gains,
                'fitness': r.fitness,
                'batch': r.episode,
                'abs_off_distance_m': r.abs_off_distance_m,
                'supply_bound_m': supply_bound(
                    runner, [base_scenario(scenario, r.surface)]
                ).episode(0)['braking_distance_m'],
                'scenario_surface': base_scenario(scenario, r.surface).surface,
                'elapsed_s': r.elapsed_s,
                'train': r.train_kpis,
                'test': r.test_kpis,
                'shipped_gains_test': r.baseline_test_kpis,
            }
            for r in results
        },
    }
    if interrupted is not None:
        (output / SUMMARY_FILE).write_text(json.dumps(summary, indent=2))
        raise TuningInterruptedError(
            f'interrupted while tuning {interrupted}; wrote the surfaces done so far '
            f'({", ".join(surfaces)}) to {output}'
        )
    if not args.no_graph:
        for r in results:
            if r.surface in GENE_SET_SECTIONS:
                continue  # the graph re-check takes gain-table gains
            summary['surfaces'][r.surface]['graph'] = recheck_on_graph(
                scenario.with_changes(surface=r.surface), r.gains, output / f'{r.surface}-best'
            )
    summary['elapsed_s'] = time.perf_counter() - started
    (output / SUMMARY_FILE).write_text(json.dumps(summary, indent=2))
    return summary


def base_scenario(scenario: Scenario, surface: str) -> Scenario:
    """The default scenario on ``surface`` (a gene set: the default scenario as it is)."""
    return scenario if surface in GENE_SET_SECTIONS else scenario.with_changes(surface=surface)


def write_settings(path: Path, result: SurfaceTuning, produced_by: str, gene_set: GeneSet) -> None:
    """A tuned gene set as ``ros__parameters`` of the ``cbm`` node, with its origin."""
    values = {
        name: round(float(value), 4)
        for name, value in result.gains.items()
        if name in gene_set.space.gene_names
    }
    test = result.test_kpis.get('fitness', math.nan)
    header = (
        f'# {result.surface} settings of the bike controller (surface auto) tuned by '
        f'{produced_by}\n# on the training scenarios of {", ".join(gene_set.surfaces)}; fitness '
        f'train {result.fitness:.4f}, test {test:.4f} (hand-set defaults on the test split: '
        f'{result.baseline_test_kpis.get("fitness", math.nan):.4f})\n'
    )
    path.write_text(header + yaml.safe_dump({'/**': {'ros__parameters': values}}, sort_keys=False))


def recheck_on_graph(scenario: Scenario, gains: dict[str, float], bag_path: Path) -> dict:
    """Run one CBM episode with ``gains`` on the node graph, recorded to ``bag_path``."""
    request = EpisodeRequest(scenario=scenario, controller='cbm', gains=gains, bag_path=bag_path)
    return run_graph_episode(request).summary()


def format_summary(summary: dict[str, object]) -> str:
    """The gain table as printed at the end, like thesis table 3.4."""
    lines = [
        f'{"surface":<8}{"k1=k3 [m/s2]":>14}{"k3 [m/s2]":>11}{"delay k2 [s]":>14}'
        f'{"batch [m]":>11}{"graph [m]":>11}{"ABS off [m]":>13}{"bound [m]":>11}{"eps":>7}'
        f'{"locked":>8}'
    ]
    for surface, entry in summary['surfaces'].items():
        gains, batch = entry['gains'], entry['batch']
        if surface in GENE_SET_SECTIONS:
            settings = ', '.join(f'{name} {value:.4g}' for name, value in gains.items())
            lines.append(
                f'{surface:<9}{settings} (default scenario on {entry["scenario_surface"]}: '
                f'{batch["braking_distance_m"]:.3f} m)'
            )
            continue
        graph = entry.get('graph', {}).get('braking_distance_m')
        graph_text = '-' if graph is None else f'{graph:.3f}'
        lines.append(
            f'{surface:<8}{gains["k1_mps2"]:>14.2f}{gains["k3_mps2"]:>11.2f}'
            f'{gains["release_delay_s"]:>14.4f}{batch["braking_distance_m"]:>11.3f}'
            f'{graph_text:>11}'
            f'{entry["abs_off_distance_m"]:>13.3f}{_bound_columns(entry, batch)}'
            f'{str(batch["locked"]):>8}'
        )
    robust = [(surface, e) for surface, e in summary['surfaces'].items() if e.get('train')]
    if robust:
        lines.append(
            f'{"surface":<9}{"split":<7}{"n":>4}{"fitness":>9}{"eps mean":>10}{"eps worst":>11}'
            f'{"bound mean [m]":>16}{">ABS off":>10}{"deep slip":>11}{"locked":>8}'
            f'{"pitched":>9}{"lift>lim":>10}{"max lift [m]":>14}'
        )
        for surface, entry in robust:
            for split in ('train', 'test', 'shipped_gains_test'):
                k = entry[split]
                if not k:
                    continue
                label = {'train': 'train', 'test': 'test', 'shipped_gains_test': 'base'}[split]
                lines.append(
                    f'{surface:<9}{label:<7}{k["scenarios"]:>4}{k["fitness"]:>9.4f}'
                    f'{k["epsilon_mean"]:>10.4f}{k["epsilon_worst"]:>11.4f}'
                    f'{k["supply_bound_mean_m"]:>16.3f}{k["longer_than_abs_off"]:>10}'
                    f'{k["deep_slip_fraction_mean"]:>11.4f}{k["locked"]:>8}'
                    f'{k["pitch_over"]:>9}{k["rear_lift_over_limit"]:>10}'
                    f'{k["max_rear_lift_m"]:>14.3f}'
                )
                if k.get('constrained'):
                    lines.append(
                        f'{"":<9}{"":<7}{k["constrained"]:>4} constrained stops (flat): '
                        f'{k["constraint_violations"]} broken, worst '
                        f'{k["constrained_bound_ratio_worst"]:.3f} x bound'
                    )
    lines.append(f'total {summary["elapsed_s"]:.1f} s')
    return '\n'.join(lines)


def _bound_columns(entry: dict, batch: dict) -> str:
    """Supply bound and epsilon columns (blank when the summary has no bound)."""
    bound = entry.get('supply_bound_m')
    if bound is None:
        return f'{"-":>11}{"-":>7}'
    return f'{bound:>11.3f}{batch["braking_distance_m"] / bound:>7.3f}'


def main(argv: list[str] | None = None) -> int:
    """Entry point; exit code 2 with one clear line on bad input."""
    args = build_parser().parse_args(argv)
    previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        summary = run(args)
    except (ConfigError, ValueError, OSError, GraphEpisodeError) as error:
        print(f'tune: error: {error}', file=sys.stderr)
        return 2
    except (TuningInterruptedError, KeyboardInterrupt) as stop:
        print(f'tune: {stop or "interrupted"}', file=sys.stderr)
        return EXIT_INTERRUPTED
    finally:
        signal.signal(signal.SIGTERM, previous)
    print(format_summary(summary))
    written = [
        name
        for name in (GAIN_TABLE_FILE, *SETTINGS_FILES.values())
        if (args.output / name).exists()
    ]
    print(f'[tune] wrote {", ".join(written)}, {HISTORY_FILE}, {SUMMARY_FILE} in {args.output}')
    return 0


def _raise_interrupt(signum: int, frame: object) -> None:
    """SIGTERM handler: unwind like Ctrl-C (what is tuned so far is written)."""
    raise KeyboardInterrupt


if __name__ == '__main__':
    sys.exit(main())
