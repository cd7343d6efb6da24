"""In-process tests of the ``plant``, ``wheel_speed_sensor`` and ``valve_actuator`` nodes.

Real rclpy and real interfaces in a private context (conftest ``ros_context``); the test's own
node plays the rest of the graph. Best-effort messages can be lost even on loopback, so every
request is re-sent until answered: the nodes under test must treat a re-sent step idempotently.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
    qos_profile_sensor_data,
)
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64
from std_srvs.srv import Trigger

from ebike_abs_controller.commands import (
    COMMAND_APPLY,
    COMMAND_RELEASE,
)
from ebike_abs_controller.config import ConfigError
from ebike_abs_controller.node_params import (
    StepKind,
    classify_step,
    make_executor,
    request_stop,
    seconds_stamp,
    spin,
    stamp_seconds,
    stop_requested,
)
from ebike_abs_msgs.msg import PlantState, ValveCommand, ValveState, WheelSpeed
from ebike_abs_plant import bike_dynamics as bd
from ebike_abs_plant import valve_timing as vt
from ebike_abs_plant.plant_node import (
    EXIT_LOCKSTEP_TIMEOUT,
    STREAM_DEPTH,
    Phase,
    PlantEpisode,
    PlantModels,
    PlantNode,
    stream_qos,
)
from ebike_abs_plant.valve_actuator_node import ValveActuatorNode
from ebike_abs_plant.wheel_speed_sensor import (
    initial_sensor_state,
    rear_sensor_seed,
    sample_sensor,
)
from ebike_abs_plant.wheel_speed_sensor_node import WheelSpeedSensorNode
from ros_helpers import assert_messages_equal, private_context, spin_until, wait_for_match

PERIOD_S = 0.001
TIMEOUT_S = 10.0
RESEND_S = 0.2


@pytest.fixture
def add_node(ros_executor):
    """Add a node under test to the executor; destroy it after the test."""
    nodes = []

    def add(node):
        nodes.append(node)
        ros_executor.add_node(node)
        return node

    yield add
    for node in nodes:
        ros_executor.remove_node(node)
        node.destroy_node()


def overrides(**values) -> list[Parameter]:
    return [Parameter(name, value=value) for name, value in values.items()]


def request(executor, publish, answered, what: str) -> None:
    """``publish()`` until ``answered()`` (a lost best-effort message is simply re-sent)."""
    deadline = time.monotonic() + TIMEOUT_S
    while time.monotonic() < deadline:
        publish()
        if spin_until(executor, answered, RESEND_S):
            return
    raise AssertionError(f'no answer to {what} within {TIMEOUT_S} s')


def spin_for(executor, duration_s: float) -> None:
    spin_until(executor, lambda: False, duration_s)


# ---------------------------------------------------------------- parameters


def test_classify_step():
    assert classify_step(0, None) is StepKind.RESET
    assert classify_step(7, None) is StepKind.RESET
    assert classify_step(4, 4) is StepKind.REPEAT
    assert classify_step(0, 0) is StepKind.REPEAT
    assert classify_step(0, 9) is StepKind.RESET
    assert classify_step(3, 9) is StepKind.STALE
    assert classify_step(10, 9) is StepKind.NEW


def test_stamps_round_trip():
    assert stamp_seconds(seconds_stamp(12.345678901)) == pytest.approx(12.345678901, abs=1e-9)
    assert seconds_stamp(-math.inf).sec == 0 and seconds_stamp(-math.inf).nanosec == 0


@pytest.mark.parametrize(
    ('node_type', 'values', 'message'),
    [
        (PlantNode, {'initial_speed_kmh': 130.0}, r'initial_speed_kmh = 130.0 is out of its range'),
        (PlantNode, {'surface': 'mud'}, r"surface = 'mud' is not one of"),
        (PlantNode, {'road_class': 'Z'}, r"road_class = 'Z' is not one of"),
        (PlantNode, {'lever_pressure_bar': 70}, r'lever_pressure_bar: .*decimal point'),
        (PlantNode, {'seed': -1}, r'seed = -1 is out of its range \[0, 2147483647\]'),
        (PlantNode, {'retransmit_period_s': 0.0}, r'retransmit_period_s = 0.0 is out of'),
        (PlantNode, {'stop_speed_kmh': 30.0}, r'stop_speed_kmh 30.0 must be below'),
        (PlantNode, {'mu_jumps': '3.0:ice,1.0:wet'}, r'mu jump at 1.0 m: positions must increase'),
        (PlantNode, {'mode': 'realtime', 'use_sim_time': True}, r'use_sim_time false'),
        (WheelSpeedSensorNode, {'teeth_per_revolution': 0}, r'teeth_per_revolution = 0 is out'),
        (WheelSpeedSensorNode, {'mode': 'optical'}, r"mode = 'optical' is not one of"),
        (WheelSpeedSensorNode, {'latency_s': 0.5}, r'latency_s 0.5 exceeds 32 sample periods'),
        (ValveActuatorNode, {'max_switch_rate_hz': 0.0}, r'max_switch_rate_hz: 0.0 must be'),
        (ValveActuatorNode, {'hold_close_delay_s': 2.0}, r'hold_close_delay_s = 2.0 is out'),
    ],
)
def test_bad_parameter_at_declaration_fails_clearly(ros_context, node_type, values, message):
    with pytest.raises(ConfigError, match=message):
        node_type(context=ros_context, parameter_overrides=overrides(**values))


def test_ranges_are_declared(ros_context, add_node):
    plant = add_node(PlantNode(context=ros_context, parameter_overrides=overrides(autostart=False)))
    descriptor = plant.describe_parameter('initial_speed_kmh')
    assert descriptor.floating_point_range[0].from_value == 0.0
    assert descriptor.floating_point_range[0].to_value == 120.0
    assert 'dry, wet, snow, ice' in plant.describe_parameter('surface').description
    assert plant.describe_parameter('seed').integer_range[0].to_value == 2**31 - 1
    sensor = add_node(WheelSpeedSensorNode(context=ros_context))
    assert sensor.describe_parameter('teeth_per_revolution').integer_range[0].from_value == 1
    # defaults are those of config/ (simulation.yaml, sensor.yaml, valves.yaml)
    models = PlantModels.load()
    default = models.simulation.default_scenario
    assert plant.get_parameter('surface').value == default.surface
    assert plant.get_parameter('initial_speed_kmh').value == default.initial_speed_kmh
    actuator = add_node(ValveActuatorNode(context=ros_context))
    assert actuator.get_parameter('max_switch_rate_hz').value == 50.0


# ---------------------------------------------------------------- plant


class PlantPeer:
    """The rest of the graph as seen by the plant: records states and clock, sends valve states."""

    def __init__(self, make_node, executor):
        self.executor = executor
        self.node = make_node('plant_peer')
        self.states: list[PlantState] = []
        self.clock: list[Clock] = []
        self.node.create_subscription(
            PlantState, 'plant/state', self.states.append, qos_profile_sensor_data
        )
        self.node.create_subscription(Clock, '/clock', self.clock.append, 10)
        self.valves = self.node.create_publisher(ValveState, 'abs/valve_state', 10)
        lever_qos = QoSProfile(
            depth=1,
            reliability=ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.TRANSIENT_LOCAL,
        )
        self.lever = self.node.create_publisher(Float64, 'brake/lever_pressure', lever_qos)

    def wait_state(self, step: int) -> PlantState:
        assert spin_until(
            self.executor, lambda: any(s.step == step for s in self.states), TIMEOUT_S
        ), f'no plant state {step}; got steps {sorted({s.step for s in self.states})}'
        return next(s for s in self.states if s.step == step)

    def answer(self, step: int, hold_open: bool = True, release_open: bool = False) -> PlantState:
        """Send the ValveState of ``step`` and return the plant's next state."""
        message = ValveState(step=step, hold_valve_open=hold_open, release_valve_open=release_open)
        request(
            self.executor,
            lambda: self.valves.publish(message),
            lambda: any(s.step == step + 1 for s in self.states),
            f'valve state {step}',
        )
        return self.wait_state(step + 1)


