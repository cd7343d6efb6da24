"""import_csv: a data logger's CSV (speed samples or tooth edges) into a bag replay reads."""

import json
import math

import numpy as np
import pytest

from ebike_abs_controller.commands import COMMAND_APPLY, COMMAND_RELEASE
from ebike_abs_tuner import import_csv, replay
from ebike_abs_tuner.bag_io import read_custom_data
from ebike_abs_tuner.logger_csv import LoggerCsvError, read_logger_csv, samples_from_edges
from ebike_abs_tuner.wheel_streams import read_ride

RADIUS_M = 0.3517
TEETH = 48
PITCH_RAD = 2.0 * math.pi / TEETH


def write_csv(path, header, rows):
    lines = [','.join(header)] + [','.join(str(cell) for cell in row) for row in rows]
    path.write_text('\n'.join(lines) + '\n')
    return path


def import_file(csv_path, bag, *options):
    return import_csv.main([str(csv_path), '--output', str(bag), *map(str, options)])


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_speed_samples_round_trip(tmp_path, storage, capsys):
    t_s = np.arange(200) * 0.001
    front_radps = 19.7 - 30.0 * t_s
    rear_kmh = 25.0 - 10.0 * t_s
    rows = []
    for k, t in enumerate(t_s):
        valid = 0 if k == 50 else 1
        command = 'RELEASE' if 100 <= k < 120 else ('HOLD' if k == 120 else 'APPLY')
        front = '' if k == 60 else repr(float(front_radps[k]))
        rows.append([repr(float(t)), front, repr(float(rear_kmh[k])), valid, command])
    header = ['time_s', 'front_speed_radps', 'rear_speed_kmh', 'front_valid', 'valve_command']
    csv_path = write_csv(tmp_path / 'log.csv', header, rows)
    assert (
        import_file(csv_path, tmp_path / 'bag', '--storage', storage, '--wheel-radius-m', RADIUS_M)
        == 0
    )
    assert '200 samples of the front and rear wheel, valve commands' in capsys.readouterr().out

    ride = read_ride(tmp_path / 'bag')
    assert (ride.front.topic, ride.rear.topic) == ('/wheel/speed', '/rear_wheel/speed')
    assert np.array_equal(ride.front.step, np.arange(200))
    assert np.allclose(ride.front.stamp_s, t_s, atol=1e-9)
    speeds = ride.front.samples['speed_radps']
    valid = ride.front.samples['valid']
    assert not valid[50] and not valid[60] and valid.sum() == 198
    keep = valid
    assert np.array_equal(speeds[keep], front_radps[keep])
    assert np.allclose(ride.rear.samples['speed_radps'], rear_kmh / 3.6 / RADIUS_M, rtol=1e-12)
    commands = ride.commands.by_step()
    assert commands[99] == COMMAND_APPLY and commands[100] == COMMAND_RELEASE
    assert commands[120] == 1
    custom = read_custom_data(tmp_path / 'bag')
    assert custom['ebike_abs.source'] == str(csv_path)
    assert custom['ebike_abs.csv_layout'] == 'speed samples'


def test_tooth_edges_become_tone_wheel_samples(tmp_path):
    omega_radps = 20.0
    front_edges = 0.0005 + np.arange(40) * PITCH_RAD / omega_radps  # steady 20 rad/s
    rear_edges = 0.0002 + np.arange(40) * PITCH_RAD / 21.0
    rows = [['front', repr(float(t))] for t in front_edges] + [
        ['rear', repr(float(t))] for t in rear_edges
    ]
    csv_path = write_csv(tmp_path / 'edges.csv', ['wheel', 'edge_time_s'], rows)
    assert import_file(csv_path, tmp_path / 'bag', '--teeth', TEETH) == 0
    ride = read_ride(tmp_path / 'bag')
    front = ride.front.samples
    assert ride.front.stamp_s[0] == pytest.approx(0.0002)
    assert np.allclose(np.diff(ride.front.stamp_s), 0.001)
    valid = front['valid']
    assert not valid[: int((front_edges[1] - 0.0002) / 0.001)].any()
    assert valid[-1] and np.allclose(front['speed_radps'][valid], omega_radps, rtol=1e-9)
    assert np.all(front['teeth_per_revolution'] == TEETH)
    assert np.allclose(front['last_tooth_period_s'][valid], PITCH_RAD / omega_radps)
    assert np.all(np.diff(front['edge_count']) >= 0) and front['edge_count'][-1] == 40
    rear = ride.rear.samples
    steady = rear['valid'] & (ride.rear.stamp_s <= rear_edges[-1])
    assert steady.sum() > 200 and np.allclose(rear['speed_radps'][steady], 21.0, rtol=1e-9)
    after = ride.rear.stamp_s > rear_edges[-1] + PITCH_RAD / 21.0  # no edge since: decaying
    assert after.any() and np.all(rear['speed_radps'][after] < 21.0)


