"""Scenario distribution of the robust tuner: seeded training and held-out test scenarios.

Each split of ``config/ga.yaml`` (``scenarios.train``, ``scenarios.test``) describes a
distribution (:class:`SplitSettings`); :func:`sample_split` draws ``per_surface`` scenarios per
surface from it with its own seed (numpy ``default_rng``), so the same config gives the same
scenarios on every machine. Per scenario:

* road: ISO 8608 class (uniform over ``road_classes``) and profile seed (uniform in
  ``road_seeds``, a half-open range);
* sensors: the tone-wheel phase of each wheel (uniform over a turn) and the edge-jitter seed;
* rider: lever pressure and its rise time (uniform), initial speed (uniform, km/h), bike + rider
  mass scale (uniform, e.g. 0.7-1.3 = +-30 %);
* with probability ``mu_jump_probability`` one mu-jump at a uniform distance to another surface
  (uniform over the others: high -> low and low -> high both occur).

The test split differs from the training split in its sampling seed, its road-seed range, its road
classes and its lever rise times (a lever profile not in training); :func:`check_disjoint`
refuses a configuration whose splits could share a road, and the test set also holds issue 9's
acceptance scenarios (flat and the first ``acceptance_seeds`` test seeds of ``acceptance_classes``,
25 km/h, 70 bar step). The fixed ``stop_speed_kmh`` and ``max_duration_s`` are those of
``config/simulation.yaml``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields

import numpy as np

from ebike_abs_controller.config import ConfigError
from ebike_abs_controller.tyre import SURFACES
from ebike_abs_plant.road import FLAT, ROAD_CLASSES
from ebike_abs_plant.scenario import Scenario

Range = tuple[float, float]


@dataclass(frozen=True)
class SplitSettings:
    """One split's scenario distribution (``scenarios.train`` / ``scenarios.test``)."""

    seed: int  # sampling seed of this split
    per_surface: int  # scenarios per surface
    road_classes: tuple[str, ...]
    road_seeds: tuple[int, int]  # profile seeds drawn from [low, high)
    lever_pressure_bar: Range
    lever_rise_time_s: Range
    initial_speed_kmh: Range
    mass_scale: Range  # bike + rider mass factor
    mu_jump_probability: float
    mu_jump_position_m: Range
    acceptance_classes: tuple[str, ...] = ()  # test split: issue 9's acceptance roads
    acceptance_seeds: int = 0  # ... this many seeds per class (plus the flat road)

    def __post_init__(self) -> None:
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError(f'seed {self.seed!r} must be a whole number >= 0')
        if not isinstance(self.per_surface, int) or self.per_surface < 1:
            raise ConfigError(f'per_surface {self.per_surface!r} must be a whole number >= 1')
        for name in ('road_classes', 'acceptance_classes'):
            unknown = [c for c in getattr(self, name) if c not in (FLAT, *ROAD_CLASSES)]
            if unknown:
                raise ConfigError(f'{name}: unknown road class(es) {unknown}')
        if not self.road_classes:
            raise ConfigError('road_classes must list at least one class')
        low, high = self.road_seeds
        if not (isinstance(low, int) and isinstance(high, int) and 0 <= low < high):
            raise ConfigError(f'road_seeds {list(self.road_seeds)} must be whole 0 <= low < high')
        limits = {
            'lever_pressure_bar': (0.0, 300.0),
            'lever_rise_time_s': (0.0, 10.0),
            'initial_speed_kmh': (9.0, 120.0),
            'mass_scale': (0.5, 2.0),
            'mu_jump_position_m': (0.0, 1000.0),
        }
        for name, (minimum, maximum) in limits.items():
            low, high = getattr(self, name)
            if not (math.isfinite(low) and math.isfinite(high) and minimum <= low <= high):
                raise ConfigError(f'{name} {[low, high]} must be {minimum} <= low <= high')
            if high > maximum:
                raise ConfigError(f'{name} {[low, high]}: high must be at most {maximum}')
        if not 0.0 <= self.mu_jump_probability <= 1.0:
            raise ConfigError(f'mu_jump_probability {self.mu_jump_probability!r} not in [0, 1]')
        if self.mu_jump_probability > 0.0 and not self.mu_jump_position_m[0] > 0.0:
            raise ConfigError('mu_jump_position_m must start above 0 m')
        if self.acceptance_seeds < 0:
            raise ConfigError(f'acceptance_seeds {self.acceptance_seeds!r} must be >= 0')

    @classmethod
    def from_mapping(cls, values: Mapping[str, object], source: str) -> SplitSettings:
        """Settings of one split from its ``config/ga.yaml`` mapping (lists become tuples)."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ConfigError(f'{source}: unknown key(s) {unknown}; known: {sorted(known)}')
        converted: dict[str, object] = {}
        for name, value in values.items():
            if isinstance(value, list):
                value = tuple(float(v) if isinstance(v, float) else v for v in value)
            converted[name] = value
        try:
            return cls(**converted)  # type: ignore[arg-type]
        except TypeError as error:
            raise ConfigError(f'{source}: {error}') from None
        except ConfigError as error:
            raise ConfigError(f'{source}: {error}') from None


@dataclass(frozen=True)
class ScenarioSets:
    """Training and test scenarios per surface."""

    train: dict[str, tuple[Scenario, ...]]
    test: dict[str, tuple[Scenario, ...]]


def check_disjoint(train: SplitSettings, test: SplitSettings) -> None:
    """Refuse splits that could draw the same road profile (class and seed) for both."""
    shared = set(train.road_classes) & set(test.road_classes + test.acceptance_classes)
    shared.discard(FLAT)  # the flat road has no profile (its seed is the sensors' only)
    overlap = train.road_seeds[0] < test.road_seeds[1] and test.road_seeds[0] < train.road_seeds[1]
    if shared and overlap:
        raise ConfigError(
            f'scenarios: the test road seeds {list(test.road_seeds)} overlap the training ones '
            f'{list(train.road_seeds)} on classes {sorted(shared)}: the split would leak'
        )
    if train.seed == test.seed:
        raise ConfigError('scenarios: train and test need different sampling seeds')


def sample_split(
    split: SplitSettings, surfaces: Sequence[str], base: Scenario
) -> dict[str, tuple[Scenario, ...]]:
    """``split.per_surface`` scenarios per surface (plus the acceptance ones), reproducibly.

    ``base`` supplies what the distribution leaves fixed (stop speed, maximum duration, model,
    rear sensor). The draws of a surface depend only on the split's seed and the surface, so
    tuning a subset of surfaces sees the same scenarios.
    """
    result = {}
    for surface in surfaces:
        rng = np.random.default_rng([split.seed, SURFACES.index(surface)])
        drawn = [_draw(rng, split, surface, base) for _ in range(split.per_surface)]
        result[surface] = tuple(drawn + _acceptance(split, surface, base))
    return result


def _uniform(rng: np.random.Generator, bounds: Range) -> float:
    low, high = bounds
    return float(low if low == high else rng.uniform(low, high))


def _draw(rng: np.random.Generator, split: SplitSettings, surface: str, base: Scenario):
    road_class = split.road_classes[int(rng.integers(len(split.road_classes)))]
    mu_jumps: tuple[tuple[float, str], ...] = ()
    jump = rng.random() < split.mu_jump_probability
    position = _uniform(rng, split.mu_jump_position_m)
    others = [s for s in SURFACES if s != surface]
    other = others[int(rng.integers(len(others)))]
    if jump:
        mu_jumps = ((round(position, 3), other),)
    return base.with_changes(
        surface=surface,
        road_class=road_class,
        seed=int(rng.integers(*split.road_seeds)),
        sensor_seed=int(rng.integers(2**31)),
        front_wheel_phase_rad=_uniform(rng, (0.0, 2.0 * math.pi)),
        rear_wheel_phase_rad=_uniform(rng, (0.0, 2.0 * math.pi)),
        lever_pressure_bar=round(_uniform(rng, split.lever_pressure_bar), 2),
        lever_rise_time_s=round(_uniform(rng, split.lever_rise_time_s), 4),
        initial_speed_kmh=round(_uniform(rng, split.initial_speed_kmh), 2),
        mass_scale=round(_uniform(rng, split.mass_scale), 4),
        mu_jumps=mu_jumps,
    )


def _acceptance(split: SplitSettings, surface: str, base: Scenario) -> list[Scenario]:
    """Issue 9's acceptance roads: flat and the first test seeds of each class, thesis rider."""
    if not split.acceptance_seeds:
        return []
    rider = {'initial_speed_kmh': 25.0, 'lever_pressure_bar': 70.0, 'lever_rise_time_s': 0.0}
    roads = [(FLAT, split.road_seeds[0])] + [
        (road_class, split.road_seeds[0] + k)
        for road_class in split.acceptance_classes
        for k in range(split.acceptance_seeds)
    ]
    return [
        base.with_changes(surface=surface, road_class=road_class, seed=seed, **rider)
        for road_class, seed in roads
    ]