def test_plant_publishes_clock_and_state_and_waits_for_the_valve_state(
    ros_context, ros_executor, make_node, add_node
):
    peer = PlantPeer(make_node, ros_executor)
    plant = add_node(
        PlantNode(
            context=ros_context,
            parameter_overrides=overrides(
                surface='dry',
                road_class='A',
                seed=4,
                retransmit_period_s=0.05,
                time_offset_s=2.5,
            ),
        )
    )
    first = peer.wait_state(0)
    assert first.header.stamp.sec == 2 and first.header.stamp.nanosec == 500_000_000
    assert first.speed_mps == pytest.approx(25.0 / 3.6)
    # eq. 2.15: the suspension starts at rest on the class-A road, the tyre at its static load
    assert first.road_height_m != 0.0
    assert first.unsprung_displacement_m == pytest.approx(first.road_height_m)
    assert first.normal_force_n == pytest.approx(399.84)
    assert not first.finished and first.hold_valve_open and not first.release_valve_open
    assert spin_until(ros_executor, lambda: len(peer.clock) > 0, TIMEOUT_S)
    assert peer.clock[0].clock == first.header.stamp
    assert wait_for_match(ros_executor, peer.valves)

    # without a ValveState the plant re-sends state 0 (wall clock) and does not advance
    spin_for(ros_executor, 0.4)
    assert len(peer.states) >= 3 and {s.step for s in peer.states} == {0}
    assert {stamp_seconds(c.clock) for c in peer.clock} == {2.5}
    # an answer to another step does not count
    peer.valves.publish(ValveState(step=5, hold_valve_open=True))
    spin_for(ros_executor, 0.2)
    assert plant.episode.step == 0

    second = peer.answer(0)
    assert stamp_seconds(second.header.stamp) == pytest.approx(2.501, abs=1e-12)
    assert spin_until(ros_executor, lambda: stamp_seconds(peer.clock[-1].clock) > 2.5005, TIMEOUT_S)
    # the very state the core gives for one period of APPLY at 70 bar
    models = PlantModels.load()
    reference = PlantEpisode(plant.episode.scenario, models, 70.0)
    reference.advance(True, False)
    expected = reference.message(second.header.stamp)
    assert_messages_equal(expected, second)
    assert second.caliper_pressure_bar == pytest.approx(0.11)

    third = peer.answer(1, hold_open=False, release_open=True)
    assert third.release_valve_open and not third.hold_valve_open
    assert third.caliper_pressure_bar == 0.0

    # scenario parameters are refused while the episode runs, with the reason
    result = plant.set_parameters([Parameter('surface', value='ice')])[0]
    assert not result.successful and 'running' in result.reason and 'surface' in result.reason
    assert plant.get_parameter('surface').value == 'dry'


