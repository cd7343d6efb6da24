"""In-process tests of the ``cbm`` and ``reference_controller`` nodes (real rclpy, no launch)."""

import dataclasses
import math
import shutil
import time

import numpy as np
import pytest
import yaml
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.exceptions import ParameterUninitializedException
from rclpy.parameter import Parameter
from rclpy.qos import qos_profile_sensor_data
from rosgraph_msgs.msg import Clock

from ebike_abs_controller.bike_parameters import load_bike_params
from ebike_abs_controller.cbm_node import CbmNode, main
from ebike_abs_controller.commands import (
    COMMAND_APPLY,
    COMMAND_HOLD,
    COMMAND_RELEASE,
    PHASE_APPLY,
    PHASE_FAULT,
    PHASE_HOLD,
    PHASE_PASSIVE,
    PHASE_RELEASE,
)
from ebike_abs_controller.config import CONFIG_DIR_ENV, ConfigError
from ebike_abs_controller.controller import (
    CONTROLLER_PARAMS_FILE,
    NODE_SETTINGS,
    Controller,
    ControllerSettings,
    load_controller_settings,
    load_ros_parameters,
)
from ebike_abs_controller.fault_monitor import (
    FAULT_INVALID_SAMPLE,
    FAULT_NONE,
    FAULT_OUT_OF_ORDER,
    FAULT_SENSOR_TIMEOUT,
)
from ebike_abs_controller.gain_table import load_gain_table
from ebike_abs_controller.node_params import seconds_stamp
from ebike_abs_controller.reference_controller_node import ReferenceControllerNode
from ebike_abs_controller.wheel_sample import wheel_sample
from ebike_abs_msgs.msg import AbsStatus, PlantState, ValveCommand, ValveState, WheelSpeed
from ebike_abs_plant.valve_actuator_node import ValveActuatorNode
from ros_helpers import private_context, spin_until, wait_for_match

PERIOD_S = 1e-3
RADIUS_M = 0.3517
REPLY_TIMEOUT_S = 5.0


class Peer:
    """The test's side of the graph: publishes samples, records what the node publishes."""

    def __init__(self, make_node, executor, node, sample_type=WheelSpeed, topic='wheel/speed'):
        self.executor = executor
        self.node = node
        self.peer = make_node('controller_test_peer')
        self.sample_type = sample_type
        self.publisher = self.peer.create_publisher(sample_type, topic, qos_profile_sensor_data)
        self.commands: list[ValveCommand] = []
        self.statuses: list[AbsStatus] = []
        self.diagnostics: list[DiagnosticArray] = []
        command_sub = self.peer.create_subscription(
            ValveCommand, 'abs/valve_command', self.commands.append, 10
        )
        self.peer.create_subscription(AbsStatus, 'abs/status', self.statuses.append, 10)
        self.peer.create_subscription(DiagnosticArray, '/diagnostics', self.diagnostics.append, 10)
        executor.add_node(node)
        assert wait_for_match(executor, self.publisher)
        assert spin_until(executor, lambda: command_sub.get_publisher_count() > 0, 10.0)

    def rear_publisher(self):
        """A publisher of the node's optional ``rear_wheel/speed`` stream, matched."""
        publisher = self.peer.create_publisher(
            WheelSpeed, 'rear_wheel/speed', qos_profile_sensor_data
        )
        assert wait_for_match(self.executor, publisher)
        return publisher

    def message(self, step, time_s, value, valid=True, stamp=None, **fields):
        """One sample of the peer's type: wheel speed (or true slip) ``value`` at ``time_s``."""
        if self.sample_type is WheelSpeed:
            sample = WheelSpeed(step=step, wheel_speed_radps=value, valid=valid)
        else:
            sample = PlantState(step=step, wheel_speed_radps=19.0, relaxed_slip=value, **fields)
        sample.header.stamp = stamp if stamp is not None else seconds_stamp(time_s)
        sample.header.frame_id = 'front_wheel'
        return sample

    def send(self, step, time_s, value, valid=True, stamp=None, **fields):
        """Publish one sample and wait for the command answering it (resent if lost)."""
        sample = self.message(step, time_s, value, valid, stamp, **fields)

        def answered():
            return any(
                c.step == step and c.header.stamp == sample.header.stamp
                for c in self.commands[count:]
            )

        count = len(self.commands)
        for _ in range(3):  # best-effort samples may be lost; a resend is answered again
            self.publisher.publish(sample)
            if spin_until(self.executor, answered, REPLY_TIMEOUT_S / 3):
                break
        assert answered(), f'no valve command for step {step}'
        command = next(c for c in self.commands[count:] if c.step == step)
        assert command.header.frame_id == 'front_wheel'
        return command

    def wait_status(self, predicate, timeout_s=REPLY_TIMEOUT_S, since=0):
        """Spin until a status (the ``since``-th or later) satisfies ``predicate``; return it."""
        assert spin_until(
            self.executor, lambda: any(predicate(s) for s in self.statuses[since:]), timeout_s
        ), f'no matching status; last: {self.statuses[-1:]}'
        return next(s for s in reversed(self.statuses[since:]) if predicate(s))

    def wait_diagnostic(self, level, timeout_s=REPLY_TIMEOUT_S):
        """Spin until a /diagnostics status of ``level`` from the node arrived; return it."""

        def matching():
            return [
                status
                for array in self.diagnostics
                for status in array.status
                if status.level == level and status.name.startswith(self.node.get_name())
            ]

        assert spin_until(self.executor, lambda: bool(matching()), timeout_s)
        return matching()[-1]


