"""Issue 11: the lift-off protection's thresholds tuned by the GA (``tune --surfaces lift_off``)."""

import dataclasses
import json

import numpy as np
import pytest
import yaml

from ebike_abs_controller.config import ConfigError
from ebike_abs_controller.controller import load_controller_settings
from ebike_abs_tuner import tune, tuning
from ebike_abs_tuner.batch_runner import K_MAX_REAR_LIFT_M, K_PITCH_OVER, BatchRunner
from ebike_abs_tuner.genetic_algorithm import GeneticAlgorithm
from ebike_abs_tuner.scenario_distribution import scenario_sets
from ebike_abs_tuner.tuning import FlatStopConstraint, ScenarioScorer, load_tuning_config

LIFT_OFF_GENES = (
    'lift_off_hold_fraction',
    'lift_off_release_fraction',
    'lift_off_rear_drop_mps2',
    'lift_off_release_s',
)


def test_the_lift_off_gene_set_is_the_protections_thresholds_on_dry_and_wet():
    gene_set = load_tuning_config().gene_set(tuning.LIFT_OFF)
    assert gene_set.space.gene_names == LIFT_OFF_GENES
    assert set(gene_set.surfaces) == {'dry', 'wet'}  # where the pitch limit binds
    base = load_controller_settings().controller_params('cbm')  # surface auto, protection on
    genes = (gene_set.space.lower + gene_set.space.upper) / 2.0
    supervisor = gene_set.space.controller(base, genes).bike.supervisor
    values = dict(zip(LIFT_OFF_GENES, genes, strict=True))
    assert supervisor.lift_enabled
    assert supervisor.hold_fraction == values['lift_off_hold_fraction']
    assert supervisor.release_fraction == values['lift_off_release_fraction']
    assert supervisor.rear_drop_mps2 == values['lift_off_rear_drop_mps2']
    assert supervisor.lift_release_s == values['lift_off_release_s']


def test_tune_lift_off_changes_the_thresholds_within_bounds_and_they_load(
    tmp_path, capsys, quick_ga_config
):
    data = yaml.safe_load(quick_ga_config.read_text())  # smaller still: 3 train, 3 test each
    data['scenarios']['train']['per_surface'] = 3
    data['scenarios']['test'].update(per_surface=2, acceptance_classes=[])
    config = tmp_path / 'ga.lift.yaml'
    config.write_text(yaml.safe_dump(data))
    out = tmp_path / 'lift'
    argv = ['--surfaces', 'lift_off', '--population', '4', '--generations', '2', '--seed', '3']
    argv += ['--output', str(out), '--config', str(config), '--no-graph']
    assert tune.main(argv) == 0
    assert 'lift_off_settings.yaml' in capsys.readouterr().out
    written = yaml.safe_load((out / 'lift_off_settings.yaml').read_text())
    values = written['/**']['ros__parameters']
    assert tuple(values) == LIFT_OFF_GENES
    bounds = load_tuning_config(config).gene_set(tuning.LIFT_OFF).space.bounds
    configured = load_controller_settings()
    for name, value in values.items():
        low, high = bounds[name]
        assert low <= value <= high
    # config/cbm.params.yaml's thresholds are the first individual (seed_with_base); the file
    # holds the best
    (history,) = json.loads((out / 'ga_history.json').read_text())
    assert tuple(history['gene_names']) == LIFT_OFF_GENES
    first, last = history['generations'][0], history['generations'][-1]
    assert first['population'][0] == [getattr(configured, name) for name in LIFT_OFF_GENES]
    assert last['best_fitness_so_far'] <= first['fitness'][0]
    best = dict(zip(LIFT_OFF_GENES, last['best_genes_so_far'], strict=True))
    assert values == {name: round(value, 4) for name, value in best.items()}
    # the file round-trips into the controller the cbm node and the batch runner build
    supervisor = load_controller_settings(**values).controller_params('cbm').bike.supervisor
    assert supervisor.hold_fraction == values['lift_off_hold_fraction']
    assert supervisor.lift_release_s == values['lift_off_release_s']
    entry = json.loads((out / 'summary.json').read_text())['surfaces']['lift_off']
    # scored on dry and wet (two-wheel model): train, held-out test and the hand-set on test
    # training: the drawn scenarios and issue 11's 2 flat stops per surface (flat_constraint)
    assert entry['train']['scenarios'] == 2 * 3 + 2 * 2
    assert entry['train']['constrained'] == 2 * 2
    assert entry['test']['scenarios'] == entry['shipped_gains_test']['scenarios'] == 2 * (2 + 1)
    for split in ('train', 'test', 'shipped_gains_test'):
        assert entry[split]['epsilon_mean'] >= 1.0  # against the pitch-safe supply bound


