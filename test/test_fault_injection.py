"""Fault injection: the ``cbm`` node driven with the faults of issue 14 (launch-free, real rclpy).

The node runs in a private context of this process and gets its samples over DDS from a peer
node, as a wheel-speed driver would send them; each fault must be answered (one ValveCommand per
sample), fail safe (APPLY), be reported on ``abs/status`` and clear again. Faults of a fresh
process (the first fault's first-time work) and bad start-up input use a process of their own.
README "Failure behaviour" lists these tests next to each fault.
"""

import json
import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from ament_index_python.packages import get_package_prefix
from builtin_interfaces.msg import Time
from rclpy.parameter import Parameter
from rclpy.qos import qos_profile_sensor_data

from ebike_abs_controller.cbm_node import CbmNode
from ebike_abs_controller.fault_monitor import FAULT_NAMES, MAX_STAMP_LEAD_S
from ebike_abs_controller.node_params import seconds_stamp
from ebike_abs_msgs.msg import AbsStatus, ValveCommand, WheelSpeed
from ros_helpers import spin_until, wait_for_match

PERIOD_S = 1e-3
STEADY_RADPS = 60.0  # 21 m/s on a 0.35 m wheel: cruising, the CBM applies
RECOVERY_SAMPLES = 3
REPLY_TIMEOUT_S = 5.0
APPLY = ValveCommand.APPLY
# the samples here are stamped from 0 s, the node runs on the wall clock: each command is decades
# "late"; the deadline watch has tests of its own (test_cbm_deadline.py)
NO_DEADLINE_FAULT = [
    Parameter('deadline_warn_misses', value=1000),
    Parameter('deadline_fault_misses', value=1000),
]


class Stream:
    """A wheel-speed sender (a peer node) and what the cbm node answers it."""

    def __init__(self, make_node, executor, node):
        self.executor, self.node = executor, node
        peer = make_node('fault_injection_peer')
        self.publisher = peer.create_publisher(WheelSpeed, 'wheel/speed', qos_profile_sensor_data)
        self.commands: list[ValveCommand] = []
        self.statuses: list[AbsStatus] = []
        commands = peer.create_subscription(
            ValveCommand, 'abs/valve_command', self.commands.append, 100
        )
        peer.create_subscription(AbsStatus, 'abs/status', self.statuses.append, 100)
        executor.add_node(node)
        assert wait_for_match(executor, self.publisher, commands)
        self.step = 0

    def send(self, speed_radps=STEADY_RADPS, stamp_s=None, valid=True) -> int:
        """Send the next step (stamped step * 1 ms unless given); return the answer's command."""
        step = self.step
        self.step += 1
        sample = WheelSpeed(step=step, wheel_speed_radps=speed_radps, valid=valid)
        sample.header.stamp = seconds_stamp(step * PERIOD_S if stamp_s is None else stamp_s)
        if stamp_s is not None and stamp_s < 0.0:
            sample.header.stamp = Time()
        count = len(self.commands)

        def answered():
            return any(command.step == step for command in self.commands[count:])

        for _ in range(3):  # best effort: a lost sample is sent again (answered once)
            self.publisher.publish(sample)
            if spin_until(self.executor, answered, REPLY_TIMEOUT_S / 3):
                break
        assert answered(), f'step {step} was not answered'
        return next(c.command for c in self.commands[count:] if c.step == step)

    def steady(self, count: int) -> list[int]:
        return [self.send() for _ in range(count)]

    def status(self, predicate) -> AbsStatus:
        assert spin_until(
            self.executor, lambda: any(predicate(s) for s in self.statuses), REPLY_TIMEOUT_S
        ), f'no such status; last {self.statuses[-1:]}'
        return next(s for s in reversed(self.statuses) if predicate(s))


@pytest.fixture
def stream(ros_context, ros_executor, make_node):
    """A cbm node (wet gains, RECOVERY_SAMPLES to recover) and its sender."""
    node = CbmNode(
        context=ros_context,
        parameter_overrides=[
            Parameter('surface', value='wet'),
            Parameter('fault_recovery_samples', value=RECOVERY_SAMPLES),
            Parameter('sensor_timeout_s', value=30.0),  # VM stalls must not time out here
            *NO_DEADLINE_FAULT,
        ],
    )
    try:
        yield Stream(make_node, ros_executor, node)
    finally:
        ros_executor.remove_node(node)
        node.destroy_node()


def faulted(code):
    return lambda status: status.phase == AbsStatus.PHASE_FAULT and status.fault_code == code


def cleared(status):
    return status.fault_code == AbsStatus.FAULT_NONE and status.phase != AbsStatus.PHASE_FAULT


