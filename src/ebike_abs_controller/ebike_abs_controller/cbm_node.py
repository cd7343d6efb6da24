"""ROS 2 node ``cbm``: the Conjugate Boundary Method ABS controller (thesis section 3.1.1).

Topics (names relative to the node's namespace, except ``/diagnostics``):

* subscribes ``wheel/speed`` (ebike_abs_msgs/WheelSpeed, sensor-data QoS);
* publishes ``abs/valve_command`` (ebike_abs_msgs/ValveCommand, reliable, depth 10) for *every*
  sample, with the sample's ``header`` (stamp, frame) and ``step``: the plant's lock-step
  handshake matches commands to samples by them;
* publishes ``abs/status`` (ebike_abs_msgs/AbsStatus) and ``/diagnostics``
  (diagnostic_msgs/DiagnosticArray) at ``status_rate_hz``, and at once when a fault is raised or
  cleared.

Each sample goes through :class:`~ebike_abs_controller.fault_monitor.FaultMonitor` and then
:class:`~ebike_abs_controller.controller.Controller` (the same compiled kernel as the batch runner).
Fail-safe: a NaN, infinite or negative speed, a non-finite or out-of-order stamp, or no valid
sample for ``sensor_timeout_s`` (checked by a timer on the node's clock, so with
``use_sim_time`` the timeout is in simulated time) raises a fault: the node commands APPLY (plain
rider braking), reports the fault with its reason on ``abs/status`` (phase FAULT) and
``/diagnostics`` (level ERROR), counts rejected samples and restarts the controller; the fault
clears after ``fault_recovery_samples`` valid samples.

Timeout command: on a timeout the node also publishes one APPLY command at once, stamped now. It
answers *no* sample: it carries ``step`` = last answered step + 1, the step the node is waiting
for, so a lock-step consumer (the ``valve_actuator``: same step = retransmission, older = stale,
newer = act) applies it instead of ignoring it as a retransmission. Should that sample arrive
later, it is used (estimate, fault recovery) but answered with APPLY again, the command already
given for its step: every consumer sees one command per step.

Lock-step stream (as the plant nodes): a sample with the step just answered is answered again
with the same command, touching nothing; a step going back to 0 (a new episode) resets the
controller and the fault monitor (the rejected-sample count is kept).

Parameters: the fields of :class:`~ebike_abs_controller.controller.ControllerSettings` (ranges
from there, the gains from the ``surface`` entry of the gain table unless ``k1_mps2``,
``k3_mps2`` or ``release_delay_s`` are set), ``sensor_timeout_s``, ``fault_recovery_samples`` and
(read-only) ``status_rate_hz``. Their defaults are the values of the installed
``config/cbm.params.yaml`` (:func:`load_node_defaults`), the file the batch runner reads too, so
``ros2 run`` without ``--params-file`` runs the same controller; ``--params-file`` and ``-p``
override them as usual. A missing or invalid file, or an out-of-range value, fails at declaration
with an error naming the file or parameter and the value (the node does not start, exit code
2); a run-time change is validated as a whole and refused with the reason when the resulting
controller would be invalid.
"""

from __future__ import annotations

import dataclasses
import math
import re
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import ParameterDescriptor, ParameterType, SetParametersResult
from rclpy.exceptions import (
    InvalidParameterTypeException,
    InvalidParameterValueException,
    ParameterUninitializedException,
)
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import qos_profile_sensor_data
from std_msgs.msg import Header

from ebike_abs_controller.bike_parameters import load_bike_params
from ebike_abs_controller.cbm import P_BOUNDARIES, R_BOUNDARIES, CbmParams
from ebike_abs_controller.commands import COMMAND_APPLY, COMMAND_NAMES, PHASE_FAULT, PHASE_NAMES
from ebike_abs_controller.config import ConfigError, from_mapping
from ebike_abs_controller.controller import (
    GAIN_NAMES,
    Controller,
    ControllerParams,
    ControllerSettings,
    controller_params_path,
    load_ros_parameters,
    settings_from_parameters,
)
from ebike_abs_controller.fault_monitor import FAULT_NAMES, FaultMonitor, FaultSettings
from ebike_abs_controller.node_params import (
    ParameterError,
    ParameterSpec,
    StepKind,
    accept,
    classify_step,
    declare_parameters,
    refuse,
    run_node,
    stamp_seconds,
    stream_qos,
)
from ebike_abs_controller.wheel_sample import sample_from_message, wheel_sample
from ebike_abs_msgs.msg import AbsStatus, ValveCommand, WheelSpeed