@pytest.mark.parametrize(
    ('change', 'fragment'),
    [
        ({'genes': ['lift_off_hold_fraction', 'lift_off_hold_fractoin']}, 'lift_off_hold_fractoin'),
        ({'bounds': {'lift_off_hold_fraction': [0.5, 3.0]}}, "setting's range"),
        ({'bounds': {'lift_off_hold_fraction': [0.9, 0.6]}}, 'not low < high'),
        ({'surfaces': ['dry', 'mud']}, 'mud'),
    ],
)
def test_a_bad_lift_off_gene_or_bound_is_one_line_and_exit_2(
    tmp_path, capsys, quick_ga_config, change, fragment
):
    data = yaml.safe_load(quick_ga_config.read_text())
    section = data['lift_off']
    for key, value in change.items():
        section[key] = {**section[key], **value} if isinstance(value, dict) else value
    bad = tmp_path / 'bad.yaml'
    bad.write_text(yaml.safe_dump(data))
    argv = ['--surfaces', 'lift_off', '--config', str(bad), '--output', str(tmp_path / 'o')]
    assert tune.main(argv) == 2
    err = capsys.readouterr().err
    assert fragment in err and 'lift_off' in err
    assert len(err.strip().splitlines()) == 1 and 'Traceback' not in err
    assert not (tmp_path / 'o').exists()


def test_tune_lift_off_refuses_the_expert_mode(tmp_path, capsys):
    argv = ['--surfaces', 'lift_off', '--no-lift-off-protection', '--output', str(tmp_path / 'o')]
    assert tune.main(argv) == 2
    assert 'no-lift-off-protection' in capsys.readouterr().err


def test_a_rear_wheel_lifted_beyond_5_cm_is_penalised_a_pitch_over_too():
    runner = BatchRunner()  # two-wheel model, tone wheels
    scenario = runner.model.simulation.default_scenario.with_changes(
        surface='dry', road_class='flat', model='two_wheel'
    )
    fitness = load_tuning_config().fitness
    assert fitness.rear_lift_limit_m == 0.05 and fitness.rear_lift_penalty > 0.0
    protected = load_controller_settings().controller_params('cbm')
    expert = load_controller_settings(lift_off_protection=False).controller_params('cbm')
    off = dataclasses.replace(protected, kind='none')
    scorer = ScenarioScorer(runner, [scenario], off, fitness)
    result = scorer.run([protected, expert])
    lift = result.kpis[:, K_MAX_REAR_LIFT_M]
    assert lift[0] <= 0.05 < lift[1] and result.kpis[1, K_PITCH_OVER] > 0.5
    scores = scorer.scores(result)[0]
    scorer.settings = dataclasses.replace(fitness, rear_lift_penalty=0.0)
    unpenalised = scorer.scores(result)[0]
    np.testing.assert_allclose(scores - unpenalised, [0.0, fitness.rear_lift_penalty])


# the hand-set thresholds (before the constrained GA's were shipped) stop the dry 25 km/h 70 bar
# flat stop within 1.018 x its bound, those of an unconstrained GA run (README, "hold in [0.5, 1]")
# at 1.066 x
HAND_SET = {
    'lift_off_hold_fraction': 0.85,
    'lift_off_release_fraction': 1.0,
    'lift_off_rear_drop_mps2': 4.0,
    'lift_off_release_s': 0.03,
}
UNCONSTRAINED_GA = {
    'lift_off_hold_fraction': 0.7591,
    'lift_off_release_fraction': 1.1056,
    'lift_off_rear_drop_mps2': 8.8839,
    'lift_off_release_s': 0.0785,
}


def test_issue_11s_flat_stops_are_constrained_training_stops_and_stay_out_of_the_test_split():
    config = load_tuning_config()
    gene_set = config.gene_set(tuning.LIFT_OFF)
    constraint = gene_set.constraint
    assert constraint.stops == ((25.0, 70.0), (45.0, 100.0))
    assert constraint.bound_ratio_limit == 1.05 and constraint.penalty > 0.0
    assert gene_set.seed_with_base
    base = BatchRunner().model.simulation.default_scenario
    stops = constraint.scenarios(gene_set.surfaces, base)
    assert {(s.surface, s.initial_speed_kmh, s.lever_pressure_bar) for s in stops} == {
        (surface, *stop) for surface in ('dry', 'wet') for stop in constraint.stops
    }
    assert all(s.road_class == 'flat' and s.lever_rise_time_s == 0.0 for s in stops)
    assert all(s.model == 'two_wheel' and s.rear_sensor for s in stops)
    sets = scenario_sets(config.train, config.test, gene_set.surfaces, base)
    test = {s for surface in gene_set.surfaces for s in sets.test[surface]}
    train = {s for surface in gene_set.surfaces for s in sets.train[surface]}
    assert not set(stops) & test and not train & test
    # the test split is the one it was: the drawn scenarios and issue 9's acceptance roads
    assert len(test) == 2 * (config.test.per_surface + 1 + 2 * config.test.acceptance_seeds)


