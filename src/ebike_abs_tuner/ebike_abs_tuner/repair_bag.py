"""``repair_bag``: rebuild a readable rosbag2 from a recording that was not closed.

    repair_bag BAG [--output DIR]

A recorder killed with SIGKILL (or a machine that lost power) leaves a bag whose storage file has
no end: an MCAP without its summary and footer, an sqlite3 database without its closing
metadata, and a ``metadata.yaml`` of the last flush marked unfinished (:mod:`bag_io`). This tool
reads every complete record of the storage file and writes a new, closed bag of the same storage
with the rosbags writer:

* MCAP: the file is read record by record from its start (the layout of the MCAP specification:
  opcode, length, content); every complete chunk (and every message, schema and channel in it)
  is kept, the first record cut short by the kill ends the reading;
* sqlite3: the committed rows (sqlite rolls back the transaction the kill interrupted).

Types keep their stored definitions and RIHS01 hashes (from the unfinished metadata.yaml, or the
project's typestore when it has none), and the bag keeps its ``custom_data`` (the episode's
scenario and namespace). Without ``--output`` the bag is rebuilt in place: the new
bag is written next to it, the damaged one moved to ``BAG.damaged`` and the new one renamed to
``BAG``. Prints what it kept; exit code 0, or 2 with one line when the bag cannot be repaired
(not a bag, already complete, nothing recoverable).
"""

from __future__ import annotations

import argparse
import shutil
import sqlite3
import struct
import sys
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import NoReturn

from rosbags.interfaces import Qos
from rosbags.rosbag2 import Writer, WriterError
from rosbags.rosbag2.metadata import parse_qos
from rosbags.rosbag2.storage_mcap import decompress
from ruamel.yaml import YAML

from ebike_abs_tuner.bag_io import (
    ROSBAG2_VERSION,
    STORAGES,
    UNFINISHED_KEY,
    BagError,
    make_typestore,
    unfinished_reason,
)

PROG = 'repair_bag'
EXIT_BAD_INPUT = 2
MCAP_MAGIC = b'\x89MCAP0\r\n'
OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 0x03, 0x04, 0x05, 0x06
DAMAGED_SUFFIX = '.damaged'


@dataclass
class Recovered:
    """What was read from a damaged storage file.

    Attributes
    ----------
    storage : str
        'mcap' or 'sqlite3'.
    topics : dict
        Connection id -> (topic, type, message definition, definition encoding, offered QoS).
    messages : list
        (connection id, log time ns, CDR bytes) in file order.
    chunks : int
        Complete MCAP chunks read (0 for sqlite3).
    lost_bytes : int
        Bytes after the last complete record (the write the kill cut short).
    """

    storage: str
    topics: dict[int, tuple[str, str, str, str, list[Qos]]] = field(default_factory=dict)
    messages: list[tuple[int, int, bytes]] = field(default_factory=list)
    chunks: int = 0
    lost_bytes: int = 0


def _string(buffer: BytesIO) -> str:
    (size,) = struct.unpack('<I', _exact(buffer, 4))
    return _exact(buffer, size).decode()


def _exact(buffer: BytesIO, size: int) -> bytes:
    data = buffer.read(size)
    if len(data) != size:
        raise EOFError
    return data


def _records(data: bytes) -> Iterator[tuple[int, bytes]]:
    """(opcode, content) of each complete record of ``data``; stops at a cut-short one."""
    offset = 0
    while offset + 9 <= len(data):
        opcode = data[offset]
        (length,) = struct.unpack_from('<Q', data, offset + 1)
        end = offset + 9 + length
        if end > len(data):
            return
        yield opcode, data[offset + 9 : end]
        offset = end


