"""ROS 2 node ``wheel_speed_sensor``: the wheel-speed sensor between the plant and the controller.

Subscribes ``plant/state`` (ebike_abs_msgs/PlantState) with sensor-data QoS (best effort: it
matches the plant's reliable and best-effort publishers alike) and publishes ``wheel/speed``
(ebike_abs_msgs/WheelSpeed) with the plant's stream QoS
(:func:`ebike_abs_controller.node_params.stream_qos`): with ``reliable_streams: true`` (the
default, for a plant in lock-step) RELIABLE keep-last ``STREAM_DEPTH`` (5000), so that a
recorder gets every sample; with ``false`` (for a plant in real-time mode, which publishes best
effort) DESIGN.md's sensor-data QoS. ``reliable_streams`` is read-only: the QoS is fixed when
the node starts. Names are relative to the node's namespace.

On each state it calls :func:`ebike_abs_plant.wheel_speed_sensor.sample_sensor` with the state's
true ``wheel_speed_radps`` and ``wheel_angle_rad`` at the state's stamp, and publishes the
measurement with the state's ``step`` and stamp and the raw tone-wheel fields
(:func:`~ebike_abs_plant.wheel_speed_sensor.sensor_fields`).

Idempotent for the lock-step handshake: a state with the same step as the last one processed (the
plant re-sends state k until it is answered) is answered with the previous WheelSpeed again
without touching the sensor state; a step going back to 0 (a new episode) resets the sensor; an
older step is dropped. Parameter changes are validated at once and take effect at the next reset.

Parameters: those of ``config/sensor.yaml`` (defaults from there), ``seed`` (default: the
``seed`` of ``config/simulation.yaml``) and ``reliable_streams``.
"""

from __future__ import annotations

import sys

import numpy as np
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import qos_profile_sensor_data
from std_msgs.msg import Header

from ebike_abs_controller.config import from_mapping
from ebike_abs_controller.node_params import (
    SEED_MAX,
    STREAM_DEPTH,
    LockstepAnswers,
    ParameterSpec,
    ParameterValue,
    build_changed,
    dataclass_specs,
    declare_parameters,
    refuse,
    run_node,
    stamp_seconds,
    stream_qos,
)
from ebike_abs_msgs.msg import PlantState, WheelSpeed
from ebike_abs_plant.scenario import load_simulation_settings
from ebike_abs_plant.wheel_speed_sensor import (
    MODES,
    SensorParams,
    initial_sensor_state,
    load_sensor_params,
    sample_sensor,
    sensor_fields,
)

NODE_NAME = 'wheel_speed_sensor'
SENSOR_DESCRIPTIONS = {
    'mode': 'ideal: the true wheel speed (+ optional noise); tone_wheel: speed from tooth-edge '
    'timing, quantised and stale at low speed',
    'sample_rate_hz': 'sample rate, Hz: one sample per plant state; the unit of latency_s',
    'teeth_per_revolution': 'tone-wheel tooth count',
    'edge_timer_resolution_s': 'tone wheel: tooth-edge timestamp resolution, s',
    'edge_jitter_s': 'tone wheel: standard deviation of the tooth-edge timing noise, s',
    'latency_s': 'output delay, s (rounded to whole sample periods)',
    'speed_noise_radps': 'ideal mode: standard deviation of white speed noise, rad/s',
}
SENSOR_MAXIMA = {'sample_rate_hz': 1.0e6}
RELIABLE_STREAMS = 'reliable_streams'


class WheelSpeedSensorNode(Node):
    """The ``wheel_speed_sensor`` node (see the module docstring).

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
        seed = load_simulation_settings().default_scenario.seed
        specs = [
            *dataclass_specs(
                SensorParams,
                load_sensor_params(),
                SENSOR_DESCRIPTIONS,
                maxima=SENSOR_MAXIMA,
                choices={'mode': MODES},
            ),
            ParameterSpec('seed', seed, 'sensor-noise seed', 0, SEED_MAX),
            ParameterSpec(
                RELIABLE_STREAMS,
                True,
                f'publish wheel/speed reliable (keep-last {STREAM_DEPTH}; for a plant in '
                "lock-step) so that a recorder gets every sample; false: DESIGN.md's sensor-data "
                'QoS (best effort); read-only',
            ),
        ]
        self._specs = {spec.name: spec for spec in specs}
        self._sensor, self._sensor_array = self._build(declare_parameters(self, specs))
        self._pending: tuple[SensorParams, np.ndarray] | None = None
        self._state = initial_sensor_state(1)
        # compile the kernel now, not on the first sample of the handshake
        sample_sensor(0, initial_sensor_state(1), 0.0, 0.0, 0.0, self._sensor_array)

        reliable = self.get_parameter(RELIABLE_STREAMS).value
        publisher = self.create_publisher(WheelSpeed, 'wheel/speed', stream_qos(reliable))
        self.answers = LockstepAnswers(publisher, self._reset)
        self.create_subscription(PlantState, 'plant/state', self._on_state, qos_profile_sensor_data)
        self.add_on_set_parameters_callback(self._check_parameters)

    @property
    def sensor(self) -> SensorParams:
        """Sensor settings in use (changes apply from the next reset)."""
        return self._sensor

    def _build(self, values: dict[str, ParameterValue]) -> tuple[SensorParams, np.ndarray]:
        sensor_values = {name: values[name] for name in SENSOR_DESCRIPTIONS}
        sensor = from_mapping(SensorParams, sensor_values, f'{NODE_NAME} parameters')
        return sensor, sensor.as_array(int(values['seed']))

    def _check_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        if any(parameter.name == RELIABLE_STREAMS for parameter in parameters):
            return refuse(
                f'{RELIABLE_STREAMS} is read-only: the QoS of wheel/speed is fixed at start'
            )
        result, built = build_changed(self, self._specs, self._build, parameters)
        if result.successful:
            self._pending = built
        return result

    def _on_state(self, state: PlantState) -> None:
        if not self.answers.admit(state.step):
            return
        speed_radps, valid = sample_sensor(
            0,
            self._state,
            state.wheel_speed_radps,
            state.wheel_angle_rad,
            stamp_seconds(state.header.stamp),
            self._sensor_array,
        )
        tone_wheel = self._sensor.mode == 'tone_wheel'
        message = WheelSpeed(
            header=Header(stamp=state.header.stamp, frame_id=state.header.frame_id),
            step=state.step,
            wheel_speed_radps=float(speed_radps),
            valid=bool(valid),
            teeth_per_revolution=self._sensor.teeth_per_revolution if tone_wheel else 0,
            **sensor_fields(self._state[0]),
        )
        self.answers.answer(state.step, message)

    def _reset(self) -> None:
        if self._pending is not None:
            self._sensor, self._sensor_array = self._pending
            self._pending = None
        self._state = initial_sensor_state(1)


def main(args: list[str] | None = None) -> int:
    """Run the wheel_speed_sensor node; returns its exit code (2 on bad input)."""
    return run_node(WheelSpeedSensorNode, NODE_NAME, args)


if __name__ == '__main__':
    sys.exit(main())
