"""A bag outlives the death of its writer: flushes, the unfinished marker, ``repair_bag``."""

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from std_msgs.msg import Float64

from ebike_abs_tuner import repair_bag
from ebike_abs_tuner.bag_io import (
    UNFINISHED_KEY,
    BagError,
    BagWriter,
    make_typestore,
    read_bag,
)
from ros_helpers import spin_until, wait_for_match

SOURCE_INTERFACES = Path(__file__).resolve().parents[1] / 'src' / 'ebike_abs_msgs'
TOPIC = '/wheel/speed'
MSGTYPE = 'std_msgs/msg/Float64'
START_TIMEOUT_S = 60.0


@pytest.fixture(scope='module')
def typestore():
    return make_typestore(SOURCE_INTERFACES)


def sample(typestore, step: int) -> bytes:
    """CDR bytes of a Float64 holding ``step``."""
    return typestore.serialize_cdr(typestore.types[MSGTYPE](data=float(step)), MSGTYPE)


def killed_copy(bag: Path, destination: Path) -> Path:
    """What a SIGKILL leaves: the directory as it is on disk now, the writer never closed."""
    shutil.copytree(bag, destination)
    return destination


def write_steps(writer: BagWriter, typestore, steps: range) -> None:
    for step in steps:
        writer.write_raw(TOPIC, sample(typestore, step), 1_000_000 * (step + 1))


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_a_flushed_bag_killed_before_closing_is_repaired_up_to_the_flush(
    tmp_path, typestore, storage
):
    writer = BagWriter(tmp_path / 'bag', storage=storage, typestore=typestore)
    writer.add_topic(TOPIC, MSGTYPE)
    write_steps(writer, typestore, range(0, 1500))
    writer.flush()
    write_steps(writer, typestore, range(1500, 1700))  # after the last flush: lost
    killed = killed_copy(tmp_path / 'bag', tmp_path / 'killed')
    writer.close()

    with pytest.raises(BagError) as caught:
        read_bag(killed)
    assert 'was not closed' in str(caught.value)
    assert f'ros2 run ebike_abs_tuner repair_bag {killed}' in str(caught.value)

    repaired, recovered, counts = repair_bag.repair(killed)
    assert repaired == killed and (tmp_path / 'killed.damaged').is_dir()
    assert counts == {TOPIC: 1500}
    series = read_bag(killed)[TOPIC]
    assert list(series['data']) == list(range(1500))
    assert series.msgtype == MSGTYPE
    if storage == 'mcap':
        assert recovered.chunks == 1


def test_the_record_a_kill_cut_short_is_dropped_and_every_complete_chunk_kept(tmp_path, typestore):
    writer = BagWriter(tmp_path / 'bag', storage='mcap', typestore=typestore)
    writer.add_topic(TOPIC, MSGTYPE)
    for second in range(3):  # three flushes: three complete chunks
        write_steps(writer, typestore, range(1000 * second, 1000 * (second + 1)))
        writer.flush()
    killed = killed_copy(tmp_path / 'bag', tmp_path / 'killed')
    writer.close()
    storage = killed / 'bag.mcap'  # the storage file keeps the name it was created with
    storage.unlink()
    shutil.copy(tmp_path / 'bag' / 'bag.mcap', storage)
    data = storage.read_bytes()
    chunk_starts = [offset for offset, opcode in top_level_records(data) if opcode == 0x06]
    assert len(chunk_starts) == 3, chunk_starts
    # cut the file in the middle of its third chunk, as a kill during that write would
    storage.write_bytes(data[: chunk_starts[2] + 5000])

    output = tmp_path / 'repaired'
    repaired, recovered, counts = repair_bag.repair(killed, output)
    assert repaired == output and killed.is_dir()  # --output leaves the damaged bag alone
    assert recovered.chunks == 2 and recovered.lost_bytes == 5000
    assert list(read_bag(output)[TOPIC]['data']) == list(range(2000))