@pytest.fixture
def cbm_peer(ros_context, ros_executor, make_node):
    """Factory of a controller node (parameter overrides as keywords) and its Peer."""
    nodes = []

    def factory(node_class=CbmNode, sample_type=WheelSpeed, topic='wheel/speed', **parameters):
        # wall-clock stalls of these VMs must not time the sensor out, except where tested
        parameters.setdefault('sensor_timeout_s', 30.0)
        # the samples here are stamped in simulated seconds on a wall-clock node, so each command
        # is decades "late": no deadline WARN or fault here (test_cbm_deadline.py tests them)
        parameters.setdefault('deadline_warn_misses', 1000)
        parameters.setdefault('deadline_fault_misses', 1000)
        node = node_class(
            context=ros_context,
            parameter_overrides=[
                Parameter(name, value=value) for name, value in parameters.items()
            ],
        )
        nodes.append(node)
        return Peer(make_node, ros_executor, node, sample_type, topic)

    yield factory
    for node in nodes:
        ros_executor.remove_node(node)
        node.destroy_node()


def decelerating_trace(count, decel_mps2=25.0, speed_mps=6.9):
    """Wheel speeds [rad/s] every ms of a wheel decelerating at ``decel_mps2``."""
    return (speed_mps - decel_mps2 * PERIOD_S * np.arange(count)) / RADIUS_M


def test_every_sample_is_answered_like_the_core_controller(cbm_peer):
    peer = cbm_peer(surface='snow')  # gains: the snow entry of the installed gain table
    decel_mps2 = load_gain_table()['snow'].k1_mps2 + 5.0  # beyond P1's threshold
    omega = decelerating_trace(120, decel_mps2=decel_mps2)  # past one R2 delay
    core = Controller(load_controller_settings(surface='snow').controller_params('cbm'))
    expected = [core.step(k * PERIOD_S, wheel_sample(w)) for k, w in enumerate(omega)]
    got = [peer.send(k, k * PERIOD_S, w).command for k, w in enumerate(omega)]
    assert got == expected
    assert ValveCommand.RELEASE in got and got[0] == ValveCommand.APPLY
    # the first status after the last sample
    status = peer.wait_status(lambda s: s.wheel_speed_radps == omega[-1])
    assert status.release_count == core.release_count > 1
    assert status.surface == 'snow' and status.fault_code == AbsStatus.FAULT_NONE
    assert status.phase == core.phase and status.last_command == expected[-1]
    assert status.wheel_deceleration_mps2 == pytest.approx(decel_mps2, rel=1e-6)
    assert status.rejected_sample_count == 0
    diagnostic = peer.wait_diagnostic(DiagnosticStatus.OK)
    values = {kv.key: kv.value for kv in diagnostic.values}
    assert values['controller'] == 'cbm' and values['surface'] == 'snow'


def test_repeated_step_is_answered_again_and_step_zero_resets(cbm_peer):
    peer = cbm_peer(surface='wet', r_boundaries=['R2'], release_delay_s=0.05)
    omega = decelerating_trace(10)
    for k in range(10):
        peer.send(k, k * PERIOD_S, omega[k])
    last = peer.commands[-1]
    assert last.command == ValveCommand.RELEASE
    again = peer.send(9, 9 * PERIOD_S, 1.0)  # a retransmission of step 9: same answer
    assert again.command == last.command
    peer.send(10, 10 * PERIOD_S, omega[9] - 0.07)
    assert peer.node.controller.release_count == 1
    # a new episode starts at step 0 again, with earlier stamps: reset, no fault
    assert peer.send(0, 0.0, 19.0).command == ValveCommand.APPLY
    assert peer.node.controller.release_count == 0 and not peer.node.fault_monitor.faulted


