"""Tests of rosbag2 writing/reading: round trips of every project type, errors on bad bags."""

import json
import shutil
import sqlite3
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader

from ebike_abs_tuner.bag_io import (
    BagError,
    BagWriter,
    interface_directory,
    make_typestore,
    offered_qos,
    project_types,
    read_bag,
)

SOURCE_INTERFACES = Path(__file__).resolve().parents[1] / 'src' / 'ebike_abs_msgs'
PROJECT_MESSAGES = (
    'AbsStatus',
    'GenerationReport',
    'PlantState',
    'ValveCommand',
    'ValveState',
    'WheelSpeed',
)
ACTION_MESSAGES = ('RunEpisode_Goal', 'RunEpisode_Result', 'RunEpisode_Feedback')
ALL_TYPES = (
    *(f'ebike_abs_msgs/msg/{name}' for name in PROJECT_MESSAGES),
    *(f'ebike_abs_msgs/action/{name}' for name in ACTION_MESSAGES),
    'rosgraph_msgs/msg/Clock',
    'std_msgs/msg/Float64',
    'std_msgs/msg/Bool',
    'diagnostic_msgs/msg/DiagnosticArray',
)
STORAGES = ('mcap', 'sqlite3')


def topic_of(msgtype: str) -> str:
    """Return a topic name per type, e.g. /t/ebike_abs_msgs_msg_PlantState."""
    return '/t/' + msgtype.replace('/', '_')


@pytest.fixture(scope='module')
def typestore():
    return make_typestore(SOURCE_INTERFACES)


# ---------------------------------------------------------------- rclpy messages (workspace) --


def rclpy_class(msgtype: str):
    """Import the rclpy class of a type name like ebike_abs_msgs/action/RunEpisode_Goal."""
    import importlib

    package, kind, name = msgtype.split('/')
    if kind == 'action':
        base, part = name.split('_')
        return getattr(getattr(importlib.import_module(f'{package}.action'), base), part)
    return getattr(importlib.import_module(f'{package}.msg'), name)


def fill(message, rng: np.random.Generator):
    """Give every field of an rclpy message a distinctive non-default value."""
    for field, kind in message.get_fields_and_field_types().items():
        current = getattr(message, field)
        if kind in ('double', 'float'):
            value = float(np.float32(rng.uniform(-1e3, 1e3)))
        elif kind == 'boolean':
            value = True
        elif kind in ('byte', 'octet'):
            value = bytes([int(rng.integers(1, 250))])
        elif kind.startswith(('uint', 'int')):
            value = int(rng.integers(1, 250))
        elif kind.startswith('string'):
            value = f'{field}-{int(rng.integers(1000))}'
        elif kind == 'sequence<double>':
            value = [float(v) for v in rng.uniform(-5, 5, size=3)]
        elif kind == 'sequence<string>':
            value = ['k1_mps2', 'release_delay_s']
        elif kind.startswith('sequence<'):
            item_class = rclpy_class_of_sequence(kind)
            value = [fill(item_class(), rng), fill(item_class(), rng)]
        else:
            value = fill(type(current)(), rng)
        setattr(message, field, value)
    return message


def rclpy_class_of_sequence(kind: str):
    """Import the item class of an rclpy field type like sequence<diagnostic_msgs/KeyValue>."""
    package, name = kind[len('sequence<') : -1].split('/')
    return rclpy_class(f'{package}/msg/{name}')


def assert_same(expected, actual, where=''):
    """Compare an rclpy message with a rosbags one, field by field (recursively)."""
    if hasattr(expected, 'get_fields_and_field_types'):
        for field in expected.get_fields_and_field_types():
            assert_same(getattr(expected, field), getattr(actual, field), f'{where}.{field}')
    elif isinstance(expected, (list, tuple)) or hasattr(expected, 'typecode'):
        assert len(expected) == len(actual), where
        for i, (e, a) in enumerate(zip(expected, actual, strict=True)):
            assert_same(e, a, f'{where}[{i}]')
    elif isinstance(expected, float):
        assert float(actual) == expected, where
    elif isinstance(expected, bytes):  # rclpy byte: bytes of length 1
        assert expected[0] == int(actual) & 0xFF, where  # rosbags reads byte as int8
    else:
        assert expected == actual, where


