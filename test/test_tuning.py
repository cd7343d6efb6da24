"""GA tuning of the CBM gains on the batch runner, and the tune / simulate CLIs."""

import dataclasses
import json

import numpy as np
import pytest

from ebike_abs_controller.config import ConfigError
from ebike_abs_controller.controller import load_controller_settings
from ebike_abs_controller.gain_table import load_gain_table
from ebike_abs_tuner import simulate, tune, tuning
from ebike_abs_tuner.batch_runner import BatchRunner, PlantModel
from ebike_abs_tuner.tuning import (
    CandidateFitness,
    load_tuning_config,
    penalised_distance,
    tune_surface,
)


@pytest.fixture(scope='module')
def runner() -> BatchRunner:
    # thesis comparison: the ideal sensor the round-1 gains were tuned with, single-wheel model
    return BatchRunner(PlantModel.thesis())


def short_config(seed: int = 0, robust: str = 'none', population: int = 20, generations: int = 8):
    """A short GA; robust none (the default scenario only) unless asked."""
    config = load_tuning_config()
    ga = dataclasses.replace(
        config.ga, population_size=population, generations=generations, seed=seed
    )
    fitness = dataclasses.replace(config.fitness, robust=robust)
    return dataclasses.replace(config, ga=ga, fitness=fitness)


def test_short_ga_on_wet_beats_thesis_gains_without_locking(runner):
    # the thesis's setting (table 3.1 CBM, ideal sensor, single wheel): with the bike
    # controller's pitch limit binding on wet every candidate stops alike
    base = load_controller_settings(surface='wet', mode='thesis').controller_params('cbm')
    scenario = runner.model.simulation.default_scenario.with_changes(model='single_wheel')
    result = tune_surface('wet', short_config(), runner, base, scenario)
    thesis = load_controller_settings(
        surface='wet', mode='thesis', k1_mps2=16.38, k3_mps2=16.38, release_delay_s=0.001
    ).controller_params('cbm')
    config = short_config()
    fitness = CandidateFitness(
        runner, scenario.with_changes(surface='wet'), thesis, config.search, config.fitness
    )
    thesis_fitness = fitness(np.array([[16.38, 0.001]]))[0]
    assert not result.episode['locked']
    assert result.gains['k1_mps2'] == result.gains['k3_mps2']  # tied, as in the thesis
    assert result.fitness <= thesis_fitness
    # unlocked, and not far from the ABS-off stop (which locks the wheel)
    assert result.episode['braking_distance_m'] < 1.1 * result.abs_off_distance_m
    history = result.ga.best_fitness_history
    assert np.all(np.diff(np.minimum.accumulate(history)) <= 0)


def test_a_stop_that_pitches_over_is_penalised_like_a_lock(runner):
    scenario = runner.model.simulation.default_scenario.with_changes(model='two_wheel')
    off = load_controller_settings(surface='dry').controller_params('none')
    episode = runner.run([scenario.with_changes(surface='dry')], [off]).episode(0)
    settings = load_tuning_config().fitness
    assert episode['pitch_over']
    fitness = penalised_distance(episode, scenario.stop_speed_mps, settings, windowed=False)
    assert fitness >= episode['braking_distance_m'] + settings.lock_penalty_m


def test_same_seed_same_result_different_seed_differs(runner):
    base = load_controller_settings(surface='wet').controller_params('cbm')
    scenario = runner.model.simulation.default_scenario

    def tuned(seed):  # reproducibility needs no long search
        return tune_surface(
            'wet', short_config(seed, population=8, generations=3), runner, base, scenario
        )

    first, again, other = tuned(3), tuned(3), tuned(4)
    assert first.gains == again.gains and first.fitness == again.fitness
    assert not np.array_equal(first.ga.history[0].population, other.ga.history[0].population)


