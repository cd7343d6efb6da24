"""Silent acceptance refused: bad CLI and config values give one line (issue 14 item 7)."""

import os
import shutil
import subprocess
from pathlib import Path

import pytest
from ament_index_python.packages import get_package_prefix

from ebike_abs_controller.bike_parameters import load_bike_params
from ebike_abs_controller.config import ConfigError, config_path
from ebike_abs_tuner import simulate, tune


def test_sprung_mass_above_the_total_mass_is_refused(tmp_path):
    path = tmp_path / 'bike.yaml'
    shutil.copy(config_path('ebike_abs_controller', 'bike.yaml'), path)
    text = path.read_text()
    mass = load_bike_params(path).vehicle.total_mass_kg
    path.write_text(
        '\n'.join(
            f'  sprung_mass_kg: {mass + 1.0}'
            if line.strip().startswith('sprung_mass_kg:')
            else line
            for line in text.splitlines()
        )
    )
    with pytest.raises(ConfigError, match=r'sprung_mass_kg .* exceed total_mass_kg'):
        load_bike_params(path)


@pytest.mark.parametrize(
    ('arguments', 'message'),
    [
        (['--abs', 'off', '--k1', '20'], '--k1: CBM gains, unused with ABS off (--abs off)'),
        (['--controller', 'oracle', '--k2', '0.1'], '--k2: CBM gains, unused with --controller'),
    ],
)
def test_gains_for_a_controller_that_ignores_them_are_refused(arguments, message, capsys):
    assert simulate.main(['--surface', 'wet', *arguments]) == 2
    error = capsys.readouterr().err
    assert message in error and error.count('\n') == 1


def test_tune_refuses_an_existing_output_directory(tmp_path, capsys):
    (tmp_path / 'taken').mkdir()
    arguments = ['--surfaces', 'wet', '--output', str(tmp_path / 'taken'), '--no-graph']
    assert tune.main(arguments) == 2
    assert 'exists already: choose another --output' in capsys.readouterr().err


@pytest.mark.parametrize('population', ['100000000', '0', '1e8'])
def test_tune_population_is_bounded(tmp_path, population, capsys):
    with pytest.raises(SystemExit) as done:
        tune.main(['--population', population, '--output', str(tmp_path / 'out')])
    assert done.value.code == 2
    assert 'tune: error: argument --population: ' in capsys.readouterr().err
    assert not (tmp_path / 'out').exists()


def test_tune_interrupted_writes_the_surfaces_done_so_far(
    tmp_path, monkeypatch, capsys, quick_ga_config
):
    calls = []
    real = tune.tune_surface

    def interrupt_second(surface, *args):
        calls.append(surface)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(surface, *args)

    monkeypatch.setattr(tune, 'tune_surface', interrupt_second)
    output = tmp_path / 'out'
    arguments = ['--surfaces', 'wet,ice', '--population', '6', '--generations', '2']
    arguments += ['--config', str(quick_ga_config)]
    assert tune.main([*arguments, '--output', str(output), '--no-graph']) == 130
    assert 'interrupted while tuning ice; wrote the surfaces done so far (wet)' in (
        capsys.readouterr().err
    )
    table = (output / tune.GAIN_TABLE_FILE).read_text()
    assert 'wet' in table and 'ice' not in table
    assert (output / tune.SUMMARY_FILE).is_file()


def test_braking_test_checks_a_broken_configuration_before_anything_starts(tmp_path, repo_root):
    config = tmp_path / 'config'
    shutil.copytree(repo_root / 'config', config)
    params = config / 'cbm.params.yaml'
    params.write_text(
        '\n'.join(
            '    k2_per_s: -5.0' if line.strip().startswith('k2_per_s:') else line
            for line in params.read_text().splitlines()
        )
    )
    done = subprocess.run(
        [
            str(Path(get_package_prefix('ebike_abs_tuner')) / 'lib/ebike_abs_tuner/braking_test'),
            '--surfaces',
            'wet',
            '--runs-dir',
            str(tmp_path / 'runs'),
            '--name',
            'broken',
        ],  # fmt: skip
        capture_output=True,
        text=True,
        timeout=600,
        env=dict(os.environ, EBIKE_ABS_CONFIG_DIR=str(config)),
    )
    assert done.returncode == 2, done.stderr
    assert done.stderr.count('\n') == 1, done.stderr
    assert 'cbm' in done.stderr and 'k2_per_s: -5.0 must be greater than 0.0' in done.stderr
    assert not (tmp_path / 'runs').exists()  # nothing started, nothing written
    assert done.stdout == ''