def is_acceptance(scenario: Scenario) -> bool:
    """Whether ``scenario`` is one of issue 9's acceptance scenarios (thesis rider, no jump)."""
    return (
        scenario.initial_speed_kmh == 25.0
        and scenario.lever_pressure_bar == 70.0
        and scenario.lever_rise_time_s == 0.0
        and scenario.mass_scale == 1.0
        and not scenario.mu_jumps
    )


def scenario_sets(
    train: SplitSettings, test: SplitSettings, surfaces: Sequence[str], base: Scenario
) -> ScenarioSets:
    """Both splits for ``surfaces``, checked to be disjoint."""
    check_disjoint(train, test)
    sets = ScenarioSets(
        train=sample_split(train, surfaces, base), test=sample_split(test, surfaces, base)
    )
    for surface in surfaces:
        leaked = set(sets.train[surface]) & set(sets.test[surface])
        if leaked:
            raise ConfigError(f'scenarios: {len(leaked)} {surface} test scenarios are in training')
    return sets


def describe(scenarios: Sequence[Scenario]) -> dict[str, object]:
    """Summary of a scenario set for reports: count, classes, ranges, jump count."""
    values = {
        name: [getattr(s, name) for s in scenarios]
        for name in ('initial_speed_kmh', 'lever_pressure_bar', 'lever_rise_time_s', 'mass_scale')
    }
    return {
        'count': len(scenarios),
        'road_classes': sorted({s.road_class for s in scenarios}),
        'mu_jumps': sum(1 for s in scenarios if s.mu_jumps),
        **{name: [min(v), max(v)] for name, v in values.items()},
    }