@pytest.mark.parametrize(
    ('bad', 'code', 'reason'),
    [
        (math.nan, AbsStatus.FAULT_INVALID_SAMPLE, 'wheel speed nan rad/s'),
        (math.inf, AbsStatus.FAULT_INVALID_SAMPLE, 'wheel speed inf rad/s'),
        (-3.0, AbsStatus.FAULT_INVALID_SAMPLE, 'wheel speed -3.0 rad/s'),
        ('out_of_order', AbsStatus.FAULT_OUT_OF_ORDER, 'not later than the newest accepted one'),
    ],
)
def test_invalid_sample_gives_apply_and_a_fault_until_valid_samples_resume(
    cbm_peer, bad, code, reason
):
    peer = cbm_peer(
        surface='wet', r_boundaries=['R2'], release_delay_s=0.05, fault_recovery_samples=3
    )
    omega = decelerating_trace(40)
    for k in range(8):
        peer.send(k, k * PERIOD_S, omega[k])
    assert peer.commands[-1].command == ValveCommand.RELEASE
    if bad == 'out_of_order':
        reply = peer.send(8, 5 * PERIOD_S, omega[8])  # stamped before step 7
    else:
        reply = peer.send(8, 8 * PERIOD_S, bad)
    assert reply.command == ValveCommand.APPLY
    status = peer.wait_status(lambda s: s.phase == AbsStatus.PHASE_FAULT)
    faulted = peer.statuses.index(status) + 1
    assert status.fault_code == code and reason in status.fault_text
    assert status.rejected_sample_count == 1
    assert status.last_command == ValveCommand.APPLY
    error = peer.wait_diagnostic(DiagnosticStatus.ERROR)
    assert reason in error.message
    # APPLY while recovering: 3 valid samples clear the fault, then control resumes
    replies = [peer.send(k, k * PERIOD_S, omega[k]).command for k in range(9, 14)]
    assert replies[:2] == [ValveCommand.APPLY] * 2
    assert not peer.node.fault_monitor.faulted
    cleared = peer.wait_status(lambda s: s.fault_code == AbsStatus.FAULT_NONE, since=faulted)
    assert cleared.phase != AbsStatus.PHASE_FAULT and cleared.rejected_sample_count == 1
    assert ValveCommand.RELEASE in replies[2:]  # still decelerating hard: releases again


def test_sensor_dropout_gives_apply_and_a_timeout_fault(cbm_peer):
    peer = cbm_peer(
        surface='wet',
        r_boundaries=['R2'],
        release_delay_s=0.5,
        sensor_timeout_s=0.2,
        fault_recovery_samples=2,
    )
    omega = decelerating_trace(30)
    for k in range(6):
        peer.send(k, k * PERIOD_S, omega[k])
    assert peer.commands[-1].command == ValveCommand.RELEASE
    count = len(peer.commands)
    # no more samples: the watchdog (wall clock here) raises the fault and commands APPLY
    status = peer.wait_status(lambda s: s.fault_code == AbsStatus.FAULT_SENSOR_TIMEOUT, 5.0)
    assert status.phase == AbsStatus.PHASE_FAULT
    assert 'no valid wheel-speed sample for' in status.fault_text
    assert spin_until(peer.executor, lambda: len(peer.commands) > count, 2.0)
    failsafe = peer.commands[count]
    # it answers no sample: the step after the last answered one, so an actuator acts on it
    assert failsafe.command == ValveCommand.APPLY and failsafe.step == 6
    assert failsafe.header.frame_id == 'front_wheel'
    assert 'sensor_timeout_s 0.2' in peer.wait_diagnostic(DiagnosticStatus.ERROR).message
    # a retransmitted step 5 still gets the answer step 5 had
    assert peer.send(5, 5 * PERIOD_S, omega[5]).command == ValveCommand.RELEASE
    # samples resume: APPLY until 2 valid samples, then control again
    assert peer.send(6, 0.5, omega[6]).command == ValveCommand.APPLY
    faulted = len(peer.statuses)
    peer.send(7, 0.501, omega[7])
    cleared = peer.wait_status(lambda s: s.fault_code == AbsStatus.FAULT_NONE, since=faulted)
    assert cleared.rejected_sample_count == 0  # a dropout rejects no sample