@pytest.mark.parametrize(
    ('speed_radps', 'code', 'text'),
    [
        (math.nan, AbsStatus.FAULT_INVALID_SAMPLE, 'wheel speed nan rad/s'),
        (math.inf, AbsStatus.FAULT_INVALID_SAMPLE, 'wheel speed inf rad/s'),
        (-1.0, AbsStatus.FAULT_INVALID_SAMPLE, 'wheel speed -1.0 rad/s'),
    ],
)
def test_an_invalid_speed_is_answered_with_apply_reported_and_cleared(
    stream, speed_radps, code, text
):
    assert stream.steady(50) == [APPLY] * 50
    assert stream.send(speed_radps) == APPLY
    status = stream.status(faulted(code))
    assert text in status.fault_text and status.rejected_sample_count == 1
    assert stream.steady(RECOVERY_SAMPLES) == [APPLY] * RECOVERY_SAMPLES
    stream.status(cleared)


def test_a_stale_sample_is_rejected_and_does_not_move_the_reference(stream):
    stream.steady(600)  # newest accepted stamp 0.599 s
    stream.send(stamp_s=0.099)  # 0.5 s in the past
    stream.send(stamp_s=0.3)  # still older than the newest accepted: rejected too
    status = stream.status(lambda s: s.rejected_sample_count == 2)
    assert status.fault_code == AbsStatus.FAULT_OUT_OF_ORDER
    assert 'newest accepted one at 0.599000 s' in status.fault_text
    stream.steady(RECOVERY_SAMPLES)  # steps 602.. stamped from 0.602 s: accepted
    stream.status(lambda s: cleared(s) and s.rejected_sample_count == 2)


def test_a_sample_stamped_far_in_the_future_is_rejected_and_the_next_one_accepted(stream):
    stream.steady(50)
    assert stream.send(stamp_s=1000.0) == APPLY
    status = stream.status(faulted(AbsStatus.FAULT_OUT_OF_ORDER))
    assert f'a stamp may lead by at most {MAX_STAMP_LEAD_S:g} s' in status.fault_text
    stream.steady(RECOVERY_SAMPLES)  # the correct stamps go on and are accepted
    stream.status(lambda s: cleared(s) and s.rejected_sample_count == 1)


def test_a_restarted_sender_is_followed_after_a_run_of_ordered_samples(stream):
    stream.step = 5000
    stream.steady(50)  # stamps 5.000-5.049 s
    stream.step = 0  # the sender restarts: step 0 is a new episode, its stamps start at 0
    stream.steady(RECOVERY_SAMPLES)
    assert not stream.node.fault_monitor.faulted  # step 0 resets: no fault at all
    stream.step = 50
    stream.steady(10)  # stamps 0.050-0.059 s
    # a restart without a step reset: the stamps jump back, a new time base after a run
    answers = [stream.send(stamp_s=k * PERIOD_S) for k in range(2 * RECOVERY_SAMPLES)]
    assert answers == [APPLY] * len(answers)
    assert stream.node.fault_monitor.rejected_count == RECOVERY_SAMPLES - 1
    stream.status(cleared)


def test_a_dropout_times_out_to_apply_and_the_stream_recovers(ros_context, ros_executor, make_node):
    node = CbmNode(
        context=ros_context,
        parameter_overrides=[
            Parameter('sensor_timeout_s', value=0.2),
            Parameter('fault_recovery_samples', value=RECOVERY_SAMPLES),
            *NO_DEADLINE_FAULT,
        ],
    )
    stream = Stream(make_node, ros_executor, node)
    try:
        stream.steady(20)
        status = stream.status(faulted(AbsStatus.FAULT_SENSOR_TIMEOUT))  # nothing sent: timeout
        assert 'no valid wheel-speed sample for' in status.fault_text
        timeout_command = stream.commands[-1]
        assert (timeout_command.step, timeout_command.command) == (20, APPLY)
        stream.steady(RECOVERY_SAMPLES)
        stream.status(cleared)
    finally:
        ros_executor.remove_node(node)
        node.destroy_node()


FIRST_FAULT_SCRIPT = textwrap.dedent(
    """
    import json, math, sys
    import rclpy
    from rclpy.context import Context
    from ebike_abs_controller.cbm_node import CbmNode
    from ebike_abs_msgs.msg import WheelSpeed

    context = Context()
    rclpy.init(context=context, args=[])
    node = CbmNode(context=context)
    calls = 0

    def count(frame, event, arg):
        global calls
        calls += event == 'call'

    def sample(step, speed):
        message = WheelSpeed(step=step, wheel_speed_radps=speed, valid=True)
        message.header.stamp.nanosec = step * 1_000_000
        return message

    counts = []
    for step in range(300):
        message = sample(step, math.nan if step in (100, 200) else 60.0)
        calls = 0
        sys.setprofile(count)
        node._on_wheel_speed(message)
        sys.setprofile(None)
        counts.append(calls)
    print(json.dumps({'first_fault': counts[100], 'second_fault': counts[200],
                      'good': counts[150]}))
    node.destroy_node()
    context.try_shutdown()
    """
)


