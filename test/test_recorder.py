"""Tests of the ``recorder`` node: real processes, real DDS (loopback), real rosbag2 files."""

import os
import signal
import subprocess
import sys
import time
from contextlib import contextmanager

import pytest
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.parameter import Parameter
from rclpy.qos import (
    DurabilityPolicy,
    QoSProfile,
    ReliabilityPolicy,
    qos_profile_sensor_data,
)
from rosbags.highlevel import AnyReader
from rosbags.interfaces import QosDurability, QosReliability
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Bool, Float64, String

from ebike_abs_msgs.msg import PlantState, ValveCommand
from ebike_abs_plant.plant_node import STREAM_DEPTH, stream_qos
from ebike_abs_tuner.bag_io import BagError, read_bag, read_custom_data
from ebike_abs_tuner.recorder_node import (
    HISTORY_DEPTH,
    Recorder,
    adapted_qos,
    bag_topic_name,
    default_output_path,
    read_metadata_file,
)
from ros_helpers import filled_message, spin_until, wait_for_match

START_TIMEOUT_S = 30.0  # a node process starts in 0.3-0.4 s; generous for VM stalls
LATCHED = QoSProfile(
    depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
)
RECORDED = ['/plant/state', '/abs/valve_command', '/brake/lever_pressure', '/clock']


@contextmanager
def recorder_process(*parameters: str):
    """Run ``python -m ebike_abs_tuner.recorder_node -p ...``; kill it if still running after."""
    command = [sys.executable, '-m', 'ebike_abs_tuner.recorder_node', '--ros-args']
    for parameter in parameters:
        command += ['-p', parameter]
    process = subprocess.Popen(
        command,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST'),
    )
    try:
        yield process
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()


class StatusListener:
    """Latest ``/diagnostics`` status of the recorder, as ``{key: value}``."""

    def __init__(self, node):
        self.values: dict[str, str] = {}
        self.ready = False
        node.create_subscription(DiagnosticArray, '/diagnostics', self._on_status, 10)
        node.create_subscription(Bool, '/recorder/ready', self._on_ready, LATCHED)

    def _on_status(self, message):
        for status in message.status:
            if status.name == '/recorder':
                self.values = {kv.key: kv.value for kv in status.values}

    def _on_ready(self, message):
        self.ready = message.data

    def messages(self, topic: str) -> int:
        return int(self.values.get(f'{topic} messages', 0))


def same(expected, actual) -> bool:
    """Whether an rclpy message and a rosbags-decoded message hold the same field values."""
    if hasattr(expected, 'get_fields_and_field_types'):
        return all(
            same(getattr(expected, f), getattr(actual, f))
            for f in expected.get_fields_and_field_types()
        )
    return expected == actual


def decoded(bag):
    """Decode every message of a bag with rosbags alone: {topic: [message, ...]}."""
    topics = {}
    with AnyReader([bag]) as reader:
        for connection, _, data in reader.messages():
            message = reader.deserialize(data, connection.msgtype)
            topics.setdefault(connection.topic, []).append(message)
    return topics