def test_lever_topic_replaces_the_target(ros_context, ros_executor, make_node, add_node):
    peer = PlantPeer(make_node, ros_executor)
    plant = add_node(PlantNode(context=ros_context))
    peer.wait_state(0)
    assert wait_for_match(ros_executor, peer.lever)
    peer.lever.publish(Float64(data=-5.0))  # refused: outside [0, 300] bar
    peer.lever.publish(Float64(data=30.0))
    assert spin_until(ros_executor, lambda: plant.episode.lever_target_bar == 30.0, TIMEOUT_S), (
        'lever pressure not taken'
    )
    state = peer.answer(0)
    assert state.lever_pressure_bar == 30.0


def test_episode_finishes_and_restarts(ros_context, ros_executor, make_node, add_node):
    peer = PlantPeer(make_node, ros_executor)
    plant = add_node(
        PlantNode(
            context=ros_context,
            parameter_overrides=overrides(autostart=False, max_duration_s=0.01),
        )
    )
    client = peer.node.create_client(Trigger, 'plant/start')
    assert client.wait_for_service(timeout_sec=TIMEOUT_S)

    def start() -> Trigger.Response:
        future = client.call_async(Trigger.Request())
        assert spin_until(ros_executor, future.done, TIMEOUT_S)
        return future.result()

    spin_for(ros_executor, 0.2)
    assert plant.phase is Phase.IDLE and not peer.states
    assert start().success
    for step in range(10):
        peer.wait_state(step)
        peer.answer(step)
    final = peer.wait_state(10)
    assert final.finished and stamp_seconds(final.header.stamp) == pytest.approx(0.01)
    assert spin_until(ros_executor, lambda: plant.phase is Phase.IDLE, TIMEOUT_S)
    finished = [s for s in peer.states if s.finished]
    assert 1 <= len(finished) <= 3 and all(s.step == 10 for s in finished)
    # between episodes the scenario can change
    assert plant.set_parameters([Parameter('surface', value='snow')])[0].successful
    refused = plant.set_parameters([Parameter('stop_speed_kmh', value=40.0)])[0]
    assert not refused.successful and 'stop_speed_kmh 40.0 must be below' in refused.reason
    peer.states.clear()
    assert start().success
    peer.wait_state(0)
    assert plant.episode.scenario.surface == 'snow'
    response = start()
    assert not response.success and 'running' in response.message


def test_lockstep_timeout_fails_loudly():
    with private_context() as context:
        executor = SingleThreadedExecutor(context=context)
        started = time.monotonic()  # before the node: its timeout runs from its construction on
        plant = PlantNode(
            context=context,
            parameter_overrides=overrides(lockstep_timeout_s=0.3, wait_for_subscribers=0),
        )
        executor.add_node(plant)
        assert spin_until(executor, lambda: stop_requested(plant), TIMEOUT_S)
        assert time.monotonic() - started >= 0.3
        assert plant.phase is Phase.FAILED and plant.exit_code == EXIT_LOCKSTEP_TIMEOUT
        assert plant.episode.step == 0
        executor.remove_node(plant)
        plant.destroy_node()