def _read_mcap_records(content: bytes, recovered: Recovered, schemas: dict[int, tuple]) -> int:
    """Take schemas, channels and messages of ``content``'s records; returns bytes consumed."""
    consumed = 0
    for opcode, record in _records(content):
        consumed += 9 + len(record)
        buffer = BytesIO(record)
        if opcode == OP_SCHEMA:
            (schema_id,) = struct.unpack('<H', _exact(buffer, 2))
            name, encoding = _string(buffer), _string(buffer)
            schemas[schema_id] = (name, encoding, _string(buffer))
        elif opcode == OP_CHANNEL:
            channel_id, schema_id = struct.unpack('<HH', _exact(buffer, 4))
            topic, _encoding = _string(buffer), _string(buffer)
            (metadata_size,) = struct.unpack('<I', _exact(buffer, 4))
            metadata = BytesIO(_exact(buffer, metadata_size))
            qos: list[Qos] = []
            while metadata.tell() < metadata_size:
                key, value = _string(metadata), _string(metadata)
                if key == 'offered_qos_profiles':
                    qos = parse_qos(value)
            name, encoding, definition = schemas.get(schema_id, ('', '', ''))
            recovered.topics[channel_id] = (topic, name, definition, encoding, qos)
        elif opcode == OP_MESSAGE:
            channel_id, _sequence, log_time_ns, _publish_ns = struct.unpack(
                '<HIQQ', _exact(buffer, 22)
            )
            recovered.messages.append((channel_id, log_time_ns, buffer.read()))
        elif opcode == OP_CHUNK:
            _start, _end, size, crc = struct.unpack('<QQQI', _exact(buffer, 28))
            compression = _string(buffer)
            (compressed_size,) = struct.unpack('<Q', _exact(buffer, 8))
            records = decompress(_exact(buffer, compressed_size), compression, size, crc)
            _read_mcap_records(records, recovered, schemas)
            recovered.chunks += 1
    return consumed


def read_damaged_mcap(path: Path) -> Recovered:
    """Every complete record of an MCAP file that may lack its end (module docstring)."""
    data = path.read_bytes()
    if not data.startswith(MCAP_MAGIC):
        raise BagError(f'{path}: not an MCAP file (bad magic)')
    recovered = Recovered('mcap')
    try:
        consumed = _read_mcap_records(data[len(MCAP_MAGIC) :], recovered, {})
    except (EOFError, struct.error, UnicodeDecodeError, ValueError) as error:
        raise BagError(f'{path}: a complete record is malformed ({error}): cannot repair') from None
    recovered.lost_bytes = len(data) - len(MCAP_MAGIC) - consumed
    return recovered


def read_damaged_sqlite(path: Path) -> Recovered:
    """The committed topics and messages of an sqlite3 bag database."""
    recovered = Recovered('sqlite3')
    try:
        connection = sqlite3.connect(f'file:{path}', uri=True)
        try:
            definitions = {
                name: (encoding, text)
                for name, encoding, text in connection.execute(
                    'SELECT topic_type, encoding, encoded_message_definition '
                    'FROM message_definitions'
                )
            }
            for topic_id, name, msgtype, qos in connection.execute(
                'SELECT id, name, type, offered_qos_profiles FROM topics ORDER BY id'
            ):
                encoding, text = definitions.get(msgtype, ('', ''))
                recovered.topics[topic_id] = (name, msgtype, text, encoding, parse_qos(qos))
            recovered.messages = [
                (topic_id, timestamp, bytes(data))
                for topic_id, timestamp, data in connection.execute(
                    'SELECT topic_id, timestamp, data FROM messages ORDER BY id'
                )
            ]
        finally:
            connection.close()
    except sqlite3.Error as error:
        raise BagError(f'{path}: cannot read the database: {error}') from None
    return recovered


def _stored_metadata(bag: Path) -> tuple[dict[str, str], dict[str, str]]:
    """(type -> RIHS01 hash, custom_data) of the bag's unfinished metadata.yaml, if it has one."""
    try:
        information = YAML(typ='safe').load((bag / 'metadata.yaml').read_text())[
            'rosbag2_bagfile_information'
        ]
        hashes = {
            entry['topic_metadata']['type']: entry['topic_metadata']['type_description_hash']
            for entry in information['topics_with_message_count']
        }
        custom = {
            str(key): str(value)
            for key, value in (information.get('custom_data') or {}).items()
            if key != UNFINISHED_KEY
        }
    except Exception:  # no or a damaged metadata.yaml: the typestore's hashes, no custom data
        return {}, {}
    return hashes, custom


def storage_file(bag: Path) -> tuple[str, Path]:
    """The storage ('mcap' or 'sqlite3') and file of ``bag``; BagError if it has none."""
    files = [(kind, path) for kind in STORAGES for path in sorted(bag.glob(_pattern(kind)))]
    if len(files) != 1:
        raise BagError(
            f'{bag}: expected one .mcap or .db3 storage file, found '
            f'{[str(path.name) for _, path in files] or "none"}'
        )
    return files[0]


def _pattern(storage: str) -> str:
    return '*.mcap' if storage == 'mcap' else '*.db3'