@pytest.mark.parametrize(
    ('signal_number', 'storage'), [(signal.SIGINT, 'mcap'), (signal.SIGTERM, 'sqlite3')]
)
def test_signal_mid_run_leaves_a_readable_bag_with_everything_received(
    tmp_path, make_node, ros_executor, signal_number, storage
):
    node = make_node('recorder_test_publisher')
    status = StatusListener(node)
    lever = node.create_publisher(Float64, '/brake/lever_pressure', LATCHED)
    lever.publish(Float64(data=70.0))  # latched before the recorder exists
    plant = node.create_publisher(PlantState, '/plant/state', qos_profile_sensor_data)
    valve = node.create_publisher(ValveCommand, '/abs/valve_command', 10)
    clock = node.create_publisher(Clock, '/clock', 10)
    bag = tmp_path / 'run' / 'bag'
    with recorder_process(
        f'output_path:={bag}', f'storage:={storage}', f'topics:=[{", ".join(RECORDED)}]'
    ) as process:
        assert spin_until(ros_executor, lambda: status.ready, START_TIMEOUT_S), 'never ready'
        for publisher in (plant, valve, clock, lever):
            assert wait_for_match(ros_executor, publisher), f'{publisher.topic_name} unmatched'

        sent_plant, sent_valve = [], []

        def publish(k):
            clock.publish(Clock(clock=filled_message(Clock, seed=k).clock))
            state = filled_message(PlantState, seed=k)
            state.step = k
            plant.publish(state)
            sent_plant.append(state)
            command = ValveCommand(step=k, command=k % 3)
            command.header.stamp.sec = k
            valve.publish(command)
            sent_valve.append(command)

        for k in range(20):
            publish(k)
            ros_executor.spin_once(timeout_sec=0.0)
        assert spin_until(
            ros_executor,
            lambda: (
                status.messages('/abs/valve_command') == 20
                and status.messages('/plant/state') == 20
                and status.messages('/brake/lever_pressure') == 1
            ),
            START_TIMEOUT_S,
        ), f'recorder status: {status.values}'
        for k in range(20, 50):  # still publishing when the signal arrives
            publish(k)
        process.send_signal(signal_number)
        output, _ = process.communicate(timeout=START_TIMEOUT_S)

    assert process.returncode == 0, output
    assert 'Traceback' not in output, output
    assert f'bag {bag} closed' in output, output
    topics = decoded(bag)
    assert 20 <= len(topics['/abs/valve_command']) <= 50
    for expected, actual in zip(sent_valve, topics['/abs/valve_command'], strict=False):
        assert same(expected, actual)  # reliable: an in-order prefix of what was sent
    by_step = {state.step: state for state in sent_plant}
    recorded_steps = [m.step for m in topics['/plant/state']]
    assert len(recorded_steps) >= 20
    assert recorded_steps == sorted(set(recorded_steps))
    for actual in topics['/plant/state']:
        assert same(by_step[actual.step], actual)
    assert [m.data for m in topics['/brake/lever_pressure']] == [70.0]
    assert len(topics['/clock']) >= 20


@pytest.mark.parametrize(
    ('parameter', 'message'),
    [
        ('storage:=zip', "parameter storage = 'zip' is not one of ['mcap', 'sqlite3']"),
        ('topics:=[]', 'parameter topics = [] names no topic'),
        ('topics:=[/ok, bad..name]', "parameter topics: 'bad..name' is not a valid topic name"),
        ('history_depth:=deep', "parameter history_depth: Trying to set parameter 'history_depth'"),
        ('history_depth:=0', 'parameter history_depth = 0 must be at least 1'),
    ],
)
def test_bad_parameter_is_one_clear_line_exit_code_2_and_no_bag(tmp_path, parameter, message):
    bag = tmp_path / 'bag'
    with recorder_process(f'output_path:={bag}', parameter) as process:
        output, _ = process.communicate(timeout=START_TIMEOUT_S)
    assert process.returncode == 2, output
    assert output.strip().splitlines() == [f'recorder: error: {message}'] or message in output
    assert output.count('\n') == 1 and 'Traceback' not in output, output
    assert not bag.exists()  # no stub directory: the same path works once the value is fixed


def test_existing_output_path_is_refused(tmp_path):
    (tmp_path / 'bag').mkdir()
    with recorder_process(f'output_path:={tmp_path / "bag"}') as process:
        output, _ = process.communicate(timeout=START_TIMEOUT_S)
    assert process.returncode == 2, output
    assert 'exists already' in output
    assert 'Traceback' not in output