def test_tune_cli_writes_a_gain_table_the_cbm_settings_load(tmp_path, capsys):
    out = tmp_path / 'tune'
    code = tune.main(
        [
            '--surfaces',
            'wet',
            '--population',
            '8',
            '--generations',
            '2',
            '--output',
            str(out),
            '--no-graph',
            '--robust',
            'none',
        ]
    )
    assert code == 0
    table = load_gain_table(out / 'cbm_gains.yaml')
    assert set(table) == {'wet'} and table['wet'].seed == 0
    history = json.loads((out / 'ga_history.json').read_text())
    assert len(history[0]['generations']) == 2
    assert len(history[0]['generations'][0]['population']) == 8
    settings = load_controller_settings(surface='wet', gain_table_file=str(out / 'cbm_gains.yaml'))
    assert settings.controller_params('cbm').cbm.k1_mps2 == pytest.approx(table['wet'].k1_mps2)
    assert 'wet' in capsys.readouterr().out


def test_tune_cli_refuses_unknown_surface(tmp_path, capsys):
    assert tune.main(['--surfaces', 'wet,mud', '--output', str(tmp_path), '--no-graph']) == 2
    assert 'mud' in capsys.readouterr().err


def test_simulate_json_has_the_documented_keys(capsys):
    # thesis comparison: the single-wheel model (two-wheel: the dry stop pitches over)
    argv = ['--surface', 'dry', '--abs', 'off', '--road', 'flat', '--model', 'single_wheel']
    assert simulate.main([*argv, '--json']) == 0
    result = json.loads(capsys.readouterr().out)
    for key in (
        'braking_distance_m',
        'stop_time_s',
        'locked',
        'min_slip',
        'release_cycles',
        'peak_fx_n',
        'mean_decel_mps2',
        'near_lock_time_s',
        'locked_time_s',
        'friction_estimate_final',
        'scenario',
    ):
        assert key in result
    assert result['braking_distance_m'] == pytest.approx(3.94, rel=0.02)
    assert result['peak_fx_n'] == pytest.approx(1200, rel=0.05)
    assert not result['locked']


def test_simulate_uses_the_gain_table_and_explicit_gains(capsys):
    assert simulate.main(['--surface', 'snow', '--gains', 'snow', '--json']) == 0
    table_run = json.loads(capsys.readouterr().out)
    assert table_run['scenario']['k1_mps2'] == load_gain_table()['snow'].k1_mps2
    assert (
        table_run['scenario']['mode'] == 'bike' and table_run['scenario']['sensor'] == 'tone_wheel'
    )
    assert 0.05 <= table_run['friction_estimate_final'] <= 1.0
    assert simulate.main(['--surface', 'snow', '--k1', '20', '--k2', '0.03', '--json']) == 0
    explicit = json.loads(capsys.readouterr().out)
    assert explicit['scenario']['k3_mps2'] == 20.0
    assert explicit['scenario']['release_delay_s'] == 0.03


@pytest.mark.parametrize(
    'argv, fragment',
    [
        (['--surface', 'ice', '--k1', '-5'], 'k1_mps2'),
        (['--initial-speed-kmh', '5', '--stop-speed-kmh', '8'], 'stop_speed_kmh'),
        (['--window-s', '-1'], 'window-s'),
        (['--mu-jump', 'two:ice'], 'mu jump'),
        (['--abs', 'off', '--k1', '20'], 'CBM gains'),
    ],
)
def test_simulate_bad_values_give_one_clear_line(argv, fragment, capsys):
    assert simulate.main(argv) == 2
    err = capsys.readouterr().err
    assert fragment in err and 'Traceback' not in err


def test_short_robust_ga_improves_its_test_fitness_over_the_thesis_gains(runner, tmp_path):
    config = short_config(robust='cvar')
    assert config.train.per_surface >= 20  # issue 10: the shipped split scores >= 20 per surface
    # a smaller split and GA than shipped keep this test short; the procedure is the same
    config = dataclasses.replace(
        config,
        ga=dataclasses.replace(config.ga, population_size=12, generations=5),
        train=dataclasses.replace(config.train, per_surface=8),
        test=dataclasses.replace(config.test, per_surface=6, acceptance_seeds=2),
    )
    thesis = load_controller_settings(
        surface='wet', k1_mps2=16.38, k3_mps2=16.38, release_delay_s=0.001
    ).controller_params('cbm')
    scenario = runner.model.simulation.default_scenario
    progress = []
    result = tune_surface('wet', config, runner, thesis, scenario, progress.append)
    # the test split: its own draws plus the flat road and 2 seeds of classes A and B
    assert result.train_kpis['scenarios'] == 8 and result.test_kpis['scenarios'] == 6 + 1 + 4
    # scored on the training scenarios only; the held-out test set is better too
    assert result.test_kpis['fitness'] < result.baseline_test_kpis['fitness']
    assert result.test_kpis['epsilon_mean'] >= 1.0  # the supply bound is a bound
    assert [p.result.generation for p in progress] == [1, 2, 3, 4, 5]
    assert all(np.isfinite(p.test_fitness) and p.remaining_s >= 0.0 for p in progress)
    assert progress[-1].train_fitness == result.fitness