def test_realtime_mode_runs_on_the_wall_clock(ros_context, ros_executor, make_node, add_node):
    peer = PlantPeer(make_node, ros_executor)
    add_node(
        PlantNode(
            context=ros_context, parameter_overrides=overrides(mode='realtime', surface='dry')
        )
    )
    peer.wait_state(0)
    spin_for(ros_executor, 0.5)
    steps = [s.step for s in peer.states]
    assert max(steps) > 20 and steps == sorted(steps)  # no handshake: it just goes
    stamps = [stamp_seconds(s.header.stamp) for s in peer.states]
    assert abs(stamps[-1] - time.time()) < 5.0 and stamps == sorted(stamps)
    assert not peer.clock  # real time: the plant owns no clock


def offered(node: Node, topic: str) -> tuple[ReliabilityPolicy, DurabilityPolicy]:
    """Reliability and durability that ``node``'s publisher of ``topic`` offers (ROS graph)."""
    (info,) = [
        i for i in node.get_publishers_info_by_topic(topic) if i.node_name == node.get_name()
    ]
    return info.qos_profile.reliability, info.qos_profile.durability


@pytest.mark.parametrize(
    ('values', 'reliability'),
    [
        ({}, ReliabilityPolicy.RELIABLE),  # lock-step, reliable_streams true: the defaults
        ({'reliable_streams': False}, ReliabilityPolicy.BEST_EFFORT),
        ({'mode': 'realtime'}, ReliabilityPolicy.BEST_EFFORT),  # real time: always sensor data
    ],
)
def test_plant_state_qos_follows_the_mode(ros_context, add_node, values, reliability):
    plant = add_node(
        PlantNode(context=ros_context, parameter_overrides=overrides(autostart=False, **values))
    )
    assert offered(plant, '/plant/state') == (reliability, DurabilityPolicy.VOLATILE)
    assert plant.get_parameter('reliable_streams').value is values.get('reliable_streams', True)


def test_plant_state_qos_changes_with_the_mode_between_episodes(ros_context, add_node):
    plant = add_node(PlantNode(context=ros_context, parameter_overrides=overrides(autostart=False)))
    qos = [offered(plant, '/plant/state')[0]]
    for name, value in (('mode', 'realtime'), ('mode', 'lockstep'), ('reliable_streams', False)):
        assert plant.set_parameters([Parameter(name, value=value)])[0].successful
        qos.append(offered(plant, '/plant/state')[0])  # the publisher was re-created
    reliable, best_effort = ReliabilityPolicy.RELIABLE, ReliabilityPolicy.BEST_EFFORT
    assert qos == [reliable, best_effort, reliable, best_effort]
    assert len(plant.get_publishers_info_by_topic('/plant/state')) == 1


def test_plant_node_mu_jumps(ros_context, ros_executor, make_node, add_node):
    peer = PlantPeer(make_node, ros_executor)
    plant = add_node(
        PlantNode(
            context=ros_context,
            parameter_overrides=overrides(surface='wet', road_class='flat', mu_jumps='0.05:ice'),
        )
    )
    state = peer.wait_state(0)
    assert plant.episode.scenario.mu_jumps == ((0.05, 'ice'),)
    assert state.peak_friction == pytest.approx(0.82, abs=1e-6)
    for step in range(10):  # 7 m/s: 7 mm per period, past 5 cm within 10 periods
        state = peer.answer(step)
    assert state.position_m > 0.05 and state.peak_friction == pytest.approx(0.1, abs=1e-6)


def test_plant_episode_ends_at_pitch_over_with_the_pitch_fields():
    # the plant node's episode (two-wheel default): dry, 70 bar, ABS off goes over the bars
    models = PlantModels.load()
    scenario = models.simulation.default_scenario.with_changes(surface='dry', road_class='flat')
    assert scenario.model == 'two_wheel'
    episode = PlantEpisode(scenario, models, 70.0)
    lifted_at = None
    while not episode.finished:
        episode.advance(True, False)
        message = episode.message(seconds_stamp(episode.time_s))
        if lifted_at is None and message.rear_lift_m > 0.0:
            lifted_at = message
    assert lifted_at is not None and lifted_at.rear_normal_force_n == 0.0
    assert lifted_at.pitch_rate_radps > 0.0 and lifted_at.speed_mps > scenario.stop_speed_mps
    assert message.finished and message.pitched_over and episode.pitched_over
    assert message.pitch_angle_rad >= models.bike.pitch_over_angle_rad
    wheelbase = models.bike.vehicle.wheelbase_m
    assert message.rear_lift_m == pytest.approx(wheelbase * math.sin(message.pitch_angle_rad))
    assert message.speed_mps < scenario.stop_speed_mps  # it went over after reaching 8 km/h
    # the lifted rear wheel kept spinning (bearing drag only) while the bike stopped
    assert message.rear_wheel_speed_radps > 0.8 * lifted_at.rear_wheel_speed_radps


