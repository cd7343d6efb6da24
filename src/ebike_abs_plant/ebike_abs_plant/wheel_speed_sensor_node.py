"""ROS 2 node ``wheel_speed_sensor``: the wheel-speed sensors between the plant and the controller.

One node measures both wheels, so that their order is guaranteed. Subscribes ``plant/state``
(ebike_abs_msgs/PlantState) with sensor-data QoS (best effort: it matches the plant's reliable and
best-effort publishers alike) and, for each state, publishes ``rear_wheel/speed`` first (unless
``rear_sensor`` is false) and then ``wheel/speed`` (the front wheel), both
ebike_abs_msgs/WheelSpeed with the state's stamp and ``step``, with the plant's stream QoS
(:func:`ebike_abs_controller.node_params.stream_qos`): with ``reliable_streams: true`` (the
default, for a plant in lock-step) RELIABLE keep-last ``STREAM_DEPTH`` (5000), so that a
recorder gets every sample; with ``false`` (for a plant in real-time mode, which publishes best
effort) DESIGN.md's sensor-data QoS. ``reliable_streams`` is read-only: the QoS is fixed when
the node starts. Names are relative to the node's namespace.

On each state it calls :func:`ebike_abs_plant.wheel_speed_sensor.sample_sensor` for the rear
wheel (``rear_wheel_speed_radps``, ``rear_wheel_angle_rad``; its own sensor state and the seed
:func:`~ebike_abs_plant.wheel_speed_sensor.rear_sensor_seed` of ``seed``) and then for the front
wheel (``wheel_speed_radps``, ``wheel_angle_rad``) at the state's stamp, in the batch runner's
order, and publishes each measurement with the raw tone-wheel fields
(:func:`~ebike_abs_plant.wheel_speed_sensor.sensor_fields`).

Idempotent for the lock-step handshake: a state with the same step as the last one processed (the
plant re-sends state k until it is answered) is answered with the previous WheelSpeed again
without touching the sensor state; a step going back to 0 (a new episode) resets the sensor; an
older step is dropped. Parameter changes are validated at once and take effect at the next reset.

Parameters: those of ``config/sensor.yaml`` (defaults from there; the same for both wheels),
``seed`` (default: the ``seed`` of ``config/simulation.yaml``), ``reliable_streams`` and
``rear_sensor`` (default: ``rear_sensor`` of ``config/simulation.yaml``; false: a bike without
a rear sensor, no ``rear_wheel/speed`` publisher at all). The last two are read-only.
"""

from __future__ import annotations

import sys

import numpy as np
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.publisher import Publisher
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
    rear_sensor_seed,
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
REAR_SENSOR = 'rear_sensor'
READ_ONLY = (RELIABLE_STREAMS, REAR_SENSOR)


class RearThenFront:
    """Publisher of one lock-step answer, a (rear, front) pair: the rear sample first.

    ``rear`` is None when the node has no rear sensor.
    """

    def __init__(self, rear: Publisher | None, front: Publisher) -> None:
        self._rear = rear
        self._front = front

    def publish(self, answer: tuple[WheelSpeed | None, WheelSpeed]) -> None:
        """Publish the rear sample (if any), then the front one."""
        rear, front = answer
        if rear is not None and self._rear is not None:
            self._rear.publish(rear)
        self._front.publish(front)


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
        default_scenario = load_simulation_settings().default_scenario
        seed = default_scenario.seed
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
            ParameterSpec(
                REAR_SENSOR,
                default_scenario.rear_sensor,
                'the bike has a rear wheel-speed sensor: publish rear_wheel/speed before '
                'wheel/speed (false: front only, no rear_wheel/speed publisher); read-only',
            ),
        ]
        self._specs = {spec.name: spec for spec in specs}
        self._sensor, self._sensor_array, self._rear_sensor_array = self._build(
            declare_parameters(self, specs)
        )
        self._pending: tuple[SensorParams, np.ndarray, np.ndarray] | None = None
        self._state = initial_sensor_state(1)
        self._rear_state = initial_sensor_state(1)
        # compile the kernel now, not on the first sample of the handshake
        sample_sensor(0, initial_sensor_state(1), 0.0, 0.0, 0.0, self._sensor_array)

        qos = stream_qos(self.get_parameter(RELIABLE_STREAMS).value)
        self.rear_sensor = bool(self.get_parameter(REAR_SENSOR).value)
        rear = (
            self.create_publisher(WheelSpeed, 'rear_wheel/speed', qos) if self.rear_sensor else None
        )
        front = self.create_publisher(WheelSpeed, 'wheel/speed', qos)
        self.answers = LockstepAnswers(RearThenFront(rear, front), self._reset)
        self.create_subscription(PlantState, 'plant/state', self._on_state, qos_profile_sensor_data)
        self.add_on_set_parameters_callback(self._check_parameters)

    @property
    def sensor(self) -> SensorParams:
        """Sensor settings in use (changes apply from the next reset)."""
        return self._sensor

    def _build(
        self, values: dict[str, ParameterValue]
    ) -> tuple[SensorParams, np.ndarray, np.ndarray]:
        sensor_values = {name: values[name] for name in SENSOR_DESCRIPTIONS}
        sensor = from_mapping(SensorParams, sensor_values, f'{NODE_NAME} parameters')
        seed = int(values['seed'])
        return sensor, sensor.as_array(seed), sensor.as_array(rear_sensor_seed(seed))

    def _check_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        for parameter in parameters:
            if parameter.name in READ_ONLY:
                return refuse(
                    f'{parameter.name} is read-only: the wheel-speed publishers are fixed at start'
                )
        result, built = build_changed(self, self._specs, self._build, parameters)
        if result.successful:
            self._pending = built
        return result

    def _on_state(self, state: PlantState) -> None:
        if not self.answers.admit(state.step):
            return
        rear = None
        if self.rear_sensor:
            rear = self._measure(
                state,
                self._rear_state,
                state.rear_wheel_speed_radps,
                state.rear_wheel_angle_rad,
                self._rear_sensor_array,
            )
        front = self._measure(
            state, self._state, state.wheel_speed_radps, state.wheel_angle_rad, self._sensor_array
        )
        self.answers.answer(state.step, (rear, front))

    def _measure(
        self,
        state: PlantState,
        sensor_state: np.ndarray,
        speed_radps: float,
        angle_rad: float,
        sensor_array: np.ndarray,
    ) -> WheelSpeed:
        """Sample one wheel of ``state`` and build its WheelSpeed (stamp and step of ``state``)."""
        measured_radps, valid = sample_sensor(
            0, sensor_state, speed_radps, angle_rad, stamp_seconds(state.header.stamp), sensor_array
        )
        tone_wheel = self._sensor.mode == 'tone_wheel'
        return WheelSpeed(
            header=Header(stamp=state.header.stamp, frame_id=state.header.frame_id),
            step=state.step,
            wheel_speed_radps=float(measured_radps),
            valid=bool(valid),
            teeth_per_revolution=self._sensor.teeth_per_revolution if tone_wheel else 0,
            **sensor_fields(sensor_state[0]),
        )

    def _reset(self) -> None:
        if self._pending is not None:
            self._sensor, self._sensor_array, self._rear_sensor_array = self._pending
            self._pending = None
        self._state = initial_sensor_state(1)
        self._rear_state = initial_sensor_state(1)


def main(args: list[str] | None = None) -> int:
    """Run the wheel_speed_sensor node; returns its exit code (2 on bad input)."""
    return run_node(WheelSpeedSensorNode, NODE_NAME, args)


if __name__ == '__main__':
    sys.exit(main())
