"""Shared helpers of the plant-side nodes: ranged parameter declaration, spinning, start-up errors.

Parameters are declared with a :class:`rcl_interfaces.msg.ParameterDescriptor` carrying a
``FloatingPointRange`` / ``IntegerRange`` (so ``ros2 param describe`` shows the range and rclpy
refuses values outside it) or, for strings, the allowed choices in its description. Ranges and
defaults come from the cores' dataclasses and YAML loaders (:func:`dataclass_specs`), so
``config/`` stays the single source of truth. Every refusal is a :class:`ParameterError` that
names the parameter, the value and the allowed range; ``main()`` of each node logs it and exits
with :data:`EXIT_BAD_PARAMETER` instead of printing a traceback.
"""

from __future__ import annotations

import dataclasses
import difflib
import enum
import math
import os
import re
import signal
import sys
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import rclpy
from builtin_interfaces.msg import Time
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    ParameterType,
    SetParametersResult,
)
from rclpy.context import Context
from rclpy.exceptions import (
    InvalidHandle,
    InvalidParameterTypeException,
    InvalidParameterValueException,
    ParameterException,
)
from rclpy.executors import Executor, ExternalShutdownException, SingleThreadedExecutor
from rclpy.experimental import EventsExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
    qos_profile_sensor_data,
)

from ebike_abs_controller.config import ConfigError, load_yaml

RCLError = _rclpy.RCLError

ParameterValue = bool | int | float | str

EXIT_BAD_PARAMETER = 2
EXIT_INTERRUPTED = 130  # 128 + SIGINT, as a shell reports a Ctrl-C
CHECK_CONFIG_FLAG = '--check-config'  # run_node: build the node, report, exit
CONFIGURATION_VALID = 'configuration valid'
EXECUTOR_ENV = 'EBIKE_ABS_EXECUTOR'
EXECUTORS = ('events', 'single_threaded')
# EventsExecutor.spin_once() without a timeout blocks in C++ holding the GIL (rclpy 7.1.6, which is
# what rclpy.spin() calls), so the nodes spin with this finite timeout instead.
SPIN_TIMEOUT_S = 0.1
# how long spin() waits for a shutdown to show after an executor error (see _shutting_down)
SHUTDOWN_GRACE_S = 0.5
INT64_MAX = 2**63 - 1
SEED_MAX = 2**31 - 1
NS_PER_S = 1_000_000_000


class ParameterError(ConfigError):
    """A node parameter is missing, of the wrong type or out of range."""


@dataclass(frozen=True)
class ParameterSpec:
    """One declared node parameter.

    Attributes
    ----------
    name : str
        Parameter name.
    default : bool, int, float or str
        Default value; its Python type fixes the parameter type.
    description : str
        What the parameter means, with its unit.
    minimum, maximum : float or int, optional
        Inclusive range of a numeric parameter (a ``FloatingPointRange`` / ``IntegerRange``).
    choices : tuple of str
        Allowed values of a string parameter (empty: any string).
    """

    name: str
    default: ParameterValue
    description: str
    minimum: float | None = None
    maximum: float | None = None
    choices: tuple[str, ...] = ()

    def descriptor(self) -> ParameterDescriptor:
        """The ``ParameterDescriptor`` (type, description, range) of this parameter."""
        descriptor = ParameterDescriptor(name=self.name, description=self.description)
        if isinstance(self.default, bool):
            descriptor.type = ParameterType.PARAMETER_BOOL
        elif isinstance(self.default, int):
            descriptor.type = ParameterType.PARAMETER_INTEGER
            descriptor.integer_range = [
                IntegerRange(
                    from_value=int(self.minimum if self.minimum is not None else -INT64_MAX),
                    to_value=int(self.maximum if self.maximum is not None else INT64_MAX),
                    step=0,
                )
            ]
        elif isinstance(self.default, float):
            descriptor.type = ParameterType.PARAMETER_DOUBLE
            descriptor.floating_point_range = [
                FloatingPointRange(
                    from_value=float(self.minimum if self.minimum is not None else -math.inf),
                    to_value=float(self.maximum if self.maximum is not None else math.inf),
                    step=0.0,
                )
            ]
        else:
            descriptor.type = ParameterType.PARAMETER_STRING
            if self.choices:
                descriptor.description += f' (one of: {", ".join(self.choices)})'
        return descriptor

    def check(self, value: ParameterValue) -> None:
        """Raise :class:`ParameterError` if ``value`` is not one of the string choices."""
        if self.choices and value not in self.choices:
            raise ParameterError(
                f'parameter {self.name} = {value!r} is not one of {list(self.choices)}'
            )


