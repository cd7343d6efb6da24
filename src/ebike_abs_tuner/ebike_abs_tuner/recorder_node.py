"""``recorder`` node: writes the ABS graph's topics to a rosbag2 through :mod:`bag_io`.

Subscribes with ``raw=True`` (CDR bytes are written as they arrive, nothing is deserialised).
Names count relative to the node's namespace, and with ``canonical_names`` (the default) they are
written to the bag without it: an episode's ``/<ns>/plant/state`` is recorded as ``/plant/state``
(the canonical name of DESIGN.md, so a Foxglove or PlotJuggler layout made for one run fits the
next), and the namespace goes into the bag's ``custom_data`` (``namespace``), next to the
string pairs of ``metadata_file`` (a JSON object, e.g. the episode's scenario and controller
settings, written by :mod:`ebike_abs_tuner.graph_episode`).

Adaptive QoS, as rosbag2 records: a topic is subscribed once the ROS graph shows a publisher of it
(checked every ``GRAPH_POLL_PERIOD_S``), with the type and the QoS its publishers offer
(:func:`adapted_qos`, from ``get_publishers_info_by_topic``): RELIABLE when every publisher offers
reliable (so a reader that falls behind loses nothing: the plant's lock-step streams), else best
effort; TRANSIENT_LOCAL (depth 1) when every publisher is transient local (a latched lever
pressure published before the recorder started is recorded), else volatile with a deep queue
(``history_depth``). That QoS is stored as the topic's offered QoS in the bag's metadata (what
``ros2 bag play`` republishes with). A publisher that appears later and offers a QoS the
subscription cannot match (best effort to a reliable subscription) is reported by rclpy's
incompatible-QoS warning and not recorded, as in rosbag2.

Readiness: once every requested topic is subscribed (so each has had a publisher), the node
publishes ``True`` on the latched ``~/ready`` (std_msgs/Bool) and logs ``recorder ready``;
:meth:`Recorder.matched_publisher_counts` tells how many publishers each subscription has matched,
so a runner can wait for the match before it starts an episode. Every second (wall clock), on
readiness and whenever a matched count changes it publishes its status on ``/diagnostics``
(diagnostic_msgs/DiagnosticArray): bag path, per topic the matched publishers and the messages
written so far.

Shutdown: ``main`` installs handlers for SIGINT, SIGTERM and SIGHUP (a closed terminal) that
only flag the request; the spin loop sees it within ``STOP_CHECK_PERIOD_S``, stops taking
callbacks and closes the bag in ``finally``: an interrupted recording is a complete, readable bag
with every message received up to the signal.

Killed without a chance to close (SIGKILL): every ``FLUSH_PERIOD_S`` (1 s, wall clock) the bag is
flushed (:meth:`ebike_abs_tuner.bag_io.BagWriter.flush`: the MCAP chunk written out complete,
sqlite3 committed, ``metadata.yaml`` current), so ``repair_bag`` rebuilds it up to at most the
last second.

Bad parameters (``topics`` empty or not a list of topic names, ``history_depth`` not an integer
of at least 1, an unknown ``storage``, an ``output_path`` that exists) stop the node before the
bag directory is created: one line, exit code 2, nothing left behind.
"""

from __future__ import annotations

import importlib
import json
import signal
import sys
from datetime import UTC, datetime
from pathlib import Path

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import ParameterDescriptor, ParameterType
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import InvalidParameterTypeException
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rclpy.subscription import Subscription
from std_msgs.msg import Bool

from ebike_abs_controller.node_params import (
    EXIT_BAD_PARAMETER,
    RCLError,
    make_executor,
    rcl_error_text,
    ros_arguments_problem,
    warn_unknown_overrides,
)
from ebike_abs_tuner.bag_io import STORAGES, BagError, BagWriter, offered_qos

#: The ABS graph's topics (DESIGN.md).
DEFAULT_TOPICS = (
    '/clock',
    '/plant/state',
    '/wheel/speed',
    '/abs/valve_command',
    '/abs/valve_state',
    '/abs/status',
    '/brake/lever_pressure',
    '/diagnostics',
)
GRAPH_POLL_PERIOD_S = 0.1  # wall-clock period of the graph check (steady clock: sim-time proof)
STATUS_PERIOD_S = 1.0  # wall-clock period of the /diagnostics status
FLUSH_PERIOD_S = 1.0  # wall-clock period of the bag flush: a SIGKILL loses at most this much
STOP_CHECK_PERIOD_S = 0.1  # longest wait of one spin before a stop request is seen
LATCHED_DEPTH = 1
HISTORY_DEPTH = 5000  # as deep as the plant's reliable streams (plant_node.STREAM_DEPTH)