# ---------------------------------------------------------------- wheel_speed_sensor


class SensorPeer:
    def __init__(self, make_node, executor):
        self.executor = executor
        self.node = make_node('sensor_peer')
        self.samples: list[WheelSpeed] = []
        self.node.create_subscription(
            WheelSpeed, 'wheel/speed', self.samples.append, qos_profile_sensor_data
        )
        self.states = self.node.create_publisher(PlantState, 'plant/state', qos_profile_sensor_data)

    def send(self, step: int, speed_radps: float, angle_rad: float) -> WheelSpeed:
        state = PlantState(step=step, wheel_speed_radps=speed_radps, wheel_angle_rad=angle_rad)
        state.header.stamp = seconds_stamp(step * PERIOD_S)
        count = len(self.samples)
        request(
            self.executor,
            lambda: self.states.publish(state),
            lambda: any(s.step == step for s in self.samples[count:]),
            f'plant state {step}',
        )
        return next(s for s in self.samples[count:] if s.step == step)


def test_sensor_is_idempotent_and_resets(ros_context, ros_executor, make_node, add_node):
    settings = {'mode': 'tone_wheel', 'edge_timer_resolution_s': 1e-6, 'edge_jitter_s': 0.0}
    peer = SensorPeer(make_node, ros_executor)
    sensor = add_node(
        WheelSpeedSensorNode(context=ros_context, parameter_overrides=overrides(**settings))
    )
    assert wait_for_match(ros_executor, peer.states)
    speed = 30.0
    replies = [peer.send(k, speed, speed * k * PERIOD_S) for k in range(40)]
    assert not replies[0].valid and replies[-1].valid
    assert replies[-1].teeth_per_revolution == 48 and replies[-1].edge_count > 2
    assert replies[-1].wheel_speed_radps == pytest.approx(speed, rel=1e-3)

    # a re-sent step (here with other content) gets the previous answer, state untouched
    repeats = sensor.answers.repeat_count
    again = peer.send(39, 99.0, 123.0)
    assert_messages_equal(replies[-1], again)
    assert sensor.answers.repeat_count > repeats
    following = peer.send(40, speed, speed * 40 * PERIOD_S)

    params = sensor.sensor.as_array(0)
    state = initial_sensor_state(1)
    for k in range(41):
        expected = sample_sensor(0, state, speed, speed * k * PERIOD_S, k * PERIOD_S, params)
    assert following.wheel_speed_radps == expected[0] and following.valid == expected[1]

    # a stale step is dropped
    stale_before = sensor.answers.stale_count
    peer.states.publish(PlantState(step=7))
    assert spin_until(ros_executor, lambda: sensor.answers.stale_count > stale_before, TIMEOUT_S)

    # step 0 again: a new episode, a fresh sensor (a tone wheel needs two edges again)
    resets = sensor.answers.reset_count
    fresh = peer.send(0, speed, 0.0)
    assert sensor.answers.reset_count == resets + 1
    assert not fresh.valid and fresh.edge_count == 0


def test_sensor_parameters_apply_at_the_next_episode(
    ros_context, ros_executor, make_node, add_node
):
    peer = SensorPeer(make_node, ros_executor)
    sensor = add_node(
        WheelSpeedSensorNode(context=ros_context, parameter_overrides=overrides(mode='tone_wheel'))
    )
    assert wait_for_match(ros_executor, peer.states)
    peer.send(0, 20.0, 0.0)
    refused = sensor.set_parameters([Parameter('teeth_per_revolution', value=0)])[0]
    assert not refused.successful
    assert sensor.set_parameters([Parameter('teeth_per_revolution', value=24)])[0].successful
    assert peer.send(1, 20.0, 0.02).teeth_per_revolution == 48  # the episode keeps its sensor
    assert peer.send(0, 20.0, 0.0).teeth_per_revolution == 24