def dataclass_specs(
    cls: type,
    defaults: Any,
    descriptions: Mapping[str, str],
    *,
    maxima: Mapping[str, float] | None = None,
    choices: Mapping[str, tuple[str, ...]] | None = None,
) -> list[ParameterSpec]:
    """Parameter specs of the fields of config dataclass ``cls``.

    Parameters
    ----------
    cls : type
        A dataclass of the cores whose numeric fields are declared with
        :func:`ebike_abs_controller.config.bounded`; their ranges become the descriptor ranges (a
        strict minimum is checked again when the dataclass is built from the values).
    defaults : instance of ``cls``
        Default values, normally loaded from ``config/``.
    descriptions : mapping
        Description of each field to declare; only these fields are declared, in this order.
    maxima : mapping, optional
        Upper limits for fields the dataclass leaves unbounded above.
    choices : mapping, optional
        Allowed values of string fields.
    """
    fields = {field.name: field for field in dataclasses.fields(cls)}
    specs = []
    for name, description in descriptions.items():
        metadata = fields[name].metadata
        maximum = metadata.get('maximum')
        if maximum is None and maxima is not None:
            maximum = maxima.get(name)
        specs.append(
            ParameterSpec(
                name=name,
                default=getattr(defaults, name),
                description=description,
                minimum=metadata.get('minimum'),
                maximum=maximum,
                choices=(choices or {}).get(name, ()),
            )
        )
    return specs


def declare_parameters(node: Node, specs: Iterable[ParameterSpec]) -> dict[str, ParameterValue]:
    """Declare ``specs`` on ``node`` and return their values (overrides applied).

    Raises
    ------
    ParameterError
        An override has the wrong type, is out of range or is not an allowed choice.
    """
    values: dict[str, ParameterValue] = {}
    for spec in specs:
        try:
            parameter = node.declare_parameter(spec.name, spec.default, spec.descriptor())
        except InvalidParameterTypeException as error:
            hint = ' (write it with a decimal point, e.g. 25.0)' if _is_float(spec) else ''
            raise ParameterError(f'parameter {spec.name}: {_reason(error, spec)}{hint}') from None
        except InvalidParameterValueException as error:
            value = re.search(r'value: (\S+)$', _reason(error, spec))
            raise ParameterError(
                f'parameter {spec.name} = {value.group(1) if value else "?"} is out of its '
                f'range [{spec.minimum}, {spec.maximum}] ({spec.description})'
            ) from None
        spec.check(parameter.value)
        values[spec.name] = parameter.value
    return values


def changed_values(
    parameters: Iterable[Parameter], specs: Mapping[str, ParameterSpec]
) -> dict[str, ParameterValue]:
    """Values of a set-parameters request restricted to ``specs``, with string choices checked."""
    values = {}
    for parameter in parameters:
        spec = specs.get(parameter.name)
        if spec is not None:
            spec.check(parameter.value)
            values[parameter.name] = parameter.value
    return values


def accept() -> SetParametersResult:
    """A successful set-parameters result."""
    return SetParametersResult(successful=True)


def refuse(reason: str) -> SetParametersResult:
    """A refused set-parameters result with its ``reason``."""
    return SetParametersResult(successful=False, reason=reason)


def make_executor(context: Context | None = None) -> Executor:
    """The executor the nodes spin in: ``$EBIKE_ABS_EXECUTOR`` (``events`` by default).

    ``events`` is :class:`rclpy.experimental.EventsExecutor`, 2.2x faster per lock-step period
    of the plant graph than ``single_threaded`` (:class:`rclpy.executors.SingleThreadedExecutor`,
    bench/bench_plant.py); timers on the steady clock and on ``/clock`` (use_sim_time) fire on
    time in it (test_plant_nodes.py).
    """
    kind = os.environ.get(EXECUTOR_ENV, 'events')
    if kind == 'events':
        return EventsExecutor(context=context)
    if kind == 'single_threaded':
        return SingleThreadedExecutor(context=context)
    raise ConfigError(f'{EXECUTOR_ENV}={kind!r} is not one of {list(EXECUTORS)}')


