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
Robust tuning (``robust: mean | worst | cvar``): each candidate runs on every training scenario
of the surface (:mod:`ebike_abs_tuner.scenario_distribution`, ``scenarios.train`` of
``config/ga.yaml``, >= 20 per surface) and is scored per scenario, dimensionless:

    score = d / d_bound + w_deep * t_deep / t_stop + w_off * max(0, d / d_off - 1)
            (+ pitch_over_penalty if the bike pitched over)
            (+ rear_lift_penalty if the rear wheel lifted more than rear_lift_limit_m)

with ``d_bound`` the scenario's supply bound (:mod:`ebike_abs_tuner.supply_bound`), ``t_deep`` the
time at slip below -0.5 (dry, wet) or -0.9 (snow, ice), ``d_off`` the ABS-off stop (left out when
ABS off pitched over: no yardstick then), the rear-lift limit issue 11's 5 cm (a stop that lifts
the rear wheel 30 cm without pitching over is no success either). The supply bounds and ABS-off
stops of the scenarios are computed once; every candidate sees the same scenarios (common random
numbers), and hopeless episodes are cut short as above. The scores are aggregated over the
scenarios as their mean, their worst, or (default) their CVaR: the mean of the worst
``cvar_fraction`` (20 %). CVaR is the choice because the mean lets a candidate buy a few locked or
longer-than-ABS-off stops with many slightly shorter ones, which is exactly the overfitting a
robust tune must avoid, while the worst case alone hangs the whole search on one scenario (often
one no gain can fix) and is noisy. The test scenarios (``scenarios.test``) are never scored during
the search; their KPIs are reported.

A gene set may carry a **constraint** (``flat_constraint`` of section ``lift_off``: issue 11's
flat acceptance): stops on the flat road (lever steps at given speeds, each surface of the set)
added to the training scenarios, scored like every other, plus ``penalty`` when the stop breaks
the constraint: longer than ``bound_ratio_limit`` x its supply bound, pitched over, or the rear
wheel lifted more than ``rear_lift_limit_m``. A gene set may also put the base controller's own
values (the hand-set settings) into the GA's first generation (``seed_with_base``).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ebike_abs_controller.config import ConfigError, config_path, load_yaml
from ebike_abs_controller.controller import ControllerParams, ControllerSettings
from ebike_abs_controller.gain_table import SurfaceGains
from ebike_abs_plant.road import FLAT
from ebike_abs_plant.scenario import Scenario
from ebike_abs_tuner.batch_runner import (
    K_CUT_SHORT,
    K_DISTANCE_M,
    K_END_SPEED_MPS,
    K_END_TIME_S,
    K_LOCKED,
    K_LOCKED_TIME_S,
    K_MAX_REAR_LIFT_M,
    K_MEAN_DECEL_MPS2,
    K_NEAR_LOCK_TIME_S,
    K_PITCH_OVER,
    K_STOPPED,
    LOCK_SLIP,
    BatchResult,
    BatchRunner,
)
from ebike_abs_tuner.genetic_algorithm import (
    GaResult,
    GaSettings,
    GenerationResult,
    GeneticAlgorithm,
)
from ebike_abs_tuner.scenario_distribution import SplitSettings, check_disjoint, scenario_sets
from ebike_abs_tuner.supply_bound import supply_bound

PACKAGE = 'ebike_abs_tuner'
FITNESS_KINDS = ('stop_distance', 'window_distance')
ROBUST_MODES = ('none', 'mean', 'worst', 'cvar')
DEEP_SLIP = {'dry': -0.5, 'wet': -0.5, 'snow': -0.9, 'ice': -0.9}  # issue 10's thresholds
GAIN_NAMES = ('k1_mps2', 'release_delay_s', 'k3_mps2')
# tune_surface's names for settings of the adaptive controller (surface auto) that hold one value
# for every surface, each the section of config/ga.yaml holding its gene set: the shared settings
# of the bike pipeline and the lift-off protection's thresholds
AUTO = 'auto'
LIFT_OFF = 'lift_off'
GENE_SET_SECTIONS = {AUTO: 'shared', LIFT_OFF: 'lift_off'}