class Recorder(Node):
    """Record topics of the ABS graph into a rosbag2.

    Parameters (ROS)
    ----------------
    output_path : str
        Bag directory to create (must not exist); empty: ``runs/<UTC timestamp>/bag``.
    storage : str
        'mcap' or 'sqlite3'.
    topics : list[str]
        Topics to record; default: all topics of the ABS graph.
    history_depth : int
        Subscription queue depth of volatile topics: deep, so that executor stalls drop nothing
        and what a reliable publisher re-sends to a recorder that fell behind fits in it (as deep
        as the plant's reliable streams, ``ebike_abs_plant.plant_node.STREAM_DEPTH``).

    Raises
    ------
    BagError
        If the bag cannot be created (bad storage, existing path).
    """

    def __init__(self, **kwargs: object) -> None:
        super().__init__('recorder', **kwargs)
        output_path = self._declare(
            'output_path',
            '',
            ParameterType.PARAMETER_STRING,
            'Bag directory to create (must not exist yet); empty: runs/<UTC timestamp>/bag '
            'relative to the working directory',
        )
        storage = self._declare(
            'storage',
            'mcap',
            ParameterType.PARAMETER_STRING,
            f'rosbag2 storage plugin: {" | ".join(STORAGES)}',
        )
        topics = self._declare(
            'topics', list(DEFAULT_TOPICS), ParameterType.PARAMETER_STRING_ARRAY, 'Topics to record'
        )
        self._history_depth = self._declare(
            'history_depth',
            HISTORY_DEPTH,
            ParameterType.PARAMETER_INTEGER,
            'Subscription queue depth of volatile topics',
        )
        canonical = self._declare(
            'canonical_names',
            True,
            ParameterType.PARAMETER_BOOL,
            'write topics of the node namespace without it (/ns/a/b as /a/b), the namespace into '
            'the bag metadata',
        )
        metadata_file = self._declare(
            'metadata_file',
            '',
            ParameterType.PARAMETER_STRING,
            "JSON object of string pairs for the bag metadata custom_data ('' = none)",
        )
        if self._history_depth < 1:
            raise BagError(f'parameter history_depth = {self._history_depth} must be at least 1')
        if storage not in STORAGES:
            raise BagError(f'parameter storage = {storage!r} is not one of {sorted(STORAGES)}')
        if not topics:
            raise BagError(
                'parameter topics = [] names no topic: give at least one '
                '(unset: every topic of the graph)'
            )
        self._wanted = []
        for topic in topics:
            try:
                self._wanted.append(self.resolve_topic_name(topic))
            except RCLError as error:
                reason = rcl_error_text(error).removeprefix('failed to resolve name: ')
                raise BagError(
                    f'parameter topics: {topic!r} is not a valid topic name: {reason}'
                ) from None
        custom_data = read_metadata_file(metadata_file) if metadata_file else {}
        path = Path(output_path or default_output_path())
        self._writer = BagWriter(path, storage=storage)
        namespace = self.get_namespace()
        self._bag_names = {
            topic: bag_topic_name(topic, namespace) if canonical else topic
            for topic in self._wanted
        }
        if canonical and namespace != '/':
            custom_data['namespace'] = namespace
        for key, value in custom_data.items():
            self._writer.set_custom_data(key, value)
        self._recorded: dict[str, Subscription] = {}
        self._unrecordable: set[str] = set()
        self._matched: dict[str, int] = {}
        self._ready_publisher = self.create_publisher(
            Bool,
            '~/ready',
            QoSProfile(
                depth=1,
                reliability=ReliabilityPolicy.RELIABLE,
                durability=DurabilityPolicy.TRANSIENT_LOCAL,
            ),
        )
        self._ready = False
        self._ready_publisher.publish(Bool(data=False))
        self._status_publisher = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.get_logger().info(f'recording {len(self._wanted)} topics to {path} ({storage})')
        self._poll_graph()
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._graph_timer = self.create_timer(GRAPH_POLL_PERIOD_S, self._poll_graph, clock=steady)
        self._status_timer = self.create_timer(STATUS_PERIOD_S, self.publish_status, clock=steady)
        self._flush_timer = self.create_timer(FLUSH_PERIOD_S, self.flush, clock=steady)

    def _declare(self, name: str, default: object, kind: int, description: str) -> object:
        """Declare a read-only parameter; a value of the wrong type is a BagError naming it."""
        try:
            return self.declare_parameter(
                name,
                default,
                ParameterDescriptor(description=description, read_only=True, type=kind),
            ).value
        except InvalidParameterTypeException as error:
            reason = str(error).removesuffix(f': {name}')
            raise BagError(f'parameter {name}: {reason}') from None

    @property
    def bag_path(self) -> Path:
        """Directory of the bag being written."""
        return self._writer.path

    @property
    def ready(self) -> bool:
        """Whether every requested topic is subscribed (with its publishers' QoS)."""
        return self._ready

    def matched_publisher_counts(self) -> dict[str, int]:
        """Publishers matched per subscribed topic (0 for topics not subscribed yet)."""
        return {
            topic: sub.get_publisher_count() if (sub := self._recorded.get(topic)) else 0
            for topic in self._wanted
        }

    def message_counts(self) -> dict[str, int]:
        """Messages written so far per topic (as named in the graph, not in the bag)."""
        counts = self._writer.message_counts
        return {topic: counts.get(self._bag_names[topic], 0) for topic in self._recorded}

    def publish_status(self) -> None:
        """Publish the recorder's DiagnosticStatus: bag path, per topic publishers and messages."""
        counts = self.message_counts()
        values = [KeyValue(key='bag_path', value=str(self._writer.path))]
        for topic, publishers in self.matched_publisher_counts().items():
            values.append(KeyValue(key=f'{topic} publishers', value=str(publishers)))
            values.append(KeyValue(key=f'{topic} messages', value=str(counts.get(topic, 0))))
        waiting = [t for t in self._wanted if t not in self._recorded]
        status = DiagnosticStatus(
            level=DiagnosticStatus.OK if self._writer.is_open else DiagnosticStatus.STALE,
            name=self.get_fully_qualified_name(),
            message=(
                ('recording' if not waiting else f'waiting for {", ".join(waiting)}')
                if self._writer.is_open
                else 'closed'
            ),
            values=values,
        )
        array = DiagnosticArray(status=[status])
        array.header.stamp = self.get_clock().now().to_msg()
        self._status_publisher.publish(array)

    def flush(self) -> None:
        """Make what is written so far survive a SIGKILL (see the module docstring)."""
        if self._writer.is_open:
            self._writer.flush()

    def close(self) -> None:
        """Finish the bag (idempotent) and log what it holds."""
        if not self._writer.is_open:
            return
        counts = self._writer.message_counts
        self._writer.close()
        summary = ', '.join(f'{topic}: {count}' for topic, count in counts.items())
        # not the node's logger: after a signal the context (and its /rosout publisher) is gone
        rclpy.logging.get_logger(f'{self.get_name()}.bag').info(
            f'bag {self._writer.path} closed ({summary or "no topics"})'
        )

    def _subscribe(self, topic: str, msgtype: str, offers: list[QoSProfile]) -> None:
        """Create the raw subscription and bag connection of a topic, its QoS adapted to offers."""
        message_class = _message_class(msgtype)
        if message_class is None or msgtype not in self._writer.typestore.fielddefs:
            if topic not in self._unrecordable:
                self._unrecordable.add(topic)
                self.get_logger().error(f'cannot record {topic}: type {msgtype} is not known')
            return
        profile = adapted_qos(offers, self._history_depth)
        reliable = profile.reliability == ReliabilityPolicy.RELIABLE
        transient_local = profile.durability == DurabilityPolicy.TRANSIENT_LOCAL
        self._writer.add_topic(
            self._bag_names[topic],
            msgtype,
            qos=offered_qos(
                reliable=reliable, transient_local=transient_local, depth=profile.depth
            ),
        )
        self._recorded[topic] = self.create_subscription(
            message_class,
            topic,
            lambda data, topic=topic: self._record(topic, data),
            profile,
            raw=True,
        )
        self.get_logger().info(
            f'{topic}: subscribed {"reliable" if reliable else "best effort"}, '
            f'{"transient local" if transient_local else "volatile"}, depth {profile.depth} '
            f'(offered by {len(offers)} publisher(s))'
        )

    def _record(self, topic: str, data: bytes) -> None:
        """Write one message, stamped with the node's ROS time (simulated under use_sim_time)."""
        if self._writer.is_open:
            self._writer.write_raw(self._bag_names[topic], data, self.get_clock().now().nanoseconds)

    def _poll_graph(self) -> None:
        """Subscribe topics that now have a publisher; report readiness and matches."""
        pending = [t for t in self._wanted if t not in self._recorded]
        if pending:
            graph = dict(self.get_topic_names_and_types())
            for topic in pending:
                if topic in self._unrecordable or not graph.get(topic):
                    continue
                offers = [info.qos_profile for info in self.get_publishers_info_by_topic(topic)]
                if offers:  # only subscribers so far: wait for a publisher to take its QoS
                    self._subscribe(topic, graph[topic][0], offers)
        if not self._ready and all(t in self._recorded for t in self._wanted):
            self._ready = True
            self._ready_publisher.publish(Bool(data=True))
            self.get_logger().info('recorder ready')
            self.publish_status()
        matched = self.matched_publisher_counts()
        if matched != self._matched:
            for topic, count in matched.items():
                if count != self._matched.get(topic, 0):
                    self.get_logger().info(f'{topic}: {count} publisher(s) matched')
            self._matched = matched
            self.publish_status()