@pytest.mark.parametrize(
    ('reliable_streams', 'reliability'),
    [(True, ReliabilityPolicy.RELIABLE), (False, ReliabilityPolicy.BEST_EFFORT)],
)
def test_sensor_qos_follows_reliable_streams(ros_context, add_node, reliable_streams, reliability):
    sensor = add_node(
        WheelSpeedSensorNode(
            context=ros_context, parameter_overrides=overrides(reliable_streams=reliable_streams)
        )
    )
    assert offered(sensor, '/wheel/speed') == (reliability, DurabilityPolicy.VOLATILE)
    refused = sensor.set_parameters([Parameter('reliable_streams', value=not reliable_streams)])
    assert not refused[0].successful and 'read-only' in refused[0].reason


def test_stream_qos():
    reliable = stream_qos(True)
    assert reliable.reliability == ReliabilityPolicy.RELIABLE
    assert reliable.history == HistoryPolicy.KEEP_LAST and reliable.depth == STREAM_DEPTH >= 1000
    assert stream_qos(False) == qos_profile_sensor_data


def test_ideal_sensor_reports_the_true_speed(ros_context, ros_executor, make_node, add_node):
    # thesis comparison mode (the default is the tone wheel)
    peer = SensorPeer(make_node, ros_executor)
    add_node(WheelSpeedSensorNode(context=ros_context, parameter_overrides=overrides(mode='ideal')))
    assert wait_for_match(ros_executor, peer.states)
    reply = peer.send(0, 17.25, 0.0)
    assert reply.valid and reply.wheel_speed_radps == 17.25
    assert reply.teeth_per_revolution == 0 and reply.edge_count == 0
    assert stamp_seconds(reply.header.stamp) == 0.0


def test_rear_sample_is_published_before_the_front_one(
    ros_context, ros_executor, make_node, add_node
):
    # default settings: tone wheels (48 teeth, edge jitter) on both wheels, rear sensor on
    node = make_node('two_wheel_peer')
    arrivals: list[tuple[str, WheelSpeed, int]] = []
    for topic in ('wheel/speed', 'rear_wheel/speed'):
        node.create_subscription(
            WheelSpeed,
            topic,
            lambda message, info, topic=topic: arrivals.append(
                (topic, message, info['source_timestamp'])
            ),
            qos_profile_sensor_data,
        )
    states = node.create_publisher(PlantState, 'plant/state', qos_profile_sensor_data)
    sensor = add_node(WheelSpeedSensorNode(context=ros_context))
    assert sensor.sensor.mode == 'tone_wheel' and sensor.sensor.edge_jitter_s > 0.0
    assert wait_for_match(ros_executor, states)
    front_radps, rear_radps = 25.0, 19.0  # a braked front wheel, the rear at the bike's speed
    for step in range(60):
        state = PlantState(
            step=step,
            wheel_speed_radps=front_radps,
            wheel_angle_rad=front_radps * step * PERIOD_S,
            rear_wheel_speed_radps=rear_radps,
            rear_wheel_angle_rad=rear_radps * step * PERIOD_S,
        )
        state.header.stamp = seconds_stamp(step * PERIOD_S)
        count = len(arrivals)
        request(
            ros_executor,
            lambda state=state: states.publish(state),
            lambda count=count, step=step: (
                sum(1 for _, message, _ in arrivals[count:] if message.step == step) >= 2
            ),
            f'plant state {step}',
        )
    by_step: dict[int, dict[str, tuple[WheelSpeed, int]]] = {}
    for topic, message, source_ns in arrivals:
        by_step.setdefault(message.step, {}).setdefault(topic, (message, source_ns))
    assert sorted(by_step) == list(range(60))
    for step, pair in by_step.items():
        (front, front_ns), (rear, rear_ns) = pair['wheel/speed'], pair['rear_wheel/speed']
        assert rear_ns < front_ns, f'step {step}: rear_wheel/speed not published first'
        assert rear.header.stamp == front.header.stamp == seconds_stamp(step * PERIOD_S)
        assert rear.teeth_per_revolution == front.teeth_per_revolution == 48
    last_front, _ = by_step[59]['wheel/speed']
    last_rear, _ = by_step[59]['rear_wheel/speed']
    assert last_front.valid and last_rear.valid
    assert last_front.wheel_speed_radps == pytest.approx(front_radps, rel=0.01)
    assert last_rear.wheel_speed_radps == pytest.approx(rear_radps, rel=0.01)
    assert last_rear.edge_count < last_front.edge_count  # the rear turns slower
    # the rear sensor has its own noise seed: the same kernel with the derived seed
    rear_params = sensor.sensor.as_array(rear_sensor_seed(0))
    rear_state = initial_sensor_state(1)
    for k in range(60):
        expected = sample_sensor(
            0, rear_state, rear_radps, rear_radps * k * PERIOD_S, k * PERIOD_S, rear_params
        )
    assert last_rear.wheel_speed_radps == expected[0]


