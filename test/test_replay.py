"""replay: an episode's bag through the controller core, open loop; bags of other writers.

One recorded graph episode (``make demo``'s wet ABS-on run: 25 -> 8 km/h, 70 bar, road class A,
seed 0, the surface's tuned gains) is shared by the module: its bag must carry the canonical topic
names and the controller settings, and replaying it with those settings must give back the
commands the ``cbm`` node sent.
"""

import json

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import Writer

from ebike_abs_controller.commands import COMMAND_APPLY, COMMAND_RELEASE
from ebike_abs_controller.config import config_path
from ebike_abs_controller.wheel_sample import WHEEL_SAMPLE_DTYPE
from ebike_abs_plant.scenario import load_simulation_settings
from ebike_abs_tuner import analyze, replay
from ebike_abs_tuner import graph_episode as ge
from ebike_abs_tuner.bag_io import (
    BagWriter,
    make_typestore,
    read_bag,
    read_custom_data,
    read_run_trace,
)
from ebike_abs_tuner.batch_runner import BatchRunner
from ebike_abs_tuner.supply_bound import supply_bound
from ebike_abs_tuner.wheel_streams import WheelStream, paired_rear_indices, read_ride

CANONICAL_TOPICS = {f'/{topic}' for topic in ge.RECORDED_TOPICS}
RADIUS_M = 0.3517


@pytest.fixture(scope='module')
def episode(tmp_path_factory):
    """The recorded demo-style wet episode (EpisodeResult), ABS on with the tuned gains."""
    root = tmp_path_factory.mktemp('replay_episode')
    scenario = load_simulation_settings().default_scenario.with_changes(surface='wet')
    request = ge.EpisodeRequest(scenario, controller='cbm', bag_path=root / 'wet-abs' / 'bag')
    return ge.run_graph_episode(request)


def recorded_status_near(bag_path, time_s):
    """What the node reported around ``time_s`` (its last AbsStatus before it and the faults)."""
    if time_s is None:
        return 'no differing command'
    status = read_bag(bag_path, ['/abs/status'])['/abs/status']
    before = np.flatnonzero(status.header_stamp_s <= time_s)
    fields = ('phase', 'fault_code', 'rear_reference', 'reference_speed_mps', 'release_count')
    last = {name: status[name][before[-1]].item() for name in fields} if before.size else None
    faults = status.header_stamp_s[status['fault_code'] != 0]
    return f'last status before it: {last}; statuses with a fault at {faults[:5].tolist()} s'


def run_replay(capsys, *arguments):
    """(exit code, parsed --json output or None, stderr) of ``replay ARGUMENTS --json``."""
    code = replay.main([str(a) for a in arguments] + ['--json'])
    captured = capsys.readouterr()
    return code, json.loads(captured.out) if code == 0 else None, captured.err


def test_episode_bag_has_canonical_topic_names_and_its_settings(episode):
    with AnyReader([episode.bag_path]) as reader:
        topics = {connection.topic for connection in reader.connections}
    assert topics == CANONICAL_TOPICS, 'the episode namespace must not be in the topic names'
    custom = read_custom_data(episode.bag_path)
    assert custom['namespace'] == episode.namespace != '/'
    assert custom[ge.METADATA_CONTROLLER] == 'cbm'
    assert json.loads(custom[ge.METADATA_SCENARIO])['surface'] == 'wet'
    parameters = json.loads(custom[ge.METADATA_CONTROLLER_PARAMETERS])
    assert parameters['surface'] == 'wet' and 'k2_per_s' in parameters
    # the project's readers take the new names as they took the namespaced ones
    trace = read_run_trace(episode.bag_path)
    assert trace.valve_command_source == '/abs/valve_command'
    assert np.array_equal(trace.step, episode.trace['step'])


