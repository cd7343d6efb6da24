"""braking_test, the main job: a reduced matrix (wet only) on the node graph, then its outputs."""

import json
import re
import subprocess
from pathlib import Path

import pytest
from ament_index_python.packages import get_package_prefix
from rosbags.highlevel import AnyReader

from ebike_abs_tuner import braking_test
from ebike_abs_tuner.bag_io import read_run_trace
from ebike_abs_tuner.graph_episode import RECORDED_TOPICS

RUN_TIMEOUT_S = 300.0
PNG_MAGIC = b'\x89PNG\r\n\x1a\n'


@pytest.fixture(scope='module')
def wet_run(tmp_path_factory):
    """``braking_test --surfaces wet`` as ``make demo`` starts it: (completed process, output)."""
    runs_dir = tmp_path_factory.mktemp('runs')
    executable = Path(get_package_prefix('ebike_abs_tuner')) / 'lib/ebike_abs_tuner/braking_test'
    done = subprocess.run(
        [str(executable), '--name', 'wet', '--surfaces', 'wet', '--runs-dir', str(runs_dir)],
        capture_output=True,
        text=True,
        timeout=RUN_TIMEOUT_S,
        check=False,
    )
    return done, runs_dir / 'wet'


def test_runs_succeed_with_one_progress_line_each(wet_run):
    done, _ = wet_run
    assert done.returncode == 0, done.stdout + done.stderr
    progress = [line for line in done.stdout.splitlines() if line.startswith('[')]
    assert len(progress) == 3, done.stdout
    for name in ('wet-abs', 'wet-off', 'wet-oracle'):
        line = next(line for line in progress if name in line)
        assert ' m to 8 km/h' in line and 's wall' in line and ' elapsed' in line
    # each run says when it starts, before any result (a line at once, not after a minute)
    lines = done.stdout.splitlines()
    starts = [k for k, line in enumerate(lines) if line.startswith('  start ')]
    assert len(starts) == 3 and starts[0] == 1 and starts[1] < lines.index(progress[0])


def test_every_run_is_a_readable_bag(wet_run):
    _, output = wet_run
    for name in ('wet-abs', 'wet-off', 'wet-oracle'):
        trace = read_run_trace(output / name / 'bag')
        assert trace.step[0] == 0 and trace.speed_mps[-1] <= 8.0 / 3.6
        with AnyReader([output / name / 'bag']) as reader:  # canonical names, any controller
            assert {c.topic for c in reader.connections} == {f'/{t}' for t in RECORDED_TOPICS}
        assert (output / name / 'logs' / 'plant.log').is_file()


def test_summary_holds_the_kpis_of_every_run(wet_run):
    _, output = wet_run
    summary = json.loads((output / 'summary.json').read_text())
    assert set(summary['runs']) == {'wet-abs', 'wet-off', 'wet-oracle'}
    assert summary['errors'] == {}
    assert summary['gains']['wet']['k1_mps2'] > 0.0
    assert summary['thesis_table_3_3_m']['wet'] == {'abs_on': 4.22, 'abs_off': 4.5}
    for run in summary['runs'].values():
        kpis = run['kpis']
        assert kpis['stopped'] and 3.0 < kpis['braking_distance_m'] < 10.0
        assert kpis['window_s'] == 0.85 and kpis['window_distance_m'] > 0.0
        # the bag's distance is the one the live observer saw
        assert kpis['braking_distance_m'] == pytest.approx(run['graph']['braking_distance_m'])
        # beside what physics allows: the (pitch-safe) supply bound of the run's scenario
        assert kpis['supply_bound_m'] > 3.0
        assert kpis['epsilon'] == pytest.approx(kpis['braking_distance_m'] / kpis['supply_bound_m'])
        # never beaten by a stop that keeps the rider on the bike (one over the bar ends early)
        assert kpis['pitch_over'] or kpis['epsilon'] >= 1.0
    bounds = {run['kpis']['supply_bound_m'] for run in summary['runs'].values()}
    assert len(bounds) == 1  # one scenario, three controllers
    assert not summary['runs']['wet-abs']['kpis']['pitch_over']
    assert summary['runs']['wet-off']['kpis']['release_cycles'] == 0