def test_the_valve_actuator_applies_the_timeout_command(cbm_peer, ros_context, ros_executor):
    peer = cbm_peer(surface='wet', r_boundaries=['R2'], release_delay_s=0.5, sensor_timeout_s=0.2)
    # the actuator as in the lock-step graph (sim time): the samples here are stamped in
    # simulated seconds and come slower than its wall-clock command timeout would allow
    actuator = ValveActuatorNode(
        context=ros_context, parameter_overrides=[Parameter('use_sim_time', value=True)]
    )
    ros_executor.add_node(actuator)
    try:
        states: list[ValveState] = []
        state_sub = peer.peer.create_subscription(ValveState, 'abs/valve_state', states.append, 10)
        assert spin_until(ros_executor, lambda: state_sub.get_publisher_count() > 0, 10.0)
        assert spin_until(
            ros_executor, lambda: peer.node.count_subscribers('abs/valve_command') >= 2, 10.0
        )
        omega = decelerating_trace(10)
        for k in range(6):
            peer.send(k, k * PERIOD_S, omega[k])
        assert spin_until(ros_executor, lambda: any(s.step == 5 for s in states), 5.0)
        released = next(s for s in states if s.step == 5)
        assert released.command == ValveCommand.RELEASE and released.release_valve_open
        # the sensor falls silent: the timeout command is a new step, so the valves apply
        assert spin_until(ros_executor, lambda: any(s.step == 6 for s in states), 5.0)
        applied = next(s for s in states if s.step == 6)
        assert applied.command == ValveCommand.APPLY
        assert applied.hold_valve_open and not applied.release_valve_open
        assert actuator.answers.repeat_count == 0 and actuator.answers.stale_count == 0
        # the sample of that step arrives late: answered APPLY too, a retransmission to the valves
        assert peer.send(6, 0.5, omega[6]).command == ValveCommand.APPLY
        assert spin_until(ros_executor, lambda: actuator.answers.repeat_count == 1, 5.0)
        assert all(s.command == ValveCommand.APPLY for s in states if s.step == 6)
    finally:
        ros_executor.remove_node(actuator)
        actuator.destroy_node()


def test_the_late_sample_of_the_timeout_step_is_answered_with_apply(cbm_peer):
    # bang-bang releases on its first sample, and one valid sample clears the fault: the step the
    # timeout command answered in advance is still answered APPLY, later steps as controlled
    peer = cbm_peer(
        ReferenceControllerNode,
        PlantState,
        'plant/state',
        sensor_timeout_s=0.2,
        fault_recovery_samples=1,
    )
    assert peer.send(0, 0.0, -0.5).command == ValveCommand.RELEASE
    count = len(peer.commands)
    peer.wait_status(lambda s: s.fault_code == AbsStatus.FAULT_SENSOR_TIMEOUT, 5.0)
    assert spin_until(peer.executor, lambda: len(peer.commands) > count, 2.0)
    assert (peer.commands[count].step, peer.commands[count].command) == (1, ValveCommand.APPLY)
    assert peer.send(1, 0.5, -0.5).command == ValveCommand.APPLY
    assert not peer.node.fault_monitor.faulted
    assert peer.send(2, 0.501, -0.5).command == ValveCommand.RELEASE


def test_timeout_runs_on_simulated_time(cbm_peer):
    peer = cbm_peer(use_sim_time=True, sensor_timeout_s=0.05)
    clock = peer.peer.create_publisher(Clock, '/clock', 10)
    assert wait_for_match(peer.executor, clock)
    omega = decelerating_trace(5, decel_mps2=5.0)

    def tick(time_s):
        clock.publish(Clock(clock=seconds_stamp(time_s)))
        target = round(time_s * 1e9)
        assert spin_until(
            peer.executor, lambda: peer.node.get_clock().now().nanoseconds == target, 5.0
        )

    for k in range(5):
        tick(k * PERIOD_S)
        peer.send(k, k * PERIOD_S, omega[k])
    # wall time passes, simulated time does not: no fault
    spin_until(peer.executor, lambda: False, 0.3)
    assert not peer.node.fault_monitor.faulted
    # 60 ms of simulated time without a sample: fault (the watchdog fires on /clock)
    for k in range(5, 70):
        tick(k * PERIOD_S)
    peer.wait_status(lambda s: s.fault_code == AbsStatus.FAULT_SENSOR_TIMEOUT)