def test_replay_with_the_recorded_settings_reproduces_the_commands(episode, tmp_path, capsys):
    code, summary, _ = run_replay(capsys, episode.bag_path, '--output', tmp_path)
    assert code == 0
    assert summary['front_topic'] == '/wheel/speed'
    assert summary['rear_topic'] == '/rear_wheel/speed', 'the default bike has a rear sensor'
    assert summary['command_topic'] == '/abs/valve_command'
    assert summary['samples'] == episode.trace['step'].size
    assert summary['commands_compared'] >= 0.99 * summary['samples']
    first_differing_s = summary['first_differing_command_s']
    assert summary['command_match_fraction'] >= 0.999, (
        f'the replay departs from the recording at {first_differing_s} s; '
        + recorded_status_near(episode.bag_path, first_differing_s)
    )
    assert summary['releases'] == summary['recorded_releases'] == episode.kpis['release_cycles']
    phases = summary['phase_samples']
    assert phases['RELEASE'] + phases['HOLD'] > 0.1 * summary['samples'], (
        'the wet demo run modulates the pressure: nothing but APPLY to compare otherwise'
    )
    if summary['releases']:
        assert 0.0 < summary['first_release_s'] < summary['duration_s']
    assert summary['settings_sources'][1].startswith('recorded (cbm')
    assert summary['defaulted_parameters'] == [] == summary['ignored_recorded_parameters']
    parameters = summary['parameters']
    friction = summary['friction_estimate_final']
    assert parameters['friction_min'] <= friction <= parameters['friction_max']
    assert (tmp_path / 'replay.png').stat().st_size > 0
    assert json.loads((tmp_path / 'replay.json').read_text())['samples'] == summary['samples']


def test_replay_with_other_gains_commands_otherwise(episode, tmp_path, capsys):
    code, summary, _ = run_replay(
        capsys, episode.bag_path, '-p', 'k1_mps2:=5.0', '--output', tmp_path
    )
    assert code == 0
    assert summary['releases'] > summary['recorded_releases'], 'P1 at 5 m/s^2 fires often'
    assert summary['command_match_fraction'] < 0.99
    # the first command that differs is a release the recorded run did not send
    assert 0.0 < summary['first_differing_command_s'] <= summary['first_release_s']
    # --compare with a cbm parameters file: round 1's controller (mode thesis) on the same ride
    round1 = tmp_path / 'round1.yaml'
    round1.write_text('/**:\n  ros__parameters:\n    mode: thesis\n')
    code, summary, _ = run_replay(
        capsys, episode.bag_path, '--compare', round1, '--output', tmp_path
    )
    assert code == 0
    assert summary['label'] == 'recorded' and summary['compare']['label'] == 'round1'
    assert summary['compare']['parameters']['mode'] == 'thesis'
    assert summary['command_match_fraction'] >= 0.999
    assert summary['compare']['command_match_fraction'] < summary['command_match_fraction']
    # --gains with a gain table: its file replaces the recorded table (and gain overrides)
    thesis = config_path('ebike_abs_controller', 'cbm_gains_thesis.yaml')
    code, summary, _ = run_replay(capsys, episode.bag_path, '--gains', thesis, '-p', 'mode:=thesis')
    assert code == 0 and summary['label'] == thesis.stem
    assert summary['parameters']['thesis_gain_table_file'] == str(thesis), (
        'the table of mode thesis'
    )


def test_bad_input_is_one_line_and_exit_code_2(episode, tmp_path, capsys):
    for arguments, text in (
        ([tmp_path / 'missing'], 'no such bag'),
        ([episode.bag_path, '-p', 'k1_mps2:=-3.0'], 'k1_mps2'),
        ([episode.bag_path, '-p', 'no_such:=1'], 'no_such'),
        ([episode.bag_path, '--front-topic', '/bike/front'], '/bike/front'),
        ([episode.bag_path, '--gains', tmp_path / 'none.yaml'], 'none.yaml'),
    ):
        code, _, err = run_replay(capsys, *arguments, '--output', tmp_path)
        assert code == 2, arguments
        assert err.startswith('replay: error:') and text in err and err.count('\n') == 1