def request_stop(node: Node, exit_code: int) -> None:
    """Ask the loop spinning ``node`` to return after this callback, with ``exit_code``.

    A node that ends itself (an episode done, a lock-step or start timeout) calls this from its
    callback instead of shutting its context down there: shutting the context down while the
    EventsExecutor is dispatching that very callback crashed the plant process now and then
    (exit code -11 after a lock-step timeout, seen under load). The context is then shut down by
    ``run_node`` after the executor has returned.
    """
    node.exit_code = exit_code
    node.stop_requested = True


def stop_requested(node: Node) -> bool:
    """Whether ``node`` asked to stop (:func:`request_stop`)."""
    return bool(getattr(node, 'stop_requested', False))


def spin(node: Node, executor: Executor) -> None:
    """Run ``node``'s callbacks in ``executor`` until its context shuts down or it asks to stop.

    Same as :func:`rclpy.spin` except for the finite wait per turn (see ``SPIN_TIMEOUT_S``) and
    the node's own stop request (:func:`request_stop`).
    """
    executor.add_node(node)
    try:
        while executor.context.ok() and not stop_requested(node):
            try:
                executor.spin_once(timeout_sec=SPIN_TIMEOUT_S)
            except RuntimeError:
                if _shutting_down(executor.context):
                    return  # the executor tripped over the shutdown of a signal: a normal stop
                raise
    finally:
        executor.remove_node(node)


def _shutting_down(context: Context) -> bool:
    """Whether ``context`` is shut down, or is within ``SHUTDOWN_GRACE_S`` of it.

    rclpy's signal handler shuts the contexts down from its own thread; a callback the
    EventsExecutor was dispatching meanwhile can fail with a RuntimeError (seen under load on
    SIGINT: "Unable to convert call argument '0' to Python object") before ``context.ok()`` turns
    False. Such an error is part of the stop; any other is re-raised.
    """
    limit_s = time.monotonic() + SHUTDOWN_GRACE_S
    while context.ok():
        if time.monotonic() > limit_s:
            return False
        time.sleep(0.01)
    return True


def report_startup_error(
    node_name: str, error: Exception | str, *, initialised: bool = True
) -> int:
    """Log why a node could not start (one line, no traceback), shut rclpy down, return 2.

    ``initialised``: whether rclpy.init succeeded (else the line goes straight to stderr, as
    rcl's logging is not set up).
    """
    if initialised:
        rclpy.logging.get_logger(node_name).error(f'cannot start: {error}')
        rclpy.try_shutdown()
    else:
        print(f'[ERROR] [{node_name}]: cannot start: {error}', file=sys.stderr)
    return EXIT_BAD_PARAMETER


class StepKind(enum.Enum):
    """How a sample of the lock-step stream relates to the last one a node processed."""

    NEW = 'new'  # the next step: process it
    RESET = 'reset'  # the first sample, or step 0 again (a new episode): reset, then process
    REPEAT = 'repeat'  # the step just processed (a retransmit): answer again, touch nothing
    STALE = 'stale'  # an older step (late or reordered): drop it


def classify_step(step: int, last_step: int | None) -> StepKind:
    """Classify ``step`` against ``last_step`` (None before the first sample), see StepKind."""
    if last_step is not None and step == last_step:
        return StepKind.REPEAT
    if last_step is None or step == 0:
        return StepKind.RESET
    if step < last_step:
        return StepKind.STALE
    return StepKind.NEW


class LockstepAnswers:
    """One answer per step of a lock-step stream, as the sensor and actuator nodes give.

    :meth:`admit` sorts an incoming step (:func:`classify_step`): a retransmission of the step
    just answered is answered again with the same message and touches nothing; an older step is
    dropped; the first sample or step 0 again (a new episode) calls ``on_reset`` first.
    :meth:`answer` publishes the answer of a step and remembers it.
    """

    def __init__(self, publisher: Any, on_reset: Callable[[], None]) -> None:
        self._publisher = publisher
        self._on_reset = on_reset
        self.last_step: int | None = None
        self.last_message: Any = None
        self.repeat_count = 0
        self.reset_count = 0
        self.stale_count = 0

    def admit(self, step: int) -> bool:
        """Whether ``step`` is to be processed (and answered with :meth:`answer`)."""
        kind = classify_step(step, self.last_step)
        if kind == StepKind.REPEAT:
            self.repeat_count += 1
            self._publisher.publish(self.last_message)
            return False
        if kind == StepKind.STALE:
            self.stale_count += 1
            return False
        if kind == StepKind.RESET:
            self.reset_count += 1
            self._on_reset()
        return True

    def answer(self, step: int, message: Any) -> None:
        """Publish ``message`` as the answer of ``step``."""
        self.last_step = step
        self.last_message = message
        self._publisher.publish(message)