@pytest.mark.parametrize('storage', STORAGES)
def test_rclpy_serialized_messages_round_trip(tmp_path, typestore, storage):
    pytest.importorskip('rclpy')
    pytest.importorskip('ebike_abs_msgs')
    from rclpy.serialization import serialize_message

    rng = np.random.default_rng(1)
    sent = {msgtype: [fill(rclpy_class(msgtype)(), rng) for _ in range(3)] for msgtype in ALL_TYPES}
    path = tmp_path / 'bag'
    with BagWriter(path, storage=storage, typestore=typestore) as writer:
        for i, msgtype in enumerate(ALL_TYPES):
            writer.add_topic(topic_of(msgtype), msgtype)
            for k, message in enumerate(sent[msgtype]):
                writer.write_raw(topic_of(msgtype), serialize_message(message), 1000 * k + i)
    assert (path / 'metadata.yaml').is_file()

    received = {msgtype: [] for msgtype in ALL_TYPES}
    with AnyReader([path]) as reader:  # no project typestore: definitions come from the bag
        for connection, _, data in reader.messages():
            received[connection.msgtype].append(reader.deserialize(data, connection.msgtype))
    for msgtype in ALL_TYPES:
        assert len(received[msgtype]) == 3, msgtype
        for expected, actual in zip(sent[msgtype], received[msgtype], strict=True):
            assert_same(expected, actual, msgtype)

    series = read_bag(path)
    plant = series[topic_of('ebike_abs_msgs/msg/PlantState')]
    assert plant.msgtype == 'ebike_abs_msgs/msg/PlantState'
    np.testing.assert_array_equal(plant['speed_mps'], [m.speed_mps for m in sent[plant.msgtype]])
    np.testing.assert_array_equal(plant['finished'], [True, True, True])
    np.testing.assert_array_equal(
        plant.header_stamp_s,
        [m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec for m in sent[plant.msgtype]],
    )
    clock = series[topic_of('rosgraph_msgs/msg/Clock')]
    np.testing.assert_array_equal(clock['clock.sec'], [m.clock.sec for m in sent[clock.msgtype]])
    i = ALL_TYPES.index(clock.msgtype)
    np.testing.assert_array_equal(clock.log_time_ns, [i, 1000 + i, 2000 + i])


def test_stored_type_hashes_match_rosidl(tmp_path, typestore):
    """The RIHS01 hashes in the bag are the ones rosidl generated for the installed package."""
    try:
        share = interface_directory()
    except BagError:
        pytest.skip('ebike_abs_msgs is not installed (workspace not built/sourced)')
    rosidl = {}
    for description in [*share.glob('msg/*.json'), *share.glob('action/*.json')]:
        for entry in json.loads(description.read_text())['type_hashes']:
            rosidl[entry['type_name']] = entry['hash_string']
    path = tmp_path / 'bag'
    with BagWriter(path, typestore=typestore) as writer:
        for msgtype in ALL_TYPES[: len(PROJECT_MESSAGES) + len(ACTION_MESSAGES)]:
            writer.add_topic(topic_of(msgtype), msgtype)
    with AnyReader([path]) as reader:
        digests = {c.msgtype: c.digest for c in reader.connections}
    assert len(digests) == len(PROJECT_MESSAGES) + len(ACTION_MESSAGES)
    for msgtype, digest in digests.items():
        assert digest == rosidl[msgtype], msgtype


# ------------------------------------------------------------- rosbags-only (no workspace) --


