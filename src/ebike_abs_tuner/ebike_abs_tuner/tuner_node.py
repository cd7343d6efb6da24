"""``tuner`` node: the GA of :mod:`ebike_abs_tuner.tuning` as a ROS 2 node.

It tunes the CBM gains of each surface in ``surfaces`` on the batch runner (default) or, with
``evaluator: episode_runners``, by sending every candidate as a ``RunEpisode`` goal to the
``episode_runner`` action servers named in ``episode_runners`` (on this host or any other in the
ROS domain: DDS spreads the work, nothing home-made). After each generation it logs one line and
publishes an ``ebike_abs_msgs/GenerationReport`` on ``tuner/generation``; at the end it re-checks
each surface's best candidate on the node graph, reports both numbers, and writes the gain table
(``<output_dir>/cbm_gains.yaml``, loadable by the ``cbm`` node) and ``summary.json``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np
import rclpy
from rcl_interfaces.msg import IntegerRange, ParameterDescriptor
from rclpy.action import ActionClient
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSDurabilityPolicy, QoSProfile, QoSReliabilityPolicy

from ebike_abs_controller.config import ConfigError
from ebike_abs_controller.controller import ControllerParams, load_controller_settings
from ebike_abs_controller.gain_table import save_gain_table
from ebike_abs_msgs.action import RunEpisode
from ebike_abs_msgs.msg import GenerationReport
from ebike_abs_plant.scenario import Scenario
from ebike_abs_tuner import tune
from ebike_abs_tuner.batch_runner import BatchRunner
from ebike_abs_tuner.genetic_algorithm import GenerationResult, GeneticAlgorithm
from ebike_abs_tuner.tuning import (
    GENE_SET_SECTIONS,
    GenerationProgress,
    SurfaceTuning,
    TuningConfig,
    gain_table,
    penalised_distance,
    tune_surface,
    with_gains,
)

EVALUATORS = ('batch', 'episode_runners')
GOAL_TIMEOUT_S = 300.0


class TunerNode(Node):
    """Runs the GA in a worker thread; the executor keeps spinning for reports and actions."""

    def __init__(self, **kwargs) -> None:
        super().__init__('tuner', **kwargs)
        text = ParameterDescriptor
        # sizes: a bad value fails at declaration, naming the parameter and its range
        self.declare_parameter('surfaces', ['wet', 'snow', 'ice'], text(description='to tune'))
        positive = ParameterDescriptor(integer_range=[IntegerRange(from_value=2, to_value=10000)])
        self.declare_parameter('population', 50, positive)
        self.declare_parameter(
            'generations',
            30,
            ParameterDescriptor(integer_range=[IntegerRange(from_value=1, to_value=10000)]),
        )
        self.declare_parameter(
            'seed',
            0,
            ParameterDescriptor(integer_range=[IntegerRange(from_value=0, to_value=2**31)]),
        )
        self.declare_parameter('output_dir', 'runs/tuner-0', text(description='gain table here'))
        self.declare_parameter('fitness', '', text(description='stop_distance | window_distance'))
        self.declare_parameter('robust', '', text(description='none | mean | worst | cvar'))
        self.declare_parameter('evaluator', 'batch', text(description='batch | episode_runners'))
        # a string array needs one element for its type to be known: [''] means none
        self.declare_parameter('episode_runners', [''], text(description='RunEpisode action names'))
        self.declare_parameter('recheck_on_graph', True, text(description='re-run the best'))
        self.declare_parameter('exit_on_done', True, text(description='shut down when done'))
        self.report_publisher = self.create_publisher(
            GenerationReport,
            'tuner/generation',
            QoSProfile(
                depth=100,
                reliability=QoSReliabilityPolicy.RELIABLE,
                durability=QoSDurabilityPolicy.TRANSIENT_LOCAL,
            ),
        )
        self.done = threading.Event()
        self.failed: str | None = None
        self.summary: dict[str, object] = {}
        self._args = self._read_arguments()
        self._clients = {
            name: ActionClient(self, RunEpisode, name) for name in self._args['episode_runners']
        }
        self._worker = threading.Thread(target=self._run, name='ga', daemon=True)
        self._worker.start()

    def _read_arguments(self) -> dict[str, object]:
        """Validate the parameters once, with a clear error naming the bad value."""
        names = (
            'surfaces',
            'population',
            'generations',
            'seed',
            'output_dir',
            'fitness',
            'robust',
            'evaluator',
            'episode_runners',
            'recheck_on_graph',
        )
        value = {name: self.get_parameter(name).value for name in names}
        surfaces = tune.parse_surfaces(','.join(value['surfaces']))
        gene_sets = [name for name in surfaces if name in GENE_SET_SECTIONS]
        if gene_sets:
            raise ConfigError(
                f'surfaces {gene_sets}: the tuner node tunes gain-table entries; '
                f'tune --surfaces {gene_sets[0]} tunes that gene set'
            )
        if value['evaluator'] not in EVALUATORS:
            raise ConfigError(f'evaluator {value["evaluator"]!r} is not one of {list(EVALUATORS)}')
        runners = [name for name in value['episode_runners'] if name]
        if value['evaluator'] == 'episode_runners' and not runners:
            raise ConfigError('evaluator episode_runners needs episode_runners: [action names]')
        value.update(surfaces=surfaces, episode_runners=runners)
        return value

    def _config(self) -> TuningConfig:
        a = self._args
        namespace = tune.build_parser().parse_args(
            [
                '--surfaces',
                ','.join(a['surfaces']),
                '--seed',
                str(a['seed']),
                '--population',
                str(a['population']),
                '--generations',
                str(a['generations']),
            ]
            + (['--fitness', a['fitness']] if a['fitness'] else [])
            + (['--robust', a['robust']] if a['robust'] else [])
        )
        return tune.configure(namespace)

    def _run(self) -> None:
        try:
            self._tune_all()
        except (ConfigError, ValueError, OSError, RuntimeError) as error:  # graph errors too
            self.failed = str(error)
            self.get_logger().error(f'tuning failed: {error}')
        finally:
            self.done.set()

    def _tune_all(self) -> None:
        config = self._config()
        runner = BatchRunner()
        scenario = runner.model.simulation.default_scenario
        output = Path(self._args['output_dir'])
        output.mkdir(parents=True, exist_ok=True)
        started = time.perf_counter()
        results: list[SurfaceTuning] = []
        for surface in self._args['surfaces']:
            base = load_controller_settings(surface=surface).controller_params('cbm')
            report = self._reporter(surface, config, started)
            if self._args['evaluator'] == 'batch':
                results.append(tune_surface(surface, config, runner, base, scenario, report))
            else:
                results.append(
                    self._tune_on_runners(surface, config, runner, base, scenario, report)
                )
        table = gain_table(results, seed=config.ga.seed)
        save_gain_table(
            output / tune.GAIN_TABLE_FILE,
            table,
            header=f'CBM gains tuned by the tuner node (seed {config.ga.seed})',
        )
        summary: dict[str, object] = {'elapsed_s': time.perf_counter() - started, 'surfaces': {}}
        for result in results:
            entry = {
                'gains': result.gains,
                'fitness': result.fitness,
                'batch': result.episode,
                'abs_off_distance_m': result.abs_off_distance_m,
            }
            if self._args['recheck_on_graph']:
                entry['graph'] = self._recheck(
                    scenario.with_changes(surface=result.surface), result, output
                )
                self.get_logger().info(
                    f'{result.surface}: best gains {result.gains}: batch '
                    f'{result.episode["braking_distance_m"]:.3f} m, graph '
                    f'{entry["graph"]["braking_distance_m"]:.3f} m'
                )
            summary['surfaces'][result.surface] = entry
        (output / tune.SUMMARY_FILE).write_text(json.dumps(summary, indent=2))
        self.summary = summary
        self.get_logger().info(
            f'wrote {output / tune.GAIN_TABLE_FILE}\n' + tune.format_summary(summary)
        )

    def _reporter(self, surface: str, config: TuningConfig, started: float):
        names = list(config.search.gene_names)

        def report(progress: GenerationProgress | GenerationResult) -> None:
            if isinstance(progress, GenerationResult):  # episode runners: no test set
                progress = GenerationProgress(
                    surface,
                    progress,
                    config.ga.generations,
                    0.0,
                    0.0,
                    progress.best_fitness_so_far,
                    math.nan,
                    {},
                )
            generation = progress.result
            elapsed = time.perf_counter() - started
            self.get_logger().info(
                f'{surface} generation {generation.generation}/{config.ga.generations}: best '
                f'{generation.best_fitness_so_far:.4f}, mean {generation.mean_fitness:.4f}, '
                f'test {progress.test_fitness:.4f}, {elapsed:.1f} s, '
                f'~{progress.remaining_s:.0f} s left'
            )
            message = GenerationReport()
            message.header.stamp = self.get_clock().now().to_msg()
            message.surface = surface
            message.generation = generation.generation
            message.generations_total = config.ga.generations
            message.best_fitness = float(generation.best_fitness_so_far)
            message.mean_fitness = float(generation.mean_fitness)
            message.gain_names = names
            message.best_gains = [float(g) for g in generation.best_genes_so_far]
            message.population_size = int(generation.population.shape[0])
            message.population = [float(g) for g in generation.population.ravel()]
            message.fitness = [float(f) if np.isfinite(f) else 1e9 for f in generation.fitness]
            message.elapsed_s = elapsed
            message.train_fitness = float(progress.train_fitness)
            message.test_fitness = float(progress.test_fitness)
            message.remaining_s = float(progress.remaining_s)
            self.report_publisher.publish(message)

        return report

    def _tune_on_runners(self, surface, config, runner, base, scenario, report) -> SurfaceTuning:
        """The GA with every candidate evaluated as a RunEpisode goal on the episode runners."""
        scenario = scenario.with_changes(surface=surface)
        space, settings = config.search, config.fitness
        windowed = settings.kind == 'window_distance'

        def evaluate(population: np.ndarray) -> np.ndarray:
            controllers = [space.controller(base, genes) for genes in population]
            episodes = self._run_goals(scenario, controllers, windowed, settings.window_s)
            return np.array(
                [
                    penalised_distance(e, scenario.stop_speed_mps, settings, windowed=windowed)
                    for e in episodes
                ]
            )

        started = time.perf_counter()
        result = GeneticAlgorithm(space.lower, space.upper, config.ga).run(evaluate, report)
        gains = space.gains(result.best_genes)
        best_controller = with_gains(base, gains, space.params)
        best = self._run_goals(scenario, [best_controller], windowed, settings.window_s)[0]
        off = self._run_goals(
            scenario, [dataclasses.replace(base, kind='none')], windowed, settings.window_s
        )[0]
        return SurfaceTuning(
            surface,
            gains,
            float(result.best_fitness),
            best,
            float(off['braking_distance_m']),
            result,
            time.perf_counter() - started,
        )

    def _run_goals(
        self,
        scenario: Scenario,
        controllers: list[ControllerParams],
        windowed: bool,
        window_s: float,
    ) -> list[dict[str, object]]:
        """Send one goal per controller, round-robin over the runners; wait for all results."""
        for name, client in self._clients.items():
            if not client.wait_for_server(timeout_sec=10.0):
                raise RuntimeError(f'episode runner {name} is not available')
        clients = list(self._clients.values())
        pending = []
        for index, controller in enumerate(controllers):
            client = clients[index % len(clients)]
            goal = episode_goal(scenario, controller, windowed, window_s)
            pending.append(client.send_goal_async(goal))
        results = []
        for future in pending:
            handle = _wait(future)
            if not handle.accepted:
                raise RuntimeError('an episode runner rejected a goal')
            results.append(_wait(handle.get_result_async()).result)
        episodes = []
        for result in results:
            if not result.success:
                raise RuntimeError(f'episode failed on the graph: {result.error}')
            episodes.append(result_kpis(result, scenario))
        return episodes

    def _recheck(self, scenario: Scenario, result: SurfaceTuning, output: Path) -> dict:
        if self._clients:
            base = load_controller_settings(surface=scenario.surface).controller_params('cbm')
            episodes = self._run_goals(scenario, [with_gains(base, result.gains)], False, 0.0)
            return episodes[0]
        return tune.recheck_on_graph(scenario, result.gains, output / f'{result.surface}-best')


def episode_goal(
    scenario: Scenario, controller: ControllerParams, windowed: bool, window_s: float
) -> RunEpisode.Goal:
    """The RunEpisode goal of one scenario and CBM controller."""
    goal = RunEpisode.Goal()
    goal.surface = scenario.surface
    goal.road_class = scenario.road_class
    goal.seed = scenario.seed
    goal.initial_speed_mps = scenario.initial_speed_mps
    goal.lever_pressure_bar = scenario.lever_pressure_bar
    goal.lever_rise_time_s = scenario.lever_rise_time_s
    goal.abs_enabled = controller.kind != 'none'
    goal.controller = controller.kind if controller.kind != 'none' else 'cbm'
    goal.k1_mps2 = controller.cbm.k1_mps2
    goal.k2_per_s = controller.cbm.k2_per_s
    goal.k3_mps2 = controller.cbm.k3_mps2
    goal.k5_mps2 = controller.cbm.k5_mps2
    goal.release_delay_s = controller.cbm.release_delay_s
    goal.stop_speed_mps = scenario.stop_speed_mps
    goal.max_duration_s = (
        min(scenario.max_duration_s, window_s) if windowed else (scenario.max_duration_s)
    )
    goal.record_bag = False
    return goal


def result_kpis(result: RunEpisode.Result, scenario: Scenario) -> dict[str, object]:
    """KPIs of a RunEpisode result, with the keys of BatchResult.episode."""
    stopped = bool(result.stopped)
    return {
        'braking_distance_m': float(result.braking_distance_m),
        'stop_time_s': float(result.stop_time_s) if stopped else None,
        'stopped': stopped,
        'locked': bool(result.locked),
        'min_slip': float(result.min_slip),
        'release_cycles': int(result.release_cycles),
        'peak_fx_n': float(result.peak_fx_n),
        'mean_decel_mps2': float(result.mean_decel_mps2),
        'end_speed_mps': scenario.stop_speed_mps if stopped else scenario.initial_speed_mps,
        'bag_path': result.bag_path,
    }


def _wait(future, timeout_s: float = GOAL_TIMEOUT_S):
    """Block the worker thread until the executor completes ``future``."""
    deadline = time.monotonic() + timeout_s
    while not future.done():
        if time.monotonic() > deadline:
            raise TimeoutError(f'no answer from an episode runner within {timeout_s} s')
        time.sleep(0.005)
    return future.result()


def main(args: list[str] | None = None) -> int:
    """Run the tuner until it is done (or Ctrl-C); exit code 1 when tuning failed."""
    rclpy.init(args=args)
    signal.signal(signal.SIGHUP, _interrupt)  # a closed terminal: as Ctrl-C
    node = None
    code = 0
    try:
        node = TunerNode()
        executor = MultiThreadedExecutor(num_threads=2)
        executor.add_node(node)
        while rclpy.ok() and not (node.done.is_set() and node.get_parameter('exit_on_done').value):
            executor.spin_once(timeout_sec=0.1)
        code = 1 if node.failed else 0
    except (ConfigError, ParameterException) as error:
        print(f'tuner: error: {error}', file=sys.stderr)
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return code


def _interrupt(signum: int, frame: object) -> None:
    """SIGHUP handler: unwind as a Ctrl-C does."""
    raise KeyboardInterrupt


if __name__ == '__main__':
    raise SystemExit(main())
