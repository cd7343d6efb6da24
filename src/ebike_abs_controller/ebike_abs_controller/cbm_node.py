"""ROS 2 node ``cbm``: the Conjugate Boundary Method ABS controller (thesis section 3.1.1).

Topics (names relative to the node's namespace, except ``/diagnostics``):

* subscribes ``wheel/speed`` (ebike_abs_msgs/WheelSpeed, sensor-data QoS) and, optionally,
  ``rear_wheel/speed`` (same type and QoS): each front sample is paired with the newest rear
  sample whose step is at most its own; without a rear sample for ``rear_timeout_s`` the node
  runs front-only and says so (``AbsStatus.rear_reference`` false). In lock-step
  (``use_sim_time``) the rear of a step is published before its front, but two topics may
  arrive in either order: a front sample whose rear is still on its way (the newest rear is one
  step older) waits for it, at most ``rear_wait_s`` of wall-clock time (plus one tick of a
  quarter of it, so that a rear sample that came in while the node itself stalled is taken
  first), so every step pairs with its own rear sample as in the batch runner;
* publishes ``abs/valve_command`` (ebike_abs_msgs/ValveCommand, reliable, depth 10) for *every*
  sample, with the sample's ``header`` (stamp, frame) and ``step``: the plant's lock-step
  handshake matches commands to samples by them;
* publishes ``abs/status`` (ebike_abs_msgs/AbsStatus) and ``/diagnostics``
  (diagnostic_msgs/DiagnosticArray) at ``status_rate_hz``, and at once when a fault is raised or
  cleared. A status that falls due while samples come is published right after the next
  command, in the gap before the sample after it (building and publishing both messages takes
  some 0.7 ms of Python, which a sample arriving meanwhile would wait for); with no samples, on
  the timer's next tick.

Each sample goes through :class:`~ebike_abs_controller.fault_monitor.FaultMonitor` and then
:class:`~ebike_abs_controller.controller.Controller` (the same compiled kernel as the batch runner).
Fail-safe: a NaN, infinite or negative speed, a non-finite or out-of-order stamp, or no valid
sample for ``sensor_timeout_s`` (checked by a timer on the node's clock, so with
``use_sim_time`` the timeout is in simulated time, where a sample counts as received at its
stamp, as ``replay`` has it) raises a fault: the node commands APPLY (plain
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

Deadline (:mod:`~ebike_abs_controller.deadline_monitor`): every answered sample's latency and
inter-arrival time go into preallocated ring buffers; commands later than ``deadline_s`` are
counted (wall-clock mode only), published on ``/diagnostics`` (``latency_p50_us``,
``latency_p99_us``, ``latency_max_us``, ``interarrival_p99_us``, ``deadline_misses``,
``deadline_s``; WARN from ``deadline_warn_misses`` within the window) and in
``AbsStatus.deadline_miss_count``; ``deadline_fault_misses`` within the window raise
FAULT_DEADLINE_MISSED (fail-safe APPLY, ERROR). Hot path (:mod:`~ebike_abs_controller.hot_path`):
the controller kernel is compiled and run through a braking trace at construction, and
:meth:`AbsControllerNode.enter_hot_path` (called by ``main()`` once the node is built) freezes the
start-up objects and takes over garbage collection (``gc_collect_period_s``), and applies
``cpu_affinity`` and ``realtime_priority``, before the node logs that it is ready.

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
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import ParameterDescriptor, ParameterType, SetParametersResult
from rclpy.clock import Clock, ClockType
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
    MODES,
    Controller,
    ControllerParams,
    ControllerSettings,
    controller_params_path,
    load_ros_parameters,
    settings_from_parameters,
)
from ebike_abs_controller.deadline_monitor import DeadlineMonitor, DeadlineSettings
from ebike_abs_controller.fault_monitor import FAULT_NAMES, FAULT_NONE, FaultMonitor, FaultSettings
from ebike_abs_controller.hot_path import (
    GapJob,
    GcSchedule,
    HotPathSettings,
    pin_to_cpus,
    use_realtime_priority,
)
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
REAR_BUFFER = 8  # rear samples kept for pairing with the front sample of the same step
STATUS_RATE_MIN_HZ = 0.1
STATUS_RATE_MAX_HZ = 1000.0
WATCHDOG_CHECKS_PER_TIMEOUT = 4  # the timeout is detected within 1.25 sensor_timeout_s

DESCRIPTIONS = {
    'mode': 'bike: the bike controller pipeline; thesis: table 3.1 alone, fixed surface',
    'surface': 'auto (gains follow the friction estimate) or a gain-table entry: dry, wet, ...',
    'gain_table_file': "CBM gain table YAML ('' = installed config/cbm_gains.yaml)",
    'thesis_gain_table_file': "mode thesis gain table ('' = installed cbm_gains_round1.yaml)",
    'rear_wheel_radius_m': 'rear wheel radius, m (default: config/bike.yaml)',
    'plausibility_max_rim_accel_mps2': 'largest plausible rim acceleration of a wheel, m/s^2',
    'plausibility_max_speed_mps': 'largest plausible rim speed, m/s',
    'plausibility_tolerance_mps': 'quantisation allowance of the plausibility gate, m/s',
    'plausibility_fault_after_s': 'implausible this long: fault (APPLY), s',
    'plausibility_recovery_s': 'plausible this long after a fault: cleared, s',
    'edge_window_s': 'tone-wheel edges of this last stretch are fitted (front), s',
    'rear_edge_window_s': 'tone-wheel edges of this last stretch are fitted (rear), s',
    'ideal_window_s': 'ideal-sensor samples of this last stretch are fitted, s',
    'edge_min_points': 'at least this many edge measurements are fitted',
    'edge_consistency_fraction': 'an edge off the fitted line by more than this fraction ...',
    'edge_consistency_accel_mps2': '... plus this rim acceleration x period is held back, m/s^2',
    'edge_overdue_factor': 'tooth periods without an edge before pitch/tau enters the fit',
    'decel_filter_s': 'time constant of the bike-deceleration low-pass, s',
    'grip_fraction': 'front-only: the front wheel grips above this fraction of v_ref',
    'sync_spin_up_mps2': 'front-only: a rim acceleration above this arms a sync point, m/s^2',
    'sync_end_mps2': 'front-only: the spin-up ends (sync point) at or below this, m/s^2 ...',
    'sync_end_fraction': '... or at or below this fraction of its peak acceleration',
    'sync_min_interval_s': 'front-only: sync points this far apart measure the deceleration, s',
    'sync_settle_s': 'front-only: released this long without a spin-up is a sync point, s',
    'sync_decel_margin_mps2': 'front-only: v_ref falls this much faster than measured, m/s^2',
    'friction_initial': 'friction estimate before the first release',
    'friction_min': 'lowest friction estimate',
    'friction_max': 'highest friction estimate',
    'friction_runaway_margin': 'friction estimate = this x mu(a) at the peak (run-away, hold)',
    'friction_evaluation_delay_s': 'a run-away is evaluated this long after it (filter lag), s',
    'friction_probe_delay_s': 'no run-away this long: the estimate probes upward, s',
    'friction_probe_rate_per_s': 'upward probing rate of the friction estimate, 1/s',
    'slip_safety_net': 'release on a slip beyond factor x peak slip (rear reference only)',
    'slip_safety_net_factor': 'safety-net threshold, multiple of the scheduled peak slip',
    'slip_safety_net_time_s': 'slip beyond the threshold this long: RELEASE, s',
    'slip_safety_net_recover_factor': 'safety-net release ends above this x the peak slip',
    'slip_safety_net_min_release_s': 'shortest safety-net release, s',
    'slip_safety_net_hold_factor': 'slip beyond this x the peak slip turns APPLY into HOLD',
    'slip_release_gate_factor': 'a CBM release within this x the peak slip becomes HOLD',
    'slip_hold_low_speed_mps': 'below this reference speed the low-speed slip hold applies, m/s',
    'slip_hold_low_speed_factor': 'slip hold factor below slip_hold_low_speed_mps',
    'front_only_safety_net': 'front-only: release on a slip beyond factor x peak slip',
    'front_only_safety_net_factor': 'front-only safety-net threshold, multiple of the peak slip',
    'front_only_safety_net_max_release_s': 'longest front-only safety-net release, s',
    'front_only_safety_net_hold_factor': 'front-only: APPLY becomes HOLD beyond this x peak slip',
    'lift_off_protection': 'limit the front pressure so the rear wheel stays down',
    'lift_off_hold_fraction': 'HOLD at this fraction of the pitch limit g (1-lambda) L / h',
    'lift_off_release_fraction': 'RELEASE at this fraction of the pitch limit',
    'lift_off_rear_drop_mps2': 'rear wheel decelerating this much less than the bike: lifting',
    'lift_off_release_s': 'release after a rear-wheel lift cue, s',
    'rear_timeout_s': 'no rear sample for this long: front-only (rear absent), s',
    'rear_wait_s': 'lock-step: wall-clock wait of a front sample for the rear of its step, s',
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
    'deadline_s': 'a command later than this after its sample is a deadline miss, s (read-only)',
    'deadline_window_samples': 'samples of the latency percentiles and miss window (read-only)',
    'deadline_warn_misses': 'misses within the window that make /diagnostics WARN (read-only)',
    'deadline_fault_misses': 'misses within the window that raise fail-safe APPLY (read-only)',
    'gc_collect_period_s': (
        'own garbage collections this often, gc frozen and disabled in between, s '
        '(0: automatic gc; read-only)'
    ),
    'cpu_affinity': "CPUs of the node's threads, e.g. '1' or '2,3' ('' = any; read-only)",
    'realtime_priority': 'SCHED_FIFO priority 1-99 of its threads (0: normal; read-only)',
}
FAULT_DEADLINE_MISSED = int(AbsStatus.FAULT_DEADLINE_MISSED)
START_UP_SETTINGS = (DeadlineSettings, HotPathSettings)  # read-only parameters
WARM_UP_SAMPLES = 200
WARM_UP_DECELERATION_MPS2 = 150.0  # beyond every k1 of the gain table: releases in the warm-up
BIKE_SETTINGS = (
    'mode',
    'thesis_gain_table_file',
    'rear_wheel_radius_m',
    'plausibility_max_rim_accel_mps2',
    'plausibility_max_speed_mps',
    'plausibility_tolerance_mps',
    'plausibility_fault_after_s',
    'plausibility_recovery_s',
    'edge_window_s',
    'rear_edge_window_s',
    'ideal_window_s',
    'edge_min_points',
    'edge_consistency_fraction',
    'edge_consistency_accel_mps2',
    'edge_overdue_factor',
    'decel_filter_s',
    'grip_fraction',
    'sync_spin_up_mps2',
    'sync_end_mps2',
    'sync_end_fraction',
    'sync_min_interval_s',
    'sync_settle_s',
    'sync_decel_margin_mps2',
    'friction_initial',
    'friction_min',
    'friction_max',
    'friction_runaway_margin',
    'friction_evaluation_delay_s',
    'friction_probe_delay_s',
    'friction_probe_rate_per_s',
    'slip_safety_net',
    'slip_safety_net_factor',
    'slip_safety_net_time_s',
    'slip_safety_net_recover_factor',
    'slip_safety_net_min_release_s',
    'slip_safety_net_hold_factor',
    'slip_release_gate_factor',
    'slip_hold_low_speed_mps',
    'slip_hold_low_speed_factor',
    'front_only_safety_net',
    'front_only_safety_net_factor',
    'front_only_safety_net_max_release_s',
    'front_only_safety_net_hold_factor',
    'lift_off_protection',
    'lift_off_hold_fraction',
    'lift_off_release_fraction',
    'lift_off_rear_drop_mps2',
    'lift_off_release_s',
)
CBM_SETTINGS = (
    *BIKE_SETTINGS,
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
CHOICES = {'p_boundary': P_BOUNDARIES, 'mode': MODES}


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
    parameters : mapping
        Its whole ``ros__parameters`` as written (the nodes' other start-up defaults).
    """

    path: Path
    settings: ControllerSettings
    fault: FaultSettings
    status_rate_hz: float
    parameters: Mapping[str, Any]


