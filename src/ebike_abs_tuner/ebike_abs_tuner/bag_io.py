"""rosbag2 writing and reading for ebike-abs, through the pure-Python ``rosbags`` library.

The writer registers the project's interfaces (``ebike_abs_msgs`` msg/*.msg and the goal, result
and feedback messages of action/*.action) next to the ROS 2 Jazzy standard types (rosgraph_msgs,
std_msgs, diagnostic_msgs, ...) and stores every topic's message definition and RIHS01 type hash in
the bag, so any rosbag2 reader (ros2 bag, Foxglove, PlotJuggler, rosbags) decodes it without this
project. It takes CDR bytes as they are (rclpy raw subscriptions deliver exactly those).

The reader returns, per topic, numpy arrays of every numeric field (nested fields joined with
dots, e.g. ``header.stamp.sec``) and the bag's receive timestamps; :func:`read_run_trace` turns an
episode's bag into the aligned signals of one braking run. Every failure to open or decode a bag
is raised as :class:`BagError` with a message that names the path.

A bag survives the death of its writer (SIGKILL, power cut of the process) up to the last
:meth:`BagWriter.flush`, which the recorder calls every second: ``metadata.yaml`` is written when
the bag is created and rewritten at every flush (marked unfinished in its ``custom_data``,
:data:`UNFINISHED_KEY`, until :meth:`BagWriter.close` writes the final one), the pending MCAP
chunk is written out as a complete chunk with its message indexes, and sqlite3 commits. Such a
bag is refused by :func:`read_bag` with a pointer to ``repair_bag``
(:mod:`ebike_abs_tuner.repair_bag`), which rebuilds it from every complete chunk.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Collection, Iterator
from dataclasses import dataclass
from io import StringIO
from pathlib import Path
from types import TracebackType
from typing import Self

import numpy as np
import yaml
from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
from rosbags.highlevel import AnyReader
from rosbags.interfaces import (
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag2 import StoragePlugin, Writer, WriterError
from rosbags.rosbag2.metadata import dump_qos_v9
from rosbags.typesys import Stores, TypesysError, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore
from ruamel.yaml import YAML

from ebike_abs_tuner.kpis import APPLY, HOLD, RELEASE

INTERFACE_PACKAGE = 'ebike_abs_msgs'
PLANT_STATE_TYPE = 'ebike_abs_msgs/msg/PlantState'
VALVE_COMMAND_TYPE = 'ebike_abs_msgs/msg/ValveCommand'
ABS_STATUS_TYPE = 'ebike_abs_msgs/msg/AbsStatus'
STORAGES = {'mcap': StoragePlugin.MCAP, 'sqlite3': StoragePlugin.SQLITE3}
ROSBAG2_VERSION = 9  # rosbag2 format of ROS 2 Jazzy
ACTION_PARTS = ('Goal', 'Result', 'Feedback')  # rosidl's RunEpisode_Goal, _Result, _Feedback
_UNSET = QosTime(0, 0)  # RMW default duration (infinite)
#: ``custom_data`` key of the metadata.yaml written while recording (absent once closed)
UNFINISHED_KEY = 'ebike_abs.unfinished'
UNFINISHED_TEXT = 'recording not closed: metadata of the last flush'
REPAIR_COMMAND = 'ros2 run ebike_abs_tuner repair_bag'


class BagError(Exception):
    """A bag cannot be written, opened or decoded; the message names the path."""


def interface_directory() -> Path:
    """Share directory of the installed ``ebike_abs_msgs`` (holds msg/ and action/).

    Returns
    -------
    Path
        ``<prefix>/share/ebike_abs_msgs`` from the ament index.

    Raises
    ------
    BagError
        If the package is not installed (the workspace is not sourced).
    """
    try:
        return Path(get_package_share_directory(INTERFACE_PACKAGE))
    except PackageNotFoundError:
        raise BagError(
            f'{INTERFACE_PACKAGE} is not installed: source install/setup.bash or pass the '
            f'interface directory (e.g. src/{INTERFACE_PACKAGE})'
        ) from None


def project_types(interface_dir: Path) -> dict[str, object]:
    """Parse the project's interface files into rosbags type definitions.

    Parameters
    ----------
    interface_dir : Path
        Directory with ``msg/*.msg`` and ``action/*.action`` (the installed share directory or
        ``src/ebike_abs_msgs``).

    Returns
    -------
    dict[str, object]
        rosbags ``Typesdict``: ``ebike_abs_msgs/msg/<Name>`` for each message and
        ``ebike_abs_msgs/action/<Name>_{Goal,Result,Feedback}`` for each action.

    Raises
    ------
    BagError
        If the directory holds no .msg file or a file does not parse.
    """
    messages = sorted((interface_dir / 'msg').glob('*.msg'))
    if not messages:
        raise BagError(f'{interface_dir}: no msg/*.msg interface files found')
    types: dict[str, object] = {}
    try:
        for path in messages:
            types.update(
                get_types_from_msg(path.read_text(), f'{INTERFACE_PACKAGE}/msg/{path.stem}')
            )
        for path in sorted((interface_dir / 'action').glob('*.action')):
            parts = re.split(r'^---[ \t]*$', path.read_text(), flags=re.MULTILINE)
            if len(parts) != len(ACTION_PARTS):
                raise BagError(f'{path}: expected goal, result and feedback separated by ---')
            for part, suffix in zip(parts, ACTION_PARTS, strict=True):
                name = f'{INTERFACE_PACKAGE}/action/{path.stem}_{suffix}'
                types.update(get_types_from_msg(part, name))
    except TypesysError as err:
        raise BagError(f'{interface_dir}: cannot parse interface files: {err}') from None
    return types


def make_typestore(interface_dir: Path | None = None) -> Typestore:
    """Typestore of ROS 2 Jazzy plus the project's interfaces.

    Parameters
    ----------
    interface_dir : Path, optional
        Where the interface files are; default: the installed ``ebike_abs_msgs``.

    Returns
    -------
    Typestore
        Standard Jazzy types (rosgraph_msgs/Clock, std_msgs, diagnostic_msgs, ...) and
        ``ebike_abs_msgs``.
    """
    typestore = get_typestore(Stores.ROS2_JAZZY)
    typestore.register(project_types(interface_dir or interface_directory()))
    return typestore


def offered_qos(*, reliable: bool, transient_local: bool, depth: int) -> Qos:
    """QoS profile to store as a topic's offered QoS (what ``ros2 bag play`` republishes with).

    Parameters
    ----------
    reliable : bool
        Reliable (True) or best effort (False).
    transient_local : bool
        Transient local (latched, True) or volatile (False).
    depth : int
        Keep-last history depth.

    Returns
    -------
    Qos
        rosbags QoS record with RMW default (infinite) durations.
    """
    return Qos(
        history=QosHistory.KEEP_LAST,
        depth=depth,
        reliability=QosReliability.RELIABLE if reliable else QosReliability.BEST_EFFORT,
        durability=QosDurability.TRANSIENT_LOCAL if transient_local else QosDurability.VOLATILE,
        deadline=_UNSET,
        lifespan=_UNSET,
        liveliness=QosLiveliness.AUTOMATIC,
        liveliness_lease_duration=_UNSET,
        avoid_ros_namespace_conventions=False,
    )


class BagWriter:
    """Write a new rosbag2 (version 9) with self-describing connections.

    Parameters
    ----------
    path : str or Path
        Bag directory to create; it must not exist yet (its parents are created).
    storage : str
        'mcap' (default) or 'sqlite3'.
    typestore : Typestore, optional
        Types to describe connections with; default :func:`make_typestore`.

    Raises
    ------
    BagError
        If the storage is unknown or the bag cannot be created.
    """

    def __init__(
        self, path: str | Path, *, storage: str = 'mcap', typestore: Typestore | None = None
    ) -> None:
        if storage not in STORAGES:
            raise BagError(f'{path}: storage {storage!r} is not one of {sorted(STORAGES)}')
        self.path = Path(path)
        self.storage = storage
        self.typestore = typestore if typestore is not None else make_typestore()
        self._connections: dict[str, object] = {}
        self._counts: dict[str, int] = {}
        try:
            self._writer: Writer | None = Writer(
                self.path, version=ROSBAG2_VERSION, storage_plugin=STORAGES[storage]
            )
            self._writer.open()
            self._write_unfinished_metadata()
        except (WriterError, OSError) as err:
            raise BagError(f'{self.path}: cannot create bag: {err}') from None

    @property
    def is_open(self) -> bool:
        """Whether messages can still be written."""
        return self._writer is not None

    @property
    def message_counts(self) -> dict[str, int]:
        """Messages written so far, per topic."""
        return dict(self._counts)

    def set_custom_data(self, key: str, value: str) -> None:
        """Store ``key: value`` in the bag's ``metadata.yaml`` ``custom_data`` (rosbag2 >= v6).

        Raises
        ------
        BagError
            If the bag is closed or ``key``/``value`` are not strings.
        """
        writer = self._open_writer()
        if not isinstance(key, str) or not isinstance(value, str):
            raise BagError(f'{self.path}: custom_data needs strings, got {key!r}: {value!r}')
        writer.set_custom_data(key, value)

    def add_topic(self, topic: str, msgtype: str, *, qos: Qos | None = None) -> None:
        """Declare a topic (a rosbag2 connection) with its type definition and hash.

        Parameters
        ----------
        topic : str
            Topic name, e.g. ``/plant/state``.
        msgtype : str
            ROS 2 type name, e.g. ``ebike_abs_msgs/msg/PlantState``.
        qos : Qos, optional
            Offered QoS to store (see :func:`offered_qos`).

        Raises
        ------
        BagError
            If the bag is closed, the topic exists already or the type is unknown.
        """
        writer = self._open_writer()
        if topic in self._connections:
            raise BagError(f'{self.path}: topic {topic} was added already')
        if msgtype not in self.typestore.fielddefs:
            raise BagError(f'{self.path}: unknown message type {msgtype!r} for topic {topic}')
        try:
            connection = writer.add_connection(
                topic,
                msgtype,
                typestore=self.typestore,
                offered_qos_profiles=[qos] if qos is not None else [],
            )
        except (WriterError, TypesysError) as err:
            raise BagError(f'{self.path}: cannot add topic {topic}: {err}') from None
        self._connections[topic] = connection
        self._counts[topic] = 0
        self._write_unfinished_metadata()

    def write_raw(self, topic: str, data: bytes | memoryview, timestamp_ns: int) -> None:
        """Append one CDR-serialised message.

        Parameters
        ----------
        topic : str
            A topic declared with :meth:`add_topic`.
        data : bytes or memoryview
            CDR bytes (e.g. from an rclpy ``raw=True`` subscription or ``serialize_message``).
        timestamp_ns : int
            Receive time to store, ns (ROS time; simulated time under use_sim_time).

        Raises
        ------
        BagError
            If the bag is closed or the topic is undeclared.
        """
        writer = self._open_writer()
        connection = self._connections.get(topic)
        if connection is None:
            raise BagError(f'{self.path}: topic {topic} was not added')
        writer.write(connection, int(timestamp_ns), data)
        self._counts[topic] += 1

    def write(self, topic: str, message: object, timestamp_ns: int) -> None:
        """Serialise a rosbags message object and append it.

        Parameters
        ----------
        topic : str
            A topic declared with :meth:`add_topic`.
        message : object
            Instance of ``self.typestore.types[msgtype]``.
        timestamp_ns : int
            Receive time to store, ns.
        """
        connection = self._connections.get(topic)
        if connection is None:
            raise BagError(f'{self.path}: topic {topic} was not added')
        data = self.typestore.serialize_cdr(message, connection.msgtype)
        self.write_raw(topic, data, timestamp_ns)

    def flush(self) -> None:
        """Make everything written so far survive a kill of this process (module docstring).

        MCAP: the pending chunk is written as a complete chunk with its message indexes (a few
        ms for the ~1 MB a second of the ABS graph) and the file is flushed; sqlite3: the open
        transaction is committed. Then ``metadata.yaml`` is rewritten with the current counts.
        Not an fsync: the data is in the kernel, safe from a dying process, not from a power cut.
        """
        writer = self._open_writer()
        storage = writer.storage
        try:
            if self.storage == 'mcap':
                if storage.chunk.bio.tell():
                    storage.close_chunk()
                storage.bio.flush()
            else:
                storage.conn.commit()
            self._write_unfinished_metadata()
        except (OSError, ValueError) as err:
            raise BagError(f'{self.path}: cannot flush bag: {err}') from None

    def _write_unfinished_metadata(self) -> None:
        """Write metadata.yaml as rosbags' close would now, marked unfinished (atomic replace)."""
        writer = self._open_writer()
        write_metadata(
            writer.path,
            storage=self.storage,
            storage_file=writer.storage.path.name,
            topics=[
                (
                    connection.topic,
                    connection.msgtype,
                    connection.ext.offered_qos_profiles,
                    connection.digest,
                    writer.counts[connection.id],
                )
                for connection in writer.connections
            ],
            start_ns=writer.min_timestamp if any(writer.counts.values()) else 0,
            end_ns=writer.max_timestamp,
            custom_data={**writer.custom_data, UNFINISHED_KEY: UNFINISHED_TEXT},
        )

    def close(self) -> None:
        """Finish the storage file and write metadata.yaml; calling it again does nothing."""
        writer, self._writer = self._writer, None
        if writer is None:
            return
        try:
            writer.close()
        except (WriterError, OSError) as err:
            raise BagError(f'{self.path}: cannot close bag: {err}') from None

    def __enter__(self) -> Self:
        """Use as a context manager; the bag is closed on exit."""
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        """Close the bag (also after an exception: everything written so far is kept)."""
        self.close()

    def _open_writer(self) -> Writer:
        if self._writer is None:
            raise BagError(f'{self.path}: bag is closed')
        return self._writer


def write_metadata(
    bag: Path,
    *,
    storage: str,
    storage_file: str,
    topics: list[tuple[str, str, list[Qos], str, int]],
    start_ns: int,
    end_ns: int,
    custom_data: dict[str, str] | None,
) -> None:
    """Write ``bag/metadata.yaml`` (rosbag2 version 9, the fields rosbags' writer writes).

    ``topics``: (name, type, offered QoS, RIHS01 type hash, message count) per connection.
    Written to a temporary file first and renamed over the old one, so a kill leaves either.
    """
    count = sum(topic[4] for topic in topics)
    duration_ns = max(0, end_ns - start_ns) if count else 0
    information = {
        'version': ROSBAG2_VERSION,
        'storage_identifier': storage,
        'relative_file_paths': [storage_file],
        'duration': {'nanoseconds': duration_ns},
        'starting_time': {'nanoseconds_since_epoch': start_ns if count else 0},
        'message_count': count,
        'topics_with_message_count': [
            {
                'topic_metadata': {
                    'name': name,
                    'type': msgtype,
                    'serialization_format': 'cdr',
                    'offered_qos_profiles': dump_qos_v9(qos),
                    'type_description_hash': digest,
                },
                'message_count': messages,
            }
            for name, msgtype, qos, digest, messages in topics
        ],
        'compression_format': '',
        'compression_mode': '',
        'files': [
            {
                'path': storage_file,
                'starting_time': {'nanoseconds_since_epoch': start_ns if count else 0},
                'duration': {'nanoseconds': duration_ns},
                'message_count': count,
            }
        ],
        'custom_data': custom_data or None,
        'ros_distro': 'rosbags',
    }
    yaml = YAML(typ='safe')
    yaml.default_flow_style = False
    text = StringIO()
    yaml.dump({'rosbag2_bagfile_information': information}, text)
    temporary = bag / 'metadata.yaml.tmp'
    temporary.write_text(text.getvalue(), 'utf8')
    temporary.replace(bag / 'metadata.yaml')


def unfinished_reason(bag: Path) -> str | None:
    """Why ``bag`` is an unfinished recording (its writer was killed or still runs), or None."""
    metadata = bag / 'metadata.yaml'
    if not metadata.is_file():
        if any(bag.glob('*.mcap')) or any(bag.glob('*.db3')):
            return 'no metadata.yaml next to its storage file (a recording that was not closed)'
        return None
    try:
        data = YAML(typ='safe').load(metadata.read_text())
        custom = data['rosbag2_bagfile_information'].get('custom_data') or {}
    except Exception:  # a damaged metadata.yaml: read_bag reports it
        return None
    if UNFINISHED_KEY in custom:
        return 'the recording was not closed (its recorder was killed, or still runs)'
    return None


def repair_hint(bag: Path) -> str:
    """The command that rebuilds ``bag``."""
    return f'`{REPAIR_COMMAND} {bag}` rebuilds it from every complete chunk'


@dataclass(frozen=True)
class TopicSeries:
    """Numeric fields of all messages of one topic, in bag order.

    Attributes
    ----------
    topic : str
        Topic name.
    msgtype : str
        ROS 2 type name.
    log_time_ns : np.ndarray
        Shape (M,), int64: receive timestamps stored in the bag.
    fields : dict[str, np.ndarray]
        Shape (M,) each: every bool, integer and float field, nested names joined with dots
        (``header.stamp.sec``); strings and arrays are not included.
    """

    topic: str
    msgtype: str
    log_time_ns: np.ndarray
    fields: dict[str, np.ndarray]

    def __len__(self) -> int:
        """Return the number of messages M."""
        return int(self.log_time_ns.size)

    def __getitem__(self, name: str) -> np.ndarray:
        """Field ``name``, shape (M,); KeyError names the available fields."""
        try:
            return self.fields[name]
        except KeyError:
            raise KeyError(
                f'{self.topic} ({self.msgtype}) has no numeric field {name!r}; '
                f'fields: {sorted(self.fields)}'
            ) from None

    @property
    def header_stamp_s(self) -> np.ndarray:
        """Shape (M,): ``header.stamp`` in s (KeyError if the type has no header)."""
        return self['header.stamp.sec'] + 1e-9 * self['header.stamp.nanosec']


def read_bag(path: str | Path, topics: Collection[str] | None = None) -> dict[str, TopicSeries]:
    """Read a rosbag2 (any storage) into numeric arrays per topic.

    Parameters
    ----------
    path : str or Path
        Bag directory (or a storage file inside it).
    topics : Collection[str], optional
        Topics to read; default all. Requested topics absent from the bag are left out of the
        result (the caller decides whether that is an error).

    Returns
    -------
    dict[str, TopicSeries]
        One entry per topic with at least one connection in the bag.

    Raises
    ------
    BagError
        If the path is missing, is not a rosbag2, or the bag is corrupt or truncated.
    """
    bag = Path(path)
    if not bag.exists():
        raise BagError(f'{bag}: no such bag (path does not exist)')
    if bag.is_file() and bag.suffix in ('.mcap', '.db3', '.yaml'):
        bag = bag.parent
    unfinished = unfinished_reason(bag) if bag.is_dir() else None
    if unfinished is not None:
        raise BagError(f'{bag}: {unfinished}; {repair_hint(bag)}')
    if not (bag / 'metadata.yaml').is_file():
        raise BagError(f'{bag}: not a rosbag2 directory (no metadata.yaml)')
    try:
        with AnyReader([bag]) as reader:
            connections = [
                c for c in reader.connections if topics is None or c.topic in set(topics)
            ]
            msgtypes: dict[str, str] = {}
            for connection in connections:
                known = msgtypes.setdefault(connection.topic, connection.msgtype)
                if known != connection.msgtype:
                    raise BagError(
                        f'{bag}: topic {connection.topic} has two types, {known} and '
                        f'{connection.msgtype}'
                    )
            rows: dict[str, list[dict[str, bool | int | float]]] = {t: [] for t in msgtypes}
            stamps: dict[str, list[int]] = {t: [] for t in msgtypes}
            for connection, timestamp, data in reader.messages(connections=connections):
                message = reader.deserialize(data, connection.msgtype)
                rows[connection.topic].append(dict(_numeric_fields(message, '')))
                stamps[connection.topic].append(timestamp)
    except BagError:
        raise
    except Exception as err:
        # A damaged file makes the storage plugins and the CDR decoder fail in any way (bad
        # magic, malformed database, overflowing lengths, MemoryError, struct and type errors);
        # every such failure means the same to the caller: this bag cannot be read.
        raise BagError(f'{bag}: corrupt or unreadable bag: {type(err).__name__}: {err}') from None
    return {
        topic: TopicSeries(
            topic=topic,
            msgtype=msgtypes[topic],
            log_time_ns=np.array(stamps[topic], dtype=np.int64),
            fields=_columns(rows[topic]),
        )
        for topic in msgtypes
    }


def read_custom_data(path: str | Path) -> dict[str, str]:
    """The ``custom_data`` of a rosbag2's ``metadata.yaml`` ({} when it has none).

    Raises
    ------
    BagError
        If the path is not a readable rosbag2.
    """
    bag = Path(path)
    if bag.is_file() and (bag.parent / 'metadata.yaml').is_file():
        bag = bag.parent
    if not (bag / 'metadata.yaml').is_file():
        raise BagError(f'{bag}: not a rosbag2 directory (no metadata.yaml)')
    try:
        information = yaml.safe_load((bag / 'metadata.yaml').read_text())
        custom = information['rosbag2_bagfile_information'].get('custom_data') or {}
        return {str(key): str(value) for key, value in custom.items()}
    except (OSError, yaml.YAMLError, TypeError, KeyError, AttributeError) as err:
        raise BagError(f'{bag}: unreadable metadata.yaml: {type(err).__name__}: {err}') from None


def _numeric_fields(message: object, prefix: str) -> Iterator[tuple[str, bool | int | float]]:
    """Yield (dotted name, value) for every scalar numeric field of a rosbags message."""
    for field in dataclasses.fields(message):
        if str(field.type).startswith('ClassVar'):
            continue  # message constants (ValveCommand.APPLY, ...) are not data
        value = getattr(message, field.name)
        name = prefix + field.name
        if isinstance(value, (bool, int, float, np.bool_, np.integer, np.floating)):
            yield name, value
        elif dataclasses.is_dataclass(value):
            yield from _numeric_fields(value, name + '.')


def _columns(rows: list[dict[str, bool | int | float]]) -> dict[str, np.ndarray]:
    """Turn per-message field dicts into one array per field, shape (M,)."""
    if not rows:
        return {}
    return {name: np.array([row[name] for row in rows]) for name in rows[0]}


@dataclass(frozen=True)
class RunTrace:
    """One braking run read from a bag, on the plant's control periods.

    Attributes
    ----------
    label : str
        Name of the run (default: the bag directory's name, or its parent's if it is ``bag``).
    bag_path : Path
        The bag it was read from.
    t_s : np.ndarray
        Shape (T,): PlantState stamp (simulated time) since the first state.
    step : np.ndarray
        Shape (T,): control-period index k, strictly increasing (repeated states dropped).
    position_m, speed_mps, wheel_speed_radps : np.ndarray
        Shape (T,): x, v_x and omega of eq. 2.1.
    relaxed_slip, kinematic_slip : np.ndarray
        Shape (T,): kappa (eq. 2.10) and (omega R - v_x) / v_x (eq. 2.9).
    caliper_pressure_bar, lever_pressure_bar : np.ndarray
        Shape (T,): caliper and master-cylinder pressure.
    fx_n, fz_n : np.ndarray
        Shape (T,): tyre longitudinal force F_x (eq. 2.13) and normal force F_z (eq. 2.15).
    valve_command : np.ndarray
        Shape (T,): ValveCommand code in force at each state (0 APPLY, 1 HOLD, 2 RELEASE).
    valve_command_source : str
        Topic the commands came from, or 'plant valve states' when the bag has no ValveCommand.
    status_t_s, wheel_deceleration_mps2 : np.ndarray or None
        Shape (M,): AbsStatus stamps (same time origin) and the controller's -omega_dot R
        estimate; None when the bag has no AbsStatus.
    pitch_angle_rad, rear_normal_force_n, rear_lift_m, pitched_over : np.ndarray or None
        Shape (T,): pitch of bike + rider (nose down > 0), rear tyre load, height of the rear
        contact above the road and the pitch-over flag; None for a bag whose PlantState has no
        such fields (recorded before the two-wheel model) or a wheel-speed-only run.
    """

    label: str
    bag_path: Path
    t_s: np.ndarray
    step: np.ndarray
    position_m: np.ndarray
    speed_mps: np.ndarray
    wheel_speed_radps: np.ndarray
    relaxed_slip: np.ndarray
    kinematic_slip: np.ndarray
    caliper_pressure_bar: np.ndarray
    lever_pressure_bar: np.ndarray
    fx_n: np.ndarray
    fz_n: np.ndarray
    valve_command: np.ndarray
    valve_command_source: str
    status_t_s: np.ndarray | None = None
    wheel_deceleration_mps2: np.ndarray | None = None
    pitch_angle_rad: np.ndarray | None = None
    rear_normal_force_n: np.ndarray | None = None
    rear_lift_m: np.ndarray | None = None
    pitched_over: np.ndarray | None = None


def held_commands(command_steps: np.ndarray, codes: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """The valve command in force at each of ``steps``: zero-order hold, APPLY before the first.

    ``command_steps`` and ``codes`` (shape (M,), any order) are the recorded ValveCommands' steps
    and commands; each holds from the step it answers until the next one. Returns shape (T,).
    """
    order = np.argsort(command_steps, kind='stable')
    ordered_steps, ordered_codes = command_steps[order], codes[order]
    index = np.searchsorted(ordered_steps, steps, side='right') - 1
    return np.where(index >= 0, ordered_codes[np.maximum(index, 0)], APPLY)


def run_label(path: str | Path) -> str:
    """Default name of a run: ``runs/wet_abs_on/bag`` -> ``wet_abs_on``, ``x/run3`` -> ``run3``."""
    bag = Path(path).resolve()
    if bag.is_file():
        bag = bag.parent
    return bag.parent.name if bag.name == 'bag' and bag.parent.name else bag.name


def read_run_trace(path: str | Path, label: str | None = None) -> RunTrace:
    """Read one episode's bag into a :class:`RunTrace`.

    Topics are found by type, so namespaced episodes (``/<ns>/plant/state``) read the same. Plant
    states repeated by the lock-step retransmission are dropped (first message of each step
    kept). Valve commands are held from the step they answer until the next one (zero-order hold;
    APPLY before the first); without a ValveCommand topic they are derived from the plant's valve
    states (hold open: APPLY, both closed: HOLD, release open: RELEASE).

    Parameters
    ----------
    path : str or Path
        Bag directory.
    label : str, optional
        Run name; default :func:`run_label`.

    Returns
    -------
    RunTrace
        The run's signals.

    Raises
    ------
    BagError
        If the bag cannot be read, has no (or several) PlantState topics, or fewer than 2 states.
    """
    bag = Path(path)
    series = read_bag(bag)
    plant = _single_topic(bag, series, PLANT_STATE_TYPE, required=True)
    steps, first = np.unique(plant['step'] if len(plant) else [], return_index=True)
    if steps.size < 2:
        raise BagError(f'{bag}: {plant.topic} holds {steps.size} plant state(s), need at least 2')
    stamps_s = plant.header_stamp_s[first]
    t0_s = stamps_s[0]

    commands = _single_topic(bag, series, VALVE_COMMAND_TYPE, required=False)
    if commands is not None and len(commands):
        valve_command = held_commands(commands['step'], commands['command'], steps)
        source = commands.topic
    else:
        hold_open = plant['hold_valve_open'][first]
        release_open = plant['release_valve_open'][first]
        valve_command = np.where(release_open, RELEASE, np.where(hold_open, APPLY, HOLD))
        source = 'plant valve states'

    status = _single_topic(bag, series, ABS_STATUS_TYPE, required=False)
    has_status = status is not None and len(status) > 0

    def column(name: str) -> np.ndarray:
        return plant[name][first].astype(float)

    def optional_column(name: str) -> np.ndarray | None:
        return column(name) if name in plant.fields else None

    return RunTrace(
        label=label or run_label(bag),
        bag_path=bag,
        t_s=stamps_s - t0_s,
        step=steps,
        position_m=column('position_m'),
        speed_mps=column('speed_mps'),
        wheel_speed_radps=column('wheel_speed_radps'),
        relaxed_slip=column('relaxed_slip'),
        kinematic_slip=column('kinematic_slip'),
        caliper_pressure_bar=column('caliper_pressure_bar'),
        lever_pressure_bar=column('lever_pressure_bar'),
        fx_n=column('longitudinal_force_n'),
        fz_n=column('normal_force_n'),
        valve_command=valve_command.astype(np.int64),
        valve_command_source=source,
        status_t_s=status.header_stamp_s - t0_s if has_status else None,
        wheel_deceleration_mps2=status['wheel_deceleration_mps2'] if has_status else None,
        pitch_angle_rad=optional_column('pitch_angle_rad'),
        rear_normal_force_n=optional_column('rear_normal_force_n'),
        rear_lift_m=optional_column('rear_lift_m'),
        pitched_over=optional_column('pitched_over'),
    )


def _single_topic(
    bag: Path, series: dict[str, TopicSeries], msgtype: str, *, required: bool
) -> TopicSeries | None:
    """The one topic of type ``msgtype``; None if absent and not required (BagError if required)."""
    matches = [s for s in series.values() if s.msgtype == msgtype]
    if len(matches) > 1:
        names = ', '.join(sorted(s.topic for s in matches))
        raise BagError(f'{bag}: several {msgtype} topics ({names}): record one episode per bag')
    if not matches:
        if required:
            present = ', '.join(sorted(series)) or 'none'
            raise BagError(f'{bag}: no {msgtype} topic in the bag (topics: {present})')
        return None
    return matches[0]