def test_in_simulated_time_a_clock_that_comes_late_does_not_age_the_samples(cbm_peer):
    """The node's /clock may start after its samples (another publisher, matched later): its
    jump from 0 to the samples' time must not raise a sensor timeout or drop the rear stream,
    since each sample counts as received at its stamp, as replay has it."""
    peer = cbm_peer(use_sim_time=True, sensor_timeout_s=0.05, rear_timeout_s=0.05)
    rear_publisher = peer.rear_publisher()
    clock = peer.peer.create_publisher(Clock, '/clock', 10)
    assert wait_for_match(peer.executor, clock)
    count = 80
    omega = decelerating_trace(count + 1, decel_mps2=5.0)
    for k in range(count):  # 80 ms of samples while the node's clock stays at 0
        rear_publisher.publish(peer.message(k, k * PERIOD_S, omega[k]))
        peer.send(k, k * PERIOD_S, omega[k])
    assert peer.node.get_clock().now().nanoseconds == 0
    assert peer.node.controller.rear_reference
    clock.publish(Clock(clock=seconds_stamp(count * PERIOD_S)))  # the clock arrives
    assert spin_until(peer.executor, lambda: peer.node.get_clock().now().nanoseconds > 0, 5.0)
    spin_until(peer.executor, lambda: False, 0.1)  # the watchdog runs on the clock's jump
    rear_publisher.publish(peer.message(count, count * PERIOD_S, omega[count]))
    assert peer.send(count, count * PERIOD_S, omega[count]).command == ValveCommand.APPLY
    assert not peer.node.fault_monitor.faulted
    assert not [s for s in peer.statuses if s.fault_code != AbsStatus.FAULT_NONE]
    assert peer.node.controller.rear_reference, 'the rear sample of the step is not stale'


def test_in_lock_step_a_front_sample_waits_for_the_rear_sample_of_its_step(cbm_peer):
    """Two topics may arrive in either order: a front sample that comes before the rear sample
    of its step is answered with that rear sample, as the batch runner pairs them."""
    peer = cbm_peer(use_sim_time=True, rear_wait_s=2.0)
    rear_publisher = peer.rear_publisher()
    count = 60
    front_radps = decelerating_trace(count, decel_mps2=40.0)  # the front wheel runs away
    rear_radps = decelerating_trace(count, decel_mps2=8.0)  # the rear rolls with the bike
    settings = load_controller_settings()
    same_step, previous_step = (Controller(settings.controller_params('cbm')) for _ in range(2))

    for k in range(count):
        expected = same_step.step(
            k * PERIOD_S, wheel_sample(front_radps[k]), wheel_sample(rear_radps[k])
        )
        previous_step.step(
            k * PERIOD_S, wheel_sample(front_radps[k]), wheel_sample(rear_radps[max(k - 1, 0)])
        )
        answered = len(peer.commands)
        peer.publisher.publish(peer.message(k, k * PERIOD_S, front_radps[k]))  # front first
        rear_publisher.publish(peer.message(k, k * PERIOD_S, rear_radps[k]))  # then its rear
        assert spin_until(peer.executor, lambda n=answered: len(peer.commands) > n, REPLY_TIMEOUT_S)
        assert peer.commands[-1].step == k and peer.commands[-1].command == expected
    assert peer.node.controller.rear_reference
    assert peer.node.controller.reference_speed_mps == same_step.reference_speed_mps
    # what pairing with the previous step's rear would have given: the test tells them apart
    assert previous_step.reference_speed_mps != same_step.reference_speed_mps
    # a rear sample that does not come: the front is answered after rear_wait_s (wall clock)
    answered = len(peer.commands)
    peer.publisher.publish(peer.message(count, count * PERIOD_S, front_radps[-1]))
    spin_until(peer.executor, lambda: False, 0.3)
    assert len(peer.commands) == answered
    assert spin_until(peer.executor, lambda: len(peer.commands) > answered, 10.0)
    assert peer.commands[-1].step == count


@pytest.mark.parametrize('ros_executor', ['single_threaded', 'events'], indirect=True)
def test_in_lock_step_a_stalled_node_still_pairs_a_front_sample_with_its_rear(cbm_peer):
    """A node that stalls (a loaded machine) while a front sample waits must not count the stall
    as the rear's lateness: the rear that came in meanwhile is taken before the wait ends.

    In the SingleThreadedExecutor the overdue timer and the rear sample are ready together after
    the stall and the timer runs first; the EventsExecutor (the nodes' own) must pair as well."""
    peer = cbm_peer(use_sim_time=True, rear_wait_s=0.02)
    rear_publisher = peer.rear_publisher()
    count = 30
    front_radps = decelerating_trace(count, decel_mps2=40.0)
    rear_radps = decelerating_trace(count, decel_mps2=8.0)
    settings = load_controller_settings()
    same_step, previous_step = (Controller(settings.controller_params('cbm')) for _ in range(2))
    for k in range(count):
        same_step.step(k * PERIOD_S, wheel_sample(front_radps[k]), wheel_sample(rear_radps[k]))
        previous_step.step(
            k * PERIOD_S, wheel_sample(front_radps[k]), wheel_sample(rear_radps[max(k - 1, 0)])
        )
        answered = len(peer.commands)
        peer.publisher.publish(peer.message(k, k * PERIOD_S, front_radps[k]))  # front first
        spin_until(peer.executor, lambda: False, 0.005)  # the node takes it and waits
        rear_publisher.publish(peer.message(k, k * PERIOD_S, rear_radps[k]))
        time.sleep(0.04)  # the node stalls for twice rear_wait_s: its rear is there meanwhile
        assert spin_until(peer.executor, lambda n=answered: len(peer.commands) > n, REPLY_TIMEOUT_S)
        assert peer.commands[-1].step == k
        # step 0 has no older rear, so it does not wait: let the node take its rear now
        spin_until(peer.executor, lambda: False, 0.02)
    assert previous_step.reference_speed_mps != same_step.reference_speed_mps
    assert peer.node.controller.reference_speed_mps == same_step.reference_speed_mps


