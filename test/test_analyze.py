"""Tests of the analyze CLI, run trace reading, plots and report on bags synthesised here."""

import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ebike_abs_tuner import import_csv
from ebike_abs_tuner.analyze import main
from ebike_abs_tuner.bag_io import BagError, BagWriter, make_typestore, read_run_trace, run_label
from ebike_abs_tuner.kpis import APPLY, HOLD, RELEASE
from ebike_abs_tuner.report import kpi_table, parse_run_label, thesis_comparison_table

SOURCE_INTERFACES = Path(__file__).resolve().parents[1] / 'src' / 'ebike_abs_msgs'
PERIOD_S = 0.001
V0_MPS = 25.0 / 3.6
STOP_MPS = 8.0 / 3.6
FZ_N = 600.0


@pytest.fixture(scope='module')
def typestore():
    return make_typestore(SOURCE_INTERFACES)


def message(typestore, msgtype, **values):
    """A rosbags message of ``msgtype`` with zeros for every field not given."""
    types = typestore.types
    cls = types[msgtype]
    defaults = {}
    for field in dataclasses.fields(cls):
        if field.name in values or str(field.type).startswith('ClassVar'):
            continue
        kind = str(field.type)
        if kind == 'float':
            defaults[field.name] = 0.0
        elif kind == 'int':
            defaults[field.name] = 0
        elif kind == 'bool':
            defaults[field.name] = False
        elif kind == 'str':
            defaults[field.name] = ''
        else:
            defaults[field.name] = message(typestore, kind.replace('__', '/'))
    return cls(**defaults, **values)


def stamp(typestore, t_s):
    sec = int(t_s)
    time = message(
        typestore, 'builtin_interfaces/msg/Time', sec=sec, nanosec=round((t_s - sec) * 1e9)
    )
    return message(typestore, 'std_msgs/msg/Header', stamp=time)


def write_episode(
    path,
    typestore,
    *,
    decel_mps2,
    commands=None,
    namespace='',
    repeats=(),
    status=True,
    storage='mcap',
    release_open=None,
    onset_s=0.0,
    pitch_from_s=None,
):
    """Bag of a constant-deceleration run from 25 km/h down to 8 km/h, like the recorder writes.

    ``commands``: {step: code} published on abs/valve_command; ``repeats``: steps whose state is
    published twice (lock-step retransmission); ``release_open``: steps with the plant's release
    valve open (hold closed); ``onset_s``: the lever is pulled then (constant speed before);
    ``pitch_from_s``: the rear lifts then and the bike pitches at 1 rad/s, over at the last state.
    """
    plant_topic = f'{namespace}/plant/state'
    duration_s = onset_s + (V0_MPS - STOP_MPS) / decel_mps2 + 2 * PERIOD_S
    steps = np.arange(int(duration_s / PERIOD_S) + 1)
    with BagWriter(path, storage=storage, typestore=typestore) as writer:
        writer.add_topic(plant_topic, 'ebike_abs_msgs/msg/PlantState')
        writer.add_topic(f'{namespace}/abs/valve_command', 'ebike_abs_msgs/msg/ValveCommand')
        if status:
            writer.add_topic(f'{namespace}/abs/status', 'ebike_abs_msgs/msg/AbsStatus')
        for k in steps:
            t_s = k * PERIOD_S
            braked_s = max(t_s - onset_s, 0.0)
            released = release_open is not None and k in release_open
            pitch_rad = 0.0 if pitch_from_s is None else max(t_s - pitch_from_s, 0.0)
            state = message(
                typestore,
                'ebike_abs_msgs/msg/PlantState',
                header=stamp(typestore, t_s),
                step=int(k),
                position_m=V0_MPS * t_s - 0.5 * decel_mps2 * braked_s**2,
                speed_mps=V0_MPS - decel_mps2 * braked_s,
                wheel_speed_radps=(V0_MPS - decel_mps2 * braked_s) / 0.3517,
                relaxed_slip=-0.95 if decel_mps2 < 5.0 else -0.05,
                caliper_pressure_bar=min(70.0, 110.0 * braked_s),
                lever_pressure_bar=70.0,
                longitudinal_force_n=-108.8 * decel_mps2,
                normal_force_n=FZ_N,
                hold_valve_open=not released,
                release_valve_open=released,
                pitch_angle_rad=pitch_rad,
                rear_lift_m=1.2 * math.sin(pitch_rad),
                rear_normal_force_n=0.0 if pitch_rad > 0.0 else 600.0,
                pitched_over=pitch_from_s is not None and k == steps[-1],
            )
            for _ in range(2 if k in repeats else 1):
                writer.write(plant_topic, state, int(t_s * 1e9))
            if commands and k in commands:
                command = message(
                    typestore,
                    'ebike_abs_msgs/msg/ValveCommand',
                    header=stamp(typestore, t_s),
                    step=int(k),
                    command=commands[k],
                )
                writer.write(f'{namespace}/abs/valve_command', command, int(t_s * 1e9))
            if status and k % 20 == 0:
                report = message(
                    typestore,
                    'ebike_abs_msgs/msg/AbsStatus',
                    header=stamp(typestore, t_s),
                    wheel_deceleration_mps2=decel_mps2,
                )
                writer.write(f'{namespace}/abs/status', report, int(t_s * 1e9))
    return path