def build_changed(
    node: Node,
    specs: Mapping[str, ParameterSpec],
    build: Callable[[dict[str, ParameterValue]], Any],
    parameters: list[Parameter],
) -> tuple[SetParametersResult, Any]:
    """On-set check of a node whose settings take effect at its next reset.

    Returns the callback's result and, when accepted, the settings ``build`` made of the current
    values with ``parameters`` applied (None when refused, with the reason).
    """
    current = {name: node.get_parameter(name).value for name in specs}
    try:
        built = build({**current, **changed_values(parameters, specs)})
    except ConfigError as error:
        return refuse(str(error)), None
    return accept(), built


def stamp_seconds(stamp: Time) -> float:
    """A ``builtin_interfaces/Time`` in seconds."""
    return stamp.sec + stamp.nanosec * 1e-9


def seconds_stamp(time_s: float) -> Time:
    """Seconds as a ``builtin_interfaces/Time``; times before 0 (never happened) give 0."""
    if not time_s > 0.0:
        return Time()
    nanoseconds = round(time_s * NS_PER_S)
    return Time(sec=nanoseconds // NS_PER_S, nanosec=nanoseconds % NS_PER_S)


def _is_float(spec: ParameterSpec) -> bool:
    return isinstance(spec.default, float)


def _reason(error: ParameterException, spec: ParameterSpec) -> str:
    """The message of an rclpy parameter exception without its generic head and name tail."""
    text = str(error).removesuffix(f': {spec.name}')
    return text.split('Reason: ', 1)[-1]


#: History of a reliable 1 kHz stream: 5 s of samples. A reader that lost some (its process
#: starved, its transport queue full) asks for them again when the writer's next heartbeat comes
#: (Fast DDS: every 3 s by default), so the writer must still hold them by then.
STREAM_DEPTH = 5000


def stream_qos(reliable: bool) -> QoSProfile:
    """QoS of a 1 kHz stream of the simulation (``plant/state``, ``wheel/speed``).

    Parameters
    ----------
    reliable : bool
        True: RELIABLE, keep-last :data:`STREAM_DEPTH`, volatile (lossless for a reader that
        subscribes reliable with as deep a queue and falls behind by less than the depth); False:
        DESIGN.md's sensor-data QoS (best effort, keep-last 5).
    """
    if not reliable:
        return qos_profile_sensor_data
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=STREAM_DEPTH,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.VOLATILE,
    )


def run_node(node_factory: Callable[[], Node], node_name: str, args: list[str] | None) -> int:
    """``main()`` of every node, the ros2/demos (Jazzy) pattern; returns the exit code.

    rclpy.init, build the node, spin until shutdown or Ctrl-C (KeyboardInterrupt,
    ExternalShutdownException), then destroy the node and ``try_shutdown``. The exit code is the
    node's ``exit_code`` attribute if it has one, else 0.

    Bad input never gives a traceback, but one line and exit code 2 (:data:`EXIT_BAD_PARAMETER`):
    a ``--params-file`` that is missing or not YAML, a malformed ``-p`` / ``-r`` rule (rcl's
    ``RCLError`` from ``rclpy.init``), a bad parameter or config file (ConfigError while the node
    is built). A Ctrl-C while the node starts ends it with one line and 130. An ``-p`` override of
    a parameter the node does not declare is warned about with the closest declared name (rclpy
    ignores it silently). SIGHUP (a closed terminal) is handled as Ctrl-C.

    ``--check-config`` before ``--ros-args``: build the node (every parameter and config file
    checked as for a run), log ``configuration valid`` and exit 0 without spinning; a refusal
    exits 2 as above. ``braking_test`` checks its nodes this way before it starts an episode.
    """
    ros_args = list(sys.argv[1:] if args is None else args)
    check_only = CHECK_CONFIG_FLAG in ros_args[: _ros_args_start(ros_args)]
    problem = ros_arguments_problem(ros_args)
    if problem is not None:
        return report_startup_error(node_name, problem, initialised=False)
    try:
        rclpy.init(args=args)
    except RCLError as error:
        return report_startup_error(node_name, rcl_error_text(error), initialised=False)
    except KeyboardInterrupt:
        return report_interrupted(node_name)
    try:
        node = node_factory()
        executor = make_executor()
    except ConfigError as error:
        return report_startup_error(node_name, error)
    except (KeyboardInterrupt, ExternalShutdownException):
        return report_interrupted(node_name)
    except (RCLError, InvalidHandle, RuntimeError):
        if rclpy.ok():
            raise
        return report_interrupted(node_name)  # a Ctrl-C shut the context down while building
    warn_unknown_overrides(node, ros_args)
    if check_only:
        node.get_logger().info(CONFIGURATION_VALID)
        node.destroy_node()
        rclpy.try_shutdown()
        return 0
    previous_hangup = signal.signal(signal.SIGHUP, _interrupt)
    try:
        spin(node, executor)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        signal.signal(signal.SIGHUP, previous_hangup)
        node.destroy_node()
        rclpy.try_shutdown()
    return int(getattr(node, 'exit_code', 0))