def top_level_records(data: bytes) -> list[tuple[int, int]]:
    """(offset, opcode) of each record of an MCAP file (opcode, uint64 length, content)."""
    records, offset = [], 8  # after the magic
    while offset + 9 <= len(data) and data[offset:] != b'\x89MCAP0\r\n':
        records.append((offset, data[offset]))
        offset += 9 + int.from_bytes(data[offset + 1 : offset + 9], 'little')
    return records


def test_metadata_is_current_while_recording_and_final_after_closing(tmp_path, typestore):
    writer = BagWriter(tmp_path / 'bag', storage='mcap', typestore=typestore)
    metadata = tmp_path / 'bag' / 'metadata.yaml'
    assert UNFINISHED_KEY in metadata.read_text()  # there from the start
    writer.add_topic(TOPIC, MSGTYPE)
    write_steps(writer, typestore, range(10))
    writer.flush()
    text = metadata.read_text()
    assert 'message_count: 10' in text and TOPIC in text
    writer.close()
    assert UNFINISHED_KEY not in metadata.read_text()
    assert len(read_bag(tmp_path / 'bag')[TOPIC]) == 10


@pytest.mark.parametrize(
    ('setup', 'message'),
    [
        (lambda path: None, 'no such bag directory'),
        (lambda path: path.mkdir(), 'expected one .mcap or .db3 storage file'),
    ],
)
def test_repair_refuses_what_it_cannot_repair(tmp_path, capsys, setup, message):
    bag = tmp_path / 'bag'
    setup(bag)
    assert repair_bag.main([str(bag)]) == 2
    error = capsys.readouterr().err
    assert message in error and error.count('\n') == 1


def test_repair_refuses_a_closed_bag(tmp_path, typestore, capsys):
    with BagWriter(tmp_path / 'bag', typestore=typestore) as writer:
        writer.add_topic(TOPIC, MSGTYPE)
        write_steps(writer, typestore, range(3))
    assert repair_bag.main([str(tmp_path / 'bag')]) == 2
    assert 'closed properly, nothing to repair' in capsys.readouterr().err


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_a_recorder_killed_with_sigkill_keeps_all_but_the_last_second(
    tmp_path, make_node, ros_executor, storage
):
    """The issue's case: before, the MCAP had no footer, no metadata.yaml, sqlite3 0 rows."""
    bag = tmp_path / 'bag'
    node = make_node('bag_survival_publisher')
    publisher = node.create_publisher(Float64, '/survival', 1000)
    process = subprocess.Popen(
        [sys.executable, '-m', 'ebike_abs_tuner.recorder_node', '--ros-args',
         '-p', f'output_path:={bag}', '-p', f'storage:={storage}', '-p', 'topics:=[/survival]'],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST'),
    )  # fmt: skip
    try:
        assert wait_for_match(ros_executor, publisher, timeout_s=START_TIMEOUT_S), 'no recorder'
        sent = 0
        started_s = time.monotonic()
        while time.monotonic() - started_s < 3.0:  # 3 s at about 500 Hz
            publisher.publish(Float64(data=float(sent)))
            sent += 1
            spin_until(ros_executor, lambda: False, 0.002)
        process.send_signal(signal.SIGKILL)
        process.wait(timeout=10)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    assert (bag / 'metadata.yaml').is_file()
    with pytest.raises(BagError, match='repair_bag'):
        read_bag(bag)
    done = subprocess.run(
        [sys.executable, '-m', 'ebike_abs_tuner.repair_bag', str(bag)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    values = read_bag(bag)['/survival']['data']
    # everything up to the last flush, at most a second (plus a flush's jitter) before the kill
    per_second = sent / 3.0
    assert len(values) >= sent - 1.5 * per_second, (len(values), sent)
    assert list(values) == list(range(int(values[0]), int(values[0]) + len(values)))