@pytest.mark.parametrize(
    ('name', 'value', 'message'),
    [
        ('k1_mps2', -5.0, r'k1_mps2 = -5.0 is out of its range \[0.0, 1000.0\]'),
        ('release_delay_s', 20.0, 'release_delay_s = 20.0 is out of its range'),
        ('estimator_window_samples', 100, r'estimator_window_samples = 100 .*range \[3, 64\]'),
        ('sensor_timeout_s', -1.0, 'sensor_timeout_s = -1.0 is out of its range'),
        ('k2_per_s', 3, "k2_per_s: .*'INTEGER'.*decimal point"),
        ('r_boundaries', 'R2', "r_boundaries: .*expecting type 'STRING_ARRAY'"),
        ('p_boundary', 'P9', r"p_boundary = 'P9' is not one of \['P1', 'P2', 'P3'\]"),
        ('status_rate_hz', 0.0, 'status_rate_hz = 0.0 is out of its range'),
        ('k1_mps2', 0.0, 'k1_mps2: 0.0 must be greater than 0'),
        ('reference_decel_mps2', 150.0, r'reference_decel_mps2 = 150.0 .*range \[0.0, 100.0\]'),
        ('reference_decel_mps2', 0.0, 'reference_decel_mps2: 0.0 must be greater than 0'),
        ('r_boundaries', ['R2', 'R7'], "r_boundaries \\['R2', 'R7'\\] must be"),
        ('surface', 'mud', r"unknown surface 'mud'.*\['dry', 'ice', 'snow', 'wet'\]"),
    ],
)
def test_bad_parameter_at_declaration_is_refused_with_a_clear_error(
    ros_context, name, value, message
):
    with pytest.raises(ConfigError, match=message):
        CbmNode(context=ros_context, parameter_overrides=[Parameter(name, value=value)])


def test_bad_parameter_makes_main_exit_with_code_2():
    assert main(['--ros-args', '-p', 'k1_mps2:=-1.0']) == 2


def test_run_time_parameter_changes_are_validated(cbm_peer):
    peer = cbm_peer()
    node = peer.node
    refusals = {
        'k1_mps2': (-1.0, 'out of range'),
        'surface': ('mud', "unknown surface 'mud'"),
        'r_boundaries': (['R9'], "'R9'"),
        'p_boundary': ('P0', "'P0' is not one of"),
        'status_rate_hz': (10.0, 'read-only'),
        'estimator_window_samples': (2, 'out of range'),
        'sensor_timeout_s': (0.0, 'sensor_timeout_s: 0.0 must be greater than 0'),
    }
    for name, (value, reason) in refusals.items():
        (result,) = node.set_parameters([Parameter(name, value=value)])
        assert not result.successful, name
        assert reason in result.reason, (name, result.reason)
    table = load_gain_table()
    # surface auto (the default): the schedule starts at the entry nearest the initial friction
    # estimate (wet), unchanged by the refused values
    assert node.controller.params.cbm.k1_mps2 == table['wet'].k1_mps2
    (result,) = node.set_parameters([Parameter('surface', value='ice')])
    assert result.successful, result.reason
    assert node.controller.params.cbm.k1_mps2 == table['ice'].k1_mps2
    assert node.controller.params.cbm.release_delay_s == table['ice'].release_delay_s
    results = node.set_parameters(
        [Parameter('k1_mps2', value=40.0), Parameter('r_boundaries', value=['R3', 'R5'])]
    )
    assert all(r.successful for r in results)
    assert node.controller.params.cbm.k1_mps2 == 40.0
    assert node.controller.params.cbm.r_boundaries == ('R3', 'R5')
    (result,) = node.set_parameters([Parameter('sensor_timeout_s', value=0.1)])
    assert result.successful and node.fault_monitor.settings.sensor_timeout_s == 0.1
    assert peer.wait_status(lambda s: s.surface == 'ice')