def write_wheel_bag(path, topics, *, speeds_radps, commands=None, namespace_free=True):
    """A bag written by rosbags' own Writer (not this project's): WheelSpeed on ``topics``."""
    typestore = make_typestore()
    wheel = typestore.types['ebike_abs_msgs/msg/WheelSpeed']
    header = typestore.types['std_msgs/msg/Header']
    time = typestore.types['builtin_interfaces/msg/Time']
    command_type = typestore.types['ebike_abs_msgs/msg/ValveCommand']
    with Writer(path, version=9) as writer:
        connections = [
            writer.add_connection(topic, 'ebike_abs_msgs/msg/WheelSpeed', typestore=typestore)
            for topic in topics
        ]
        command_connection = None
        if commands is not None:
            command_connection = writer.add_connection(
                '/bike/modulator/command', 'ebike_abs_msgs/msg/ValveCommand', typestore=typestore
            )
        for k, speed in enumerate(speeds_radps):
            stamp = time(sec=k // 1000, nanosec=(k % 1000) * 1_000_000)
            for connection, omega in zip(connections, (speed, speeds_radps[0]), strict=False):
                message = wheel(
                    header=header(stamp=stamp, frame_id='wheel'),
                    step=k,
                    wheel_speed_radps=float(omega),
                    valid=True,
                    teeth_per_revolution=0,
                    edge_count=0,
                    last_tooth_period_s=0.0,
                    time_since_last_edge_s=0.0,
                )
                writer.write(
                    connection, k * 1_000_000, typestore.serialize_cdr(message, wheel.__msgtype__)
                )
            if command_connection is not None:
                message = command_type(
                    header=header(stamp=stamp, frame_id=''), step=k, command=commands[k]
                )
                writer.write(
                    command_connection,
                    k * 1_000_000,
                    typestore.serialize_cdr(message, command_type.__msgtype__),
                )


def locking_wheel(samples=600):
    """A wheel braked hard from 25 km/h: -40 m/s^2 from sample 100 on (P1 must fire)."""
    t_s = np.arange(samples) * 0.001
    speed_mps = 25.0 / 3.6 - 40.0 * np.clip(t_s - 0.1, 0.0, None)
    return np.clip(speed_mps, 0.5, None) / RADIUS_M


def test_a_bag_of_another_writer_replays_with_front_topic(tmp_path, capsys):
    bag = tmp_path / 'other'
    speeds = locking_wheel()
    write_wheel_bag(bag, ['/bike/front/speed', '/bike/rear/speed'], speeds_radps=speeds)
    code, _, err = run_replay(capsys, bag, '--output', tmp_path)
    assert code == 2 and '--front-topic' in err, 'two unknown WheelSpeed topics: ambiguous'
    code, summary, _ = run_replay(
        capsys, bag, '--front-topic', '/bike/front/speed', '--rear-topic', 'bike/rear/speed',
        '-p', 'surface:=wet', '--output', tmp_path,
    )  # fmt: skip
    assert code == 0
    assert summary['front_topic'] == '/bike/front/speed'
    assert summary['rear_topic'] == '/bike/rear/speed'
    assert summary['samples'] == speeds.size
    assert summary['command_match_fraction'] is None and summary['command_topic'] is None
    assert summary['releases'] >= 1 and 0.1 < summary['first_release_s'] < 0.2
    assert summary['settings_sources'] == ['installed cbm.params.yaml', '-p surface:=wet']


def test_a_single_wheel_topic_of_any_name_is_the_front_wheel(tmp_path, capsys):
    bag = tmp_path / 'single'
    speeds = locking_wheel(300)
    commands = [COMMAND_APPLY] * speeds.size
    write_wheel_bag(bag, ['/logger/ws'], speeds_radps=speeds, commands=commands)
    no_release = ('-p', 'k1_mps2:=500.0', '-p', 'front_only_safety_net:=false')
    code, summary, _ = run_replay(capsys, bag, *no_release, '--output', tmp_path)
    assert code == 0 and summary['front_topic'] == '/logger/ws'
    assert summary['command_topic'] == '/bike/modulator/command'
    assert summary['command_match_fraction'] == 1.0, 'no release at k1 500: all APPLY'
    assert summary['first_differing_command_s'] is None
    # front-only (no rear topic), the front-only safety net releases the locking wheel that no P
    # boundary at k1 500 sees
    code, summary, _ = run_replay(capsys, bag, '-p', 'k1_mps2:=500.0', '--output', tmp_path)
    assert code == 0 and summary['releases'] >= 1
    assert summary['command_match_fraction'] < 1.0


def test_old_namespaced_episode_bags_are_found(tmp_path):
    bag = tmp_path / 'old'
    typestore = make_typestore()
    wheel = typestore.types['ebike_abs_msgs/msg/WheelSpeed']
    header = typestore.types['std_msgs/msg/Header']
    time = typestore.types['builtin_interfaces/msg/Time']
    command = typestore.types['ebike_abs_msgs/msg/ValveCommand']
    prefix = '/ebike_episode_4394_7_d723a7'
    with BagWriter(bag, typestore=typestore) as writer:
        writer.add_topic(f'{prefix}/wheel/speed', 'ebike_abs_msgs/msg/WheelSpeed')
        writer.add_topic(f'{prefix}/rear_wheel/speed', 'ebike_abs_msgs/msg/WheelSpeed')
        writer.add_topic(f'{prefix}/abs/valve_command', 'ebike_abs_msgs/msg/ValveCommand')
        for k in range(5):
            stamp = header(stamp=time(sec=0, nanosec=k * 1_000_000), frame_id='')
            for topic, omega in (('rear_wheel/speed', 20.0), ('wheel/speed', 19.0 + k)):
                writer.write(
                    f'{prefix}/{topic}',
                    wheel(header=stamp, step=k, wheel_speed_radps=omega, valid=True,
                          teeth_per_revolution=48, edge_count=k, last_tooth_period_s=0.007,
                          time_since_last_edge_s=0.0),
                    k * 1_000_000,
                )  # fmt: skip
            writer.write(
                f'{prefix}/abs/valve_command',
                command(header=stamp, step=k, command=COMMAND_RELEASE if k == 3 else COMMAND_APPLY),
                k * 1_000_000,
            )
    ride = read_ride(bag)
    assert ride.front.topic == f'{prefix}/wheel/speed'
    assert ride.rear.topic == f'{prefix}/rear_wheel/speed'
    assert ride.commands.by_step()[3] == COMMAND_RELEASE
    assert ride.front.samples['speed_radps'].tolist() == [19.0, 20.0, 21.0, 22.0, 23.0]
    assert ride.front.samples['teeth_per_revolution'].tolist() == [48.0] * 5
    assert ride.front.samples['present'].all() and ride.rear.samples['present'].all()
    assert np.allclose(ride.front.stamp_s, np.arange(5) * 0.001)


def wheel_stream(steps, stamps_s):
    samples = np.zeros(len(steps), dtype=WHEEL_SAMPLE_DTYPE)
    return WheelStream('/x', np.array(stamps_s, float), np.array(steps, np.int64), samples)


def test_rear_samples_pair_as_the_node_pairs_them():
    front = wheel_stream([0, 1, 2, 3, 4], [0.000, 0.001, 0.002, 0.003, 0.100])
    # rear: step 1 missing, step 2 twice (a retransmit: the later copy), nothing after step 3
    rear = wheel_stream([0, 2, 2, 3], [0.000, 0.002, 0.002, 0.003])
    assert paired_rear_indices(front, rear).tolist() == [0, 0, 2, 3, 3]
    # the node's rear_timeout_s: a rear sample 97 ms old is no rear stream
    assert paired_rear_indices(front, rear, 0.05).tolist() == [0, 0, 2, 3, -1]
    # counters that do not match (rear ahead): the newest rear stamped no later
    ahead = wheel_stream([10, 11, 12], [0.0005, 0.0015, 0.0025])
    assert paired_rear_indices(front, ahead).tolist() == [-1, 0, 1, 2, 2]


def test_analyze_measures_an_episode_bag_against_its_recorded_scenarios_supply_bound(
    episode, tmp_path, capsys
):
    # analyze's own tests use synthetic bags; this module has a real episode bag at hand
    assert analyze.main([str(episode.bag_path), '--output', str(tmp_path), '--json']) == 0
    (run,) = json.loads(capsys.readouterr().out)['runs'].values()
    scenario = load_simulation_settings().default_scenario.with_changes(surface='wet')
    expected = supply_bound(BatchRunner(), [scenario]).braking_distance_m[0]
    assert run['kpis']['supply_bound_m'] == pytest.approx(expected, rel=1e-12)
    assert run['kpis']['epsilon'] == pytest.approx(episode.braking_distance_m / expected, rel=1e-6)
    assert run['kpis']['epsilon'] >= 1.0
    assert 'supply bound' in (tmp_path / 'report.md').read_text()