def adapted_qos(offers: list[QoSProfile], history_depth: int) -> QoSProfile:
    """QoS of a subscription that matches every one of ``offers`` (rosbag2's adaptive rule).

    RELIABLE only when every publisher offers reliable, TRANSIENT_LOCAL (depth
    :data:`LATCHED_DEPTH`) only when every publisher is transient local: a stricter request would
    not match the others. A volatile subscription keeps ``history_depth`` messages (discovery does
    not tell a publisher's history depth).
    """
    reliable = all(qos.reliability == ReliabilityPolicy.RELIABLE for qos in offers)
    latched = all(qos.durability == DurabilityPolicy.TRANSIENT_LOCAL for qos in offers)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=LATCHED_DEPTH if latched else history_depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


def bag_topic_name(topic: str, namespace: str) -> str:
    """Canonical bag name of ``topic``: without ``namespace`` if inside it, else unchanged.

    ``bag_topic_name('/ep7/plant/state', '/ep7')`` is ``/plant/state``; ``/clock`` stays.
    """
    prefix = namespace.rstrip('/') + '/'
    if prefix != '/' and topic.startswith(prefix):
        return '/' + topic[len(prefix) :]
    return topic


def read_metadata_file(path: str | Path) -> dict[str, str]:
    """The JSON object of ``path`` as string pairs for the bag's ``custom_data``.

    Raises
    ------
    BagError
        The file is missing, not JSON, or not an object of strings (the message names it).
    """
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError) as err:
        raise BagError(f'metadata_file {path}: cannot read a JSON object: {err}') from None
    if not isinstance(data, dict) or not all(
        isinstance(key, str) and isinstance(value, str) for key, value in data.items()
    ):
        raise BagError(f'metadata_file {path}: expected a JSON object of strings')
    return data