def braking_distance_m(decel_mps2):
    return (V0_MPS**2 - STOP_MPS**2) / (2 * decel_mps2)


def test_one_bag_summary_plots_report_and_table(tmp_path, typestore, capsys):
    bag = write_episode(tmp_path / 'dry_abs_off' / 'bag', typestore, decel_mps2=6.0)
    assert main([str(bag)]) == 0
    out = capsys.readouterr().out
    run_dir = tmp_path / 'dry_abs_off'
    summary = json.loads((run_dir / 'summary.json').read_text())
    kpis = summary['runs']['dry_abs_off']['kpis']
    assert kpis['braking_distance_m'] == pytest.approx(braking_distance_m(6.0), rel=1e-4)
    assert kpis['stop_time_s'] == pytest.approx((V0_MPS - STOP_MPS) / 6.0, rel=1e-6)
    assert kpis['mfdd_mps2'] == pytest.approx(6.0, rel=1e-4)
    # the run reaches 8 km/h after 0.79 s: the 0.85 s window is not covered, says so
    assert kpis['window_complete'] is False
    assert kpis['window_distance_m'] == pytest.approx(kpis['distance_m'])
    assert kpis['adhesion_utilisation'] == pytest.approx(108.8 * 6.0 / FZ_N)
    assert kpis['release_cycles'] == 0
    assert kpis['locked'] is False
    assert summary['runs']['dry_abs_off']['valve_command_source'] == 'plant valve states'
    assert (run_dir / 'dry_abs_off.png').stat().st_size > 10_000
    assert (run_dir / 'report.md').read_text().startswith('# Braking runs')
    assert 'braking distance to stop speed [m]' in out
    assert f'{braking_distance_m(6.0):.3f}' in out


def test_abs_on_vs_off_side_by_side_with_thesis_table(tmp_path, typestore, capsys):
    cycles = {0: APPLY, 100: RELEASE, 130: APPLY, 300: RELEASE, 320: HOLD, 340: APPLY}
    on = write_episode(tmp_path / 'wet_abs_on' / 'bag', typestore, decel_mps2=6.0, commands=cycles)
    off = write_episode(tmp_path / 'wet_abs_off' / 'bag', typestore, decel_mps2=4.0)
    output = tmp_path / 'compare'
    assert main([str(on), str(off), '--output', str(output), '--k1-mps2', '16.38']) == 0
    out = capsys.readouterr().out
    summary = json.loads((output / 'summary.json').read_text())
    on_kpis = summary['runs']['wet_abs_on']['kpis']
    off_kpis = summary['runs']['wet_abs_off']['kpis']
    assert on_kpis['release_cycles'] == 2
    assert off_kpis['locked'] is True  # relaxed slip -0.95 all run long
    assert on_kpis['braking_distance_m'] < off_kpis['braking_distance_m']
    assert (output / 'comparison.png').is_file()
    assert (output / 'wet_abs_on.png').is_file()
    assert 'thesis table 3.3' in out
    wet_row = next(line for line in out.splitlines() if line.startswith('| wet'))
    assert '4.22' in wet_row and '4.50' in wet_row
    assert f'{braking_distance_m(6.0):.3f}' in wet_row
    assert '![comparison](comparison.png)' in (output / 'report.md').read_text()