def test_explicit_gains_override_the_table(ros_context):
    node = CbmNode(
        context=ros_context,
        parameter_overrides=[
            Parameter('surface', value='snow'),
            Parameter('release_delay_s', value=0.01),
        ],
    )
    try:
        cbm = node.controller.params.cbm
        snow = load_gain_table()['snow']
        assert (cbm.k1_mps2, cbm.k3_mps2, cbm.release_delay_s) == (snow.k1_mps2, snow.k3_mps2, 0.01)
    finally:
        node.destroy_node()


@pytest.mark.parametrize(
    ('controller', 'slips', 'expected'),
    [
        ('bangbang', [-0.05, -0.15, -0.09, -0.4], [0, 2, 0, 2]),
        ('oracle', [-0.05, -0.118, -0.2, -0.11], [0, 1, 2, 0]),  # wet peak -0.1175 +- 0.005
    ],
)
def test_reference_controller_acts_on_the_true_slip(cbm_peer, controller, slips, expected):
    peer = cbm_peer(
        ReferenceControllerNode,
        PlantState,
        'plant/state',
        controller=controller,
        surface='wet',
        oracle_band=0.005,
    )
    got = [peer.send(k, k * PERIOD_S, slip).command for k, slip in enumerate(slips)]
    assert got == expected
    status = peer.wait_status(lambda s: s.release_count == expected.count(2))
    assert status.surface == 'wet' and status.wheel_speed_radps == 19.0
    values = {kv.key: kv.value for kv in peer.wait_diagnostic(DiagnosticStatus.OK).values}
    assert values['controller'] == controller


def test_reference_controller_kinematic_slip_and_nan(cbm_peer):
    peer = cbm_peer(ReferenceControllerNode, PlantState, 'plant/state', slip_source='kinematic')
    # the relaxed slip says release, the kinematic one (selected) says apply
    assert peer.send(0, 0.0, -0.5, kinematic_slip=-0.05).command == ValveCommand.APPLY
    assert peer.send(1, 0.001, -0.05, kinematic_slip=-0.5).command == ValveCommand.RELEASE
    assert peer.send(2, 0.002, -0.05, kinematic_slip=math.nan).command == ValveCommand.APPLY


def test_stamp_before_the_epoch_is_out_of_order_only_after_a_later_one(cbm_peer):
    peer = cbm_peer()
    assert peer.send(0, 0.0, 19.0, stamp=Time(sec=5)).command == ValveCommand.APPLY
    assert peer.send(1, 0.0, 19.0, stamp=Time(sec=4)).command == ValveCommand.APPLY
    assert peer.node.fault_monitor.fault_code == AbsStatus.FAULT_OUT_OF_ORDER


def test_constants_match_the_interfaces():
    assert (AbsStatus.PHASE_PASSIVE, AbsStatus.PHASE_APPLY, AbsStatus.PHASE_RELEASE) == (
        PHASE_PASSIVE,
        PHASE_APPLY,
        PHASE_RELEASE,
    )
    assert (AbsStatus.PHASE_HOLD, AbsStatus.PHASE_FAULT) == (PHASE_HOLD, PHASE_FAULT)
    assert (ValveCommand.APPLY, ValveCommand.HOLD, ValveCommand.RELEASE) == (
        COMMAND_APPLY,
        COMMAND_HOLD,
        COMMAND_RELEASE,
    )
    assert (
        AbsStatus.FAULT_NONE,
        AbsStatus.FAULT_SENSOR_TIMEOUT,
        AbsStatus.FAULT_INVALID_SAMPLE,
        AbsStatus.FAULT_OUT_OF_ORDER,
    ) == (FAULT_NONE, FAULT_SENSOR_TIMEOUT, FAULT_INVALID_SAMPLE, FAULT_OUT_OF_ORDER)


def test_params_file_starts_the_node_with_the_batch_runner_settings(repo_root):
    path = repo_root / 'config' / 'cbm.params.yaml'
    with private_context(['--ros-args', '--params-file', str(path)]) as context:
        node = CbmNode(context=context)
        try:
            assert node.controller.params == load_controller_settings().controller_params('cbm')
            declared = set(node.list_parameters([], 0).names)
            # the node-only keys the batch runner leaves out are exactly the node's own
            node_only = declared - {f.name for f in dataclasses.fields(ControllerSettings)}
            assert node_only - {'start_type_description_service'} == set(NODE_SETTINGS)
        finally:
            node.destroy_node()


def declared_values(node):
    """Declared parameter name -> value (None while unset)."""
    values = {}
    for name in node.list_parameters([], 0).names:
        try:
            values[name] = node.get_parameter(name).value
        except ParameterUninitializedException:
            values[name] = None
    return values