def test_sim_time_stamps_and_discovered_topic(tmp_path, ros_context, ros_executor, make_node):
    bag = tmp_path / 'bag'
    recorder = Recorder(
        context=ros_context,
        parameter_overrides=[
            Parameter('output_path', value=str(bag)),
            Parameter('topics', value=['/clock', '/abs/valve_command', '/custom/text']),
            Parameter('use_sim_time', value=True),
        ],
    )
    ros_executor.add_node(recorder)
    try:
        node = make_node('sim_time_publisher')
        clock = node.create_publisher(Clock, '/clock', 10)
        valve = node.create_publisher(ValveCommand, '/abs/valve_command', 10)
        text = node.create_publisher(String, '/custom/text', qos_profile_sensor_data)
        assert not recorder.ready  # subscribed at a graph poll, once a publisher shows its QoS
        assert spin_until(ros_executor, lambda: recorder.ready, START_TIMEOUT_S)
        for publisher in (clock, valve, text):
            assert wait_for_match(ros_executor, publisher)
        assert set(recorder.matched_publisher_counts()) == {
            '/clock',
            '/abs/valve_command',
            '/custom/text',
        }
        assert recorder.matched_publisher_counts()['/abs/valve_command'] == 1

        sim_ns = 42_500_000_000
        message = Clock()
        message.clock.sec, message.clock.nanosec = 42, 500_000_000
        clock.publish(message)
        assert spin_until(
            ros_executor, lambda: recorder.get_clock().now().nanoseconds == sim_ns, 10.0
        )
        valve.publish(ValveCommand(step=7, command=ValveCommand.RELEASE))
        text.publish(String(data='hello'))
        assert spin_until(
            ros_executor,
            lambda: (
                recorder.message_counts().get('/abs/valve_command') == 1
                and recorder.message_counts().get('/custom/text') == 1
            ),
            10.0,
        ), recorder.message_counts()
    finally:
        ros_executor.remove_node(recorder)
        recorder.close()
        recorder.destroy_node()

    series = read_bag(bag)
    assert series['/abs/valve_command'].log_time_ns.tolist() == [sim_ns]
    assert series['/abs/valve_command']['command'].tolist() == [ValveCommand.RELEASE]
    assert series['/custom/text'].msgtype == 'std_msgs/msg/String'
    assert decoded(bag)['/custom/text'][0].data == 'hello'
    with AnyReader([bag]) as reader:
        (connection,) = [c for c in reader.connections if c.topic == '/custom/text']
        # the best-effort publisher's QoS was adopted (a reliable reader would not match it)
        assert connection.ext.offered_qos_profiles[0].reliability == QosReliability.BEST_EFFORT


def test_default_output_path_is_timestamped_under_runs():
    from datetime import UTC, datetime

    path = default_output_path(datetime(2026, 1, 2, 3, 4, 5, tzinfo=UTC))
    assert str(path) == 'runs/20260102T030405Z/bag'


def test_qos_adapts_to_the_publishers_inside_an_episode_namespace(
    tmp_path, ros_context, ros_executor, make_node
):
    bag = tmp_path / 'bag'
    recorder = Recorder(
        context=ros_context,
        namespace='/ep7',
        parameter_overrides=[
            Parameter('output_path', value=str(bag)),
            Parameter('topics', value=['plant/state', 'abs/valve_command', 'clock', 'lever']),
        ],
    )
    ros_executor.add_node(recorder)
    try:
        # no publisher yet: nothing to take the QoS from, so nothing is subscribed
        assert not recorder.ready
        assert recorder.matched_publisher_counts() == dict.fromkeys(
            ['/ep7/plant/state', '/ep7/abs/valve_command', '/ep7/clock', '/ep7/lever'], 0
        )
        node = make_node('episode_publishers', namespace='/ep7')
        publishers = [
            node.create_publisher(PlantState, 'plant/state', stream_qos(True)),  # lock-step plant
            node.create_publisher(ValveCommand, 'abs/valve_command', 10),
            node.create_publisher(Clock, 'clock', 10),
            node.create_publisher(Clock, 'clock', qos_profile_sensor_data),  # one best effort
            node.create_publisher(Float64, 'lever', LATCHED),
        ]
        assert spin_until(ros_executor, lambda: recorder.ready, START_TIMEOUT_S), 'never ready'
        for publisher in publishers:
            assert wait_for_match(ros_executor, publisher), publisher.topic_name
        assert recorder.matched_publisher_counts()['/ep7/clock'] == 2
        (subscription,) = recorder.get_subscriptions_info_by_topic('/ep7/plant/state')
        assert subscription.qos_profile.reliability == ReliabilityPolicy.RELIABLE
    finally:
        ros_executor.remove_node(recorder)
        recorder.close()
        recorder.destroy_node()
    with AnyReader([bag]) as reader:
        qos = {c.topic: c.ext.offered_qos_profiles[0] for c in reader.connections}
    # canonical names: recorded without the namespace, which the metadata keeps
    assert set(qos) == {'/plant/state', '/abs/valve_command', '/clock', '/lever'}
    assert read_custom_data(bag) == {'namespace': '/ep7'}
    assert qos['/plant/state'].reliability == QosReliability.RELIABLE
    assert qos['/plant/state'].depth == HISTORY_DEPTH >= STREAM_DEPTH
    assert qos['/abs/valve_command'].reliability == QosReliability.RELIABLE
    assert qos['/clock'].reliability == QosReliability.BEST_EFFORT
    assert qos['/lever'].durability == QosDurability.TRANSIENT_LOCAL
    assert qos['/lever'].depth == 1