def test_json_output_and_oracle_ratio(tmp_path, typestore, capsys):
    run = write_episode(tmp_path / 'run' / 'bag', typestore, decel_mps2=5.0)
    oracle = write_episode(tmp_path / 'oracle' / 'bag', typestore, decel_mps2=6.25)
    assert main([str(run), '--oracle', str(oracle), '--json', '--stop-speed-kmh', '10']) == 0
    summary = json.loads(capsys.readouterr().out)
    kpis = summary['runs']['run']['kpis']
    assert kpis['stop_speed_mps'] == pytest.approx(10.0 / 3.6)
    assert kpis['adhesion_utilisation_ratio_to_oracle'] == pytest.approx(5.0 / 6.25)
    assert summary['settings']['oracle_bag'] == str(oracle)


def test_namespaced_retransmitted_states_and_held_commands(tmp_path, typestore):
    bag = write_episode(
        tmp_path / 'ep' / 'bag',
        typestore,
        decel_mps2=6.0,
        namespace='/ep42',
        repeats={0, 5, 6},
        commands={3: RELEASE, 7: HOLD, 10: APPLY},
        storage='sqlite3',
    )
    trace = read_run_trace(bag)
    assert trace.label == 'ep'
    np.testing.assert_array_equal(trace.step, np.arange(trace.step.size))
    assert np.all(np.diff(trace.t_s) > 0)
    assert trace.valve_command_source == '/ep42/abs/valve_command'
    np.testing.assert_array_equal(
        trace.valve_command[:12],
        [APPLY, APPLY, APPLY, RELEASE, RELEASE, RELEASE, RELEASE, HOLD, HOLD, HOLD, APPLY, APPLY],
    )
    assert trace.status_t_s is not None
    np.testing.assert_allclose(trace.wheel_deceleration_mps2, 6.0)


def test_valve_commands_from_plant_valve_states_without_command_topic(tmp_path, typestore):
    bag = write_episode(
        tmp_path / 'b', typestore, decel_mps2=6.0, status=False, release_open={4, 5, 9}
    )
    trace = read_run_trace(bag, label='custom')
    assert trace.label == 'custom'
    assert trace.valve_command_source == 'plant valve states'
    assert trace.status_t_s is None
    np.testing.assert_array_equal(np.flatnonzero(trace.valve_command == RELEASE), [4, 5, 9])


def test_corrupt_bag_is_one_line_and_exit_2(tmp_path, typestore, capsys):
    bag = write_episode(tmp_path / 'broken' / 'bag', typestore, decel_mps2=6.0)
    data = next(bag.glob('*.mcap'))
    data.write_bytes(data.read_bytes()[:1000])
    assert main([str(bag)]) == 2
    err = capsys.readouterr().err
    assert err.count('\n') == 1
    assert err.startswith(f'analyze: error: {bag}: corrupt or unreadable bag')


def test_missing_bag_and_missing_topic_are_clear_errors(tmp_path, typestore, capsys):
    assert main([str(tmp_path / 'nothing')]) == 2
    assert 'no such bag' in capsys.readouterr().err
    other = tmp_path / 'other'
    with BagWriter(other, typestore=typestore) as writer:
        writer.add_topic('/x', 'std_msgs/msg/Float64')
        writer.write('/x', message(typestore, 'std_msgs/msg/Float64', data=1.0), 1)
    assert main([str(other)]) == 2
    err = capsys.readouterr().err
    assert 'no ebike_abs_msgs/msg/PlantState topic in the bag (topics: /x)' in err


