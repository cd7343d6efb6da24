"""Reusable helpers for launch-free rclpy tests (import them: ``from ros_helpers import ...``).

Everything here uses the real rclpy and the real generated interfaces:

- ``private_context()``: a context manager around a private ``rclpy.Context`` (the ``ros_context``
  fixture of conftest.py wraps it), so tests never touch rclpy's global context.
- ``spin_until(executor, predicate, timeout_s)``: spin an executor until ``predicate()`` is true.
- ``wait_for_match(executor, publisher, subscription)``: wait until DDS matched both ends.
- ``filled_message(msg_type)`` / ``assert_messages_equal(a, b)``: a message whose every field has a
  non-default value, and a field-by-field comparison with readable failures.

Never let a test's correctness depend on wall-clock timing: the timeouts here are generous upper
bounds (these machines stall for 40-200 ms at times), not expectations.
"""

from __future__ import annotations

import contextlib
import importlib
import time
from array import array
from collections.abc import Callable, Iterator

import numpy as np
import rclpy
from rclpy.context import Context
from rclpy.executors import Executor
from rclpy.publisher import Publisher
from rclpy.subscription import Subscription
from rosidl_parser.definition import (
    AbstractNestedType,
    AbstractString,
    Array,
    BasicType,
    BoundedSequence,
    NamespacedType,
)

#: Discovery and matching on loopback take 0-0.7 s; this bound leaves room for VM stalls.
MATCH_TIMEOUT_S = 10.0


@contextlib.contextmanager
def private_context(args: list[str] | None = None) -> Iterator[Context]:
    """Yield a freshly initialised private rclpy context; shut it down afterwards.

    ``args`` are ROS command-line arguments, e.g. ``['--ros-args', '-p', 'use_sim_time:=true']``.
    """
    context = Context()
    rclpy.init(args=args, context=context)
    try:
        yield context
    finally:
        context.try_shutdown()


def spin_until(
    executor: Executor,
    predicate: Callable[[], bool],
    timeout_s: float,
    *,
    step_s: float = 0.02,
) -> bool:
    """Spin ``executor`` one callback at a time until ``predicate()`` is true.

    Returns True as soon as the predicate holds (checked before every ``spin_once``), False when
    ``timeout_s`` seconds of wall time passed without it. Callers assert on the result, e.g.
    ``assert spin_until(executor, lambda: received, 5.0), 'no message within 5 s'``.
    """
    deadline = time.monotonic() + timeout_s
    while not predicate():
        remaining = deadline - time.monotonic()
        if remaining <= 0.0:
            return bool(predicate())
        executor.spin_once(timeout_sec=min(step_s, remaining))
    return True


def wait_for_match(
    executor: Executor,
    publisher: Publisher,
    subscription: Subscription | None = None,
    timeout_s: float = MATCH_TIMEOUT_S,
) -> bool:
    """Spin until ``publisher`` has a matched subscriber (and ``subscription`` a publisher).

    A publisher needs up to ~0.7 s to match: messages published before that are lost.
    """

    def matched() -> bool:
        if publisher.get_subscription_count() < 1:
            return False
        return subscription is None or subscription.get_publisher_count() >= 1

    return spin_until(executor, matched, timeout_s)


def _message_class(namespaced: NamespacedType) -> type:
    module = importlib.import_module('.'.join(namespaced.namespaces))
    return getattr(module, namespaced.name)


def _basic_value(type_name: str, index: int):
    """Return a deterministic value of a ROS basic type that differs from its default."""
    if type_name == 'boolean':
        return True
    if type_name in ('float', 'double'):
        return 0.25 + 1.5 * index  # exact in float32 and float64, never 0.0
    if type_name in ('char', 'octet', 'uint8'):
        return 1 + index % 250
    if type_name == 'int8':
        return -1 - index % 120
    if type_name == 'uint16':
        return 60_000 - index
    if type_name == 'int16':
        return -30_000 + index
    if type_name == 'uint32':
        return 4_000_000_000 - index  # above 2**31: catches a signed mapping
    if type_name == 'int32':
        return -2_000_000_000 + index
    if type_name == 'uint64':
        return 2**63 + 12_345 + index  # above 2**63: catches a signed mapping
    if type_name == 'int64':
        return -(2**62) - index
    raise NotImplementedError(f'no test value for ROS basic type {type_name!r}')