def test_a_silent_tone_wheel_decays_toward_zero():
    edges = np.array([0.0, 0.01, 0.02])  # 13.09 rad/s, then no edge: locking
    t_s = np.array([0.005, 0.015, 0.025, 0.04, 0.1])
    samples = samples_from_edges(edges, t_s, TEETH)
    assert samples['valid'].tolist() == [False, True, True, True, True]
    assert samples['speed_radps'][1] == pytest.approx(PITCH_RAD / 0.01)
    assert samples['speed_radps'][2] == pytest.approx(PITCH_RAD / 0.01)
    assert samples['speed_radps'][3] == pytest.approx(PITCH_RAD / 0.02)
    assert samples['speed_radps'][4] == pytest.approx(PITCH_RAD / 0.08)
    assert samples['time_since_last_edge_s'][4] == pytest.approx(0.08)


def test_an_imported_braking_log_replays(tmp_path, capsys):
    t_s = np.arange(600) * 0.001
    speed_mps = np.clip(25.0 / 3.6 - 40.0 * np.clip(t_s - 0.1, 0.0, None), 0.5, None)
    rows = [[repr(float(t)), repr(float(v))] for t, v in zip(t_s, speed_mps, strict=True)]
    csv_path = write_csv(tmp_path / 'lock.csv', ['time_s', 'front_speed_mps'], rows)
    assert import_file(csv_path, tmp_path / 'bag') == 0
    capsys.readouterr()
    code = replay.main(
        [str(tmp_path / 'bag'), '-p', 'surface:=wet', '--json', '--output', str(tmp_path)]
    )
    summary = json.loads(capsys.readouterr().out)
    assert code == 0 and summary['samples'] == 600 and summary['rear_topic'] is None
    assert summary['releases'] >= 1 and 0.1 < summary['first_release_s'] < 0.2


@pytest.mark.parametrize(
    ('header', 'rows', 'options', 'text'),
    [
        (['t', 'front_speed_radps'], [[0, 1]], [], 'neither time_s'),
        (['time_s', 'speed'], [[0, 1]], [], 'no front speed column'),
        (['time_s', 'front_speed_radps'], [[0, 1], [0, 2]], [], 'not strictly increasing'),
        (['time_s', 'front_speed_radps'], [[0, 'x']], [], "'x' is not a number"),
        (['time_s', 'front_speed_radps', 'valve_command'], [[0, 1, 'OPEN']], [], 'OPEN'),
        (['wheel', 'edge_time_s'], [['front', 0], ['front', 1]], [], '--teeth'),
        (['wheel', 'edge_time_s'], [['middle', 0]], ['--teeth', 48], 'middle'),
    ],
)
def test_bad_files_are_one_line_and_exit_code_2(tmp_path, capsys, header, rows, options, text):
    csv_path = write_csv(tmp_path / 'bad.csv', header, rows)
    assert import_file(csv_path, tmp_path / 'bag', *options) == 2
    err = capsys.readouterr().err
    assert err.startswith('import_csv: error:') and text in err and err.count('\n') == 1
    assert not (tmp_path / 'bag').exists()


def test_missing_file_is_reported(tmp_path):
    with pytest.raises(LoggerCsvError, match='cannot read'):
        read_logger_csv(tmp_path / 'none.csv', wheel_radius_m=RADIUS_M)