def _ros_args_start(arguments: Sequence[str]) -> int:
    """Index of the first ``--ros-args`` (the length when there is none)."""
    return list(arguments).index('--ros-args') if '--ros-args' in arguments else len(arguments)


def _interrupt(signum: int, frame: object) -> None:
    """SIGHUP handler: unwind as a Ctrl-C does."""
    raise KeyboardInterrupt


def report_interrupted(node_name: str) -> int:
    """One line for a Ctrl-C while the node starts; shut rclpy down; return 130."""
    print(f'[{node_name}] interrupted while starting', file=sys.stderr)
    rclpy.try_shutdown()
    return EXIT_INTERRUPTED


def ros_argument_values(ros_args: Sequence[str], flags: tuple[str, ...]) -> list[str]:
    """Values following ``flags`` (e.g. ``-p``, ``--param``) within the ``--ros-args`` sections."""
    values, inside, arguments = [], False, list(ros_args)
    for index, argument in enumerate(arguments):
        if argument == '--ros-args':
            inside = True
        elif argument == '--':
            inside = False
        elif inside and argument in flags and index + 1 < len(arguments):
            values.append(arguments[index + 1])
    return values


def ros_arguments_problem(ros_args: Sequence[str]) -> str | None:
    """What rcl would refuse in ``ros_args``, said plainly, or None.

    A ``--params-file`` that is missing or not YAML, a ``-p`` / ``-r`` rule without ``:=``, or a
    flag without its value (rcl's own errors say "Expected lexeme type (22) not found").
    """
    arguments = list(ros_args)
    rules = {'-p': 'name:=value', '--param': 'name:=value', '-r': 'from:=to', '--remap': 'from:=to'}
    inside = False
    for index, argument in enumerate(arguments):
        if argument == '--ros-args':
            inside = True
            continue
        if argument == '--' or not inside:
            inside = inside and argument != '--'
            continue
        if argument in (*rules, '--params-file') and index + 1 >= len(arguments):
            return f'{argument} needs a value after it'
        value = arguments[index + 1] if index + 1 < len(arguments) else ''
        if argument in rules and ':=' not in value:
            return f'{argument} {value}: expected {rules[argument]}'
        if argument == '--params-file':
            try:
                load_yaml(value)
            except ConfigError as error:
                return f'--params-file: {error}'.replace('config file ', 'parameters file ')
    return None


def rcl_error_text(error: RCLError) -> str:
    """Rcl's message without the C source locations (``, at /project/src/rcl/...``)."""
    text = str(error).replace('\n', ' ')
    text = re.sub(r',? at /\S+:\d+', '', text)
    return text.removeprefix('failed to initialize rcl: ').strip()


def warn_unknown_overrides(node: Node, ros_args: Sequence[str]) -> list[str]:
    """Warn about ``-p`` overrides of parameters ``node`` did not declare; returns their names.

    rclpy ignores an override nobody declares, so a mistyped gain would silently run with the
    default: the warning names the closest declared parameter. Rules for another node
    (``other_node:name:=value``) are not this node's business.
    """
    declared = sorted(node._parameters)  # rclpy keeps no public list of the declared names
    unknown = []
    for rule in ros_argument_values(ros_args, ('-p', '--param')):
        name, separator, _ = rule.partition(':=')
        if not separator:
            continue
        target, _, name = name.rpartition(':')
        if target and target not in (node.get_name(), node.get_fully_qualified_name()):
            continue
        if name in declared:
            continue
        unknown.append(name)
        close = difflib.get_close_matches(name, declared, n=1, cutoff=0.6)
        hint = f'; did you mean {close[0]}?' if close else f'; declared: {", ".join(declared)}'
        node.get_logger().warning(f'unknown parameter {name!r} (-p {rule}) is ignored{hint}')
    return unknown