def default_output_path(now: datetime | None = None) -> Path:
    """``runs/<UTC timestamp>/bag``, e.g. runs/20260101T120000Z/bag."""
    stamp = (now or datetime.now(UTC)).strftime('%Y%m%dT%H%M%SZ')
    return Path('runs') / stamp / 'bag'


def _message_class(msgtype: str) -> type | None:
    """Generated rclpy class of ``pkg/msg/Name``; None for other kinds or missing packages."""
    package, kind, name = (msgtype.split('/') + ['', ''])[:3]
    if kind != 'msg':
        return None
    try:
        return getattr(importlib.import_module(f'{package}.msg'), name)
    except (ImportError, AttributeError):
        return None


class StopRequest:
    """Signal handler that only records the request; the spin loop acts on it.

    rclpy's own handlers shut the context down from another thread, which races with the executor
    (``RCLError: failed to initialize wait set``, ros2/rclpy#398) and can interrupt a bag write;
    this one lets the current callback finish and the bag be closed in order.
    """

    def __init__(self) -> None:
        self.signal_name: str | None = None

    def __call__(self, signum: int, frame: object) -> None:
        """Remember the first signal received."""
        self.signal_name = self.signal_name or signal.Signals(signum).name

    def install(self) -> None:
        """Handle SIGINT (Ctrl-C), SIGTERM (process managers, timeouts), SIGHUP (a closed tty)."""
        for signum in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            signal.signal(signum, self)


def main(args: list[str] | None = None) -> int:
    """Run the recorder until SIGINT/SIGTERM/SIGHUP, then close the bag (ros2/demos pattern)."""
    ros_args = list(sys.argv[1:] if args is None else args)
    problem = ros_arguments_problem(ros_args)
    if problem is not None:
        print(f'recorder: error: {problem}', file=sys.stderr)
        return EXIT_BAD_PARAMETER
    stop = StopRequest()
    stop.install()
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except RCLError as error:
        print(f'recorder: error: {rcl_error_text(error)}', file=sys.stderr)
        return EXIT_BAD_PARAMETER
    recorder = None
    exit_code = 0
    try:
        recorder = Recorder()
        warn_unknown_overrides(recorder, ros_args)
        # the nodes' executor (EventsExecutor): the SingleThreadedExecutor rebuilt its wait set
        # for every message and fell behind two 1 kHz lock-step episodes on 2 cores (a 12 s ice
        # stop's bag held 4600 of its 12323 states when the episode ended)
        executor = make_executor()
        executor.add_node(recorder)
        while stop.signal_name is None:
            executor.spin_once(timeout_sec=STOP_CHECK_PERIOD_S)
        rclpy.logging.get_logger('recorder').info(f'{stop.signal_name}: closing the bag')
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except BagError as err:
        print(f'recorder: error: {err}', file=sys.stderr)
        exit_code = EXIT_BAD_PARAMETER
    finally:
        if recorder is not None:
            recorder.close()
            recorder.destroy_node()
        rclpy.try_shutdown()
    return exit_code


if __name__ == '__main__':
    sys.exit(main())