def test_bag_with_a_single_state_is_refused(tmp_path, typestore):
    bag = tmp_path / 'short'
    with BagWriter(bag, typestore=typestore) as writer:
        writer.add_topic('/plant/state', 'ebike_abs_msgs/msg/PlantState')
        writer.write('/plant/state', message(typestore, 'ebike_abs_msgs/msg/PlantState'), 0)
    with pytest.raises(BagError, match='holds 1 plant state'):
        read_run_trace(bag)


@pytest.mark.parametrize(
    'arguments', [['--window-s', '0'], ['--stop-speed-kmh', '-1'], ['--window-s', 'nan'], []]
)
def test_bad_arguments_exit_2(arguments, capsys):
    with pytest.raises(SystemExit) as raised:
        main(['some_bag', *arguments] if arguments else arguments)
    assert raised.value.code == 2
    assert 'error:' in capsys.readouterr().err


def test_cli_process_reports_corrupt_bag_without_traceback(tmp_path, typestore):
    bag = write_episode(tmp_path / 'bad' / 'bag', typestore, decel_mps2=6.0, storage='sqlite3')
    next(bag.glob('*.db3')).write_bytes(b'not a database' * 100)
    done = subprocess.run(
        [sys.executable, '-m', 'ebike_abs_tuner.analyze', str(bag)],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert done.returncode == 2
    assert 'Traceback' not in done.stderr
    assert done.stderr.startswith(f'analyze: error: {bag}: corrupt or unreadable bag')


def test_run_labels_and_report_tables():
    assert run_label('/x/runs/wet_abs_on/bag') == 'wet_abs_on'
    assert run_label('/x/runs/run7') == 'run7'
    assert parse_run_label('wet_abs_on') == ('wet', True)
    assert parse_run_label('2026-ICE-abs-off') == ('ice', False)
    assert parse_run_label('snow') == ('snow', None)
    assert parse_run_label('absolute') == (None, None)
    kpis = {'braking_distance_m': 1.23456, 'locked': True, 'release_cycles': 3, 'mfdd_mps2': None}
    table = kpi_table({'a': kpis})
    assert '| braking distance to stop speed [m]' in table and '1.235 |' in table
    assert 'yes' in table and '| 3 |' in table.replace(' ', '').replace('|3|', '| 3 |')
    base = {'window_s': 0.85, 'stop_speed_mps': 8 / 3.6, 'braking_distance_m': 3.0}
    runs = {
        'dry_abs_on': {**base, 'window_distance_m': 3.9, 'window_complete': False},
        'unlabelled': {**base, 'window_distance_m': 1.0},
    }
    comparison = thesis_comparison_table(runs, {'dry': {'abs_on': 3.94, 'abs_off': 3.94}})
    assert '3.900*' in comparison and '3.94' in comparison
    assert '8 km/h' in comparison
    assert thesis_comparison_table({'unlabelled': base}, {}) is None


def test_three_runs_in_one_table_and_overlay_aligned_at_brake_onset(tmp_path, typestore, capsys):
    # an older episode bag (namespaced topics), a canonical one braked 0.2 s later, and a
    # wheel-speed log without the plant (import_csv: front and rear wheel, no pressure)
    old = write_episode(tmp_path / 'old' / 'bag', typestore, decel_mps2=6.0, namespace='/ep1')
    late = write_episode(tmp_path / 'late' / 'bag', typestore, decel_mps2=5.0, onset_s=0.2)
    t_s = np.arange(1200) * PERIOD_S
    rear_mps = np.maximum(V0_MPS - 4.0 * np.maximum(t_s - 0.1, 0.0), 1.0)
    front_mps = rear_mps * np.where(t_s > 0.1, 0.9, 1.0)  # slip -0.1 while braking
    rows = [
        f'{t!r},{f / 0.3517!r},{r / 0.3517!r}'
        for t, f, r in zip(t_s.tolist(), front_mps.tolist(), rear_mps.tolist(), strict=True)
    ]
    log = tmp_path / 'log.csv'
    log.write_text('time_s,front_speed_radps,rear_speed_radps\n' + '\n'.join(rows) + '\n')
    assert import_csv.main([str(log), '--output', str(tmp_path / 'ride' / 'bag')]) == 0
    output = tmp_path / 'three'
    bags = [str(old), str(late), str(tmp_path / 'ride' / 'bag')]
    assert main([*bags, '--output', str(output)]) == 0
    out = capsys.readouterr().out
    header = next(line for line in out.splitlines() if line.startswith('| KPI'))
    assert [cell.strip() for cell in header.split('|')[2:5]] == ['old', 'late', 'ride']
    assert 'aligned at brake onset' in out
    summary = json.loads((output / 'summary.json').read_text())
    runs = summary['runs']
    assert runs['old']['aligned_at_s'] == pytest.approx(PERIOD_S)
    assert runs['late']['aligned_at_s'] == pytest.approx(0.2 + PERIOD_S)
    # the log's speed falls 1 % below v0 after 0.1 s + 0.01 v0 / 4 m/s^2
    assert runs['ride']['aligned_at_s'] == pytest.approx(0.1 + 0.01 * V0_MPS / 4.0, abs=2e-3)
    late_kpis, ride_kpis = runs['late']['kpis'], runs['ride']['kpis']
    assert late_kpis['braking_distance_m'] == pytest.approx(
        0.2 * V0_MPS + braking_distance_m(5.0), rel=1e-3
    )
    assert ride_kpis['min_slip'] == pytest.approx(-0.1, abs=1e-6), 'slip from the rear wheel'
    assert ride_kpis['peak_fx_n'] is None and ride_kpis['max_caliper_pressure_bar'] is None
    assert ride_kpis['release_cycles'] is None, 'the log holds no valve commands'
    assert runs['ride']['valve_command_source'] == 'none recorded'
    assert (output / 'overlay.png').stat().st_size > 10_000
    assert '![overlay](overlay.png)' in (output / 'report.md').read_text()


def test_a_stop_speed_above_the_initial_speed_is_refused(tmp_path, typestore, capsys):
    bag = write_episode(tmp_path / 'dry_abs_off' / 'bag', typestore, decel_mps2=6.0)
    assert main([str(bag), '--stop-speed-kmh', '40']) == 2  # starts at 25 km/h
    error = capsys.readouterr().err
    assert '--stop-speed-kmh 40 is not below the initial speed of dry_abs_off (25.0 km/h)' in error
    assert error.count('\n') == 1


def test_pitch_kpis_and_panels_of_a_two_wheel_run(tmp_path, typestore):
    flat = write_episode(tmp_path / 'dry_abs_on' / 'bag', typestore, decel_mps2=6.0)
    over = write_episode(
        tmp_path / 'dry_abs_off' / 'bag', typestore, decel_mps2=8.0, pitch_from_s=0.3
    )
    output = tmp_path / 'both'
    assert main([str(flat), str(over), '--output', str(output)]) == 0
    runs = json.loads((output / 'summary.json').read_text())['runs']
    down, lifted = runs['dry_abs_on']['kpis'], runs['dry_abs_off']['kpis']
    assert down['pitch_over'] is False and down['max_rear_lift_m'] == 0.0
    assert down['rear_lift_time_s'] == 0.0
    duration_s = (V0_MPS - STOP_MPS) / 8.0 + 2 * PERIOD_S
    assert lifted['pitch_over'] is True
    assert lifted['max_pitch_deg'] == pytest.approx(math.degrees(duration_s - 0.3), abs=0.2)
    assert lifted['rear_lift_time_s'] == pytest.approx(duration_s - 0.3, abs=2 * PERIOD_S)
    assert lifted['max_rear_lift_m'] == pytest.approx(1.2 * math.sin(duration_s - 0.3), abs=0.01)
    assert 'pitched over (two-wheel model)' in (output / 'report.md').read_text()
