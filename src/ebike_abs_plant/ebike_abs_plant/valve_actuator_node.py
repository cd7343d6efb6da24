"""ROS 2 node ``valve_actuator``: the modulator's two solenoid valves (thesis section 2.5).

Subscribes ``abs/valve_command`` (ebike_abs_msgs/ValveCommand) and publishes ``abs/valve_state``
(ebike_abs_msgs/ValveState), both reliable with depth 10 (names relative to the node's namespace).
Each command goes through :func:`ebike_abs_plant.valve_timing.update_valves` at the command's
stamp (the switching-rate limit and the opening/closing delays); the state published carries the
command's ``step`` and stamp, the valve states that hold from that time on, when each valve last
changed state and the switch and refused-switch counts.

Idempotent for the lock-step handshake: a command with the same step as the last one processed is
answered with the previous ValveState again without touching the valve state; a step going back to
0 (a new episode) resets the valves; an older step is dropped. A command code that is not APPLY,
HOLD or RELEASE is logged as an error and acted on as APPLY, the de-energised state of a real
modulator. Parameter changes are validated at once and take effect at the next reset.

Modulator fail-safe (wall-clock mode, ``use_sim_time: false``, as on a bike): when no valid
command has arrived for ``command_timeout_s`` (receipt time, steady clock, checked by a timer
four times per timeout), both valves are de-energised at once
(:func:`~ebike_abs_plant.valve_timing.de_energise_valves`: hold open, release closed, i.e. plain
rider braking), that ValveState is published immediately with ``fail_safe: true`` (and again for
a re-sent step), and the fault is reported on ``/diagnostics`` (ERROR; OK again once it clears,
and every second). The next valid command (a new step with a known code) ends it. Its time base is
the commands' stamps: the fail-safe happens at the last command's stamp plus the time since it
came. In lock-step simulation (``use_sim_time: true``) there is no such timer: time only moves
when the plant's handshake moves it, and a controller that stops answering makes the plant fail
its lock-step timeout instead.

Parameters: those of ``config/valves.yaml`` (defaults from there) and ``command_timeout_s``
(default from the installed ``config/valve_actuator.params.yaml``).
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.parameter import Parameter
from std_msgs.msg import Header

from ebike_abs_controller.commands import (
    COMMAND_APPLY,
    COMMAND_HOLD,
    COMMAND_RELEASE,
)
from ebike_abs_controller.config import bounded, config_path, from_mapping
from ebike_abs_controller.controller import load_ros_parameters
from ebike_abs_controller.node_params import (
    LockstepAnswers,
    ParameterValue,
    build_changed,
    changed_values,
    dataclass_specs,
    declare_parameters,
    run_node,
    seconds_stamp,
    stamp_seconds,
    stream_qos,
)
from ebike_abs_msgs.msg import ValveCommand, ValveState
from ebike_abs_plant import valve_timing as vt

NODE_NAME = 'valve_actuator'
VALVE_DESCRIPTIONS = {
    'max_switch_rate_hz': 'each valve changes state at most this often, Hz (50: 20 ms apart)',
    'hold_close_delay_s': 'hold (inlet) valve closing time, s',
    'hold_open_delay_s': 'hold (inlet) valve opening time, s',
    'release_open_delay_s': 'release (outlet) valve opening time, s',
    'release_close_delay_s': 'release (outlet) valve closing time, s',
}
VALVE_MAXIMA = {'max_switch_rate_hz': 1.0e4}
COMMANDS = (COMMAND_APPLY, COMMAND_HOLD, COMMAND_RELEASE)
PARAMS_FILE = 'valve_actuator.params.yaml'
FAIL_SAFE_DESCRIPTIONS = {
    'command_timeout_s': (
        'wall-clock mode: de-energise the valves (hold open, release closed) when no valid '
        'command came for this long, s'
    ),
}
WATCHDOG_CHECKS_PER_TIMEOUT = 4  # the silence is noticed within 1.25 command_timeout_s
DIAGNOSTICS_PERIOD_S = 1.0


@dataclass(frozen=True)
class FailSafeSettings:
    """The modulator driver's command watchdog (``config/valve_actuator.params.yaml``).

    Attributes
    ----------
    command_timeout_s : float
        Longest silence of the controller tolerated in wall-clock mode (10 ms: ten samples).
    """

    command_timeout_s: float = bounded(0.0, 10.0, strict_min=True)


def load_fail_safe_settings() -> FailSafeSettings:
    """The :class:`FailSafeSettings` of the installed ``valve_actuator.params.yaml``."""
    path = config_path(vt.PACKAGE, PARAMS_FILE)
    parameters = load_ros_parameters(path)
    values = {name: parameters.get(name) for name in FAIL_SAFE_DESCRIPTIONS}
    return from_mapping(FailSafeSettings, values, f'{path}:ros__parameters')


class ValveActuatorNode(Node):
    """The ``valve_actuator`` node (see the module docstring).

    Parameters
    ----------
    **node_options
        Passed to :class:`rclpy.node.Node` (``context``, ``namespace``, ``parameter_overrides``...).

    Raises
    ------
    ConfigError
        A config file or a parameter is invalid (the message names the value).
    """

    def __init__(self, **node_options) -> None:
        super().__init__(NODE_NAME, **node_options)
        self.exit_code = 0
        specs = dataclass_specs(
            vt.ValveParams, vt.load_valve_params(), VALVE_DESCRIPTIONS, maxima=VALVE_MAXIMA
        )
        self._specs = {spec.name: spec for spec in specs}
        self._valve_array = self._build(declare_parameters(self, specs))
        self._pending: np.ndarray | None = None
        self._state = vt.initial_valve_state(1)
        self.invalid_command_count = 0
        # compile the kernel now, not on the first command of the handshake
        vt.update_valves(0, vt.initial_valve_state(1), COMMAND_APPLY, 0.0, self._valve_array)

        fail_safe_specs = dataclass_specs(
            FailSafeSettings, load_fail_safe_settings(), FAIL_SAFE_DESCRIPTIONS
        )
        self._fail_safe_specs = {spec.name: spec for spec in fail_safe_specs}
        self._fail_safe_settings = from_mapping(
            FailSafeSettings,
            declare_parameters(self, fail_safe_specs),
            f'{NODE_NAME} parameters',
        )
        self.fail_safe = False
        self.fail_safe_count = 0
        self._last_receipt_s: float | None = None  # steady clock, last valid command
        self._last_command_stamp_s = 0.0
        self._last_code = COMMAND_APPLY

        # reliable and deep (stream_qos): no state lost to a recorder that falls behind
        publisher = self.create_publisher(ValveState, 'abs/valve_state', stream_qos(True))
        self.answers = LockstepAnswers(publisher, self._reset)
        self.create_subscription(ValveCommand, 'abs/valve_command', self._on_command, 10)
        self.add_on_set_parameters_callback(self._check_parameters)
        self.wall_clock = not self.get_parameter('use_sim_time').value
        self._watchdog = None
        if self.wall_clock:
            self._diagnostics_publisher = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
            self._steady_clock = Clock(clock_type=ClockType.STEADY_TIME)
            self._create_watchdog()
            self.create_timer(
                DIAGNOSTICS_PERIOD_S, self._publish_diagnostics, clock=self._steady_clock
            )

    def _build(self, values: dict[str, ParameterValue]) -> np.ndarray:
        valve_values = {name: values[name] for name in VALVE_DESCRIPTIONS}
        return from_mapping(vt.ValveParams, valve_values, f'{NODE_NAME} parameters').as_array()

    def _check_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        result, built = build_changed(self, self._specs, self._build, parameters)
        if not result.successful:
            return result
        changed = changed_values(parameters, self._fail_safe_specs)
        if changed:
            result, settings = build_changed(
                self,
                self._fail_safe_specs,
                lambda values: from_mapping(FailSafeSettings, values, f'{NODE_NAME} parameters'),
                parameters,
            )
            if not result.successful:
                return result
            self._fail_safe_settings = settings  # takes effect at once
            if self._watchdog is not None:
                self.destroy_timer(self._watchdog)
                self._create_watchdog()
        self._pending = built
        return result

    def _create_watchdog(self) -> None:
        period_s = self._fail_safe_settings.command_timeout_s / WATCHDOG_CHECKS_PER_TIMEOUT
        self._watchdog = self.create_timer(period_s, self._check_silence, clock=self._steady_clock)

    def _on_command(self, command: ValveCommand) -> None:
        if not self.answers.admit(command.step):
            return
        code = command.command
        if code in COMMANDS:
            self._last_receipt_s = time.monotonic()
            self._last_command_stamp_s = stamp_seconds(command.header.stamp)
            self._last_code = code
            if self.fail_safe:
                self.fail_safe = False
                self.get_logger().info(
                    f'valve command of step {command.step} received: fail-safe ended'
                )
                self._publish_diagnostics()
        else:
            self.invalid_command_count += 1
            self.get_logger().error(
                f'valve command {code} of step {command.step} is not APPLY ({COMMAND_APPLY}), '
                f'HOLD ({COMMAND_HOLD}) or RELEASE ({COMMAND_RELEASE}): acting as APPLY '
                '(valves de-energised)'
            )
            code = COMMAND_APPLY
        hold_open, release_open = vt.update_valves(
            0, self._state, code, stamp_seconds(command.header.stamp), self._valve_array
        )
        message = self._valve_state(command.header, command.step, code, hold_open, release_open)
        self.answers.answer(command.step, message)

    def _valve_state(
        self, header: Header, step: int, code: int, hold_open: bool, release_open: bool
    ) -> ValveState:
        row = self._state[0]
        return ValveState(
            header=Header(stamp=header.stamp, frame_id=header.frame_id),
            step=step,
            command=code,
            hold_valve_open=bool(hold_open),
            release_valve_open=bool(release_open),
            hold_valve_last_switch=seconds_stamp(row[vt.V_HOLD_SWITCHED_S]),
            release_valve_last_switch=seconds_stamp(row[vt.V_RELEASE_SWITCHED_S]),
            switch_count=int(row[vt.V_SWITCH_COUNT]),
            refused_switch_count=int(row[vt.V_REFUSED_COUNT]),
            fail_safe=self.fail_safe,
        )

    def _check_silence(self) -> None:
        """Wall-clock watchdog: de-energise the valves once the commands stopped (docstring)."""
        if self.fail_safe or self._last_receipt_s is None:
            return
        silence_s = time.monotonic() - self._last_receipt_s
        timeout_s = self._fail_safe_settings.command_timeout_s
        if silence_s <= timeout_s:
            return
        self.fail_safe = True
        self.fail_safe_count += 1
        time_s = self._last_command_stamp_s + silence_s
        hold_open, release_open = vt.de_energise_valves(0, self._state, time_s)
        last = self.answers.last_message
        header = Header(stamp=seconds_stamp(time_s), frame_id=last.header.frame_id)
        message = self._valve_state(
            header, self.answers.last_step, self._last_code, hold_open, release_open
        )
        self.answers.answer(self.answers.last_step, message)  # a re-sent step gets this too
        self.get_logger().error(
            f'no valve command for {silence_s * 1e3:.1f} ms (command_timeout_s {timeout_s}): '
            'valves de-energised, hold open and release closed (rider braking)'
        )
        self._publish_diagnostics()

    def _publish_diagnostics(self) -> None:
        if self.fail_safe:
            level = DiagnosticStatus.ERROR
            message = (
                'fail-safe: no valve command within command_timeout_s '
                f'{self._fail_safe_settings.command_timeout_s}; valves de-energised'
            )
        elif self._last_receipt_s is None:
            level, message = DiagnosticStatus.WARN, 'no valve command received yet'
        else:
            level, message = DiagnosticStatus.OK, 'commands on time'
        row = self._state[0]
        values = {
            'fail_safe': str(self.fail_safe).lower(),
            'fail_safe_count': str(self.fail_safe_count),
            'command_timeout_s': str(self._fail_safe_settings.command_timeout_s),
            'hold_valve_open': str(row[vt.V_HOLD_OPEN] > 0.5).lower(),
            'release_valve_open': str(row[vt.V_RELEASE_OPEN] > 0.5).lower(),
            'last_step': str(self.answers.last_step),
            'invalid_command_count': str(self.invalid_command_count),
        }
        status = DiagnosticStatus(
            level=level,
            name=f'{self.get_name()}: valve modulator',
            message=message,
            hardware_id='modulator',
            values=[KeyValue(key=key, value=value) for key, value in values.items()],
        )
        self._diagnostics_publisher.publish(
            DiagnosticArray(header=Header(stamp=self.get_clock().now().to_msg()), status=[status])
        )

    def _reset(self) -> None:
        if self._pending is not None:
            self._valve_array = self._pending
            self._pending = None
        self._state = vt.initial_valve_state(1)


def main(args: list[str] | None = None) -> int:
    """Run the valve_actuator node; returns its exit code (2 on bad input)."""
    return run_node(ValveActuatorNode, NODE_NAME, args)


if __name__ == '__main__':
    sys.exit(main())