@pytest.mark.parametrize('storage', STORAGES)
def test_rosbags_messages_round_trip_with_qos(tmp_path, typestore, storage):
    types = typestore.types
    header = types['std_msgs/msg/Header'](
        stamp=types['builtin_interfaces/msg/Time'](sec=3, nanosec=250_000_000), frame_id='wheel'
    )
    commands = [0, 2, 1, 0]
    path = tmp_path / 'bag'
    latched = offered_qos(reliable=True, transient_local=True, depth=1)
    with BagWriter(path, storage=storage, typestore=typestore) as writer:
        writer.add_topic('/abs/valve_command', 'ebike_abs_msgs/msg/ValveCommand')
        writer.add_topic('/brake/lever_pressure', 'std_msgs/msg/Float64', qos=latched)
        for step, command in enumerate(commands):
            message = types['ebike_abs_msgs/msg/ValveCommand'](
                header=header, step=step, command=command
            )
            writer.write('/abs/valve_command', message, 10 + step)
        writer.write('/brake/lever_pressure', types['std_msgs/msg/Float64'](data=70.0), 5)
        assert writer.message_counts == {'/abs/valve_command': 4, '/brake/lever_pressure': 1}
    assert not writer.is_open

    series = read_bag(path)
    valve = series['/abs/valve_command']
    assert len(valve) == 4
    np.testing.assert_array_equal(valve['command'], commands)
    np.testing.assert_array_equal(valve['step'], [0, 1, 2, 3])
    np.testing.assert_allclose(valve.header_stamp_s, 3.25)
    np.testing.assert_array_equal(valve.log_time_ns, [10, 11, 12, 13])
    assert 'header.frame_id' not in valve.fields  # strings are not numeric fields
    assert 'APPLY' not in valve.fields  # nor are message constants
    np.testing.assert_array_equal(series['/brake/lever_pressure']['data'], [70.0])
    with AnyReader([path]) as reader:
        (lever,) = [c for c in reader.connections if c.topic == '/brake/lever_pressure']
        assert lever.ext.offered_qos_profiles == [latched]

    only = read_bag(path, topics=['/brake/lever_pressure', '/not/recorded'])
    assert list(only) == ['/brake/lever_pressure']
    with pytest.raises(KeyError, match=r"no numeric field 'speed'.*'command'"):
        valve['speed']


def test_project_types_from_source_and_action_parts():
    types = project_types(SOURCE_INTERFACES)
    for name in PROJECT_MESSAGES:
        assert f'ebike_abs_msgs/msg/{name}' in types
    for name in ACTION_MESSAGES:
        assert f'ebike_abs_msgs/action/{name}' in types


def test_project_types_error_names_directory(tmp_path):
    with pytest.raises(BagError, match=f'{tmp_path}: no msg/'):
        project_types(tmp_path)


def test_interrupted_writer_keeps_everything_written_before_an_exception(tmp_path, typestore):
    path = tmp_path / 'bag'
    clock = typestore.types['rosgraph_msgs/msg/Clock']
    time = typestore.types['builtin_interfaces/msg/Time']
    with pytest.raises(RuntimeError), BagWriter(path, typestore=typestore) as writer:
        writer.add_topic('/clock', 'rosgraph_msgs/msg/Clock')
        for k in range(5):
            writer.write('/clock', clock(clock=time(sec=k, nanosec=0)), k)
        raise RuntimeError('simulated crash')
    np.testing.assert_array_equal(read_bag(path)['/clock']['clock.sec'], range(5))


# ------------------------------------------------------------------------------- errors --


def write_small_bag(path: Path, typestore, storage: str = 'mcap', count: int = 200) -> Path:
    """Write a valid bag with `count` Float64 messages."""
    with BagWriter(path, storage=storage, typestore=typestore) as writer:
        writer.add_topic('/x', 'std_msgs/msg/Float64')
        for k in range(count):
            writer.write('/x', typestore.types['std_msgs/msg/Float64'](data=float(k)), k)
    return path


def test_missing_bag_is_bag_error_naming_path(tmp_path):
    missing = tmp_path / 'nope'
    with pytest.raises(BagError, match=f'{missing}: no such bag'):
        read_bag(missing)


def test_directory_that_is_not_a_bag(tmp_path):
    (tmp_path / 'notes.txt').write_text('hello')
    with pytest.raises(BagError, match=f'{tmp_path}: not a rosbag2 directory'):
        read_bag(tmp_path)


