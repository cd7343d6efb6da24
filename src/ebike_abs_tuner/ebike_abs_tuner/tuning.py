"""Tuning the CBM gains per surface with the genetic algorithm (thesis section 3.1.2-3.2).

A candidate is a gene vector: ``(k1_mps2, release_delay_s)`` with ``k3 = k1`` as in the thesis
(``tie_k1_k3: true``), or ``(k1_mps2, release_delay_s, k3_mps2)`` untied. Its fitness is the
braking distance of its episode(s) on the batch runner, smaller is better:

* ``stop_distance`` (default): distance to the stop speed (thesis: 25 -> 8 km/h);
* ``window_distance``: distance covered within ``window_s`` (the thesis's 0.85 s).

A candidate whose wheel locks (relaxed slip below -0.9 for more than 50 ms) gets
``lock_penalty_m`` added; one that does not reach the stop speed within the maximum duration gets
its remaining distance extrapolated at its mean deceleration plus the same penalty. Hopeless
episodes are cut short (locked for ``cut_locked_after_s``, or beyond ``distance_cap_factor`` times
the ABS-off distance) and extrapolated the same way, which saves most of the time on ice.
With ``robust: mean`` or ``worst`` each candidate runs on every road seed x road class listed and
the fitness is the mean or worst case over them.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ebike_abs_controller.config import ConfigError, config_path, load_yaml
from ebike_abs_controller.controller import ControllerParams
from ebike_abs_controller.gain_table import SurfaceGains
from ebike_abs_plant.scenario import Scenario
from ebike_abs_tuner.batch_runner import BatchResult, BatchRunner
from ebike_abs_tuner.genetic_algorithm import (
    GaResult,
    GaSettings,
    GenerationResult,
    GeneticAlgorithm,
)

PACKAGE = 'ebike_abs_tuner'
FITNESS_KINDS = ('stop_distance', 'window_distance')
ROBUST_MODES = ('none', 'mean', 'worst')
GAIN_NAMES = ('k1_mps2', 'release_delay_s', 'k3_mps2')


@dataclass(frozen=True)
class SearchSpace:
    """Genes and their bounds."""

    tie_k1_k3: bool
    bounds: dict[str, tuple[float, float]]

    def __post_init__(self) -> None:
        for name in self.gene_names:
            if name not in self.bounds:
                raise ConfigError(f'search bounds lack {name!r}')
            low, high = self.bounds[name]
            if not (math.isfinite(low) and math.isfinite(high) and 0.0 <= low < high):
                raise ConfigError(
                    f'search bounds of {name}: [{low}, {high}] is not 0 <= low < high'
                )

    @property
    def gene_names(self) -> tuple[str, ...]:
        """Names of the genes, in gene order."""
        return GAIN_NAMES[:2] if self.tie_k1_k3 else GAIN_NAMES

    @property
    def lower(self) -> np.ndarray:
        """Lower bounds (D,)."""
        return np.array([self.bounds[name][0] for name in self.gene_names])

    @property
    def upper(self) -> np.ndarray:
        """Upper bounds (D,)."""
        return np.array([self.bounds[name][1] for name in self.gene_names])

    def gains(self, genes: np.ndarray) -> dict[str, float]:
        """Gains of one gene vector (D,): k1_mps2, k3_mps2 and release_delay_s."""
        values = dict(zip(self.gene_names, (float(g) for g in genes), strict=True))
        values.setdefault('k3_mps2', values['k1_mps2'])
        return values


@dataclass(frozen=True)
class FitnessSettings:
    """How a candidate's episodes become one number (see the module docstring)."""

    kind: str = 'stop_distance'
    window_s: float = 0.85
    lock_penalty_m: float = 50.0
    cut_locked_after_s: float = 0.2
    distance_cap_factor: float = 2.0
    robust: str = 'none'
    road_seeds: tuple[int, ...] = (0,)
    road_classes: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.kind not in FITNESS_KINDS:
            raise ConfigError(f'fitness kind {self.kind!r} is not one of {list(FITNESS_KINDS)}')
        if self.robust not in ROBUST_MODES:
            raise ConfigError(f'robust {self.robust!r} is not one of {list(ROBUST_MODES)}')
        for name in ('window_s', 'lock_penalty_m', 'cut_locked_after_s', 'distance_cap_factor'):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not value >= 0.0:
                raise ConfigError(f'fitness {name} = {value!r} must be a number >= 0')
        if self.kind == 'window_distance' and not self.window_s > 0.0:
            raise ConfigError(f'window_distance needs window_s > 0, got {self.window_s!r}')
        if not self.road_seeds:
            raise ConfigError('fitness road_seeds must list at least one seed')