def test_sensor_without_rear_publishes_only_the_front(ros_context, add_node):
    sensor = add_node(
        WheelSpeedSensorNode(context=ros_context, parameter_overrides=overrides(rear_sensor=False))
    )
    topics = {
        name
        for name, _ in sensor.get_publisher_names_and_types_by_node(
            sensor.get_name(), sensor.get_namespace()
        )
    }
    assert '/wheel/speed' in topics and '/rear_wheel/speed' not in topics
    refused = sensor.set_parameters([Parameter('rear_sensor', value=True)])[0]
    assert not refused.successful and 'read-only' in refused.reason


# ---------------------------------------------------------------- valve_actuator


class ActuatorPeer:
    def __init__(self, make_node, executor):
        self.executor = executor
        self.node = make_node('actuator_peer')
        self.replies: list[ValveState] = []
        self.node.create_subscription(ValveState, 'abs/valve_state', self.replies.append, 10)
        self.commands = self.node.create_publisher(ValveCommand, 'abs/valve_command', 10)

    def send(self, step: int, command: int) -> ValveState:
        message = ValveCommand(step=step, command=command)
        message.header.stamp = seconds_stamp(step * PERIOD_S)
        count = len(self.replies)
        request(
            self.executor,
            lambda: self.commands.publish(message),
            lambda: any(r.step == step for r in self.replies[count:]),
            f'valve command {step}',
        )
        return next(r for r in self.replies[count:] if r.step == step)


def test_actuator_is_idempotent_and_resets(ros_context, ros_executor, make_node, add_node):
    peer = ActuatorPeer(make_node, ros_executor)
    # lock-step (sim time): no wall-clock command timeout between the test's slow round trips
    actuator = add_node(
        ValveActuatorNode(context=ros_context, parameter_overrides=overrides(use_sim_time=True))
    )
    assert wait_for_match(ros_executor, peer.commands)
    replies = [peer.send(k, COMMAND_RELEASE) for k in range(10)]
    assert replies[0].hold_valve_open and not replies[0].release_valve_open  # delays
    assert replies[1].release_valve_open and replies[2].hold_valve_open
    assert not replies[3].hold_valve_open
    last = replies[-1]
    assert last.switch_count == 2 and last.command == COMMAND_RELEASE
    assert stamp_seconds(last.hold_valve_last_switch) == pytest.approx(0.003)
    assert stamp_seconds(last.release_valve_last_switch) == pytest.approx(0.001)

    # a re-sent step (here with another command) gets the previous answer, valves untouched
    again = peer.send(9, COMMAND_APPLY)
    assert_messages_equal(last, again)
    assert actuator.answers.repeat_count >= 1
    following = peer.send(10, COMMAND_APPLY)
    state = vt.initial_valve_state(1)
    params = vt.load_valve_params().as_array()
    for k in range(10):
        vt.update_valves(0, state, COMMAND_RELEASE, k * PERIOD_S, params)
    hold, release = vt.update_valves(0, state, COMMAND_APPLY, 10 * PERIOD_S, params)
    assert (following.hold_valve_open, following.release_valve_open) == (hold, release)
    assert following.refused_switch_count == int(state[0, vt.V_REFUSED_COUNT]) > 0

    # an invalid command code: logged, acted on as APPLY (de-energised)
    invalid = peer.send(11, 7)
    assert invalid.command == COMMAND_APPLY and actuator.invalid_command_count == 1

    # step 0 again: a new episode, fresh valves
    fresh = peer.send(0, COMMAND_APPLY)
    assert fresh.hold_valve_open and not fresh.release_valve_open
    assert fresh.switch_count == 0 and fresh.refused_switch_count == 0
    assert actuator.answers.reset_count == 2


def test_plant_node_state_matches_the_core(ros_context, ros_executor, make_node, add_node):
    # ten periods through the plant node equal ten periods of the core (the batch runner's step)
    peer = PlantPeer(make_node, ros_executor)
    plant = add_node(PlantNode(context=ros_context, parameter_overrides=overrides(surface='ice')))
    peer.wait_state(0)
    for step in range(10):
        state = peer.answer(step)
    models = PlantModels.load()
    reference = PlantEpisode(plant.episode.scenario, models, 70.0)
    for _ in range(10):
        reference.advance(True, False)
    assert state.position_m == reference.state[0, bd.S_POSITION]
    assert state.wheel_angle_rad == reference.state[0, bd.S_WHEEL_ANGLE]
    np.testing.assert_array_equal(
        [state.speed_mps, state.relaxed_slip, state.caliper_pressure_bar],
        reference.state[0, [bd.S_SPEED, bd.S_RELAXED_SLIP, bd.S_PRESSURE]],
    )
    # single-wheel model: the rear wheel rolls with the bike, quasi-static rear load, no pitch
    rear_radius = models.bike.vehicle.rear_wheel_radius_m
    assert state.rear_wheel_speed_radps == pytest.approx(state.speed_mps / rear_radius, rel=1e-12)
    assert state.rear_wheel_angle_rad == pytest.approx(state.position_m / rear_radius, rel=1e-12)
    assert state.rear_normal_force_n == pytest.approx(
        models.bike.static_rear_load_n - state.load_transfer_n, abs=1e-9
    )
    assert state.peak_friction == pytest.approx(0.1, abs=1e-6)  # ice, table 2.2: D
    assert state.pitch_angle_rad == 0.0 and state.rear_lift_m == 0.0 and not state.pitched_over