def require_keys(parameters: Mapping[str, Any], names: tuple[str, ...], where: str) -> None:
    """ConfigError naming the keys of ``names`` that ``parameters`` lacks (at ``where``)."""
    if missing := [name for name in names if name not in parameters]:
        raise ConfigError(f'{where}: missing key(s) {missing}')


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
    require_keys(parameters, (*FAULT_PARAMETERS, 'status_rate_hz'), where)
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
    return NodeDefaults(path, settings, fault, float(rate_hz), parameters)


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
    defaults : NodeDefaults, optional
        The parameters file as read (default: :func:`load_node_defaults` of the installed one);
        a subclass that needs the file for its own specs reads it once and passes it on.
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
        defaults: NodeDefaults | None = None,
        **node_options: Any,
    ) -> None:
        super().__init__(node_name, **node_options)
        self._defaults = defaults if defaults is not None else load_node_defaults()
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
        deadline_settings, self._hot_path = self._declare_start_up_settings()
        self._sim_time = bool(self.get_parameter('use_sim_time').value)
        self._deadline = DeadlineMonitor(deadline_settings, check_deadline=not self._sim_time)
        self._gc = GcSchedule(self._hot_path.gc_collect_period_s)
        self._status_job = GapJob(self._publish_status)
        self._warm_up()

        # reliable and deep: a command per sample, none lost to a recorder that falls behind
        self._command_publisher = self.create_publisher(
            ValveCommand, 'abs/valve_command', stream_qos(True)
        )
        self._status_publisher = self.create_publisher(AbsStatus, 'abs/status', 10)
        self._diagnostics_publisher = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.create_timer(1.0 / status_rate_hz, self._status_job.tick)
        self._watchdog = self.create_timer(self._watchdog_period_s(), self._check_timeout)
        self.add_on_set_parameters_callback(self._check_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        self._warm_up_fault_path()

    def _warm_up_fault_path(self) -> None:
        """Pay the first-time costs of the fault path now, not on the first fault.

        rclpy's logger finds its caller with ``inspect`` (source lines, every loaded module) and
        costs 0.2-0.4 s on its first call in a process; the first status and diagnostics build
        their messages. On the first fault that blocked the sample callback long enough for
        6-12 samples (or hundreds on a loaded machine) to be dropped from the sensor-data queue
        (depth 5), unanswered (issue 14 item 3). Logging the start-up line and publishing the
        first status here moves that to start-up.
        """
        self.get_logger().info(
            f'ready: {self._controller.params.kind} controller, waiting for samples'
        )
        self._publish_status()

    # --- parameters -------------------------------------------------------------------------

    def _scalar_specs(self, settings: tuple[str, ...]) -> list[ParameterSpec]:
        """Specs of the scalar parameters, defaults from the parameters file (typed values)."""
        defaults = self._defaults.settings
        specs = []
        for name in settings:
            if name in GAIN_NAMES or name == 'r_boundaries':
                continue  # declared by _declare_special
            default = getattr(defaults, name)
            if name in ('wheel_radius_m', 'rear_wheel_radius_m'):
                if default is None:
                    default = getattr(load_bike_params().vehicle, name)
                bounds = _bounds(CbmParams, 'wheel_radius_m')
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
        if 'r_boundaries' in self._settings_names and not values['r_boundaries']:
            # rclpy gives an empty list override (-p "r_boundaries:=[]") no type: None
            raise ParameterError(
                f'parameter r_boundaries = [] names no boundary: give at least one of '
                f'{list(R_BOUNDARIES)}'
            )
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

    def _declare_start_up_settings(self) -> tuple[DeadlineSettings, HotPathSettings]:
        """Declare the read-only deadline and hot-path parameters (defaults: params file)."""
        file_values = self._defaults.parameters
        where = f'{self._defaults.path}:ros__parameters'
        built = []
        for cls in START_UP_SETTINGS:
            names = [field.name for field in dataclasses.fields(cls)]
            defaults = from_mapping(cls, {name: file_values.get(name) for name in names}, where)
            values = {}
            for name in names:
                default = getattr(defaults, name)
                bounds = _bounds(cls, name) if not isinstance(default, str) else (None, None)
                descriptor = ParameterSpec(name, default, DESCRIPTIONS[name], *bounds).descriptor()
                descriptor.read_only = True
                values[name] = self._declare_checked(name, default, descriptor).value
            built.append(from_mapping(cls, values, f'{self.get_name()} parameters'))
        return built[0], built[1]

    def _warm_up(self) -> None:
        """Compile the kernel and run it through a braking trace: sample 1 as fast as sample 1000.

        Every per-sample path of the node (fault monitor, deadline monitor, messages, status)
        runs once too; all of them start afresh afterwards.
        """
        sample = self._front_sample
        deceleration_radps2 = WARM_UP_DECELERATION_MPS2 / self._controller.params.cbm.wheel_radius_m
        for k in range(WARM_UP_SAMPLES):
            sample[0]['valid'] = True
            sample[0]['present'] = True
            sample[0]['speed_radps'] = max(20.0 - deceleration_radps2 * k * 1e-3, 1.0)
            self._controller.step(k * 1e-3, sample)
            self._monitor.check_sample(k * 1e-3, float(sample[0]['speed_radps']), True, k * 1e-3)
            self._deadline.record(1e-4, k * 1e-3)
        sample_from_message(WheelSpeed(), sample)
        ValveCommand(header=Header(), step=0, command=self._controller.command)
        self._diagnostics(self._status())
        self._controller.reset()
        self._monitor = FaultMonitor(self._monitor.settings)
        self._deadline = DeadlineMonitor(self._deadline.settings, self._deadline.check_deadline)

    def enter_hot_path(self) -> None:
        """Once the node is built: CPU affinity, SCHED_FIFO and the gc schedule; log ready."""
        for warning in (
            pin_to_cpus(self._hot_path.cpus),
            use_realtime_priority(self._hot_path.realtime_priority),
        ):
            if warning is not None:
                self.get_logger().warning(warning)
        if self._gc.active:
            self.create_timer(self._gc.period_s, self._gc.tick)
        self._gc.start()
        gc_text = (
            f'frozen, collected every {self._gc.period_s} s' if self._gc.active else 'automatic'
        )
        self.get_logger().info(
            f'ready: kernels compiled and warmed; gc {gc_text}; '
            f'cpu_affinity {self._hot_path.cpu_affinity or "any"}; realtime_priority '
            f'{self._hot_path.realtime_priority}; deadline {self._deadline.settings.deadline_s} s'
            f'{"" if self._deadline.check_deadline else " (sim time: not checked)"}'
        )

    def destroy_node(self) -> None:
        """Destroy the node; the process gets its automatic garbage collector back."""
        self._gc.stop()
        super().destroy_node()

    # --- samples ----------------------------------------------------------------------------

    def _now_s(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _receipt_s(self, stamp: Time) -> float:
        """When a sample stamped ``stamp`` counts as received, on the watchdog's clock, s.

        On the wall clock: now. In simulated time: its stamp, the simulated moment it was sent
        (as ``replay`` times it). The node clock follows ``/clock``, another publisher's topic: its
        subscription may match after the samples' (discovery on a loaded machine), and a clock
        that jumps from 0 to the samples' time would make the received samples look 50 ms old.
        """
        return stamp_seconds(stamp) if self._sim_time else self._now_s()

    def _answer(
        self,
        header: Header,
        step: int,
        front: np.ndarray,
        true_slip: float,
        rear: np.ndarray | None = None,
    ) -> None:
        """Answer one sample with a ValveCommand (see the module docstring).

        ``front``: the (1,) WHEEL_SAMPLE_DTYPE array of the sample; ``rear``: the rear wheel's
        sample paired with it (None: no rear stream).
        """
        receipt_s = time.time()
        omega_radps = float(front[0]['speed_radps'])
        valid = bool(front[0]['valid'])
        kind = classify_step(step, self._last_step)
        if kind == StepKind.REPEAT:
            self._command_publisher.publish(self._last_answer)
            return
        if kind == StepKind.RESET:
            self._controller.reset()
            self._monitor.reset()
            self._deadline.restart_intervals()
            self._failsafe_step = None
        stamp_s = stamp_seconds(header.stamp)
        if self._monitor.check_sample(stamp_s, omega_radps, valid, self._receipt_s(header.stamp)):
            self._controller.step(stamp_s, front, rear, true_slip=true_slip)
            if valid:
                self._last_speed_radps = omega_radps
        else:
            self._controller.reset()
        if self._monitor.faulted or self._deadline.faulted or step == self._failsafe_step:
            command = COMMAND_APPLY
        else:
            command = self._controller.command
        self._last_command = ValveCommand(header=header, step=step, command=command)
        if kind != StepKind.STALE:
            self._last_step = step
            self._last_answer = self._last_command
        self._command_publisher.publish(self._last_command)
        # wall clock: from the sensor's stamp; sim time: the node's own part (deadline_monitor)
        start_s = stamp_s if self._deadline.check_deadline else receipt_s
        self._deadline.record(time.time() - start_s, receipt_s)
        self._report_fault_change()
        # right after a command, the next sample a period away: a due status, a due collection
        self._status_job.after_command()
        self._gc.after_command()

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

    def _fault(self) -> tuple[int, str]:
        """The active fault (code, text): the stream's, the plausibility gate's, the deadline's."""
        if not self._monitor.faulted and self._controller.implausible_fault:
            return (
                int(AbsStatus.FAULT_IMPLAUSIBLE_SAMPLE),
                'wheel-speed samples stay implausible (speed change beyond what a wheel can do)',
            )
        if self._monitor.faulted or not self._deadline.faulted:
            return self._monitor.fault_code, self._monitor.fault_text
        settings = self._deadline.settings
        return FAULT_DEADLINE_MISSED, (
            f'{self._deadline.window_misses} of the last {settings.deadline_window_samples} '
            f'commands later than deadline_s {settings.deadline_s}'
        )

    def _report_fault_change(self) -> None:
        code, text = self._fault()
        if code == self._last_fault_code:
            return
        self._last_fault_code = code
        if code != FAULT_NONE:
            self.get_logger().error(f'fault {fault_name(code)}: {text}; commanding APPLY')
        else:
            self.get_logger().info('fault cleared: control resumed')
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
    def deadline_monitor(self) -> DeadlineMonitor:
        """The deadline watch in use (read-only use: misses, fault, statistics)."""
        return self._deadline

    @property
    def gc_schedule(self) -> GcSchedule:
        """The garbage-collection schedule of :meth:`enter_hot_path`."""
        return self._gc

    @property
    def phase(self) -> int:
        """AbsStatus phase: FAULT while a fault is active, else the controller's."""
        faulted = self._monitor.faulted or self._deadline.faulted
        faulted = faulted or self._controller.implausible_fault
        return PHASE_FAULT if faulted else self._controller.phase

    def _status(self) -> AbsStatus:
        controller, monitor = self._controller, self._monitor
        fault_code, fault_text = self._fault()
        surface = controller.surface or str(self.get_parameter('surface').value)
        return AbsStatus(
            header=Header(stamp=self.get_clock().now().to_msg()),
            phase=self.phase,
            fault_code=fault_code,
            fault_text=fault_text,
            deadline_miss_count=self._deadline.miss_count,
            surface=surface,
            mode=controller.params.mode if controller.params.kind == 'cbm' else '',
            rear_reference=controller.rear_reference,
            friction_estimate=controller.friction_estimate,
            reference_speed_mps=controller.reference_speed_mps,
            slip_estimate=controller.slip_estimate,
            bike_deceleration_mps2=controller.bike_deceleration_mps2,
            last_release_cause=controller.last_release_cause,
            lift_off_protection_active=controller.lift_off_protection_active,
            implausible_sample_count=controller.implausible_sample_count,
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
        deadline = self._deadline.statistics()
        if status.phase == PHASE_FAULT:
            level, message = DiagnosticStatus.ERROR, f'fail-safe APPLY: {status.fault_text}'
        elif self._last_step is None:
            level, message = DiagnosticStatus.WARN, 'no wheel-speed sample received yet'
        elif self._deadline.warning:
            level = DiagnosticStatus.WARN
            message = (
                f'{deadline.window_misses} of the last {deadline.samples} commands later than '
                f'deadline_s {self._deadline.settings.deadline_s}'
            )
        else:
            level, message = DiagnosticStatus.OK, f'phase {PHASE_NAMES[status.phase]}'
        values = {
            'controller': self._controller.params.kind,
            'mode': status.mode,
            'rear_reference': str(status.rear_reference),
            'friction_estimate': f'{status.friction_estimate:.3f}',
            'slip_estimate': f'{status.slip_estimate:.3f}',
            'implausible_sample_count': str(status.implausible_sample_count),
            'phase': PHASE_NAMES[status.phase],
            'fault': fault_name(status.fault_code),
            'surface': status.surface,
            'wheel_speed_radps': f'{status.wheel_speed_radps:.4f}',
            'wheel_deceleration_mps2': f'{status.wheel_deceleration_mps2:.3f}',
            'reference_speed_mps': f'{self._controller.reference_speed_mps:.3f}',
            'release_count': str(status.release_count),
            'rejected_sample_count': str(status.rejected_sample_count),
            'last_command': COMMAND_NAMES[status.last_command],
            'last_step': str(self._last_step),
            'latency_p50_us': f'{deadline.latency_p50_us:.1f}',
            'latency_p99_us': f'{deadline.latency_p99_us:.1f}',
            'latency_max_us': f'{deadline.latency_max_us:.1f}',
            'interarrival_p99_us': f'{deadline.interarrival_p99_us:.1f}',
            'deadline_misses': str(deadline.deadline_misses),
            'deadline_window_misses': str(deadline.window_misses),
            'deadline_s': str(self._deadline.settings.deadline_s),
            'deadline_checked': str(self._deadline.check_deadline).lower(),
            'gc_collections': str(self._gc.collections),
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
        defaults = load_node_defaults()
        names = ('rear_timeout_s', 'rear_wait_s')
        require_keys(defaults.parameters, names, f'{defaults.path}:ros__parameters')
        rear_specs = [
            ParameterSpec(name, float(defaults.parameters[name]), DESCRIPTIONS[name], 0.001, 10.0)
            for name in names
        ]
        super().__init__(NODE_NAME, CBM_SETTINGS, rear_specs, defaults, **node_options)
        # the newest rear samples: (step, receipt time (_receipt_s), (1,) sample array)
        self._rear_samples: deque[tuple[int, float, np.ndarray]] = deque(maxlen=REAR_BUFFER)
        self._rear_present = False
        # lock-step: the front sample waiting for its rear (header, step, since: monotonic s)
        self._waiting_front: tuple[Header, int, float] | None = None
        # the waiting step the timer found overdue: answered at its next tick
        self._overdue_step: int | None = None
        if self._sim_time:  # lock-step: a front sample may wait for its rear
            self.create_timer(
                float(self.get_parameter('rear_wait_s').value) / 4.0,
                self._answer_overdue_front,
                clock=Clock(clock_type=ClockType.STEADY_TIME),
            )
        self.create_subscription(
            WheelSpeed, 'wheel/speed', self._on_wheel_speed, qos_profile_sensor_data
        )
        self.create_subscription(
            WheelSpeed, 'rear_wheel/speed', self._on_rear_wheel_speed, qos_profile_sensor_data
        )

    def _on_rear_wheel_speed(self, sample: WheelSpeed) -> None:
        rear = wheel_sample(0.0, valid=False)
        sample_from_message(sample, rear)
        self._rear_samples.append((int(sample.step), self._receipt_s(sample.header.stamp), rear))
        waiting = self._waiting_front
        if waiting is not None and waiting[1] == int(sample.step):
            self._waiting_front = None
            self._answer(waiting[0], waiting[1], self._front_sample, math.nan, rear)

    def _answer_waiting_front(self) -> None:
        """Answer the front sample still waiting for its rear, with the newest older rear."""
        header, step, _ = self._waiting_front
        self._waiting_front = None
        self._answer(header, step, self._front_sample, math.nan, self._rear_for(step, header.stamp))

    def _answer_overdue_front(self) -> None:
        """Steady-clock timer (lock-step only): the rear of a step did not come in rear_wait_s.

        Answered at the tick after the one that finds the wait overdue: a node that stalled
        (a loaded machine) wakes with the timer and the rear sample ready at once, and rclpy's
        executors may run the timer first (SingleThreadedExecutor always does). The rear sample
        that came in during the stall is taken in between, so the stall is not the rear's delay.
        """
        waiting = self._waiting_front
        if waiting is None or (
            time.monotonic() - waiting[2] < float(self.get_parameter('rear_wait_s').value)
        ):
            return
        if self._overdue_step == waiting[1]:
            self._answer_waiting_front()
        else:
            self._overdue_step = waiting[1]

    def _rear_for(self, step: int, stamp: Time) -> np.ndarray | None:
        """The rear sample paired with front step ``step`` stamped ``stamp``, or None.

        The newest rear sample with a step at most the front's (in lock-step the rear is
        published before the front of the same step), else the newest; none received within
        ``rear_timeout_s`` before the front (:meth:`_receipt_s`): the rear stream is absent.
        """
        timeout_s = float(self.get_parameter('rear_timeout_s').value)
        now_s = self._receipt_s(stamp)
        chosen = None
        for rear_step, arrived_s, rear in reversed(self._rear_samples):
            if now_s - arrived_s > timeout_s:
                break
            if chosen is None or rear_step <= step:
                chosen = rear
                if rear_step <= step:
                    break
        present = chosen is not None
        if present != self._rear_present:
            self._rear_present = present
            if present:
                self.get_logger().info('rear wheel-speed stream present: rear reference speed')
            else:
                self.get_logger().warning('no rear wheel-speed stream: front-only reference speed')
        return chosen

    def _on_wheel_speed(self, sample: WheelSpeed) -> None:
        step = int(sample.step)
        if self._waiting_front is not None:
            if self._waiting_front[1] == step:
                return  # a retransmission of the sample that waits for its rear
            self._answer_waiting_front()  # a newer front came first: answer the old one now
        sample_from_message(sample, self._front_sample)
        rear = self._rear_for(step, sample.header.stamp)
        if self._sim_time and rear is not None and self._rear_samples[-1][0] == step - 1:
            self._waiting_front = (sample.header, step, time.monotonic())
            return
        self._answer(sample.header, step, self._front_sample, math.nan, rear)


def fault_name(code: int) -> str:
    """Name of an AbsStatus fault code (the stream's of fault_monitor, or the deadline's)."""
    return 'DEADLINE_MISSED' if code == FAULT_DEADLINE_MISSED else FAULT_NAMES[code]


def start_cbm_node() -> CbmNode:
    """A :class:`CbmNode` in its hot-path set-up (what ``main()`` runs)."""
    node = CbmNode()
    node.enter_hot_path()
    return node


def main(args: list[str] | None = None) -> int:
    """Run the ``cbm`` node; returns its exit code (2 on bad parameters)."""
    return run_node(start_cbm_node, NODE_NAME, args)


if __name__ == '__main__':
    sys.exit(main())