NODE_NAME = 'cbm'
STATUS_RATE_MIN_HZ = 0.1
STATUS_RATE_MAX_HZ = 1000.0
WATCHDOG_CHECKS_PER_TIMEOUT = 4  # the timeout is detected within 1.25 sensor_timeout_s

DESCRIPTIONS = {
    'surface': 'gain-table entry (and tyre, for the oracle) in use, e.g. dry, wet, snow, ice',
    'gain_table_file': "CBM gain table YAML ('' = installed config/cbm_gains.yaml)",
    'tyre_table_file': "tyre coefficient YAML ('' = installed config/tyres.yaml)",
    'k1_mps2': 'P1/P3 threshold -omega_dot R > k1, m/s^2 (unset: from the gain table)',
    'k3_mps2': 'R3 threshold omega_dot R > k3, m/s^2 (unset: from the gain table)',
    'release_delay_s': 'R2 fixed delay after a release starts, s (unset: from the gain table)',
    'k2_per_s': 'P2/P3 threshold -omega_dot / omega > k2, 1/s',
    'k5_mps2': 'R5 bound omega_dot R < k5 (with omega_ddot < 0), m/s^2',
    'p_boundary': 'prediction boundary of table 3.1',
    'r_boundaries': 'reselection boundaries of table 3.1; a release ends when any holds',
    'hold_time_s': 'HOLD after a release before APPLY, s (0: straight to APPLY)',
    'min_active_speed_mps': 'below this reference speed v_ref the CBM is passive (APPLY), m/s',
    'reference_decel_mps2': (
        'bound of the bike deceleration: v_ref = max(omega R, v_ref - a dt), m/s^2'
    ),
    'evaluation_period_s': 'boundaries evaluated at most this often, s (0: every sample)',
    'wheel_radius_m': 'wheel radius R, m (default: config/bike.yaml)',
    'estimator_window_samples': 'least-squares window M of the acceleration estimate, samples',
    'reference_slip': 'bang-bang reference slip sigma_r (eq. 2.17)',
    'oracle_band': 'oracle HOLD band half-width around the peak slip',
    'sensor_timeout_s': 'fault when no valid wheel-speed sample came for this long, s',
    'fault_recovery_samples': 'consecutive valid samples that clear a fault',
    'status_rate_hz': 'rate of abs/status and /diagnostics, Hz (read-only)',
}
CBM_SETTINGS = (
    'surface',
    'gain_table_file',
    *GAIN_NAMES,
    'k2_per_s',
    'k5_mps2',
    'p_boundary',
    'r_boundaries',
    'hold_time_s',
    'min_active_speed_mps',
    'reference_decel_mps2',
    'evaluation_period_s',
    'wheel_radius_m',
    'estimator_window_samples',
)
# node parameters that are the fields of FaultSettings
FAULT_PARAMETERS = tuple(field.name for field in dataclasses.fields(FaultSettings))
CHOICES = {'p_boundary': P_BOUNDARIES}


@dataclass(frozen=True)
class NodeDefaults:
    """Declaration defaults of the controller nodes, read from a parameters file.

    Attributes
    ----------
    path : Path
        The file (normally the installed ``config/cbm.params.yaml``).
    settings : ControllerSettings
        Its controller settings.
    fault : FaultSettings
        Its ``sensor_timeout_s`` and ``fault_recovery_samples``.
    status_rate_hz : float
        Its ``status_rate_hz``.
    """

    path: Path
    settings: ControllerSettings
    fault: FaultSettings
    status_rate_hz: float