# ---------------------------------------------------------------- executor


def test_events_executor_keeps_sim_time_timers_regular():
    """A /clock-driven timer of a node spun by spin(make_executor()) fires every period.

    The clock advances as a lock-step graph drives it: 2 ms of simulated time per step, the next
    step once the node's clock has the last one (a wall-clock feeder made the test depend on the
    machine: after a stall of the loaded VM the node got one jump over several periods).
    """
    with private_context() as clock_context, private_context() as context:
        clock_node = Node('clock_source', context=clock_context)
        clock_publisher = clock_node.create_publisher(Clock, '/clock', 10)
        user = Node(
            'sim_time_user', context=context, parameter_overrides=overrides(use_sim_time=True)
        )
        stopped = threading.Event()

        def feed() -> None:
            step = 0
            while not stopped.is_set():
                step += 1
                target_ns = step * round(2 * PERIOD_S * 1e9)
                # sent again until the node has it: the first ones may precede the match
                while not stopped.is_set() and user.get_clock().now().nanoseconds < target_ns:
                    clock_publisher.publish(Clock(clock=seconds_stamp(target_ns * 1e-9)))
                    deadline = time.monotonic() + 0.05
                    while (
                        user.get_clock().now().nanoseconds < target_ns
                        and time.monotonic() < deadline
                    ):
                        time.sleep(1e-4)

        feeder = threading.Thread(target=feed)
        fired = []

        def on_timer() -> None:
            fired.append(user.get_clock().now().nanoseconds * 1e-9)
            if len(fired) >= 25:
                context.try_shutdown()

        user.create_timer(0.02, on_timer)
        feeder.start()
        try:
            spin(user, make_executor(context))
        except ExternalShutdownException:
            pass
        finally:
            stopped.set()
            feeder.join()
            user.destroy_node()
            clock_node.destroy_node()
        assert len(fired) >= 25
        # once per period, none skipped and none doubled: as many firings as periods of
        # simulated time passed (each callback reads the clock when it runs: a step or two late)
        periods = (fired[-1] - fired[2]) / 0.02
        assert abs(periods - (len(fired) - 3)) <= 1.0, np.diff(fired[2:])


class _FailingExecutor(SingleThreadedExecutor):
    """A real executor whose next turn fails as the EventsExecutor's did on a SIGINT under load."""

    def __init__(self, context, *, shut_down_first: bool) -> None:
        super().__init__(context=context)
        self.shut_down_first = shut_down_first

    def spin_once(self, timeout_sec: float | None = None) -> None:
        if self.shut_down_first:
            self.context.try_shutdown()
        raise RuntimeError("Unable to convert call argument '0' to Python object")


def test_spin_ends_quietly_on_an_executor_error_during_shutdown():
    with private_context() as context:
        node = Node('failing_during_shutdown', context=context)
        try:
            spin(node, _FailingExecutor(context, shut_down_first=True))  # returns, no raise
        finally:
            node.destroy_node()
        assert not context.ok()


def test_spin_raises_an_executor_error_while_running():
    with private_context() as context:
        node = Node('failing_while_running', context=context)
        try:
            with pytest.raises(RuntimeError, match='call argument'):
                spin(node, _FailingExecutor(context, shut_down_first=False))
            assert context.ok()
        finally:
            node.destroy_node()


def test_spin_returns_when_its_node_requests_a_stop_and_leaves_the_context_up():
    with private_context() as context:
        node = Node('stops_itself', context=context)
        fired = []

        def on_timer() -> None:
            fired.append(True)
            if len(fired) == 3:
                request_stop(node, 7)

        node.create_timer(0.01, on_timer)
        try:
            spin(node, make_executor(context))
            assert context.ok()  # run_node shuts it down after the executor returned
        finally:
            node.destroy_node()
        assert len(fired) == 3 and node.exit_code == 7