def test_tune_cli_summary_holds_train_and_test_kpis_per_surface(tmp_path, capsys, quick_ga_config):
    out = tmp_path / 'robust'
    argv = ['--surfaces', 'wet', '--population', '6', '--generations', '2', '--output', str(out)]
    argv += ['--config', str(quick_ga_config)]
    assert tune.main([*argv, '--no-graph', '--robust', 'mean']) == 0
    printed = capsys.readouterr().out
    assert 'test' in printed and 'left' in printed
    entry = json.loads((out / 'summary.json').read_text())['surfaces']['wet']
    for split in ('train', 'test', 'shipped_gains_test'):
        assert entry[split]['epsilon_mean'] >= 1.0
    batch = entry['batch']
    assert batch['pitch_over'] or batch['braking_distance_m'] >= entry['supply_bound_m']


def test_genes_are_controller_settings_written_into_the_controller_parameters():
    config = load_tuning_config()
    genes = ('k1_mps2', 'release_delay_s', 'k3_mps2', 'hold_time_s', 'estimator_window_samples')
    bounds = {
        **config.search.bounds,
        'hold_time_s': (0.0, 0.05),
        'estimator_window_samples': (5, 31),
    }
    space = dataclasses.replace(config.search, genes=genes, bounds=bounds)
    assert space.gene_names == (
        'k1_mps2',
        'release_delay_s',
        'hold_time_s',
        'estimator_window_samples',
    )
    base = load_controller_settings(surface='wet').controller_params('cbm')
    tuned = space.controller(base, np.array([20.0, 0.05, 0.01, 12.6]))
    assert tuned.cbm.k1_mps2 == tuned.cbm.k3_mps2 == 20.0 and tuned.cbm.hold_time_s == 0.01
    assert tuned.estimator.window_samples == 13  # whole-number setting, rounded
    with pytest.raises(ConfigError, match='controller settings'):
        dataclasses.replace(config.search, genes=('k1_mps2', 'no_such_setting'))


def test_shared_genes_are_the_bike_pipelines_settings_for_every_surface():
    config = load_tuning_config()
    space = config.gene_set(tuning.AUTO).space
    assert set(config.gene_set(tuning.AUTO).surfaces) >= {'wet', 'snow', 'ice'}
    base = load_controller_settings().controller_params('cbm')  # surface auto
    genes = (space.lower + space.upper) / 2.0
    tuned = space.controller(base, genes)
    values = dict(zip(space.gene_names, genes, strict=True))
    assert tuned.bike.supervisor.net_hold_factor == values['slip_safety_net_hold_factor']
    assert tuned.bike.supervisor.release_gate_factor == values['slip_release_gate_factor']
    assert tuned.bike.friction.runaway_margin == values['friction_runaway_margin']
    assert tuned.bike.supervisor.low_speed_mps == values['slip_hold_low_speed_mps']
    assert tuned.bike.supervisor.low_speed_hold_factor == values['slip_hold_low_speed_factor']
    assert tuned.bike.schedule_auto  # the gain table stays scheduled on the friction estimate
    assert tuning.gain_table([], seed=0) == {}
    with pytest.raises(ConfigError, match='shared'):
        tune_surface(
            tuning.AUTO,
            dataclasses.replace(config, gene_sets={}),
            BatchRunner(),
            base,
            BatchRunner().model.simulation.default_scenario,
        )
