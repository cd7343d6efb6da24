"""The wheel-speed streams and valve commands of a rosbag2, as the controller received them.

A bike's sensor drivers (or this project's ``wheel_speed_sensor`` nodes, or ``import_csv``)
record ``ebike_abs_msgs/WheelSpeed`` messages; :func:`read_ride` reads the front stream (and the
rear one, when there is one) of any rosbag2, MCAP or sqlite3, into arrays of
:data:`~ebike_abs_controller.wheel_sample.WHEEL_SAMPLE_DTYPE` records filled by
:func:`~ebike_abs_controller.wheel_sample.sample_from_message`, the very function the ``cbm``
node converts each message with, plus the ``ebike_abs_msgs/ValveCommand`` stream the controller
actually sent, when the bag holds it, and the bag's ``custom_data``.

Topics are found by name or by type: canonical names (``/wheel/speed``, ``/rear_wheel/speed``,
``/abs/valve_command``), the namespaced names of older episode bags
(``/<episode>/wheel/speed``) and, when a bag holds a single WheelSpeed topic, whatever it is
called. Other names are chosen explicitly (``front_topic``, ``rear_topic``). Every failure is a
:class:`~ebike_abs_tuner.bag_io.BagError` naming the bag.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader

from ebike_abs_controller.commands import COMMAND_APPLY
from ebike_abs_controller.wheel_sample import WHEEL_SAMPLE_DTYPE, sample_from_message
from ebike_abs_tuner.bag_io import (
    VALVE_COMMAND_TYPE,
    BagError,
    RunTrace,
    held_commands,
    make_typestore,
    read_custom_data,
)

WHEEL_SPEED_TYPE = 'ebike_abs_msgs/msg/WheelSpeed'
FRONT_TOPIC = '/wheel/speed'
REAR_TOPIC = '/rear_wheel/speed'
COMMAND_TOPIC = '/abs/valve_command'
NO_COMMANDS_SOURCE = 'none recorded'  # RunTrace.valve_command_source of a log without them


@dataclass(frozen=True)
class WheelStream:
    """One wheel's WheelSpeed messages in bag order.

    Attributes
    ----------
    topic : str
        Topic name in the bag.
    stamp_s : np.ndarray
        Shape (M,): ``header.stamp`` (the sample instant, sensor clock), s.
    step : np.ndarray
        Shape (M,), int64: the messages' ``step`` counters.
    samples : np.ndarray
        Shape (M,) of WHEEL_SAMPLE_DTYPE: the messages as the controller takes them.
    """

    topic: str
    stamp_s: np.ndarray
    step: np.ndarray
    samples: np.ndarray

    def __len__(self) -> int:
        """Return the number of messages M."""
        return int(self.step.size)


@dataclass(frozen=True)
class CommandStream:
    """The ValveCommand messages of a bag, in bag order.

    Attributes
    ----------
    topic : str
        Topic name in the bag.
    step : np.ndarray
        Shape (K,), int64: step of the sample each command answers.
    command : np.ndarray
        Shape (K,), int64: APPLY, HOLD or RELEASE.
    """

    topic: str
    step: np.ndarray
    command: np.ndarray

    def by_step(self) -> dict[int, int]:
        """Command per step (the last one recorded for a step: retransmits repeat it)."""
        return dict(zip(self.step.tolist(), self.command.tolist(), strict=True))


@dataclass(frozen=True)
class RecordedRide:
    """What :func:`read_ride` found in a bag.

    Attributes
    ----------
    bag_path : Path
        The bag.
    front : WheelStream
        The front (braked) wheel.
    rear : WheelStream or None
        The rear wheel, if the bag has its stream.
    commands : CommandStream or None
        The valve commands sent, if recorded.
    custom_data : dict of str
        The bag metadata's ``custom_data`` (episode bags: namespace, scenario, controller
        parameters).
    """

    bag_path: Path
    front: WheelStream
    rear: WheelStream | None
    commands: CommandStream | None
    custom_data: dict[str, str]


def _choose(
    bag: Path, topics: list[str], given: str | None, canonical: str, what: str, option: str
) -> str | None:
    """The topic of ``what``: ``given``, else the canonical or namespaced-canonical name."""
    if given is not None:
        name = given if given.startswith('/') else '/' + given
        if name not in topics:
            raise BagError(
                f'{bag}: {option} {given}: no such {what} topic '
                f'(topics of that type: {", ".join(topics) or "none"})'
            )
        return name
    if canonical in topics:
        return canonical
    namespaced = [t for t in topics if re.fullmatch(f'(/[^/]+)+{re.escape(canonical)}', t)]
    if len(namespaced) == 1:
        return namespaced[0]
    if len(namespaced) > 1:
        raise BagError(
            f'{bag}: several {what} topics ({", ".join(namespaced)}): choose one with {option}'
        )
    return None


def select_topics(
    bag: Path,
    wheel_topics: list[str],
    command_topics: list[str],
    front_topic: str | None = None,
    rear_topic: str | None = None,
) -> tuple[str, str | None, str | None]:
    """Front, rear and command topics among a bag's WheelSpeed and ValveCommand topics.

    The front stream is ``front_topic``, else ``/wheel/speed`` or ``/<ns>/wheel/speed``, else the
    only WheelSpeed topic that is not the rear one; the rear stream ``rear_topic``, else
    ``/rear_wheel/speed`` or ``/<ns>/rear_wheel/speed``, else none.

    Raises
    ------
    BagError
        A given topic is not a WheelSpeed topic of the bag, or the choice is ambiguous.
    """
    rear = _choose(bag, wheel_topics, rear_topic, REAR_TOPIC, 'WheelSpeed', '--rear-topic')
    front = _choose(bag, wheel_topics, front_topic, FRONT_TOPIC, 'WheelSpeed', '--front-topic')
    if front is None:
        others = [t for t in wheel_topics if t != rear]
        if len(others) != 1:
            raise BagError(
                f'{bag}: {"no" if not others else "several"} {WHEEL_SPEED_TYPE} topic(s) '
                f'({", ".join(wheel_topics) or "none"}): choose the front one with --front-topic'
            )
        front = others[0]
    if front == rear:
        raise BagError(f'{bag}: front and rear wheel are the same topic {front}')
    if len(command_topics) == 1:
        command = command_topics[0]
    else:
        command = _choose(bag, command_topics, None, COMMAND_TOPIC, 'ValveCommand', '')
    return front, rear, command


def read_ride(
    path: str | Path, *, front_topic: str | None = None, rear_topic: str | None = None
) -> RecordedRide:
    """Read the wheel-speed streams and the valve commands of a rosbag2 (module docstring).

    Parameters
    ----------
    path : str or Path
        Bag directory (or a storage file in it).
    front_topic, rear_topic : str, optional
        Topic names of the front and rear WheelSpeed streams; default: found as described in
        :func:`select_topics`.

    Raises
    ------
    BagError
        The bag is missing or unreadable, or the streams cannot be found.
    """
    bag = Path(path)
    if not bag.exists():
        raise BagError(f'{bag}: no such bag (path does not exist)')
    if bag.is_file():
        bag = bag.parent
    custom_data = read_custom_data(bag)
    try:
        with AnyReader([bag], default_typestore=make_typestore()) as reader:
            by_type: dict[str, list[str]] = {WHEEL_SPEED_TYPE: [], VALVE_COMMAND_TYPE: []}
            for connection in reader.connections:
                names = by_type.get(connection.msgtype)
                if names is not None and connection.topic not in names:
                    names.append(connection.topic)
            front, rear, command = select_topics(
                bag, by_type[WHEEL_SPEED_TYPE], by_type[VALVE_COMMAND_TYPE], front_topic, rear_topic
            )
            wanted = {front, rear, command} - {None}
            messages: dict[str, list[tuple[int, object]]] = {topic: [] for topic in wanted}
            connections = [c for c in reader.connections if c.topic in wanted]
            for connection, timestamp, data in reader.messages(connections=connections):
                message = reader.deserialize(data, connection.msgtype)
                messages[connection.topic].append((timestamp, message))
    except BagError:
        raise
    except Exception as err:  # any damage means the same: unreadable (see bag_io.read_bag)
        raise BagError(f'{bag}: corrupt or unreadable bag: {type(err).__name__}: {err}') from None
    front_stream = _wheel_stream(front, messages[front])
    if not len(front_stream):
        raise BagError(f'{bag}: {front} holds no messages')
    return RecordedRide(
        bag_path=bag,
        front=front_stream,
        rear=_wheel_stream(rear, messages[rear]) if rear is not None else None,
        commands=_command_stream(command, messages[command]) if command is not None else None,
        custom_data=custom_data,
    )


def _wheel_stream(topic: str, messages: list[tuple[int, object]]) -> WheelStream:
    """Arrays of WheelSpeed messages; each converted by the node's ``sample_from_message``."""
    samples = np.zeros(len(messages), dtype=WHEEL_SAMPLE_DTYPE)
    one = np.zeros(1, dtype=WHEEL_SAMPLE_DTYPE)
    for index, (_, message) in enumerate(messages):
        sample_from_message(message, one)
        samples[index] = one[0]
    return WheelStream(
        topic=topic,
        stamp_s=np.array(
            [m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec for _, m in messages], dtype=float
        ),
        step=np.array([m.step for _, m in messages], dtype=np.int64),
        samples=samples,
    )