def test_plots_and_report(wet_run):
    done, output = wet_run
    for name in ('wet_abs_on', 'wet_abs_off', 'wet_oracle', 'wet_comparison'):
        assert (output / f'{name}.png').read_bytes()[:8] == PNG_MAGIC
    report = (output / 'report.md').read_text()
    assert '## Braking distance, thesis table 3.3' in report
    table = next(line for line in report.splitlines() if line.startswith('| wet '))
    assert '4.22' in table and '4.50' in table  # thesis numbers next to these runs
    assert '![wet: comparison](wet_comparison.png)' in report
    assert table in done.stdout, 'the table is printed at the end'


@pytest.mark.parametrize(
    ('arguments', 'message'),
    [
        (['--surfaces', 'mud'], 'unknown surface(s) mud'),
        (['--surfaces', ','], 'give at least one surface'),
        (['--jobs', '0'], '0 is not within 1-16'),
        (['--max-duration-s', '-1'], "'-1' is not within (0, 600] s"),
        (['--name', '../x'], "'../x' is not a directory name"),
        (['--frobnicate'], 'unrecognized arguments: --frobnicate'),
    ],
)
def test_bad_arguments_give_one_line_and_exit_2(arguments, message, capsys):
    with pytest.raises(SystemExit) as exit_info:
        braking_test.main(arguments)
    assert exit_info.value.code == 2
    error = capsys.readouterr().err
    assert error.count('\n') == 1 and message in error, error


def test_existing_run_name_is_refused(tmp_path, capsys):
    (tmp_path / 'taken').mkdir()
    code = braking_test.main(['--name', 'taken', '--runs-dir', str(tmp_path)])
    assert code == 2
    error = capsys.readouterr().err
    assert error.count('\n') == 1 and 'exists already' in error


def test_matrix_has_the_mu_jump_and_lift_off_scenarios(tmp_path):
    matrix = braking_test.load_matrix(braking_test.build_parser().parse_args([]), tmp_path)
    runs = {run.name: run for run in matrix.runs}
    for case in ('mujump-wet2ice-2m', 'mujump-ice2wet-2m', 'liftoff-dry45-100bar'):
        assert {f'{case}-abs', f'{case}-off'} <= set(runs) and f'{case}-oracle' not in runs
    down, up = runs['mujump-wet2ice-2m-abs'], runs['mujump-ice2wet-2m-off']
    assert down.scenario.surface == 'wet' and down.scenario.mu_jumps == ((2.0, 'ice'),)
    assert down.gains is not None and up.gains is None and up.scenario.surfaces == ('ice', 'wet')
    fast = runs['liftoff-wet45-100bar-abs'].scenario
    assert (fast.initial_speed_kmh, fast.lever_pressure_bar) == (45.0, 100.0)
    assert all(run.scenario.model == 'two_wheel' for run in matrix.runs)
    assert runs['dry-abs'].label == 'dry_abs_on' and runs['dry-oracle'].case == ''
    # a --surfaces selection runs those surfaces only
    only_wet = braking_test.load_matrix(
        braking_test.build_parser().parse_args(['--surfaces', 'wet']), tmp_path
    )
    assert {run.name for run in only_wet.runs} == {'wet-abs', 'wet-off', 'wet-oracle'}


@pytest.mark.parametrize(
    ('entry', 'message'),
    [
        ('{name: dry-fast, surface: dry}', 'without a surface'),
        ('{name: fast, surface: dry, colour: red}', "unknown key(s) ['colour']"),
        ('{name: jumpy, surface: wet, mu_jumps: [[2.0, mud]]}', "unknown surface 'mud'"),
        ('{surface: wet}', 'with a name'),
    ],
)
def test_bad_extra_scenario_is_refused(tmp_path, monkeypatch, entry, message):
    source = Path(__file__).resolve().parents[1] / 'config'  # every package's config files
    config = tmp_path / 'config'
    config.mkdir()
    for path in source.glob('*.yaml'):
        (config / path.name).write_text(path.read_text())
    text = (config / 'scenarios.yaml').read_text()
    start = text.index('  extra:')
    end = text.index('\n\n', start)
    (config / 'scenarios.yaml').write_text(text[:start] + f'  extra:\n    - {entry}' + text[end:])
    monkeypatch.setenv('EBIKE_ABS_CONFIG_DIR', str(config))
    with pytest.raises(braking_test.ConfigError, match=re.escape(message)):
        braking_test.load_matrix(braking_test.build_parser().parse_args([]), tmp_path / 'out')