@dataclass(frozen=True)
class TuningConfig:
    """``config/ga.yaml``: GA settings, search space and fitness."""

    ga: GaSettings
    search: SearchSpace
    fitness: FitnessSettings


def load_tuning_config(path: str | Path | None = None) -> TuningConfig:
    """Load :class:`TuningConfig` (default: the installed ``config/ga.yaml``)."""
    path = Path(path) if path is not None else config_path(PACKAGE, 'ga.yaml')
    data = load_yaml(path)
    try:
        ga = GaSettings.from_mapping(data['ga'])
        search = data['search']
        bounds = {name: tuple(float(v) for v in pair) for name, pair in search['bounds'].items()}
        space = SearchSpace(tie_k1_k3=bool(search['tie_k1_k3']), bounds=bounds)
        fitness_data = dict(data['fitness'])
        for key in ('road_seeds', 'road_classes'):
            if key in fitness_data:
                fitness_data[key] = tuple(fitness_data[key])
        fitness = FitnessSettings(**fitness_data)
    except KeyError as error:
        raise ConfigError(f'{path}: missing key {error}') from None
    except (TypeError, ValueError) as error:
        raise ConfigError(f'{path}: {error}') from None
    return TuningConfig(ga=ga, search=space, fitness=fitness)


def with_gains(base: ControllerParams, gains: dict[str, float]) -> ControllerParams:
    """``base`` (a CBM controller) with the gains k1_mps2, k3_mps2, release_delay_s replaced."""
    return dataclasses.replace(base, cbm=dataclasses.replace(base.cbm, **gains))


class CandidateFitness:
    """Fitness of a whole population at once on the batch runner.

    Parameters
    ----------
    runner : BatchRunner
    scenario : the surface's base scenario (its road seed and class are varied when robust)
    base_controller : CBM controller settings the genes are written into
    space, fitness : search space and fitness settings
    """

    def __init__(
        self,
        runner: BatchRunner,
        scenario: Scenario,
        base_controller: ControllerParams,
        space: SearchSpace,
        fitness: FitnessSettings,
    ) -> None:
        self.runner = runner
        self.space = space
        self.settings = fitness
        self.base_controller = base_controller
        classes = fitness.road_classes or (scenario.road_class,)
        seeds = fitness.road_seeds if fitness.robust != 'none' else (scenario.seed,)
        if fitness.robust == 'none':
            classes = (scenario.road_class,)
        self.scenarios = [
            scenario.with_changes(road_class=road, seed=seed) for road in classes for seed in seeds
        ]
        self.window_s = fitness.window_s if fitness.kind == 'window_distance' else 0.0
        abs_off = dataclasses.replace(base_controller, kind='none')
        reference = runner.run(self.scenarios, [abs_off], window_s=self.window_s)
        self.abs_off_distance_m = reference.braking_distance_m
        self.last_results: list[BatchResult] = []

    def __call__(self, population: np.ndarray) -> np.ndarray:
        """Fitness (N,) of ``population`` (N, D); smaller is better."""
        controllers = [with_gains(self.base_controller, self.space.gains(g)) for g in population]
        per_scenario = np.empty((len(self.scenarios), len(controllers)))
        self.last_results = []
        for s, scenario in enumerate(self.scenarios):
            result = self.runner.run(
                [scenario],
                controllers,
                window_s=self.window_s,
                lock_abort_s=self.settings.cut_locked_after_s or math.inf,
                distance_cap_m=(
                    self.settings.distance_cap_factor * self.abs_off_distance_m[s]
                    if self.settings.distance_cap_factor > 0.0 and self.window_s == 0.0
                    else math.inf
                ),
            )
            self.last_results.append(result)
            per_scenario[s] = self.score(result)
        if self.settings.robust == 'worst':
            return per_scenario.max(axis=0)
        return per_scenario.mean(axis=0)

    def score(self, result: BatchResult) -> np.ndarray:
        """Penalised distance (N,) of one batch (see the module docstring)."""
        return np.array(
            [
                penalised_distance(
                    result.episode(i),
                    result.scenarios[i].stop_speed_mps,
                    self.settings,
                    windowed=self.window_s > 0.0,
                )
                for i in range(result.kpis.shape[0])
            ]
        )