def write_repaired(recovered: Recovered, bag: Path, output: Path) -> dict[str, int]:
    """Write ``recovered`` as a closed bag at ``output``; returns messages per topic."""
    hashes, custom_data = _stored_metadata(bag)
    typestore = None
    writer = Writer(output, version=ROSBAG2_VERSION, storage_plugin=STORAGES[recovered.storage])
    for key, value in custom_data.items():  # e.g. the episode's scenario and namespace
        writer.set_custom_data(key, value)
    writer.open()
    counts: dict[str, int] = {}
    try:
        connections = {}
        for connection_id, (topic, msgtype, definition, _encoding, qos) in sorted(
            recovered.topics.items()
        ):
            digest = hashes.get(msgtype)
            if not definition or not digest:
                typestore = typestore or make_typestore()
                if msgtype not in typestore.fielddefs:
                    raise BagError(f'{bag}: type {msgtype} of {topic} has no stored definition')
                definition = typestore.generate_msgdef(msgtype, ros_version=2)[0]
                digest = typestore.hash_rihs01(msgtype)
            connections[connection_id] = writer.add_connection(
                topic, msgtype, msgdef=definition, rihs01=digest, offered_qos_profiles=qos
            )
            counts[topic] = 0
        for connection_id, timestamp_ns, data in recovered.messages:
            connection = connections.get(connection_id)
            if connection is None:
                continue  # a message of a channel whose record was lost: cannot be typed
            writer.write(connection, timestamp_ns, data)
            counts[connection.topic] += 1
    except BaseException:
        writer.abort()
        shutil.rmtree(output, ignore_errors=True)
        raise
    writer.close()
    return counts


def repair(bag: Path, output: Path | None = None) -> tuple[Path, Recovered, dict[str, int]]:
    """Rebuild ``bag`` (module docstring); returns the repaired bag, what was read, the counts.

    Raises
    ------
    BagError
        Not a bag directory, a bag that was closed properly, or nothing to recover.
    """
    bag = Path(bag)
    if not bag.is_dir():
        raise BagError(f'{bag}: no such bag directory')
    if unfinished_reason(bag) is None and (bag / 'metadata.yaml').is_file():
        raise BagError(f'{bag}: the bag was closed properly, nothing to repair')
    kind, path = storage_file(bag)
    recovered = read_damaged_mcap(path) if kind == 'mcap' else read_damaged_sqlite(path)
    if not recovered.topics:
        raise BagError(f'{bag}: no complete chunk with a topic in {path.name}: nothing to recover')
    # in place: written as <bag>.repairing/<bag name> (its storage file named as the bag's)
    work = bag.with_name(bag.name + '.repairing')
    target = Path(output) if output is not None else work / bag.name
    damaged = bag.with_name(bag.name + DAMAGED_SUFFIX)
    for taken in (target, damaged) if output is None else (target,):
        if taken.exists():
            raise BagError(f'{taken} exists already: move it away first')
    try:
        counts = write_repaired(recovered, bag, target)
    except (WriterError, OSError) as error:
        raise BagError(f'{target}: cannot write the repaired bag: {error}') from None
    if output is not None:
        return target, recovered, counts
    bag.rename(damaged)
    target.rename(bag)
    work.rmdir()
    return bag, recovered, counts


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_BAD_INPUT, f'{self.prog}: error: {message}\n')


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``repair_bag`` (module docstring)."""
    parser = _Parser(prog=PROG, description=__doc__.splitlines()[0])
    parser.add_argument('bag', type=Path, help='bag directory of a recording that was not closed')
    parser.add_argument(
        '--output',
        type=Path,
        help='write the repaired bag there and leave BAG as it is (default: rebuild in place, '
        f'the damaged bag kept as BAG{DAMAGED_SUFFIX})',
    )
    args = parser.parse_args(argv)
    try:
        repaired, recovered, counts = repair(args.bag, args.output)
    except BagError as error:
        print(f'{PROG}: error: {error}', file=sys.stderr)
        return EXIT_BAD_INPUT
    kept = ', '.join(f'{topic}: {count}' for topic, count in counts.items())
    detail = (
        f'{recovered.chunks} complete chunk(s), {recovered.lost_bytes} bytes of a cut-short '
        'record dropped'
        if recovered.storage == 'mcap'
        else 'the committed rows'
    )
    print(f'{PROG}: {repaired}: {sum(counts.values())} messages from {detail} ({kept})')
    if args.output is None:
        print(f'{PROG}: the damaged bag is kept as {args.bag}{DAMAGED_SUFFIX}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
