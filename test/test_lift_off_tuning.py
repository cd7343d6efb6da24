"""Issue 11: the lift-off protection's thresholds tuned by the GA (``tune --surfaces lift_off``)."""

import dataclasses
import json

import numpy as np
import pytest
import yaml

from ebike_abs_controller.controller import load_controller_settings
from ebike_abs_tuner import tune, tuning
from ebike_abs_tuner.batch_runner import K_MAX_REAR_LIFT_M, K_PITCH_OVER, BatchRunner
from ebike_abs_tuner.tuning import ScenarioScorer, load_tuning_config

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
    hand_set = load_controller_settings()
    for name, value in values.items():
        low, high = bounds[name]
        assert low <= value <= high
    assert any(values[name] != getattr(hand_set, name) for name in LIFT_OFF_GENES)
    # the file round-trips into the controller the cbm node and the batch runner build
    supervisor = load_controller_settings(**values).controller_params('cbm').bike.supervisor
    assert supervisor.hold_fraction == values['lift_off_hold_fraction']
    assert supervisor.lift_release_s == values['lift_off_release_s']
    entry = json.loads((out / 'summary.json').read_text())['surfaces']['lift_off']
    # scored on dry and wet (two-wheel model): train, held-out test and the hand-set on test
    assert entry['train']['scenarios'] == 2 * 3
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