@pytest.mark.parametrize('storage', STORAGES)
def test_truncated_storage_file_is_bag_error(tmp_path, typestore, storage):
    path = write_small_bag(tmp_path / 'bag', typestore, storage)
    (data_file,) = [p for p in path.iterdir() if p.name != 'metadata.yaml']
    content = data_file.read_bytes()
    data_file.write_bytes(content[: len(content) // 2])
    with pytest.raises(BagError, match=f'{path}: corrupt or unreadable bag'):
        read_bag(path)


@pytest.mark.parametrize('storage', STORAGES)
def test_garbage_storage_file_is_bag_error(tmp_path, typestore, storage):
    path = write_small_bag(tmp_path / 'bag', typestore, storage)
    (data_file,) = [p for p in path.iterdir() if p.name != 'metadata.yaml']
    data_file.write_bytes(b'\x00garbage' * 64)
    with pytest.raises(BagError, match=f'{path}: corrupt or unreadable bag'):
        read_bag(path)


@pytest.mark.parametrize('storage', STORAGES)
def test_randomly_damaged_bags_read_or_raise_bag_error(tmp_path, typestore, storage):
    rng = np.random.default_rng(42)
    for trial in range(12):
        path = write_small_bag(tmp_path / f'bag{trial}', typestore, storage)
        (data_file,) = [p for p in path.iterdir() if p.name != 'metadata.yaml']
        content = bytearray(data_file.read_bytes())
        for index in rng.integers(0, len(content), size=20):
            content[index] = int(rng.integers(0, 256))
        data_file.write_bytes(bytes(content))
        try:
            read_bag(path)
        except BagError as err:
            assert str(path) in str(err)


def test_garbage_metadata_is_bag_error(tmp_path, typestore):
    path = write_small_bag(tmp_path / 'bag', typestore)
    (path / 'metadata.yaml').write_text('rosbag2_bagfile_information: [unclosed')
    with pytest.raises(BagError, match=f'{path}: corrupt or unreadable bag'):
        read_bag(path)


def test_storage_file_path_reads_its_bag(tmp_path, typestore):
    path = write_small_bag(tmp_path / 'bag', typestore, count=3)
    (data_file,) = [p for p in path.iterdir() if p.name != 'metadata.yaml']
    np.testing.assert_array_equal(read_bag(data_file)['/x']['data'], [0.0, 1.0, 2.0])


def test_sqlite_with_missing_table_is_bag_error(tmp_path, typestore):
    path = write_small_bag(tmp_path / 'bag', typestore, storage='sqlite3')
    (data_file,) = list(path.glob('*.db3'))
    with sqlite3.connect(data_file) as db:
        db.execute('DROP TABLE messages')
    with pytest.raises(BagError, match=f'{path}: corrupt or unreadable bag'):
        read_bag(path)


def test_writer_errors(tmp_path, typestore):
    existing = write_small_bag(tmp_path / 'bag', typestore, count=1)
    with pytest.raises(BagError, match=f'{existing}: cannot create bag'):
        BagWriter(existing, typestore=typestore)
    with pytest.raises(BagError, match="storage 'rosbag1' is not one of"):
        BagWriter(tmp_path / 'b2', storage='rosbag1', typestore=typestore)
    writer = BagWriter(tmp_path / 'b3', typestore=typestore)
    with pytest.raises(BagError, match="unknown message type 'foo_msgs/msg/Bar'"):
        writer.add_topic('/foo', 'foo_msgs/msg/Bar')
    writer.add_topic('/x', 'std_msgs/msg/Float64')
    with pytest.raises(BagError, match='topic /x was added already'):
        writer.add_topic('/x', 'std_msgs/msg/Float64')
    with pytest.raises(BagError, match='topic /y was not added'):
        writer.write_raw('/y', b'', 0)
    writer.close()
    writer.close()  # idempotent
    with pytest.raises(BagError, match='bag is closed'):
        writer.write_raw('/x', b'', 0)
    shutil.rmtree(tmp_path / 'b3')
