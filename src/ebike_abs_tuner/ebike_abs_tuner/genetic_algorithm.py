"""Real-valued, bounded genetic algorithm (thesis section 3.1.2, table 3.2).

The algorithm follows the structure of MATLAB's ``ga`` that the thesis used (Global Optimization
Toolbox):

* the first generation is drawn uniformly inside the bounds, its first rows replaced by the
  ``initial`` individuals given to :meth:`GeneticAlgorithm.run` (e.g. the hand-set settings, so a
  known good point competes from the start and, by elitism, is never lost unless beaten);
* each generation keeps ``elite_count`` best individuals unchanged (elitism);
* of the remaining ``N - elite_count`` children, ``round(crossover_fraction * (N - elite_count))``
  are made by crossover of two tournament-selected parents, the rest by mutation of one
  tournament-selected parent;
* crossover is "intermediate" (a random point of the box spanned by the two parents, the
  default) or "scattered" (each gene from either parent with probability 1/2, MATLAB's default).
  With the thesis's two genes (k1 = k3, release delay) scattered crossover can only swap the two
  values, so intermediate is the default; both keep children inside the bounds;
* mutation is "adaptive feasible"-style: a random direction, projected onto the feasible cone
  where the parent sits on a bound, scaled by a step that shrinks geometrically from
  ``mutation_scale_initial`` to ``mutation_scale_final`` (fractions of each gene's range) over
  the generations, and shortened along its own direction until the child is inside the bounds.
  Children never leave the bounds.

The fitness is minimised (braking distance in m). Non-finite fitness values (a simulation that
diverged) rank as the worst possible value. The whole population is evaluated in one call per
generation, so a vectorised batch runner can simulate all candidates at once.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, fields

import numpy as np

CROSSOVER_KINDS = ('intermediate', 'scattered')


@dataclass(frozen=True)
class GaSettings:
    """Settings of the genetic algorithm; the defaults are thesis table 3.2.

    Attributes
    ----------
    population_size : int
        Individuals per generation N (table 3.2: 50).
    generations : int
        Number of generations evaluated (table 3.2: 30).
    crossover_fraction : float
        Fraction of the non-elite children made by crossover, the rest by mutation (table 3.2: 0.8).
    elite_count : int or None
        Best individuals copied unchanged into the next generation. ``None`` means MATLAB's
        default ``ceil(0.05 * population_size)``.
    tournament_size : int
        Individuals drawn (with replacement) per tournament; the fittest wins (MATLAB's
        selectiontournament defaults to 4; 2 is the classic binary tournament).
    mutation_scale_initial : float
        Mutation step in the first generation, as a fraction of each gene's range (ub - lb).
    mutation_scale_final : float
        Mutation step in the last generation, as a fraction of each gene's range.
    crossover : str
        'intermediate' (default) or 'scattered' (MATLAB's default).
    seed : int or None
        Seed of the numpy Generator; the same seed gives the same history. ``None`` draws fresh
        entropy.
    """

    population_size: int = 50
    generations: int = 30
    crossover_fraction: float = 0.8
    elite_count: int | None = None
    tournament_size: int = 2
    mutation_scale_initial: float = 0.5
    mutation_scale_final: float = 0.02
    crossover: str = 'intermediate'
    seed: int | None = 0

    def __post_init__(self) -> None:
        """Validate every field; raise ValueError naming the bad field and value."""
        _require_int('population_size', self.population_size, minimum=2)
        _require_int('generations', self.generations, minimum=1)
        _require_int('tournament_size', self.tournament_size, minimum=1)
        if self.tournament_size > self.population_size:
            raise ValueError(
                f'tournament_size={self.tournament_size!r} exceeds '
                f'population_size={self.population_size!r}'
            )
        if self.elite_count is not None:
            _require_int('elite_count', self.elite_count, minimum=0)
            if self.elite_count >= self.population_size:
                raise ValueError(
                    f'elite_count={self.elite_count!r} must be smaller than '
                    f'population_size={self.population_size!r}'
                )
        _require_real('crossover_fraction', self.crossover_fraction, 0.0, 1.0)
        _require_real(
            'mutation_scale_initial', self.mutation_scale_initial, 0.0, 1.0, open_low=True
        )
        _require_real('mutation_scale_final', self.mutation_scale_final, 0.0, 1.0, open_low=True)
        if self.mutation_scale_final > self.mutation_scale_initial:
            raise ValueError(
                f'mutation_scale_final={self.mutation_scale_final!r} must not exceed '
                f'mutation_scale_initial={self.mutation_scale_initial!r} (the step shrinks)'
            )
        if self.crossover not in CROSSOVER_KINDS:
            raise ValueError(f'crossover={self.crossover!r} is not one of {CROSSOVER_KINDS}')
        if self.seed is not None:
            _require_int('seed', self.seed, minimum=0)

    @property
    def effective_elite_count(self) -> int:
        """Elite count in use: ``elite_count`` or ``ceil(0.05 * population_size)``."""
        if self.elite_count is not None:
            return self.elite_count
        return math.ceil(0.05 * self.population_size)

    @property
    def crossover_count(self) -> int:
        """Children per generation made by crossover: round(fraction * (N - elite))."""
        return round(self.crossover_fraction * (self.population_size - self.effective_elite_count))

    @property
    def mutation_count(self) -> int:
        """Children per generation made by mutation: the non-elite rest."""
        return self.population_size - self.effective_elite_count - self.crossover_count

    @classmethod
    def from_mapping(cls, values: Mapping[str, object]) -> GaSettings:
        """Build settings from a mapping (e.g. the ``ga:`` section of config/ga.yaml).

        Parameters
        ----------
        values : Mapping[str, object]
            Field names to values; missing fields keep their defaults.

        Raises
        ------
        ValueError
            On an unknown key or a bad value.
        """
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f'unknown GA setting(s) {unknown}; known: {sorted(known)}')
        return cls(**values)  # type: ignore[arg-type]


@dataclass(frozen=True)
class GenerationResult:
    """One evaluated generation.

    Attributes
    ----------
    generation : int
        1-based generation index.
    population : np.ndarray
        Shape (N, D): the genes evaluated in this generation.
    fitness : np.ndarray
        Shape (N,): the fitness values as returned by ``evaluate`` (non-finite values kept).
    best_index : int
        Row of the best individual of this generation.
    best_fitness : float
        Smallest fitness of this generation (``inf`` if none is finite).
    mean_fitness : float
        Mean of the finite fitness values of this generation (``nan`` if none is finite).
    best_genes_so_far : np.ndarray
        Shape (D,): best individual over all generations up to this one.
    best_fitness_so_far : float
        Its fitness.
    mutation_scale : float
        Mutation step (fraction of the gene range) used to make the *next* generation.
    """

    generation: int
    population: np.ndarray
    fitness: np.ndarray
    best_index: int
    best_fitness: float
    mean_fitness: float
    best_genes_so_far: np.ndarray
    best_fitness_so_far: float
    mutation_scale: float

    @property
    def best_genes(self) -> np.ndarray:
        """Shape (D,): best individual of this generation."""
        return self.population[self.best_index]


@dataclass(frozen=True)
class GaResult:
    """Outcome of a GA run.

    Attributes
    ----------
    best_genes : np.ndarray
        Shape (D,): best individual found over the whole run.
    best_fitness : float
        Its fitness.
    history : tuple[GenerationResult, ...]
        One entry per generation, in order.
    """

    best_genes: np.ndarray
    best_fitness: float
    history: tuple[GenerationResult, ...]

    @property
    def best_fitness_history(self) -> np.ndarray:
        """Shape (G,): best fitness of each generation."""
        return np.array([g.best_fitness for g in self.history])

    @property
    def mean_fitness_history(self) -> np.ndarray:
        """Shape (G,): mean finite fitness of each generation."""
        return np.array([g.mean_fitness for g in self.history])


class GeneticAlgorithm:
    """Bounded real-valued GA minimising a batch fitness function.

    Parameters
    ----------
    bounds_lower : array_like
        Shape (D,): lower bound of each gene.
    bounds_upper : array_like
        Shape (D,): upper bound of each gene, strictly greater than the lower bound.
    settings : GaSettings, optional
        Algorithm settings (thesis table 3.2 by default).

    Raises
    ------
    ValueError
        If the bounds are not finite 1-D arrays of equal length with lower < upper.
    """

    def __init__(
        self,
        bounds_lower: np.ndarray,
        bounds_upper: np.ndarray,
        settings: GaSettings | None = None,
    ) -> None:
        lower = np.asarray(bounds_lower, dtype=float)
        upper = np.asarray(bounds_upper, dtype=float)
        if lower.ndim != 1 or lower.size == 0:
            raise ValueError(f'bounds_lower must have shape (D,), got shape {lower.shape}')
        if upper.shape != lower.shape:
            raise ValueError(
                f'bounds_upper shape {upper.shape} differs from bounds_lower shape {lower.shape}'
            )
        for name, values in (('bounds_lower', lower), ('bounds_upper', upper)):
            if not np.all(np.isfinite(values)):
                raise ValueError(f'{name} must be finite, got {values.tolist()}')
        bad = np.flatnonzero(lower >= upper)
        if bad.size:
            i = int(bad[0])
            raise ValueError(
                f'bounds_lower[{i}]={float(lower[i])!r} must be smaller than '
                f'bounds_upper[{i}]={float(upper[i])!r}'
            )
        self.bounds_lower = lower
        self.bounds_upper = upper
        self.settings = settings if settings is not None else GaSettings()

    @property
    def gene_count(self) -> int:
        """Number of genes D."""
        return self.bounds_lower.size

    def mutation_scale(self, generation: int) -> float:
        """Mutation step for making generation ``generation + 1`` from ``generation``.

        Geometric schedule from ``mutation_scale_initial`` (generation 1) to
        ``mutation_scale_final`` (last generation): s_g = s_i (s_f / s_i)^((g - 1) / (G - 1)).

        Parameters
        ----------
        generation : int
            1-based index of the parent generation.

        Returns
        -------
        float
            Step as a fraction of each gene's range.
        """
        s = self.settings
        if s.generations == 1:
            return s.mutation_scale_initial
        progress = (generation - 1) / (s.generations - 1)
        return (
            s.mutation_scale_initial
            * (s.mutation_scale_final / s.mutation_scale_initial) ** progress
        )

    def run(
        self,
        evaluate: Callable[[np.ndarray], np.ndarray],
        on_generation: Callable[[GenerationResult], None] | None = None,
        initial: np.ndarray | None = None,
    ) -> GaResult:
        """Run all generations.

        Parameters
        ----------
        evaluate : Callable[[np.ndarray], np.ndarray]
            Maps the population, shape (N, D), to fitness values, shape (N,); smaller is better.
            Called exactly once per generation.
        on_generation : Callable[[GenerationResult], None], optional
            Called after each generation has been evaluated (progress reports).
        initial : np.ndarray, optional
            Shape (K, D), K <= N: individuals that replace the first K of the uniformly drawn
            first generation (the draws themselves are unchanged, same seed, same others).

        Returns
        -------
        GaResult
            Best individual over the run and the per-generation history.

        Raises
        ------
        ValueError
            If ``evaluate`` returns an array of the wrong shape or of non-numeric values, or
            ``initial`` is not (K <= N, D) inside the bounds.
        """
        s = self.settings
        rng = np.random.default_rng(s.seed)
        span = self.bounds_upper - self.bounds_lower
        population = self.bounds_lower + rng.random((s.population_size, self.gene_count)) * span
        if initial is not None:
            seeds = self._checked_initial(initial)
            population[: seeds.shape[0]] = seeds
        history: list[GenerationResult] = []
        best_genes = population[0].copy()
        best_fitness = math.inf
        for generation in range(1, s.generations + 1):
            raw = self._evaluate(evaluate, population)
            ranked = np.where(np.isfinite(raw), raw, np.inf)
            best_index = int(np.argmin(ranked))
            if ranked[best_index] < best_fitness or generation == 1:
                best_fitness = float(ranked[best_index])
                best_genes = population[best_index].copy()
            finite = raw[np.isfinite(raw)]
            scale = self.mutation_scale(generation)
            result = GenerationResult(
                generation=generation,
                population=population.copy(),
                fitness=raw.copy(),
                best_index=best_index,
                best_fitness=float(ranked[best_index]),
                mean_fitness=float(finite.mean()) if finite.size else math.nan,
                best_genes_so_far=best_genes.copy(),
                best_fitness_so_far=best_fitness,
                mutation_scale=scale,
            )
            history.append(result)
            if on_generation is not None:
                on_generation(result)
            if generation < s.generations:
                population = self._next_generation(population, ranked, scale, rng)
        return GaResult(best_genes=best_genes, best_fitness=best_fitness, history=tuple(history))

    def _checked_initial(self, initial: np.ndarray) -> np.ndarray:
        """``initial`` as a (K, D) array, K <= N, every gene inside its bounds."""
        seeds = np.atleast_2d(np.asarray(initial, dtype=float))
        if seeds.ndim != 2 or seeds.shape[1] != self.gene_count:
            raise ValueError(f'initial must have shape (K, {self.gene_count}), got {seeds.shape}')
        if seeds.shape[0] > self.settings.population_size:
            raise ValueError(
                f'{seeds.shape[0]} initial individuals exceed the population of '
                f'{self.settings.population_size}'
            )
        outside = ~((seeds >= self.bounds_lower) & (seeds <= self.bounds_upper))
        if outside.any():
            row, gene = (int(i) for i in np.argwhere(outside)[0])
            raise ValueError(
                f'initial[{row}][{gene}]={seeds[row, gene]!r} is outside its bounds '
                f'[{self.bounds_lower[gene]!r}, {self.bounds_upper[gene]!r}]'
            )
        return seeds

    def _evaluate(
        self, evaluate: Callable[[np.ndarray], np.ndarray], population: np.ndarray
    ) -> np.ndarray:
        """Call ``evaluate`` on a copy of the population and check its answer, shape (N,)."""
        try:
            raw = np.asarray(evaluate(population.copy()), dtype=float)
        except (TypeError, ValueError) as err:
            raise ValueError(f'evaluate returned non-numeric fitness values: {err}') from None
        if raw.shape != (population.shape[0],):
            raise ValueError(
                f'evaluate must return shape ({population.shape[0]},), got shape {raw.shape}'
            )
        return raw

    def _next_generation(
        self,
        population: np.ndarray,
        ranked: np.ndarray,
        scale: float,
        rng: np.random.Generator,
    ) -> np.ndarray:
        """Elites, crossover children and mutation children, shape (N, D)."""
        s = self.settings
        order = np.argsort(ranked, kind='stable')
        elites = population[order[: s.effective_elite_count]]
        parents_a = population[self._tournament(ranked, s.crossover_count, rng)]
        parents_b = population[self._tournament(ranked, s.crossover_count, rng)]
        crossed = self._crossover(parents_a, parents_b, rng)
        mutated = self._mutate(
            population[self._tournament(ranked, s.mutation_count, rng)], scale, rng
        )
        return np.vstack([elites, crossed, mutated])

    def _tournament(self, ranked: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
        """Run ``count`` tournaments and return the winners' indices, shape (count,).

        Each tournament draws ``tournament_size`` individuals with replacement; the one with the
        smallest fitness wins (ties: the first drawn).
        """
        contestants = rng.integers(0, ranked.size, size=(count, self.settings.tournament_size))
        winners = np.argmin(ranked[contestants], axis=1)
        return contestants[np.arange(count), winners]

    def _crossover(
        self, parents_a: np.ndarray, parents_b: np.ndarray, rng: np.random.Generator
    ) -> np.ndarray:
        """Children of parent pairs, shape (M, D); both kinds stay inside the bounds."""
        if self.settings.crossover == 'scattered':
            mask = rng.random(parents_a.shape) < 0.5
            return np.where(mask, parents_a, parents_b)
        weights = rng.random(parents_a.shape)
        return parents_a + weights * (parents_b - parents_a)

    def _mutate(self, parents: np.ndarray, scale: float, rng: np.random.Generator) -> np.ndarray:
        """Feasible mutation of parents, shape (M, D).

        The direction d ~ N(0, (scale (ub - lb))^2) per gene is projected onto the box's tangent
        cone (components pointing out of a bound the parent sits on are zeroed, so the child can
        stay on that bound face), then the whole step is shortened to the largest t <= 1 with
        parent + t d inside the bounds.
        """
        lower, upper = self.bounds_lower, self.bounds_upper
        direction = rng.standard_normal(parents.shape) * (scale * (upper - lower))
        outward = ((parents <= lower) & (direction < 0)) | ((parents >= upper) & (direction > 0))
        direction = np.where(outward, 0.0, direction)
        room = np.where(direction > 0, upper - parents, parents - lower)
        magnitude = np.abs(direction)
        with np.errstate(divide='ignore', invalid='ignore'):
            limits = np.where(magnitude > 0, room / magnitude, np.inf)
        step = np.minimum(1.0, limits.min(axis=1, keepdims=True))
        return np.clip(parents + step * direction, lower, upper)


def _require_int(name: str, value: object, *, minimum: int) -> None:
    """Raise ValueError unless ``value`` is an int (not bool) >= ``minimum``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f'{name}={value!r} must be an integer >= {minimum}')


def _require_real(
    name: str, value: object, low: float, high: float, *, open_low: bool = False
) -> None:
    """Raise ValueError unless ``value`` is a finite real in [low, high] (or (low, high])."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise ValueError(f'{name}={value!r} must be a number')
    too_low = value <= low if open_low else value < low
    if not math.isfinite(value) or too_low or value > high:
        interval = f'({low}, {high}]' if open_low else f'[{low}, {high}]'
        raise ValueError(f'{name}={value!r} must lie in {interval}')