def load_node_defaults(path: str | Path | None = None) -> NodeDefaults:
    """Read and check the parameter defaults of the controller nodes.

    Parameters
    ----------
    path : str or Path, optional
        A ROS 2 parameters file; default: the installed ``config/cbm.params.yaml``.

    Raises
    ------
    ConfigError
        The file is missing or not YAML, or a key is missing, unknown, of the wrong type or out
        of range (the message names the file, the key and the value).
    """
    path = Path(path) if path is not None else controller_params_path()
    parameters = load_ros_parameters(path)
    where = f'{path}:ros__parameters'
    missing = [name for name in (*FAULT_PARAMETERS, 'status_rate_hz') if name not in parameters]
    if missing:
        raise ConfigError(f'{where}: missing key(s) {missing}')
    settings = settings_from_parameters(parameters, where)
    fault = from_mapping(
        FaultSettings, {name: parameters[name] for name in FAULT_PARAMETERS}, where
    )
    rate_hz = parameters['status_rate_hz']
    if (
        isinstance(rate_hz, bool)
        or not isinstance(rate_hz, (int, float))
        or not STATUS_RATE_MIN_HZ <= rate_hz <= STATUS_RATE_MAX_HZ
    ):
        raise ConfigError(
            f'{where}.status_rate_hz: {rate_hz!r} is not a number within '
            f'[{STATUS_RATE_MIN_HZ}, {STATUS_RATE_MAX_HZ}] Hz'
        )
    return NodeDefaults(path, settings, fault, float(rate_hz))


def _bounds(cls: type, field_name: str) -> tuple[float | None, float | None]:
    """(minimum, maximum) metadata of ``cls.field_name``."""
    metadata = {field.name: field.metadata for field in dataclasses.fields(cls)}[field_name]
    return metadata.get('minimum'), metadata.get('maximum')


def _ranged_descriptor(name: str, bounds: tuple[float | None, float | None]) -> ParameterDescriptor:
    """A DOUBLE descriptor with the range ``bounds``, via the plant's ParameterSpec."""
    return ParameterSpec(name, 0.0, DESCRIPTIONS[name], *bounds).descriptor()