def penalised_distance(
    episode: dict, stop_speed_mps: float, settings: FitnessSettings, *, windowed: bool
) -> float:
    """Fitness of one episode's KPIs (batch runner or graph): distance plus penalties.

    ``episode`` has the keys of :meth:`BatchResult.episode` (braking_distance_m, locked, stopped,
    cut_short, end_speed_mps, mean_decel_mps2).
    """
    distance = float(episode['braking_distance_m'])
    penalty = settings.lock_penalty_m if episode['locked'] else 0.0
    if not windowed and not episode['stopped']:
        if not episode.get('cut_short', False):
            decel = max(float(episode['mean_decel_mps2']), 0.1)
            remaining = float(episode['end_speed_mps']) ** 2 - stop_speed_mps**2
            distance += max(remaining, 0.0) / (2.0 * decel)
        penalty = settings.lock_penalty_m
    return distance + penalty


@dataclass(frozen=True)
class SurfaceTuning:
    """Result of tuning one surface."""

    surface: str
    gains: dict[str, float]
    fitness: float
    episode: dict[str, float | int | bool]  # KPIs of the best candidate on the base scenario
    abs_off_distance_m: float
    ga: GaResult
    elapsed_s: float


def tune_surface(
    surface: str,
    config: TuningConfig,
    runner: BatchRunner,
    base_controller: ControllerParams,
    scenario: Scenario,
    on_generation: Callable[[GenerationResult], None] | None = None,
) -> SurfaceTuning:
    """Run the GA for ``surface`` and re-run its best candidate once for its KPIs."""
    started = time.perf_counter()
    scenario = scenario.with_changes(surface=surface)
    fitness = CandidateFitness(runner, scenario, base_controller, config.search, config.fitness)
    algorithm = GeneticAlgorithm(config.search.lower, config.search.upper, config.ga)
    result = algorithm.run(fitness, on_generation)
    gains = config.search.gains(result.best_genes)
    best = runner.run(
        [scenario], [with_gains(base_controller, gains)], window_s=fitness.window_s
    ).episode(0)
    return SurfaceTuning(
        surface=surface,
        gains=gains,
        fitness=float(result.best_fitness),
        episode=best,
        abs_off_distance_m=float(fitness.abs_off_distance_m[0]),
        ga=result,
        elapsed_s=time.perf_counter() - started,
    )


def gain_table(results: Sequence[SurfaceTuning], seed: int | None) -> dict[str, SurfaceGains]:
    """The per-surface gain table (like thesis table 3.4) of tuning results."""
    return {
        r.surface: SurfaceGains(
            k1_mps2=round(r.gains['k1_mps2'], 3),
            k3_mps2=round(r.gains['k3_mps2'], 3),
            release_delay_s=round(r.gains['release_delay_s'], 4),
            source='GA (ebike_abs_tuner tune)',
            seed=seed,
            fitness=round(r.fitness, 4),
        )
        for r in results
    }