def test_bag_topic_names_drop_the_node_namespace_only():
    assert bag_topic_name('/ep7/plant/state', '/ep7') == '/plant/state'
    assert bag_topic_name('/ep7/plant/state', '/ep7/') == '/plant/state'
    assert bag_topic_name('/clock', '/ep7') == '/clock'
    assert bag_topic_name('/ep70/plant/state', '/ep7') == '/ep70/plant/state'
    assert bag_topic_name('/plant/state', '/') == '/plant/state'


def test_metadata_file_must_be_an_object_of_strings(tmp_path):
    good = tmp_path / 'good.json'
    good.write_text('{"episode": "wet-abs", "gains": "{\\"k1_mps2\\": 17.6}"}')
    assert read_metadata_file(good) == {'episode': 'wet-abs', 'gains': '{"k1_mps2": 17.6}'}
    for text in ('[1, 2]', '{"k": 1}', 'not json'):
        bad = tmp_path / 'bad.json'
        bad.write_text(text)
        with pytest.raises(BagError, match='metadata_file'):
            read_metadata_file(bad)
    with pytest.raises(BagError, match='metadata_file'):
        read_metadata_file(tmp_path / 'missing.json')


def test_adapted_qos_matches_every_publisher():
    reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    latched = QoSProfile(
        depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
    )
    profile = adapted_qos([reliable, latched], 300)
    assert profile.reliability == ReliabilityPolicy.RELIABLE
    assert profile.durability == DurabilityPolicy.VOLATILE and profile.depth == 300
    profile = adapted_qos([latched, latched], 300)
    assert profile.durability == DurabilityPolicy.TRANSIENT_LOCAL and profile.depth == 1
    profile = adapted_qos([reliable, qos_profile_sensor_data], 300)
    assert profile.reliability == ReliabilityPolicy.BEST_EFFORT


STREAM_STEPS = 3000  # 3 s at 1 kHz
STALLS_S = ((0.5, 1.3), (1.8, 2.6))  # the recorder is stopped (SIGSTOP) over these windows


def publish_1khz_with_stalls(publisher, process) -> None:
    """Publish steps 0..STREAM_STEPS-1 at 1 kHz, stopping the recorder process in STALLS_S.

    A stall of 0.8 s (800 samples) is longer than the recorder's transport queue holds: a
    best-effort stream loses samples there, a reliable one has them sent again.
    """
    stops = [(start, signal.SIGSTOP) for start, _ in STALLS_S]
    stops += [(end, signal.SIGCONT) for _, end in STALLS_S]
    stops.sort()
    started = time.monotonic()
    try:
        for step in range(STREAM_STEPS):
            publisher.publish(PlantState(step=step))
            while stops and time.monotonic() - started >= stops[0][0]:
                process.send_signal(stops.pop(0)[1])
            while time.monotonic() - started < (step + 1) * 1e-3:
                pass
    finally:
        process.send_signal(signal.SIGCONT)


@pytest.mark.parametrize('reliable', [True, False], ids=['reliable', 'best_effort'])
def test_reliable_1khz_stream_is_complete_although_the_recorder_stalls(
    tmp_path, make_node, ros_executor, reliable
):
    node = make_node('stream_publisher')
    status = StatusListener(node)
    plant = node.create_publisher(PlantState, '/plant/state', stream_qos(reliable))
    bag = tmp_path / 'bag'
    with recorder_process(f'output_path:={bag}', 'topics:=[/plant/state]') as process:
        assert spin_until(ros_executor, lambda: status.ready, START_TIMEOUT_S), 'never ready'
        assert wait_for_match(ros_executor, plant)
        publish_1khz_with_stalls(plant, process)
        # reliable: the lost samples come again with the next heartbeats (every 3 s); best
        # effort: whatever got through is written within a few status periods
        complete = spin_until(
            ros_executor,
            lambda: status.messages('/plant/state') == STREAM_STEPS,
            START_TIMEOUT_S if reliable else 3.0,
        )
        process.send_signal(signal.SIGINT)
        output, _ = process.communicate(timeout=START_TIMEOUT_S)
    assert process.returncode == 0, output
    steps = read_bag(bag)['/plant/state']['step'].tolist()
    if reliable:
        assert complete, f'recorder status: {status.values}'
        assert steps == list(range(STREAM_STEPS))  # every step, in order
    else:  # the control: the same stalls lose samples of a best-effort stream
        assert not complete and len(steps) < STREAM_STEPS
