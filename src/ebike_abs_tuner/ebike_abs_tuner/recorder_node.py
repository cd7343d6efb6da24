"""``recorder`` node: writes the ABS graph's topics to a rosbag2 through :mod:`bag_io`.

Subscribes with ``raw=True`` (CDR bytes are written as they arrive, nothing is deserialised) using
the QoS of DESIGN.md: sensor data (best effort) for ``/plant/state`` and ``/wheel/speed``, reliable
for the valve topics, transient local depth 1 for ``/brake/lever_pressure``. Names count relative
to the node's namespace, so an episode's ``/<ns>/plant/state`` is recorded like ``/plant/state``.
Other topics are subscribed as soon as the ROS graph shows a publisher (type and a compatible
QoS taken from it).

Readiness: once every requested topic is subscribed, the node publishes ``True`` on the latched
``~/ready`` (std_msgs/Bool) and logs ``recorder ready``; :meth:`Recorder.matched_publisher_counts`
tells how many publishers each subscription sees, so a runner can wait for the match before it
starts an episode. Every second (wall clock) and on readiness it publishes its status on
``/diagnostics`` (diagnostic_msgs/DiagnosticArray): bag path, per topic the matched publishers and
the messages written so far.

Shutdown: ``main`` installs handlers for SIGINT and SIGTERM that only flag the request; the spin
loop sees it within ``STOP_CHECK_PERIOD_S``, stops taking callbacks and closes the bag in
``finally``: an interrupted recording is a complete, readable bag with every message received up
to the signal.
"""

from __future__ import annotations

import importlib
import signal
import sys
from datetime import UTC, datetime
from pathlib import Path

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.clock import Clock, ClockType
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rclpy.subscription import Subscription
from std_msgs.msg import Bool

from ebike_abs_tuner.bag_io import STORAGES, BagError, BagWriter, offered_qos

