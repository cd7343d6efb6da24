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

Parameters: those of ``config/valves.yaml`` (defaults from there).
"""

from __future__ import annotations

import sys

import numpy as np
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter
from std_msgs.msg import Header

from ebike_abs_controller.commands import (
    COMMAND_APPLY,
    COMMAND_HOLD,
    COMMAND_RELEASE,
)
from ebike_abs_controller.config import from_mapping
from ebike_abs_controller.node_params import (
    LockstepAnswers,
    ParameterValue,
    build_changed,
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

        # reliable and deep (stream_qos): no state lost to a recorder that falls behind
        publisher = self.create_publisher(ValveState, 'abs/valve_state', stream_qos(True))
        self.answers = LockstepAnswers(publisher, self._reset)
        self.create_subscription(ValveCommand, 'abs/valve_command', self._on_command, 10)
        self.add_on_set_parameters_callback(self._check_parameters)

    def _build(self, values: dict[str, ParameterValue]) -> np.ndarray:
        valve_values = {name: values[name] for name in VALVE_DESCRIPTIONS}
        return from_mapping(vt.ValveParams, valve_values, f'{NODE_NAME} parameters').as_array()

    def _check_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        result, built = build_changed(self, self._specs, self._build, parameters)
        if result.successful:
            self._pending = built
        return result

    def _on_command(self, command: ValveCommand) -> None:
        if not self.answers.admit(command.step):
            return
        code = command.command
        if code not in COMMANDS:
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
        row = self._state[0]
        message = ValveState(
            header=Header(stamp=command.header.stamp, frame_id=command.header.frame_id),
            step=command.step,
            command=code,
            hold_valve_open=bool(hold_open),
            release_valve_open=bool(release_open),
            hold_valve_last_switch=seconds_stamp(row[vt.V_HOLD_SWITCHED_S]),
            release_valve_last_switch=seconds_stamp(row[vt.V_RELEASE_SWITCHED_S]),
            switch_count=int(row[vt.V_SWITCH_COUNT]),
            refused_switch_count=int(row[vt.V_REFUSED_COUNT]),
        )
        self.answers.answer(command.step, message)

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