@dataclass(frozen=True)
class SearchSpace:
    """Genes and their bounds: a list of controller settings (``search`` of config/ga.yaml).

    Each gene is a field of :class:`~ebike_abs_controller.controller.ControllerSettings` (the
    ``cbm`` node's parameters); its value is written into the same-named field of the resolved
    :class:`~ebike_abs_controller.controller.ControllerParams` (searched through its nested
    settings), or into the field ``params`` names for it (``estimator.window_samples``).
    Whole-number fields are rounded. With ``tie_k1_k3`` the gene ``k3_mps2`` follows ``k1_mps2``
    (the thesis's table 3.4 has k1 = k3) instead of being searched.
    """

    tie_k1_k3: bool
    bounds: dict[str, tuple[float, float]]
    genes: tuple[str, ...] = GAIN_NAMES
    params: dict[str, str] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        settings = {f.name for f in dataclasses.fields(ControllerSettings)}
        unknown = [name for name in self.genes if name not in settings]
        if unknown:
            raise ConfigError(f'search genes {unknown} are not controller settings')
        if self.tie_k1_k3 and 'k1_mps2' not in self.genes:
            raise ConfigError('tie_k1_k3 needs the gene k1_mps2')
        ranges = {f.name: f.metadata for f in dataclasses.fields(ControllerSettings)}
        for name in self.gene_names:
            if name not in self.bounds:
                raise ConfigError(f'search bounds lack {name!r}')
            low, high = self.bounds[name]
            if not (math.isfinite(low) and math.isfinite(high) and low < high):
                raise ConfigError(f'search bounds of {name}: [{low}, {high}] is not low < high')
            minimum, maximum = ranges[name].get('minimum'), ranges[name].get('maximum')
            if (minimum is not None and low < minimum) or (maximum is not None and high > maximum):
                raise ConfigError(
                    f"search bounds of {name}: [{low}, {high}] leave the setting's range "
                    f'[{minimum}, {maximum}]'
                )

    @property
    def gene_names(self) -> tuple[str, ...]:
        """Names of the genes searched, in gene order."""
        return tuple(g for g in self.genes if not (self.tie_k1_k3 and g == 'k3_mps2'))

    @property
    def lower(self) -> np.ndarray:
        """Lower bounds (D,)."""
        return np.array([self.bounds[name][0] for name in self.gene_names])

    @property
    def upper(self) -> np.ndarray:
        """Upper bounds (D,)."""
        return np.array([self.bounds[name][1] for name in self.gene_names])

    def gains(self, genes: np.ndarray) -> dict[str, float]:
        """Settings of one gene vector (D,) by name (k3_mps2 = k1_mps2 when tied)."""
        values = dict(zip(self.gene_names, (float(g) for g in genes), strict=True))
        if self.tie_k1_k3:
            values['k3_mps2'] = values['k1_mps2']
        return values

    def controller(self, base: ControllerParams, genes: np.ndarray) -> ControllerParams:
        """``base`` with the settings of one gene vector written in."""
        return with_gains(base, self.gains(genes), self.params)

    def genes_of(self, params: ControllerParams) -> np.ndarray:
        """The gene vector (D,) of the settings ``params`` holds (the inverse of controller)."""
        values = []
        for name in self.gene_names:
            value: object = params
            for part in _gene_path(params, name, self.params).split('.'):
                value = getattr(value, part)
            values.append(float(value))
        return np.array(values)


@dataclass(frozen=True)
class FitnessSettings:
    """How a candidate's episodes become one number (see the module docstring)."""

    kind: str = 'stop_distance'
    window_s: float = 0.85
    lock_penalty_m: float = 50.0
    cut_locked_after_s: float = 0.2
    distance_cap_factor: float = 2.0
    robust: str = 'cvar'
    cvar_fraction: float = 0.2
    deep_slip_penalty: float = 2.0
    abs_off_penalty: float = 5.0
    pitch_over_penalty: float = 10.0
    rear_lift_penalty: float = 5.0
    rear_lift_limit_m: float = 0.05  # issue 11: the rear wheel lifts at most 5 cm

    def __post_init__(self) -> None:
        if self.kind not in FITNESS_KINDS:
            raise ConfigError(f'fitness kind {self.kind!r} is not one of {list(FITNESS_KINDS)}')
        if self.robust not in ROBUST_MODES:
            raise ConfigError(f'robust {self.robust!r} is not one of {list(ROBUST_MODES)}')
        for name in (
            'window_s',
            'lock_penalty_m',
            'cut_locked_after_s',
            'distance_cap_factor',
            'deep_slip_penalty',
            'abs_off_penalty',
            'pitch_over_penalty',
            'rear_lift_penalty',
            'rear_lift_limit_m',
        ):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not value >= 0.0:
                raise ConfigError(f'fitness {name} = {value!r} must be a number >= 0')
        if self.kind == 'window_distance' and not self.window_s > 0.0:
            raise ConfigError(f'window_distance needs window_s > 0, got {self.window_s!r}')
        if not 0.0 < self.cvar_fraction <= 1.0:
            raise ConfigError(f'fitness cvar_fraction = {self.cvar_fraction!r} not in (0, 1]')