#: The ABS graph's topics (DESIGN.md) and their types.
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
KNOWN_TYPES = {
    '/clock': 'rosgraph_msgs/msg/Clock',
    '/plant/state': 'ebike_abs_msgs/msg/PlantState',
    '/wheel/speed': 'ebike_abs_msgs/msg/WheelSpeed',
    '/abs/valve_command': 'ebike_abs_msgs/msg/ValveCommand',
    '/abs/valve_state': 'ebike_abs_msgs/msg/ValveState',
    '/abs/status': 'ebike_abs_msgs/msg/AbsStatus',
    '/brake/lever_pressure': 'std_msgs/msg/Float64',
    '/diagnostics': 'diagnostic_msgs/msg/DiagnosticArray',
}
#: (reliable, transient_local) per topic, DESIGN.md; /clock best effort so that it matches a
#: clock publisher of either reliability.
KNOWN_QOS = {
    '/clock': (False, False),
    '/plant/state': (False, False),
    '/wheel/speed': (False, False),
    '/abs/valve_command': (True, False),
    '/abs/valve_state': (True, False),
    '/abs/status': (True, False),
    '/brake/lever_pressure': (True, True),
    '/diagnostics': (True, False),
}
GRAPH_POLL_PERIOD_S = 0.25  # wall-clock period of the graph check (steady clock: sim-time proof)
STATUS_PERIOD_S = 1.0  # wall-clock period of the /diagnostics status
STOP_CHECK_PERIOD_S = 0.1  # longest wait of one spin before a stop request is seen
LATCHED_DEPTH = 1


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
        Subscription queue depth of volatile topics (deep, so executor stalls drop nothing).

    Raises
    ------
    BagError
        If the bag cannot be created (bad storage, existing path).
    """

    def __init__(self, **kwargs: object) -> None:
        super().__init__('recorder', **kwargs)
        output_path = self.declare_parameter(
            'output_path',
            '',
            ParameterDescriptor(
                description='Bag directory to create (must not exist yet); empty: '
                'runs/<UTC timestamp>/bag relative to the working directory',
                read_only=True,
            ),
        ).value
        storage = self.declare_parameter(
            'storage',
            'mcap',
            ParameterDescriptor(
                description=f'rosbag2 storage plugin: {" | ".join(STORAGES)}', read_only=True
            ),
        ).value
        topics = self.declare_parameter(
            'topics',
            list(DEFAULT_TOPICS),
            ParameterDescriptor(description='Topics to record', read_only=True),
        ).value
        self._history_depth = self.declare_parameter(
            'history_depth',
            1000,
            ParameterDescriptor(
                description='Subscription queue depth of volatile topics', read_only=True
            ),
        ).value
        if self._history_depth < 1:
            raise BagError(f'history_depth={self._history_depth} must be >= 1')
        path = Path(output_path or default_output_path())
        self._writer = BagWriter(path, storage=storage)
        self._wanted = [self.resolve_topic_name(t) for t in topics]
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
        for topic in self._wanted:
            design_name = self._design_name(topic)
            if design_name in KNOWN_TYPES:
                self._subscribe(topic, KNOWN_TYPES[design_name], KNOWN_QOS[design_name])
        self.get_logger().info(f'recording {len(self._wanted)} topics to {path} ({storage})')
        self._poll_graph()
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._graph_timer = self.create_timer(GRAPH_POLL_PERIOD_S, self._poll_graph, clock=steady)
        self._status_timer = self.create_timer(STATUS_PERIOD_S, self.publish_status, clock=steady)

    @property
    def bag_path(self) -> Path:
        """Directory of the bag being written."""
        return self._writer.path

    @property
    def ready(self) -> bool:
        """Whether every requested topic is subscribed."""
        return self._ready

    def matched_publisher_counts(self) -> dict[str, int]:
        """Publishers matched per subscribed topic (0 for topics not subscribed yet)."""
        return {
            topic: sub.get_publisher_count() if (sub := self._recorded.get(topic)) else 0
            for topic in self._wanted
        }

    def message_counts(self) -> dict[str, int]:
        """Messages written so far per topic."""
        return self._writer.message_counts

    def publish_status(self) -> None:
        """Publish the recorder's DiagnosticStatus: bag path, per topic publishers and messages."""
        counts = self._writer.message_counts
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

    def _subscribe(self, topic: str, msgtype: str, qos: tuple[bool, bool]) -> None:
        """Create a raw subscription and the bag connection of one topic."""
        message_class = _message_class(msgtype)
        if message_class is None or msgtype not in self._writer.typestore.fielddefs:
            if topic not in self._unrecordable:
                self._unrecordable.add(topic)
                self.get_logger().error(f'cannot record {topic}: type {msgtype} is not known')
            return
        reliable, transient_local = qos
        depth = LATCHED_DEPTH if transient_local else self._history_depth
        self._writer.add_topic(
            topic,
            msgtype,
            qos=offered_qos(reliable=reliable, transient_local=transient_local, depth=depth),
        )
        profile = QoSProfile(
            history=HistoryPolicy.KEEP_LAST,
            depth=depth,
            reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
            durability=(
                DurabilityPolicy.TRANSIENT_LOCAL if transient_local else DurabilityPolicy.VOLATILE
            ),
        )
        self._recorded[topic] = self.create_subscription(
            message_class,
            topic,
            lambda data, topic=topic: self._record(topic, data),
            profile,
            raw=True,
        )

    def _record(self, topic: str, data: bytes) -> None:
        """Write one message, stamped with the node's ROS time (simulated under use_sim_time)."""
        if self._writer.is_open:
            self._writer.write_raw(topic, data, self.get_clock().now().nanoseconds)

    def _poll_graph(self) -> None:
        """Subscribe topics whose type the graph now shows; report readiness and matches."""
        pending = [t for t in self._wanted if t not in self._recorded]
        if pending:
            graph = dict(self.get_topic_names_and_types())
            for topic in pending:
                if topic in self._unrecordable or not graph.get(topic):
                    continue
                if self.count_publishers(topic) == 0:
                    continue  # only subscribers so far: wait for a publisher to take its QoS
                msgtype = graph[topic][0]
                qos = KNOWN_QOS.get(self._design_name(topic)) or self._publisher_qos(topic)
                self._subscribe(topic, msgtype, qos)
        if not self._ready and all(t in self._recorded for t in self._wanted):
            self._ready = True
            self._ready_publisher.publish(Bool(data=True))
            self.get_logger().info('recorder ready')
            self.publish_status()
        matched = self.matched_publisher_counts()
        for topic, count in matched.items():
            if count != self._matched.get(topic, 0):
                self.get_logger().info(f'{topic}: {count} publisher(s) matched')
        self._matched = matched

    def _design_name(self, topic: str) -> str:
        """Name of a resolved topic without the node's namespace (/ep/clock -> /clock)."""
        namespace = self.get_namespace()
        if namespace != '/' and topic.startswith(namespace + '/'):
            return topic[len(namespace) :]
        return topic

    def _publisher_qos(self, topic: str) -> tuple[bool, bool]:
        """(reliable, transient_local) compatible with every publisher of ``topic``."""
        infos = self.get_publishers_info_by_topic(topic)
        reliable = all(i.qos_profile.reliability == ReliabilityPolicy.RELIABLE for i in infos)
        latched = all(i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for i in infos)
        return reliable, latched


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
        """Handle SIGINT (Ctrl-C) and SIGTERM (process managers, timeouts)."""
        signal.signal(signal.SIGINT, self)
        signal.signal(signal.SIGTERM, self)


def main(args: list[str] | None = None) -> int:
    """Run the recorder until SIGINT/SIGTERM, then close the bag (ros2/demos Jazzy pattern)."""
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    stop = StopRequest()
    stop.install()
    recorder = None
    exit_code = 0
    try:
        recorder = Recorder()
        executor = SingleThreadedExecutor()
        executor.add_node(recorder)
        while stop.signal_name is None:
            executor.spin_once(timeout_sec=STOP_CHECK_PERIOD_S)
        rclpy.logging.get_logger('recorder').info(f'{stop.signal_name}: closing the bag')
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except BagError as err:
        print(f'recorder: {err}', file=sys.stderr)
        exit_code = 2
    finally:
        if recorder is not None:
            recorder.close()
            recorder.destroy_node()
        rclpy.try_shutdown()
    return exit_code


if __name__ == '__main__':
    sys.exit(main())