def test_the_first_fault_of_a_process_does_no_first_time_work():
    """Issue 14 item 3: the first fault left 6-12 samples unanswered (~25 ms, 0.2-0.4 s here).

    The cause: rclpy's first log call in a process finds its caller with ``inspect`` (source
    lines of every loaded module: ~135000 Python calls). The node now pays that at start-up;
    counted in Python calls (not time, which this shared VM makes noisy), the first fault of a
    fresh process costs what a later one does.
    """
    done = subprocess.run(
        [sys.executable, '-c', FIRST_FAULT_SCRIPT],
        capture_output=True,
        text=True,
        timeout=300,
        env=dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST'),
    )
    assert done.returncode == 0, done.stderr
    counts = json.loads(done.stdout.strip().splitlines()[-1])
    assert counts['first_fault'] <= 2 * counts['second_fault'], counts
    assert counts['second_fault'] < 20 * counts['good'], counts


def executable(package: str, name: str) -> str:
    return str(Path(get_package_prefix(package)) / 'lib' / package / name)


def run_node(arguments: list[str], timeout_s: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run(
        arguments,
        capture_output=True,
        text=True,
        timeout=timeout_s,
        env=dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST'),
    )


@pytest.mark.parametrize(
    ('arguments', 'message'),
    [
        (['--params-file', '/nonexistent.yaml'], 'cannot read parameters file /nonexistent.yaml'),
        (['--params-file', '{broken}'], 'is not valid YAML'),
        (['-p', 'k1_mps2'], '-p k1_mps2: expected name:=value'),
        (['-r', 'wheel/speed'], '-r wheel/speed: expected from:=to'),
        (['-p'], '-p needs a value after it'),
        (['-p', 'r_boundaries:=[]'], 'parameter r_boundaries = [] names no boundary'),
        (['-p', 'k1_mps2:=-3.0'], 'parameter k1_mps2 = -3.0 is out of its range'),
    ],
)
def test_bad_start_up_input_is_one_line_and_exit_code_2(tmp_path, arguments, message):
    if '{broken}' in arguments:
        broken = tmp_path / 'broken.yaml'
        broken.write_text('/**:\n  ros__parameters: [k1_mps2\n')
        arguments = [str(broken) if a == '{broken}' else a for a in arguments]
    done = run_node([executable('ebike_abs_controller', 'cbm'), '--ros-args', *arguments])
    assert done.returncode == 2, done.stderr
    assert message in done.stderr and 'Traceback' not in done.stderr, done.stderr
    errors = [line for line in done.stderr.splitlines() if 'ERROR' in line]
    assert len(errors) == 1, done.stderr


def test_a_mistyped_parameter_is_warned_with_the_closest_name():
    done = run_node(
        [
            executable('ebike_abs_controller', 'cbm'),
            '--check-config',
            '--ros-args',
            '-p',
            'k1_msp2:=20.0',
            '-p',
            'reference_controller:controller:=oracle',  # another node's: not warned
        ]  # fmt: skip
    )
    assert done.returncode == 0, done.stderr
    assert "unknown parameter 'k1_msp2' (-p k1_msp2:=20.0) is ignored; did you mean k1_mps2?" in (
        done.stderr
    )
    assert 'controller' not in done.stderr.split('k1_mps2?')[1]
    assert 'configuration valid' in done.stderr


# --- plausibility gate (issue 14 item 1, the ctrl helper's core), driven at the node ---------


@pytest.mark.parametrize('glitch_radps', [66.0, 90.0, 1e300, 30.0, 120.0])
def test_a_single_implausible_sample_never_releases_the_brake(stream, glitch_radps):
    """+10 %, +50 %, 1e300, a missing tooth (half speed) and a doubled edge in a 60 rad/s stream."""
    stream.steady(100)
    answers = [stream.send(glitch_radps), *stream.steady(60)]
    assert ValveCommand.RELEASE not in answers
    status = stream.status(lambda s: s.implausible_sample_count >= 1)
    assert status.fault_code == AbsStatus.FAULT_NONE
    assert math.isfinite(status.wheel_deceleration_mps2)
    assert abs(status.wheel_deceleration_mps2) < 100.0  # the glitch never reached the estimate


def test_a_stream_that_stays_implausible_is_a_fault_with_apply(stream):
    stream.steady(100)
    # a burst of noise (+-25 rad/s each sample): rejected until the allowance covers a jump,
    # never a release
    noise = [stream.send(STEADY_RADPS + (25.0 if k % 2 else -25.0)) for k in range(40)]
    assert ValveCommand.RELEASE not in noise
    # then a stream stuck beyond any wheel speed (500 rad/s: 175 m/s at the rim) for 40 ms
    answers = [stream.send(500.0) for _ in range(40)]
    assert ValveCommand.RELEASE not in answers
    status = stream.status(faulted(AbsStatus.FAULT_IMPLAUSIBLE_SAMPLE))
    assert status.implausible_sample_count >= 40
    assert answers[-1] == APPLY
    stream.steady(60)
    stream.status(cleared)


def test_every_fault_code_of_abs_status_has_a_name():
    """A fault the node logs by name (an IndexError here crashed it on the first gate fault)."""
    codes = {getattr(AbsStatus, name) for name in dir(AbsStatus) if name.startswith('FAULT_')}
    assert codes == set(FAULT_NAMES)