@dataclass(frozen=True)
class FlatStopConstraint:
    """Issue 11's flat acceptance as constrained training stops (``lift_off.flat_constraint``).

    Each of ``stops`` (initial speed [km/h], lever step [bar]) on the flat road, two-wheel model,
    on every surface of the gene set, joins the training scenarios; a candidate whose stop is
    longer than ``bound_ratio_limit`` x its (pitch-safe) supply bound, pitches over or lifts the
    rear wheel beyond the fitness's ``rear_lift_limit_m`` gets ``penalty`` on that stop's score.
    """

    stops: tuple[tuple[float, float], ...]
    bound_ratio_limit: float = 1.05  # issue 11: each flat stop <= 1.05 x its pitch-safe bound
    penalty: float = 50.0

    def __post_init__(self) -> None:
        if not self.stops or any(len(stop) != 2 for stop in self.stops):
            raise ConfigError(f'flat_constraint stops {self.stops!r}: [[speed km/h, bar], ...]')
        for speed_kmh, lever_bar in self.stops:
            if not (9.0 < speed_kmh <= 120.0 and 0.0 < lever_bar <= 300.0):
                raise ConfigError(
                    f'flat_constraint stop [{speed_kmh}, {lever_bar}]: speed in (9, 120] km/h, '
                    'lever in (0, 300] bar'
                )
        if not (math.isfinite(self.bound_ratio_limit) and self.bound_ratio_limit >= 1.0):
            raise ConfigError(
                f'flat_constraint bound_ratio_limit {self.bound_ratio_limit!r} must be >= 1'
            )
        if not (math.isfinite(self.penalty) and self.penalty > 0.0):
            raise ConfigError(f'flat_constraint penalty {self.penalty!r} must be > 0')

    def scenarios(self, surfaces: Sequence[str], base: Scenario) -> tuple[Scenario, ...]:
        """The constrained stops: ``base`` on the flat road with each lever step, per surface."""
        return tuple(
            base.with_changes(
                surface=surface,
                road_class=FLAT,
                model='two_wheel',
                initial_speed_kmh=float(speed_kmh),
                lever_pressure_bar=float(lever_bar),
                lever_rise_time_s=0.0,
            )
            for surface in surfaces
            for speed_kmh, lever_bar in self.stops
        )


@dataclass(frozen=True)
class GeneSet:
    """Settings every surface shares, tuned with ``surface: auto`` (a section like ``shared``).

    ``space``: the genes; ``surfaces``: the surfaces whose training scenarios score them together;
    ``constraint``: constrained training stops added to them; ``seed_with_base``: the base
    controller's values (the hand-set settings) are an individual of the first generation.
    """

    space: SearchSpace
    surfaces: tuple[str, ...]
    constraint: FlatStopConstraint | None = None
    seed_with_base: bool = False

    def __post_init__(self) -> None:
        unknown = [name for name in self.surfaces if name not in DEEP_SLIP]
        if not self.surfaces or unknown:
            raise ConfigError(
                f'gene set surfaces {list(self.surfaces)}: unknown {unknown or "(empty)"}'
            )


@dataclass(frozen=True)
class TuningConfig:
    """``config/ga.yaml``: GA settings, search space and fitness."""

    ga: GaSettings
    search: SearchSpace
    fitness: FitnessSettings
    train: SplitSettings
    test: SplitSettings
    # the gene sets of surface auto by section name (GENE_SET_SECTIONS): shared (the bike
    # pipeline's settings), lift_off (the lift-off protection's thresholds)
    gene_sets: Mapping[str, GeneSet] = dataclasses.field(default_factory=dict)

    def gene_set(self, target: str) -> GeneSet:
        """The gene set tuned as ``target`` (:data:`AUTO` or :data:`LIFT_OFF`)."""
        section = GENE_SET_SECTIONS[target]
        if section not in self.gene_sets or self.fitness.robust == 'none':
            raise ConfigError(
                f'{target} needs the section {section} (genes, bounds, surfaces) of '
                'config/ga.yaml and a robust fitness'
            )
        return self.gene_sets[section]

    def search_space(self, target: str) -> SearchSpace:
        """The genes tuned as ``target``: a gene set's (:meth:`gene_set`), else a surface's."""
        return self.gene_set(target).space if target in GENE_SET_SECTIONS else self.search