class AbsControllerNode(Node):
    """Common machinery of the ``cbm`` and ``reference_controller`` nodes.

    Declares the parameters, runs samples through the fault monitor and the controller, answers
    every sample with a ValveCommand and publishes status and diagnostics.

    Parameters
    ----------
    node_name : str
        Node name.
    settings : tuple of str
        Fields of :class:`ControllerSettings` declared as parameters.
    extra_specs : list of ParameterSpec
        Further scalar parameters of the subclass.
    **node_options
        Passed to :class:`rclpy.node.Node` (``context``, ``namespace``, ``parameter_overrides``...).

    Raises
    ------
    ConfigError
        A parameter or a config file is invalid (the message names the value).
    """

    def __init__(
        self,
        node_name: str,
        settings: tuple[str, ...],
        extra_specs: list[ParameterSpec],
        **node_options: Any,
    ) -> None:
        super().__init__(node_name, **node_options)
        self._defaults = load_node_defaults()
        self._settings_names = settings
        self._extra_names = tuple(spec.name for spec in extra_specs)
        self._specs = {spec.name: spec for spec in self._scalar_specs(settings) + extra_specs}
        declare_parameters(self, self._specs.values())
        self._declare_special(settings)
        status_rate_hz = self._declare_status_rate()
        params, fault_settings = self._build(self._values())
        self._controller = Controller(params)
        self._monitor = FaultMonitor(fault_settings)
        self._pending: tuple[ControllerParams, FaultSettings] | None = None
        self._last_step: int | None = None
        self._last_answer: ValveCommand | None = None  # the command answering _last_step
        self._last_command: ValveCommand | None = None  # the last one published
        self._failsafe_step: int | None = None  # step the timeout command answered in advance
        self._last_speed_radps = math.nan
        self._last_fault_code = self._monitor.fault_code
        self._front_sample = wheel_sample(0.0, valid=False)
        self._controller.step(0.0, self._front_sample)  # compile the kernel before the first sample
        self._controller.reset()

        # reliable and deep: a command per sample, none lost to a recorder that falls behind
        self._command_publisher = self.create_publisher(
            ValveCommand, 'abs/valve_command', stream_qos(True)
        )
        self._status_publisher = self.create_publisher(AbsStatus, 'abs/status', 10)
        self._diagnostics_publisher = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.create_timer(1.0 / status_rate_hz, self._publish_status)
        self._watchdog = self.create_timer(self._watchdog_period_s(), self._check_timeout)
        self.add_on_set_parameters_callback(self._check_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)

    # --- parameters -------------------------------------------------------------------------

    def _scalar_specs(self, settings: tuple[str, ...]) -> list[ParameterSpec]:
        """Specs of the scalar parameters, defaults from the parameters file (typed values)."""
        defaults = self._defaults.settings
        specs = []
        for name in settings:
            if name in GAIN_NAMES or name == 'r_boundaries':
                continue  # declared by _declare_special
            default = getattr(defaults, name)
            if name == 'wheel_radius_m':
                if default is None:
                    default = load_bike_params().vehicle.wheel_radius_m
                bounds = _bounds(CbmParams, name)
            elif isinstance(default, str):
                bounds = (None, None)
            else:
                bounds = _bounds(ControllerSettings, name)
            specs.append(
                ParameterSpec(name, default, DESCRIPTIONS[name], *bounds, CHOICES.get(name, ()))
            )
        for name in FAULT_PARAMETERS:
            specs.append(
                ParameterSpec(
                    name,
                    getattr(self._defaults.fault, name),
                    DESCRIPTIONS[name],
                    *_bounds(FaultSettings, name),
                )
            )
        return specs

    def _declare_special(self, settings: tuple[str, ...]) -> None:
        """Declare the optional gains (typed; unset unless the file sets them) and r_boundaries."""
        for name in GAIN_NAMES:
            if name in settings:
                default = getattr(self._defaults.settings, name)
                self._declare_checked(
                    name,
                    Parameter.Type.DOUBLE if default is None else default,
                    _ranged_descriptor(name, _bounds(CbmParams, name)),
                )
        if 'r_boundaries' in settings:
            descriptor = ParameterDescriptor(
                name='r_boundaries',
                type=ParameterType.PARAMETER_STRING_ARRAY,
                description=f'{DESCRIPTIONS["r_boundaries"]} (any of: {", ".join(R_BOUNDARIES)})',
            )
            self._declare_checked(
                'r_boundaries', list(self._defaults.settings.r_boundaries), descriptor
            )

    def _declare_status_rate(self) -> float:
        default_hz = self._defaults.status_rate_hz
        descriptor = ParameterSpec(
            'status_rate_hz',
            default_hz,
            DESCRIPTIONS['status_rate_hz'],
            STATUS_RATE_MIN_HZ,
            STATUS_RATE_MAX_HZ,
        ).descriptor()
        descriptor.read_only = True
        return float(self._declare_checked('status_rate_hz', default_hz, descriptor).value)

    def _declare_checked(self, name: str, value: Any, descriptor: ParameterDescriptor) -> Parameter:
        """Declare one parameter; a refused override is a ParameterError naming the value."""
        try:
            return self.declare_parameter(name, value, descriptor)
        except InvalidParameterTypeException as error:
            reason = str(error).removesuffix(f': {name}')
            hint = (
                ' (write it with a decimal point, e.g. 25.0)'
                if descriptor.type == ParameterType.PARAMETER_DOUBLE
                else ''
            )
            raise ParameterError(f'parameter {name}: {reason}{hint}') from None
        except InvalidParameterValueException as error:
            given = re.search(r'value: (\S+)$', str(error).removesuffix(f': {name}'))
            ranges = descriptor.floating_point_range
            limits = f' [{ranges[0].from_value}, {ranges[0].to_value}]' if ranges else ''
            raise ParameterError(
                f'parameter {name} = {given.group(1) if given else "?"} is out of its '
                f'range{limits} ({descriptor.description})'
            ) from None

    def _values(self) -> dict[str, Any]:
        """Current values of the declared parameters (unset gains as None)."""
        values: dict[str, Any] = {}
        for name in (*self._settings_names, *FAULT_PARAMETERS, *self._extra_names):
            try:
                values[name] = self.get_parameter(name).value
            except ParameterUninitializedException:
                values[name] = None
        return values

    def _controller_kind(self, values: Mapping[str, Any]) -> str:
        """Controller kind (of :data:`ebike_abs_controller.controller.KINDS`) to run."""
        return 'cbm'

    def _build(self, values: Mapping[str, Any]) -> tuple[ControllerParams, FaultSettings]:
        """Controller and fault settings from parameter values; ConfigError if invalid.

        Settings this node does not declare (e.g. the reference controllers' for ``cbm``) keep
        the parameters file's values.
        """
        where = f'{self.get_name()} parameters'
        for name, spec in self._specs.items():
            spec.check(values[name])
        settings = dataclasses.asdict(self._defaults.settings)
        settings.update({name: values[name] for name in self._settings_names})
        controller_settings = from_mapping(ControllerSettings, settings, where)
        params = controller_settings.controller_params(self._controller_kind(values))
        fault = from_mapping(
            FaultSettings, {name: values[name] for name in FAULT_PARAMETERS}, where
        )
        return params, fault

    def _check_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        values = self._values()
        for parameter in parameters:
            if parameter.name in values:
                values[parameter.name] = parameter.value
        try:
            self._pending = self._build(values)
        except ConfigError as error:
            return refuse(str(error))
        return accept()

    def _apply_parameters(self, parameters: list[Parameter]) -> None:
        if self._pending is None:
            return
        params, fault_settings = self._pending
        self._pending = None
        self._controller.set_params(params)
        timeout_changed = fault_settings.sensor_timeout_s != self._monitor.settings.sensor_timeout_s
        self._monitor.settings = fault_settings
        if timeout_changed:
            self.destroy_timer(self._watchdog)
            self._watchdog = self.create_timer(self._watchdog_period_s(), self._check_timeout)
        self.get_logger().info(
            'parameters changed: ' + ', '.join(f'{p.name}={p.value!r}' for p in parameters)
        )

    def _watchdog_period_s(self) -> float:
        return self._monitor.settings.sensor_timeout_s / WATCHDOG_CHECKS_PER_TIMEOUT

    # --- samples ----------------------------------------------------------------------------

    def _now_s(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _answer(self, header: Header, step: int, front: np.ndarray, true_slip: float) -> None:
        """Answer one sample with a ValveCommand (see the module docstring).

        ``front``: the (1,) WHEEL_SAMPLE_DTYPE array of the sample.
        """
        omega_radps = float(front[0]['speed_radps'])
        valid = bool(front[0]['valid'])
        kind = classify_step(step, self._last_step)
        if kind == StepKind.REPEAT:
            self._command_publisher.publish(self._last_answer)
            return
        if kind == StepKind.RESET:
            self._controller.reset()
            self._monitor.reset()
            self._failsafe_step = None
        stamp_s = stamp_seconds(header.stamp)
        if self._monitor.check_sample(stamp_s, omega_radps, valid, self._now_s()):
            self._controller.step(stamp_s, front, true_slip=true_slip)
            if valid:
                self._last_speed_radps = omega_radps
        else:
            self._controller.reset()
        if self._monitor.faulted or step == self._failsafe_step:
            command = COMMAND_APPLY
        else:
            command = self._controller.command
        self._last_command = ValveCommand(header=header, step=step, command=command)
        if kind != StepKind.STALE:
            self._last_step = step
            self._last_answer = self._last_command
        self._command_publisher.publish(self._last_command)
        self._report_fault_change()

    def _check_timeout(self) -> None:
        """Raise the sensor timeout; publish the timeout command (module docstring)."""
        if not self._monitor.check_timeout(self._now_s()):
            return
        self._controller.reset()
        # armed by a valid sample, which was answered: there is a last step and its answer
        assert self._last_step is not None and self._last_answer is not None
        self._failsafe_step = self._last_step + 1
        self._last_command = ValveCommand(
            header=Header(
                stamp=self.get_clock().now().to_msg(),
                frame_id=self._last_answer.header.frame_id,
            ),
            step=self._failsafe_step,
            command=COMMAND_APPLY,
        )
        self._command_publisher.publish(self._last_command)
        self._report_fault_change()

    def _report_fault_change(self) -> None:
        code = self._monitor.fault_code
        if code == self._last_fault_code:
            return
        self._last_fault_code = code
        if self._monitor.faulted:
            self.get_logger().error(
                f'fault {FAULT_NAMES[code]}: {self._monitor.fault_text}; commanding APPLY'
            )
        else:
            self.get_logger().info('wheel-speed stream valid again: control resumed')
        self._publish_status()

    # --- status -----------------------------------------------------------------------------

    @property
    def controller(self) -> Controller:
        """The controller core in use (read-only use: estimates, phase, release count)."""
        return self._controller

    @property
    def fault_monitor(self) -> FaultMonitor:
        """The fail-safe supervision in use (read-only use: fault, rejected count)."""
        return self._monitor

    @property
    def phase(self) -> int:
        """AbsStatus phase: FAULT while a fault is active, else the controller's."""
        return PHASE_FAULT if self._monitor.faulted else self._controller.phase

    def _status(self) -> AbsStatus:
        controller, monitor = self._controller, self._monitor
        return AbsStatus(
            header=Header(stamp=self.get_clock().now().to_msg()),
            phase=self.phase,
            fault_code=monitor.fault_code,
            fault_text=monitor.fault_text,
            surface=str(self.get_parameter('surface').value),
            wheel_speed_radps=self._last_speed_radps,
            wheel_deceleration_mps2=controller.wheel_deceleration_mps2,
            wheel_jerk_radps3=controller.omega_ddot_radps3,
            release_count=controller.release_count,
            rejected_sample_count=monitor.rejected_count,
            last_command=(
                self._last_command.command if self._last_command is not None else COMMAND_APPLY
            ),
        )

    def _diagnostics(self, status: AbsStatus) -> DiagnosticArray:
        if self._monitor.faulted:
            level, message = DiagnosticStatus.ERROR, f'fail-safe APPLY: {status.fault_text}'
        elif self._last_step is None:
            level, message = DiagnosticStatus.WARN, 'no wheel-speed sample received yet'
        else:
            level, message = DiagnosticStatus.OK, f'phase {PHASE_NAMES[status.phase]}'
        values = {
            'controller': self._controller.params.kind,
            'phase': PHASE_NAMES[status.phase],
            'fault': FAULT_NAMES[status.fault_code],
            'surface': status.surface,
            'wheel_speed_radps': f'{status.wheel_speed_radps:.4f}',
            'wheel_deceleration_mps2': f'{status.wheel_deceleration_mps2:.3f}',
            'reference_speed_mps': f'{self._controller.reference_speed_mps:.3f}',
            'release_count': str(status.release_count),
            'rejected_sample_count': str(status.rejected_sample_count),
            'last_command': COMMAND_NAMES[status.last_command],
            'last_step': str(self._last_step),
        }
        return DiagnosticArray(
            header=status.header,
            status=[
                DiagnosticStatus(
                    level=level,
                    name=f'{self.get_name()}: ABS controller',
                    message=message,
                    hardware_id='front_wheel',
                    values=[KeyValue(key=k, value=v) for k, v in values.items()],
                )
            ],
        )

    def _publish_status(self) -> None:
        status = self._status()
        self._status_publisher.publish(status)
        self._diagnostics_publisher.publish(self._diagnostics(status))


class CbmNode(AbsControllerNode):
    """The ``cbm`` node (see the module docstring).

    Parameters
    ----------
    **node_options
        Passed to :class:`rclpy.node.Node` (``context``, ``namespace``, ``parameter_overrides``...).

    Raises
    ------
    ConfigError
        A parameter or a config file is invalid (the message names the value).
    """

    def __init__(self, **node_options: Any) -> None:
        super().__init__(NODE_NAME, CBM_SETTINGS, [], **node_options)
        self.create_subscription(
            WheelSpeed, 'wheel/speed', self._on_wheel_speed, qos_profile_sensor_data
        )

    def _on_wheel_speed(self, sample: WheelSpeed) -> None:
        sample_from_message(sample, self._front_sample)
        self._answer(sample.header, sample.step, self._front_sample, math.nan)


def main(args: list[str] | None = None) -> int:
    """Run the ``cbm`` node; returns its exit code (2 on bad parameters)."""
    return run_node(CbmNode, NODE_NAME, args)


if __name__ == '__main__':
    sys.exit(main())