def test_declared_defaults_are_the_values_of_the_installed_params_file(ros_context):
    in_file = load_ros_parameters()
    declared_by = {}
    for node_class in (CbmNode, ReferenceControllerNode):
        node = node_class(context=ros_context)  # no --params-file, no -p
        try:
            values = declared_values(node)
        finally:
            node.destroy_node()
        for name, value in values.items():
            declared_by.setdefault(name, value)
            if name in in_file:
                expected = in_file[name]
                assert value == expected and type(value) is type(expected), name
        if node_class is CbmNode:
            assert values['k1_mps2'] is None and values['release_delay_s'] is None
            assert values['wheel_radius_m'] == load_bike_params().vehicle.wheel_radius_m
    # every key of the file is a parameter of one of the controller nodes
    assert set(in_file) <= set(declared_by)


@pytest.fixture
def config_copy(repo_root, tmp_path, monkeypatch):
    """A copy of config/ the nodes read instead of the installed files; its params file path."""
    directory = tmp_path / 'config'
    shutil.copytree(repo_root / 'config', directory)
    monkeypatch.setenv(CONFIG_DIR_ENV, str(directory))
    return directory / CONTROLLER_PARAMS_FILE


def test_an_edited_params_file_changes_the_declared_defaults(ros_context, config_copy):
    data = yaml.safe_load(config_copy.read_text())
    parameters = data['/**']['ros__parameters']
    edits = {
        'k2_per_s': 3.25,
        'reference_decel_mps2': 9.0,
        'hold_time_s': 0.002,
        'k1_mps2': 21.0,
        'r_boundaries': ['R3'],
        'sensor_timeout_s': 0.125,
        'fault_recovery_samples': 7,
        'status_rate_hz': 20.0,
        'rear_wait_s': 0.35,  # the rear-stream and deadline settings come from the same file
        'deadline_window_samples': 500,
    }
    parameters.update(edits)
    config_copy.write_text(yaml.safe_dump(data))
    node = CbmNode(context=ros_context)
    try:
        values = declared_values(node)
        assert {name: values[name] for name in edits} == edits
        cbm = node.controller.params.cbm
        assert (cbm.k1_mps2, cbm.k2_per_s, cbm.reference_decel_mps2) == (21.0, 3.25, 9.0)
        assert cbm.k3_mps2 == load_gain_table()['wet'].k3_mps2  # auto: starts at the wet entry
        assert node.fault_monitor.settings.fault_recovery_samples == 7
    finally:
        node.destroy_node()


def test_params_file_and_p_override_the_defaults(ros_context, tmp_path):
    path = tmp_path / 'override.yaml'
    path.write_text(
        yaml.safe_dump({'/**': {'ros__parameters': {'k2_per_s': 3.0, 'hold_time_s': 0.004}}})
    )
    args = ['--ros-args', '--params-file', str(path), '-p', 'k2_per_s:=4.0']
    with private_context(args) as context:
        node = CbmNode(context=context)
        try:
            cbm = node.controller.params.cbm
            assert (cbm.k2_per_s, cbm.hold_time_s) == (4.0, 0.004)
            assert cbm.k5_mps2 == load_ros_parameters()['k5_mps2']  # not overridden
        finally:
            node.destroy_node()


@pytest.mark.parametrize(
    ('edit', 'message'),
    [
        (lambda p: p.pop('k2_per_s'), "ros__parameters: missing key 'k2_per_s'"),
        (lambda p: p.pop('status_rate_hz'), r"missing key\(s\) \['status_rate_hz'\]"),
        (lambda p: p.update(k5_mps2='high'), "k5_mps2: expected a number, got 'high'"),
        (lambda p: p.update(reference_decel_mps2=0.0), 'reference_decel_mps2: 0.0 must be'),
        (lambda p: p.update(fault_recovery_samples=0), 'fault_recovery_samples: 0 must be'),
        (lambda p: p.update(status_rate_hz=5000.0), r'status_rate_hz: 5000.0 is not a number'),
        (lambda p: p.update(k6_mps2=1.0), r"unknown key\(s\) \['k6_mps2'\]"),
    ],
)
def test_an_invalid_params_file_stops_the_node_with_a_clear_error(
    ros_context, config_copy, edit, message
):
    data = yaml.safe_load(config_copy.read_text())
    edit(data['/**']['ros__parameters'])
    config_copy.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError, match=f'{config_copy}.*{message}'):
        CbmNode(context=ros_context)


def test_a_missing_params_file_stops_the_node_with_a_clear_error(ros_context, config_copy):
    config_copy.unlink()
    with pytest.raises(ConfigError, match=f'cannot read config file {config_copy}: No such file'):
        CbmNode(context=ros_context)
    assert main([]) == 2