def load_tuning_config(path: str | Path | None = None) -> TuningConfig:
    """Load :class:`TuningConfig` (default: the installed ``config/ga.yaml``)."""
    path = Path(path) if path is not None else config_path(PACKAGE, 'ga.yaml')
    data = load_yaml(path)
    try:
        ga = GaSettings.from_mapping(data['ga'])
        search = data['search']
        bounds = {name: tuple(float(v) for v in pair) for name, pair in search['bounds'].items()}
        space = SearchSpace(
            tie_k1_k3=bool(search['tie_k1_k3']),
            bounds=bounds,
            genes=tuple(search.get('genes', GAIN_NAMES)),
            params=dict(search.get('params') or {}),
        )
        gene_sets = {
            name: _gene_set(data[name], f'{path}:{name}')
            for name in GENE_SET_SECTIONS.values()
            if data.get(name)
        }
        fitness = FitnessSettings(**data['fitness'])
        train = SplitSettings.from_mapping(data['scenarios']['train'], f'{path}:scenarios.train')
        test = SplitSettings.from_mapping(data['scenarios']['test'], f'{path}:scenarios.test')
        check_disjoint(train, test)
    except KeyError as error:
        raise ConfigError(f'{path}: missing key {error}') from None
    except ConfigError:
        raise
    except (TypeError, ValueError) as error:
        raise ConfigError(f'{path}: {error}') from None
    return TuningConfig(
        ga=ga,
        search=space,
        fitness=fitness,
        train=train,
        test=test,
        gene_sets=gene_sets,
    )


def _gene_set(section: Mapping, where: str) -> GeneSet:
    """A gene-set section of config/ga.yaml.

    Keys: ``genes``, ``params``, ``bounds``, ``surfaces``, optional ``flat_constraint`` and
    ``seed_with_base``.
    """
    try:
        constraint = section.get('flat_constraint')
        seed_with_base = section.get('seed_with_base', False)
        if not isinstance(seed_with_base, bool):
            raise ConfigError(f'seed_with_base {seed_with_base!r} must be true or false')
        return GeneSet(
            space=SearchSpace(
                tie_k1_k3=False,
                bounds={
                    name: tuple(float(v) for v in pair) for name, pair in section['bounds'].items()
                },
                genes=tuple(section['genes']),
                params=dict(section.get('params') or {}),
            ),
            surfaces=tuple(section['surfaces']),
            constraint=None
            if constraint is None
            else FlatStopConstraint(
                stops=tuple(tuple(float(v) for v in stop) for stop in constraint['stops']),
                bound_ratio_limit=float(constraint['bound_ratio_limit']),
                penalty=float(constraint['penalty']),
            ),
            seed_with_base=seed_with_base,
        )
    except KeyError as error:
        raise ConfigError(f'{where}: missing key {error}') from None
    except ConfigError as error:
        raise ConfigError(f'{where}: {error}') from None


def with_gains(
    base: ControllerParams, gains: Mapping[str, float], params: Mapping[str, str] | None = None
) -> ControllerParams:
    """``base`` with the settings ``gains`` (name to value) written into its fields.

    A name goes to the field ``params[name]`` (a dotted path such as ``estimator.window_samples``)
    or to the same-named field of ``base`` or of one of its nested settings; whole-number fields
    are rounded. Raises ConfigError for a name with no such field.
    """
    changes = [(_gene_path(base, name, params).split('.'), value) for name, value in gains.items()]
    return _replaced(base, changes)


def _gene_path(base: ControllerParams, name: str, params: Mapping[str, str] | None) -> str:
    """Dotted path of the field gene ``name`` sets: ``params[name]`` if given, else found."""
    return (params or {}).get(name) or _field_path(base, name)


def _field_path(params: object, name: str) -> str:
    """Dotted path of the field ``name`` in ``params`` or its nested dataclasses."""
    names = {f.name for f in dataclasses.fields(params)}
    if name in names:
        return name
    for field in dataclasses.fields(params):
        value = getattr(params, field.name)
        if dataclasses.is_dataclass(value) and name in {f.name for f in dataclasses.fields(value)}:
            return f'{field.name}.{name}'
    raise ConfigError(
        f'gene {name!r}: no such field in the controller parameters (give its path in '
        'search.params of config/ga.yaml)'
    )


