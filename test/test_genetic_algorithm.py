"""Tests of the bounded genetic algorithm core (thesis section 3.1.2, table 3.2)."""

import itertools
from pathlib import Path

import numpy as np
import pytest
import yaml

from ebike_abs_tuner.genetic_algorithm import GaSettings, GenerationResult, GeneticAlgorithm

LOWER = np.array([-5.12, -5.12])
UPPER = np.array([5.12, 5.12])
SPHERE_OPTIMUM = np.array([3.0, -2.0])
RASTRIGIN_OPTIMUM = np.array([1.5, -0.5])
GA_YAML = Path(__file__).resolve().parents[1] / 'config' / 'ga.yaml'


def shifted_sphere(population: np.ndarray) -> np.ndarray:
    """Sum of squares around SPHERE_OPTIMUM, shape (N, D) -> (N,)."""
    return np.sum((population - SPHERE_OPTIMUM) ** 2, axis=1)


def shifted_rastrigin(population: np.ndarray) -> np.ndarray:
    """Rastrigin function (many local minima 1 apart) around RASTRIGIN_OPTIMUM, (N, D) -> (N,)."""
    z = population - RASTRIGIN_OPTIMUM
    return 10.0 * z.shape[1] + np.sum(z**2 - 10.0 * np.cos(2.0 * np.pi * z), axis=1)


def test_table_3_2_defaults():
    settings = GaSettings()
    assert settings.population_size == 50
    assert settings.generations == 30
    assert settings.crossover_fraction == 0.8
    assert settings.tournament_size == 2
    assert settings.effective_elite_count == 3  # ceil(0.05 * 50)
    assert settings.crossover_count == 38  # round(0.8 * 47)
    assert settings.mutation_count == 9
    assert settings.effective_elite_count + settings.crossover_count + settings.mutation_count == 50


@pytest.mark.parametrize('seed', [0, 1, 2, 3, 4])
def test_finds_shifted_sphere_optimum(seed):
    ga = GeneticAlgorithm(LOWER, UPPER, GaSettings(seed=seed))
    result = ga.run(shifted_sphere)
    np.testing.assert_allclose(result.best_genes, SPHERE_OPTIMUM, atol=1e-2)
    assert result.best_fitness == pytest.approx(shifted_sphere(result.best_genes[None])[0])


@pytest.mark.parametrize('seed', [0, 1, 2, 3, 4])
def test_finds_global_optimum_of_rastrigin(seed):
    ga = GeneticAlgorithm(LOWER, UPPER, GaSettings(seed=seed))
    result = ga.run(shifted_rastrigin)
    np.testing.assert_allclose(result.best_genes, RASTRIGIN_OPTIMUM, atol=1e-2)
    assert result.best_fitness < 0.05


def test_scattered_crossover_converges_on_sphere():
    ga = GeneticAlgorithm(LOWER, UPPER, GaSettings(seed=0, crossover='scattered'))
    result = ga.run(shifted_sphere)
    np.testing.assert_allclose(result.best_genes, SPHERE_OPTIMUM, atol=0.1)


def test_optimum_on_a_bound_is_reached():
    lower, upper = np.array([0.0, 0.0]), np.array([1.0, 2.0])
    ga = GeneticAlgorithm(lower, upper, GaSettings(seed=3))
    result = ga.run(lambda p: p[:, 0] - p[:, 1])  # minimum at the corner (0, 2)
    np.testing.assert_allclose(result.best_genes, [0.0, 2.0], atol=1e-2)


def test_history_shapes_and_monotone_best_so_far():
    settings = GaSettings(population_size=20, generations=7, seed=5)
    seen: list[GenerationResult] = []
    result = GeneticAlgorithm(LOWER, UPPER, settings).run(shifted_sphere, seen.append)
    assert len(result.history) == 7
    assert [g.generation for g in seen] == list(range(1, 8))
    for generation in result.history:
        assert generation.population.shape == (20, 2)
        assert generation.fitness.shape == (20,)
        np.testing.assert_array_equal(generation.fitness, shifted_sphere(generation.population))
        assert generation.best_fitness == generation.fitness.min()
        np.testing.assert_array_equal(
            generation.best_genes, generation.population[np.argmin(generation.fitness)]
        )
    so_far = [g.best_fitness_so_far for g in result.history]
    assert all(b <= a for a, b in itertools.pairwise(so_far))
    assert result.best_fitness == so_far[-1] == min(result.best_fitness_history)
    scales = [g.mutation_scale for g in result.history]
    assert scales[0] == pytest.approx(settings.mutation_scale_initial)
    assert scales[-1] == pytest.approx(settings.mutation_scale_final)
    assert all(b < a for a, b in itertools.pairwise(scales))


def test_elites_survive_unchanged():
    settings = GaSettings(population_size=20, generations=5, elite_count=4, seed=2)
    result = GeneticAlgorithm(LOWER, UPPER, settings).run(shifted_sphere)
    for previous, current in itertools.pairwise(result.history):
        elites = previous.population[np.argsort(previous.fitness, kind='stable')[:4]]
        np.testing.assert_array_equal(current.population[:4], elites)


def test_evaluate_called_once_per_generation_with_whole_population():
    calls = []

    def evaluate(population):
        calls.append(population.shape)
        return shifted_sphere(population)

    GeneticAlgorithm(LOWER, UPPER, GaSettings(population_size=12, generations=4)).run(evaluate)
    assert calls == [(12, 2)] * 4