@pytest.mark.parametrize(
    ('change', 'fragment'),
    [
        ({'stops': [[25.0]]}, 'stops'),
        ({'stops': [[5.0, 70.0]]}, 'speed'),
        ({'bound_ratio_limit': 0.9}, 'bound_ratio_limit'),
        ({'penalty': 0.0}, 'penalty'),
    ],
)
def test_a_bad_flat_constraint_is_refused_naming_it(tmp_path, quick_ga_config, change, fragment):
    data = yaml.safe_load(quick_ga_config.read_text())
    data['lift_off']['flat_constraint'].update(change)
    bad = tmp_path / 'bad.yaml'
    bad.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError, match=fragment):
        load_tuning_config(bad)


def test_the_constraint_penalty_fires_on_a_flat_stop_beyond_1_05_x_its_bound_only():
    runner = BatchRunner()  # two-wheel model, tone wheels
    config = load_tuning_config()
    constraint = config.gene_set(tuning.LIFT_OFF).constraint
    base = runner.model.simulation.default_scenario
    (dry_25_70,) = FlatStopConstraint(stops=((25.0, 70.0),)).scenarios(['dry'], base)
    hand_set = load_controller_settings(**HAND_SET).controller_params('cbm')
    slower = load_controller_settings(**UNCONSTRAINED_GA).controller_params('cbm')
    off = dataclasses.replace(hand_set, kind='none')
    scorer = ScenarioScorer(
        runner, [], off, config.fitness, constraint=constraint, constrained=[dry_25_70]
    )
    result = scorer.run([hand_set, slower])
    ratio = result.braking_distance_m / scorer.bound_m[0]
    assert ratio[0] <= 1.05 < ratio[1]  # issue 11's acceptance: 1.018 and 1.066 x
    assert not result.kpis[:, K_PITCH_OVER].any()
    assert (result.kpis[:, K_MAX_REAR_LIFT_M] <= 0.05).all()
    scores = scorer.scores(result)[0]
    unconstrained = ScenarioScorer(runner, [dry_25_70], off, config.fitness)
    plain = unconstrained.scores(result)[0]
    np.testing.assert_allclose(scores - plain, [0.0, constraint.penalty])
    assert scorer.kpis(slower)['constraint_violations'] == 1
    assert scorer.kpis(hand_set)['constraint_violations'] == 0


def test_constrained_stops_need_their_constraint():
    runner = BatchRunner()
    base = runner.model.simulation.default_scenario
    off = load_controller_settings().controller_params('none')
    with pytest.raises(ConfigError, match='constraint'):
        ScenarioScorer(runner, [], off, load_tuning_config().fitness, constrained=[base])


def test_the_ga_starts_from_the_configured_thresholds_and_keeps_its_draws():
    space = load_tuning_config().gene_set(tuning.LIFT_OFF).space
    base = load_controller_settings().controller_params('cbm')
    configured = space.genes_of(base)
    settings = load_controller_settings()
    np.testing.assert_array_equal(configured, [getattr(settings, n) for n in LIFT_OFF_GENES])
    assert space.controller(base, configured) == base
    ga = load_tuning_config().ga
    ga = dataclasses.replace(ga, population_size=6, generations=1, elite_count=1)
    seen = []

    def record(population):
        seen.append(population)
        return np.zeros(population.shape[0])

    GeneticAlgorithm(space.lower, space.upper, ga).run(record, initial=configured[None, :])
    GeneticAlgorithm(space.lower, space.upper, ga).run(record)
    seeded, drawn = seen
    np.testing.assert_array_equal(seeded[0], configured)
    np.testing.assert_array_equal(seeded[1:], drawn[1:])
    outside = configured.copy()
    outside[0] = space.upper[0] + 1.0
    with pytest.raises(ValueError, match='outside its bounds'):
        GeneticAlgorithm(space.lower, space.upper, ga).run(record, initial=outside[None, :])