def _replaced(params: object, changes: list[tuple[list[str], float]]) -> object:
    """``params`` with the field at each path of ``changes`` set to its value.

    Whole-number fields are rounded. One ``dataclasses.replace`` per changed dataclass (each
    checks its ranges again, and a GA generation writes the genes of every candidate), so the
    ranges are checked on the settings as a whole, not on a half-changed intermediate.
    """
    nested: dict[str, list[tuple[list[str], float]]] = {}
    values: dict[str, object] = {}
    for path, value in changes:
        head = path[0]
        if len(path) > 1:
            nested.setdefault(head, []).append((path[1:], value))
            continue
        current = getattr(params, head)
        if isinstance(current, int) and not isinstance(current, bool):
            value = int(round(value))
        values[head] = value
    for head, inner in nested.items():
        values[head] = _replaced(getattr(params, head), inner)
    return dataclasses.replace(params, **values)


class ScenarioScorer:
    """Scores of controllers on a fixed scenario set against its supply bounds (robust fitness).

    The supply bound and the ABS-off stop of every scenario are computed once, here; each
    population then runs as one batch of (scenarios x candidates) episodes, every candidate on
    the same scenarios (common random numbers). ``constrained`` scenarios (appended after
    ``scenarios``) also carry the penalty of ``constraint``.
    """

    def __init__(
        self,
        runner: BatchRunner,
        scenarios: Sequence[Scenario],
        abs_off: ControllerParams,
        settings: FitnessSettings,
        constraint: FlatStopConstraint | None = None,
        constrained: Sequence[Scenario] = (),
    ) -> None:
        if constrained and constraint is None:
            raise ConfigError('constrained scenarios need their constraint')
        self.runner = runner
        self.scenarios = (*scenarios, *constrained)
        self.settings = settings
        self.constraint = constraint
        self.constrained = np.arange(len(self.scenarios)) >= len(scenarios)
        self.bound_m = supply_bound(runner, self.scenarios).braking_distance_m
        off = runner.run(self.scenarios, [abs_off])
        self.abs_off_m = off.braking_distance_m
        self.abs_off_pitched_over = off.kpis[:, K_PITCH_OVER] > 0.5
        self.deep_slip = np.array([DEEP_SLIP[s.surface] for s in self.scenarios])

    def run(self, controllers: Sequence[ControllerParams]) -> BatchResult:
        """All (scenario, controller) episodes, scenario-major: row s * N + n."""
        count = len(controllers)
        # each episode's own cap: a multiple of its scenario's ABS-off stop or bound (one cap per
        # batch, the largest, kept the hopeless short stops running as long as an ice stop)
        cap = self.settings.distance_cap_factor * np.maximum(self.abs_off_m, self.bound_m)
        return self.runner.run(
            [s for s in self.scenarios for _ in range(count)],
            [c for _ in self.scenarios for c in controllers],
            lock_abort_s=self.settings.cut_locked_after_s or math.inf,
            distance_cap_m=np.repeat(cap, count)
            if self.settings.distance_cap_factor > 0
            else math.inf,
        )

    def scores(self, result: BatchResult) -> np.ndarray:
        """Per-scenario scores (S, N) of a :meth:`run` result (see the module docstring)."""
        kpis = result.kpis.reshape(len(self.scenarios), -1, result.kpis.shape[1])
        distance = kpis[:, :, K_DISTANCE_M]
        stopped = kpis[:, :, K_STOPPED] > 0.5
        cut = kpis[:, :, K_CUT_SHORT] > 0.5
        # not stopped within the maximum duration: the rest extrapolated at the mean deceleration
        remaining = np.maximum(
            kpis[:, :, K_END_SPEED_MPS] ** 2
            - np.array([s.stop_speed_mps**2 for s in self.scenarios])[:, None],
            0.0,
        ) / (2.0 * np.maximum(kpis[:, :, K_MEAN_DECEL_MPS2], 0.1))
        distance = np.where(~stopped & ~cut, distance + remaining, distance)
        epsilon = distance / self.bound_m[:, None]
        longer = np.where(
            self.abs_off_pitched_over[:, None],
            0.0,
            np.maximum(distance / self.abs_off_m[:, None] - 1.0, 0.0),
        )
        settings = self.settings
        pitched, lifted = self._unsafe(kpis)
        return (
            epsilon
            + settings.deep_slip_penalty * self._deep_fraction(kpis)
            + settings.abs_off_penalty * longer
            + settings.pitch_over_penalty * pitched
            + settings.rear_lift_penalty * lifted
            + (self.constraint.penalty if self.constraint else 0.0)
            * self.violations(epsilon, pitched | lifted)
        )

    def violations(self, epsilon: np.ndarray, unsafe: np.ndarray) -> np.ndarray:
        """Which (scenario, candidate) pairs (S, N) break the constraint (none without one).

        A constrained stop breaks it when longer than its bound ratio limit, or ``unsafe``
        (pitched over or the rear lifted beyond the limit).
        """
        if self.constraint is None:
            return np.zeros_like(epsilon, dtype=bool)
        over = epsilon > self.constraint.bound_ratio_limit
        return self.constrained[:, None] & (over | unsafe)

    def _deep_fraction(self, kpis: np.ndarray) -> np.ndarray:
        """Fraction (S, N) of each stop at deep slip, from ``kpis`` (S, N, K).

        Deep: below -0.9 on snow and ice, below -0.5 on dry and wet.
        """
        locked = self.deep_slip[:, None] <= LOCK_SLIP
        deep_s = np.where(locked, kpis[:, :, K_LOCKED_TIME_S], kpis[:, :, K_NEAR_LOCK_TIME_S])
        return deep_s / np.maximum(kpis[:, :, K_END_TIME_S], 1e-3)

    def _unsafe(self, kpis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(pitched over, rear lifted beyond ``rear_lift_limit_m``), each (S, N).

        ``kpis``: (S, N, K), as in :meth:`scores`.
        """
        return (
            kpis[:, :, K_PITCH_OVER] > 0.5,
            kpis[:, :, K_MAX_REAR_LIFT_M] > self.settings.rear_lift_limit_m,
        )

    def aggregate(self, scores: np.ndarray) -> np.ndarray:
        """Scores (S, N) over the scenarios by the robust mode: (N,).

        A set of several surfaces (surface auto) is aggregated per surface (the surface a
        scenario starts on) and the surfaces' results averaged: every surface counts alike,
        instead of the worst 20 % of all scenarios being one surface's that no shared setting
        moves.
        """
        surfaces = np.array([s.surface for s in self.scenarios])
        return np.mean(
            [self._aggregate(scores[surfaces == name]) for name in np.unique(surfaces)], axis=0
        )

    def _aggregate(self, scores: np.ndarray) -> np.ndarray:
        mode = self.settings.robust
        if mode == 'worst':
            return scores.max(axis=0)
        if mode == 'cvar':
            tail = max(1, math.ceil(self.settings.cvar_fraction * scores.shape[0]))
            return np.sort(scores, axis=0)[-tail:].mean(axis=0)
        return scores.mean(axis=0)

    def kpis(self, controller: ControllerParams) -> dict[str, float | int]:
        """Report KPIs of one controller on this set: epsilon, deep slip, against ABS off."""
        result = self.run([controller])
        scores = self.scores(result)[:, 0]
        kpis = result.kpis
        epsilon = kpis[:, K_DISTANCE_M] / self.bound_m
        deep_fraction = self._deep_fraction(kpis[:, None, :])[:, 0]
        pitched, lifted = (flags[:, 0] for flags in self._unsafe(kpis[:, None, :]))
        ratio_off = kpis[:, K_DISTANCE_M] / self.abs_off_m
        comparable = ~self.abs_off_pitched_over
        return {
            'scenarios': len(self.scenarios),
            'fitness': float(self.aggregate(scores[:, None])[0]),
            'epsilon_mean': float(epsilon.mean()),
            'epsilon_worst': float(epsilon.max()),
            'supply_bound_mean_m': float(self.bound_m.mean()),
            'distance_mean_m': float(kpis[:, K_DISTANCE_M].mean()),
            'abs_off_mean_m': float(self.abs_off_m.mean()),
            'longer_than_abs_off': int(np.count_nonzero(comparable & (ratio_off > 1.0))),
            'worst_vs_abs_off': float(ratio_off[comparable].max()) if comparable.any() else 0.0,
            'deep_slip_fraction_mean': float(deep_fraction.mean()),
            'deep_slip_fraction_worst': float(deep_fraction.max()),
            'locked': int(np.count_nonzero(kpis[:, K_LOCKED] > 0.5)),
            'pitch_over': int(np.count_nonzero(pitched)),
            'max_rear_lift_m': float(kpis[:, K_MAX_REAR_LIFT_M].max()),
            'rear_lift_over_limit': int(np.count_nonzero(lifted)),
            'constrained': int(np.count_nonzero(self.constrained)),
            'constraint_violations': int(
                np.count_nonzero(self.violations(epsilon[:, None], (pitched | lifted)[:, None]))
            ),
            'constrained_bound_ratio_worst': float(epsilon[self.constrained].max())
            if self.constrained.any()
            else math.nan,
        }


class CandidateFitness:
    """Fitness of a whole population at once on the batch runner.

    Parameters
    ----------
    runner : BatchRunner
    scenario : the surface's base scenario (robust none: the only one scored)
    base_controller : CBM controller settings the genes are written into
    space, fitness : search space and fitness settings
    train : the surface's training scenarios (robust modes)
    constraint, constrained : constrained training stops and their constraint (robust modes)
    """

    def __init__(
        self,
        runner: BatchRunner,
        scenario: Scenario,
        base_controller: ControllerParams,
        space: SearchSpace,
        fitness: FitnessSettings,
        train: Sequence[Scenario] = (),
        constraint: FlatStopConstraint | None = None,
        constrained: Sequence[Scenario] = (),
    ) -> None:
        self.runner = runner
        self.space = space
        self.settings = fitness
        self.base_controller = base_controller
        self.scenario = scenario
        self.window_s = fitness.window_s if fitness.kind == 'window_distance' else 0.0
        abs_off = dataclasses.replace(base_controller, kind='none')
        self.scorer: ScenarioScorer | None = None
        if fitness.robust != 'none':
            if not train:
                raise ConfigError(f'robust {fitness.robust!r} needs training scenarios')
            self.scorer = ScenarioScorer(
                runner, train, abs_off, fitness, constraint=constraint, constrained=constrained
            )
        reference = runner.run([scenario], [abs_off], window_s=self.window_s)
        self.abs_off_distance_m = reference.braking_distance_m

    def __call__(self, population: np.ndarray) -> np.ndarray:
        """Fitness (N,) of ``population`` (N, D); smaller is better."""
        controllers = [self.space.controller(self.base_controller, g) for g in population]
        if self.scorer is not None:
            return self.scorer.aggregate(self.scorer.scores(self.scorer.run(controllers)))
        result = self.runner.run(
            [self.scenario],
            controllers,
            window_s=self.window_s,
            lock_abort_s=self.settings.cut_locked_after_s or math.inf,
            distance_cap_m=(
                self.settings.distance_cap_factor * self.abs_off_distance_m[0]
                if self.settings.distance_cap_factor > 0.0 and self.window_s == 0.0
                else math.inf
            ),
        )
        return self.score(result)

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
    cut_short, end_speed_mps, mean_decel_mps2, pitch_over). A stop that pitches the rider over
    (two-wheel model; it may have reached the stop speed first, with the rear in the air) gets
    ``lock_penalty_m`` like a locked wheel.
    """
    distance = float(episode['braking_distance_m'])
    penalty = settings.lock_penalty_m if episode['locked'] else 0.0
    if episode.get('pitch_over', False):
        penalty += settings.lock_penalty_m
    if not windowed and not episode['stopped']:
        if not episode.get('cut_short', False):
            decel = max(float(episode['mean_decel_mps2']), 0.1)
            remaining = float(episode['end_speed_mps']) ** 2 - stop_speed_mps**2
            distance += max(remaining, 0.0) / (2.0 * decel)
        penalty = settings.lock_penalty_m
    return distance + penalty


@dataclass(frozen=True)
class SurfaceTuning:
    """Result of tuning one surface (train and test KPIs: robust modes only)."""

    surface: str
    gains: dict[str, float]
    fitness: float
    episode: dict[str, float | int | bool]  # KPIs of the best candidate on the base scenario
    abs_off_distance_m: float
    ga: GaResult
    elapsed_s: float
    train_kpis: dict[str, float | int] = dataclasses.field(default_factory=dict)
    test_kpis: dict[str, float | int] = dataclasses.field(default_factory=dict)
    baseline_test_kpis: dict[str, float | int] = dataclasses.field(default_factory=dict)


@dataclass(frozen=True)
class GenerationProgress:
    """One generation as reported: the GA's result and the best candidate's train/test KPIs."""

    surface: str
    result: GenerationResult
    generations_total: int
    elapsed_s: float
    remaining_s: float  # expected, from the mean time per generation so far
    train_fitness: float
    test_fitness: float  # NaN when not robust (no test set)
    test_kpis: dict[str, float | int]


def tune_surface(
    surface: str,
    config: TuningConfig,
    runner: BatchRunner,
    base_controller: ControllerParams,
    scenario: Scenario,
    on_generation: Callable[[GenerationProgress], None] | None = None,
) -> SurfaceTuning:
    """Run the GA for ``surface`` and re-run its best candidate once for its KPIs.

    Robust: the fitness is scored on the surface's training scenarios; after every generation
    the best candidate so far is also scored on the test scenarios (reported, never selected on).
    ``surface`` :data:`AUTO` or :data:`LIFT_OFF`: the genes are that gene set of ``config``
    (settings every surface shares, ``base_controller`` with ``surface: auto``; :data:`AUTO`: the
    bike pipeline's, :data:`LIFT_OFF`: the lift-off protection's thresholds), scored on the
    training scenarios of all of its surfaces at once (robust modes only); ``scenario`` keeps its
    surface.
    """
    started = time.perf_counter()
    robust = config.fitness.robust != 'none'
    space = config.search_space(surface)
    surfaces = [surface]
    gene_set = None
    if surface in GENE_SET_SECTIONS:
        gene_set = config.gene_set(surface)
        surfaces = list(gene_set.surfaces)
    else:
        scenario = scenario.with_changes(surface=surface)
    sets = scenario_sets(config.train, config.test, surfaces, scenario) if robust else None
    constraint = gene_set.constraint if gene_set is not None and sets else None
    constrained = constraint.scenarios(surfaces, scenario) if constraint else ()
    leaked = set(constrained) & {s for name in surfaces for s in sets.test[name]} if sets else ()
    if leaked:
        raise ConfigError(f'flat_constraint: {len(leaked)} constrained stops are test scenarios')
    fitness = CandidateFitness(
        runner,
        scenario,
        base_controller,
        space,
        config.fitness,
        train=[s for name in surfaces for s in sets.train[name]] if sets else (),
        constraint=constraint,
        constrained=constrained,
    )
    abs_off = dataclasses.replace(base_controller, kind='none')
    tester = (
        ScenarioScorer(
            runner, [s for name in surfaces for s in sets.test[name]], abs_off, config.fitness
        )
        if sets
        else None
    )

    def controller(genes: np.ndarray) -> ControllerParams:
        return space.controller(base_controller, genes)

    def report(generation: GenerationResult) -> None:
        test_kpis = tester.kpis(controller(generation.best_genes_so_far)) if tester else {}
        elapsed = time.perf_counter() - started
        total = config.ga.generations
        if on_generation is not None:
            on_generation(
                GenerationProgress(
                    surface=surface,
                    result=generation,
                    generations_total=total,
                    elapsed_s=elapsed,
                    remaining_s=elapsed / generation.generation * (total - generation.generation),
                    train_fitness=generation.best_fitness_so_far,
                    test_fitness=float(test_kpis.get('fitness', math.nan)),
                    test_kpis=test_kpis,
                )
            )

    algorithm = GeneticAlgorithm(space.lower, space.upper, config.ga)
    seeded = gene_set is not None and gene_set.seed_with_base
    initial = space.genes_of(base_controller)[None, :] if seeded else None
    result = algorithm.run(fitness, report, initial=initial)
    gains = space.gains(result.best_genes)
    best_controller = space.controller(base_controller, result.best_genes)
    best = runner.run([scenario], [best_controller], window_s=fitness.window_s).episode(0)
    train_kpis = fitness.scorer.kpis(best_controller) if fitness.scorer else {}
    test_kpis = tester.kpis(best_controller) if tester else {}
    baseline = tester.kpis(base_controller) if tester else {}
    return SurfaceTuning(
        surface=surface,
        gains=gains,
        fitness=float(result.best_fitness),
        episode=best,
        abs_off_distance_m=float(fitness.abs_off_distance_m[0]),
        ga=result,
        elapsed_s=time.perf_counter() - started,
        train_kpis=train_kpis,
        test_kpis=test_kpis,
        baseline_test_kpis=baseline,
    )


def gain_table(results: Sequence[SurfaceTuning], seed: int | None) -> dict[str, SurfaceGains]:
    """The per-surface gain table (like thesis table 3.4) of tuning results (gene sets left out)."""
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
        if r.surface not in GENE_SET_SECTIONS
    }