def _command_stream(topic: str, messages: list[tuple[int, object]]) -> CommandStream:
    """Arrays of ValveCommand messages."""
    return CommandStream(
        topic=topic,
        step=np.array([m.step for _, m in messages], dtype=np.int64),
        command=np.array([m.command for _, m in messages], dtype=np.int64),
    )


def paired_rear_indices(
    front: WheelStream, rear: WheelStream, timeout_s: float = math.inf
) -> np.ndarray:
    """Index of the rear sample the ``cbm`` node pairs with each front sample (-1: none).

    As the node does: the rear sample with the largest step at most the front's (in lock-step
    the rear sample of the same step, published first), else the newest one stamped no later
    than the front sample; none when that sample is more than ``timeout_s`` older than the
    front one (the node's ``rear_timeout_s``: the rear stream is absent then).
    """
    by_step = np.lexsort((np.arange(len(rear)), rear.step))  # step order, bag order within
    position = np.searchsorted(rear.step[by_step], front.step, side='right') - 1
    chosen = np.where(position >= 0, by_step[np.maximum(position, 0)], -1)
    by_stamp = np.argsort(rear.stamp_s, kind='stable')
    newest = np.searchsorted(rear.stamp_s[by_stamp], front.stamp_s, side='right') - 1
    newest = np.where(newest >= 0, by_stamp[np.maximum(newest, 0)], -1)
    chosen = np.where(chosen >= 0, chosen, newest)
    stale = front.stamp_s - rear.stamp_s[np.maximum(chosen, 0)] > timeout_s + 1e-9
    return np.where((chosen >= 0) & ~stale, chosen, -1)