def _field_value(slot_type, name: str, index: int):
    if isinstance(slot_type, BasicType):
        return _basic_value(slot_type.typename, index)
    if isinstance(slot_type, AbstractString):
        return f'{name}-{index}'
    if isinstance(slot_type, NamespacedType):
        msg_class = _message_class(slot_type)
        if tuple(slot_type.namespaces) == ('builtin_interfaces', 'msg'):
            # a valid Time / Duration (nanosec below 1e9) that rclpy can convert
            return msg_class(sec=1_700_000_000 + index, nanosec=123_456_789 + index)
        return filled_message(msg_class, seed=index)
    if isinstance(slot_type, AbstractNestedType):
        size = slot_type.size if isinstance(slot_type, Array) else 3
        if isinstance(slot_type, BoundedSequence):
            size = min(size, slot_type.maximum_size)
        values = [_field_value(slot_type.value_type, name, index + k) for k in range(size)]
        if isinstance(slot_type, Array) and isinstance(slot_type.value_type, BasicType):
            return np.array(values)
        return values
    raise NotImplementedError(f'no test value for field {name!r} of type {slot_type!r}')


def filled_message(msg_type: type, seed: int = 0):
    """Return an instance of ``msg_type`` in which every field differs from its default.

    Works for any generated message (including action Goal/Result/Feedback), nested messages and
    sequences included. Values depend only on the field position and ``seed``.
    """
    message = msg_type()
    names = msg_type.get_fields_and_field_types()  # in SLOT_TYPES order
    for position, (name, slot_type) in enumerate(zip(names, msg_type.SLOT_TYPES, strict=True)):
        setattr(message, name, _field_value(slot_type, name, seed + position))
    return message


def message_fields(message) -> dict:
    """Return ``{field name: value}`` of a generated message, nested messages as dicts."""
    fields = {}
    for name in message.get_fields_and_field_types():
        value = getattr(message, name)
        if hasattr(value, 'get_fields_and_field_types'):
            value = message_fields(value)
        elif isinstance(value, array | np.ndarray | tuple):
            value = list(value)
        elif isinstance(value, list):
            value = [
                message_fields(v) if hasattr(v, 'get_fields_and_field_types') else v for v in value
            ]
        fields[name] = value
    return fields


def assert_messages_equal(expected, actual, path: str = '') -> None:
    """Assert that two messages are of one type and equal field by field (nested too)."""
    assert type(actual) is type(expected), (
        f'{path or "message"}: {type(actual)} != {type(expected)}'
    )
    for name in expected.get_fields_and_field_types():
        want, got = getattr(expected, name), getattr(actual, name)
        where = f'{path}.{name}' if path else name
        if hasattr(want, 'get_fields_and_field_types'):
            assert_messages_equal(want, got, where)
        elif isinstance(want, array | np.ndarray | list | tuple):
            assert len(got) == len(want), f'{where}: length {len(got)} != {len(want)}'
            for k, (w, g) in enumerate(zip(want, got, strict=True)):
                if hasattr(w, 'get_fields_and_field_types'):
                    assert_messages_equal(w, g, f'{where}[{k}]')
                else:
                    assert g == w, f'{where}[{k}]: {g!r} != {w!r}'
        else:
            assert got == want, f'{where}: {got!r} != {want!r}'


def fields_differing_from_default(message) -> set[str]:
    """Return the names of the top-level fields whose value differs from a default instance."""
    default = message_fields(type(message)())
    return {name for name, value in message_fields(message).items() if value != default[name]}