def test_same_seed_same_history_different_seed_different():
    def run(seed):
        return GeneticAlgorithm(LOWER, UPPER, GaSettings(generations=5, seed=seed)).run(
            shifted_rastrigin
        )

    first, again, other = run(7), run(7), run(8)
    for a, b in zip(first.history, again.history, strict=True):
        np.testing.assert_array_equal(a.population, b.population)
        np.testing.assert_array_equal(a.fitness, b.fitness)
    np.testing.assert_array_equal(first.best_genes, again.best_genes)
    assert not np.array_equal(first.history[0].population, other.history[0].population)
    assert not np.array_equal(first.history[-1].population, other.history[-1].population)


def test_bounds_always_respected():
    lower = np.array([1.0, 0.001, 1.0])
    upper = np.array([100.0, 0.2, 100.0])
    # Optimum far outside the box pushes the population against the bounds.
    target = np.array([-50.0, 1.0, 500.0])
    settings = GaSettings(mutation_scale_initial=1.0, mutation_scale_final=0.5, seed=0)
    result = GeneticAlgorithm(lower, upper, settings).run(
        lambda p: np.sum(((p - target) / (upper - lower)) ** 2, axis=1)
    )
    for generation in result.history:
        assert np.all(generation.population >= lower)
        assert np.all(generation.population <= upper)
    corner = np.array([1.0, 0.2, 100.0])
    np.testing.assert_allclose((result.best_genes - corner) / (upper - lower), 0.0, atol=1e-2)


def test_non_finite_fitness_is_worst_and_never_crashes():
    def evaluate(population):
        fitness = shifted_sphere(population)
        fitness[population[:, 0] > 0.0] = np.nan  # half of the box "diverges"
        fitness[population[:, 1] > 4.0] = np.inf
        return fitness

    result = GeneticAlgorithm(LOWER, UPPER, GaSettings(seed=1)).run(evaluate)
    assert np.isfinite(result.best_fitness)
    assert result.best_genes[0] <= 0.0
    np.testing.assert_allclose(result.best_genes, [0.0, -2.0], atol=0.05)
    for generation in result.history:
        finite = generation.fitness[np.isfinite(generation.fitness)]
        assert generation.mean_fitness == pytest.approx(finite.mean())


def test_all_nan_fitness_gives_infinite_best_without_crash():
    settings = GaSettings(population_size=6, generations=3)
    result = GeneticAlgorithm(LOWER, UPPER, settings).run(lambda p: np.full(len(p), np.nan))
    assert result.best_fitness == np.inf
    assert result.best_genes.shape == (2,)
    assert np.isnan(result.history[0].mean_fitness)


def test_wrong_fitness_shape_is_a_clear_error():
    ga = GeneticAlgorithm(LOWER, UPPER, GaSettings(population_size=8, generations=2))
    with pytest.raises(ValueError, match=r'shape \(8,\), got shape \(8, 1\)'):
        ga.run(lambda p: np.zeros((len(p), 1)))


@pytest.mark.parametrize(
    ('field', 'value', 'message'),
    [
        ('population_size', 1, 'population_size=1'),
        ('population_size', 10.5, 'population_size=10.5'),
        ('generations', 0, 'generations=0'),
        ('crossover_fraction', 1.5, 'crossover_fraction=1.5'),
        ('crossover_fraction', float('nan'), 'crossover_fraction=nan'),
        ('elite_count', 50, 'elite_count=50'),
        ('elite_count', -1, 'elite_count=-1'),
        ('tournament_size', 0, 'tournament_size=0'),
        ('tournament_size', 51, 'tournament_size=51'),
        ('mutation_scale_initial', 0.0, 'mutation_scale_initial=0.0'),
        ('mutation_scale_final', 0.9, 'mutation_scale_final=0.9'),
        ('crossover', 'uniform', "crossover='uniform'"),
        ('seed', -3, 'seed=-3'),
        ('seed', True, 'seed=True'),
    ],
)
def test_bad_settings_raise_value_error_naming_field(field, value, message):
    with pytest.raises(ValueError, match=message.replace('(', r'\(').replace('.', r'\.')):
        GaSettings(**{field: value})


def test_unknown_setting_key_is_rejected():
    with pytest.raises(ValueError, match=r"unknown GA setting.*'populaton_size'"):
        GaSettings.from_mapping({'populaton_size': 50})


@pytest.mark.parametrize(
    ('lower', 'upper', 'message'),
    [
        ([0.0, 1.0], [1.0, 1.0], r'bounds_lower\[1\]=1\.0 must be smaller'),
        ([0.0], [1.0, 2.0], 'bounds_upper shape'),
        ([[0.0]], [[1.0]], 'shape'),
        ([0.0, np.nan], [1.0, 2.0], 'bounds_lower must be finite'),
    ],
)
def test_bad_bounds_raise_value_error(lower, upper, message):
    with pytest.raises(ValueError, match=message):
        GeneticAlgorithm(np.array(lower), np.array(upper))


def test_ga_yaml_holds_table_3_2_and_search_bounds():
    config = yaml.safe_load(GA_YAML.read_text())
    settings = GaSettings.from_mapping(config['ga'])
    assert (settings.population_size, settings.generations) == (50, 30)
    assert settings.crossover_fraction == 0.8
    assert settings.seed == 0
    assert config['search']['tie_k1_k3'] is True
    assert config['search']['bounds'] == {
        'k1_mps2': [1.0, 100.0],
        'release_delay_s': [0.001, 0.2],
        'k3_mps2': [1.0, 100.0],
    }
    fitness = config['fitness']
    assert (fitness['kind'], fitness['window_s'], fitness['lock_penalty_m']) == (
        'stop_distance',
        0.85,
        50.0,
    )
    # issue 10: robust by default, CVaR of the worst 20 % of the training scenarios
    assert (fitness['robust'], fitness['cvar_fraction']) == ('cvar', 0.2)
    assert config['search']['genes'] == ['k1_mps2', 'release_delay_s', 'k3_mps2']