def _valid_speed(stamp_s: np.ndarray, samples: np.ndarray, what: str, bag: Path) -> np.ndarray:
    """The measured speed with invalid samples filled in linearly from the valid ones."""
    valid = samples['valid'] & np.isfinite(samples['speed_radps'])
    if np.count_nonzero(valid) < 2:
        raise BagError(f'{bag}: {what} has {np.count_nonzero(valid)} valid sample(s), need 2')
    return np.interp(stamp_s, stamp_s[valid], samples['speed_radps'][valid])


def wheel_speed_trace(ride: RecordedRide, *, wheel_radius_m: float, label: str) -> RunTrace:
    """A :class:`~ebike_abs_tuner.bag_io.RunTrace` from the wheel-speed streams alone.

    For rides recorded without the plant (a bike's log, ``import_csv``): the bike speed is the
    rear wheel's circumferential speed omega_r R (the unbraked wheel), or, without a rear stream,
    the front wheel's (then the slip is unknown); position by trapezoidal integration; slip
    (omega_f R - v) / max(v, 0.1 m/s) (eq. 2.9) with a rear stream. Signals a wheel-speed log does
    not hold (pressures, forces; the slip without a rear wheel) are NaN. Samples repeated or
    stamped no later than the one before are dropped; invalid ones are filled in linearly.
    """
    front = ride.front
    keep = np.concatenate(([True], np.diff(np.maximum.accumulate(front.stamp_s)) > 0.0))
    stamp_s = front.stamp_s[keep]
    if stamp_s.size < 2:
        raise BagError(f'{ride.bag_path}: {front.topic} holds {stamp_s.size} sample(s), need 2')
    front_radps = _valid_speed(stamp_s, front.samples[keep], front.topic, ride.bag_path)
    nan = np.full(stamp_s.size, np.nan)
    slip = nan
    if ride.rear is not None:
        rear_radps = _valid_speed(
            ride.rear.stamp_s, ride.rear.samples, ride.rear.topic, ride.bag_path
        )
        speed_mps = np.interp(stamp_s, ride.rear.stamp_s, rear_radps) * wheel_radius_m
        slip = (front_radps * wheel_radius_m - speed_mps) / np.maximum(speed_mps, 0.1)
    else:
        speed_mps = front_radps * wheel_radius_m
    t_s = stamp_s - stamp_s[0]
    position_m = np.concatenate(
        ([0.0], np.cumsum(0.5 * (speed_mps[1:] + speed_mps[:-1]) * np.diff(t_s)))
    )
    steps = front.step[keep]
    if ride.commands is not None:
        valve_command = held_commands(ride.commands.step, ride.commands.command, steps)
        source = ride.commands.topic
    else:
        valve_command = np.full(stamp_s.size, COMMAND_APPLY)
        source = NO_COMMANDS_SOURCE
    return RunTrace(
        label=label,
        bag_path=ride.bag_path,
        t_s=t_s,
        step=steps,
        position_m=position_m,
        speed_mps=speed_mps,
        wheel_speed_radps=front_radps,
        relaxed_slip=slip,
        kinematic_slip=slip,
        caliper_pressure_bar=nan,
        lever_pressure_bar=nan,
        fx_n=nan,
        fz_n=nan,
        valve_command=valve_command.astype(np.int64),
        valve_command_source=source,
    )
