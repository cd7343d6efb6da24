"""The ``cbm`` node's deadline watch and hot path, in-process with real rclpy.

Late samples are samples stamped well before they are sent: in wall-clock mode the node measures
the latency from the stamp, so their commands miss the deadline. Thresholds are generous (a
deadline of 0.2 s, samples 2 s late) so that the machine's own stalls cannot decide a test.
"""

from __future__ import annotations

import gc
import time

import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.parameter import Parameter
from rclpy.qos import qos_profile_sensor_data

from ebike_abs_controller.cbm_node import CbmNode
from ebike_abs_controller.config import ConfigError
from ebike_abs_controller.node_params import seconds_stamp
from ebike_abs_msgs.msg import AbsStatus, ValveCommand, WheelSpeed
from ros_helpers import spin_until, wait_for_match

TIMEOUT_S = 10.0
DEADLINE_KEYS = (
    'latency_p50_us',
    'latency_p99_us',
    'latency_max_us',
    'interarrival_p99_us',
    'deadline_misses',
    'deadline_s',
)
LATE_S = 2.0


class Peer:
    def __init__(self, make_node, executor, node):
        self.executor = executor
        self.node = node
        self.peer = make_node('deadline_peer')
        self.publisher = self.peer.create_publisher(
            WheelSpeed, 'wheel/speed', qos_profile_sensor_data
        )
        self.commands: list[ValveCommand] = []
        self.statuses: list[AbsStatus] = []
        self.diagnostics: list[DiagnosticStatus] = []
        self.peer.create_subscription(ValveCommand, 'abs/valve_command', self.commands.append, 10)
        self.peer.create_subscription(AbsStatus, 'abs/status', self.statuses.append, 10)
        self.peer.create_subscription(
            DiagnosticArray,
            '/diagnostics',
            lambda array: self.diagnostics.extend(
                s for s in array.status if s.name.startswith('cbm')
            ),
            10,
        )
        executor.add_node(node)
        assert wait_for_match(executor, self.publisher)

    def send(self, step: int, stamp_s: float, speed_radps: float = 19.7) -> ValveCommand:
        sample = WheelSpeed(step=step, wheel_speed_radps=speed_radps, valid=True)
        sample.header.stamp = seconds_stamp(stamp_s)
        sample.header.frame_id = 'front_wheel'
        count = len(self.commands)
        self.publisher.publish(sample)
        assert spin_until(
            self.executor, lambda: any(c.step == step for c in self.commands[count:]), TIMEOUT_S
        ), f'no command for step {step}'
        return next(c for c in self.commands[count:] if c.step == step)

    def diagnostic(self, predicate) -> dict[str, str]:
        """Spin until a cbm diagnostic satisfies ``predicate(status, values)``; its values."""

        def found():
            return [
                (s, {kv.key: kv.value for kv in s.values})
                for s in self.diagnostics
                if predicate(s, {kv.key: kv.value for kv in s.values})
            ]

        assert spin_until(self.executor, lambda: bool(found()), TIMEOUT_S), (
            f'no matching diagnostic; last: {self.diagnostics[-1:]}'
        )
        return found()[-1][1]


FAULT_RECOVERY_SAMPLES = 5


@pytest.fixture
def deadline_node(ros_context, ros_executor, make_node):
    nodes = []

    def factory(**parameters) -> Peer:
        parameters.setdefault('sensor_timeout_s', 30.0)
        node = CbmNode(
            context=ros_context,
            parameter_overrides=[Parameter(k, value=v) for k, v in parameters.items()],
        )
        nodes.append(node)
        return Peer(make_node, ros_executor, node)

    yield factory
    for node in nodes:
        ros_executor.remove_node(node)
        node.destroy_node()


def test_late_samples_are_counted_warned_and_persistent_misses_fail_safe(deadline_node):
    peer = deadline_node(
        fault_recovery_samples=FAULT_RECOVERY_SAMPLES,
        surface='wet',
        deadline_s=0.2,
        deadline_window_samples=10,
        deadline_warn_misses=2,
        deadline_fault_misses=4,
        status_rate_hz=50.0,
    )
    start_s = time.time()
    step = 0
    for _ in range(3):  # 3 samples 2 s late
        peer.send(step, start_s - LATE_S + step * 1e-3)
        step += 1
    values = peer.diagnostic(
        lambda s, v: s.level == DiagnosticStatus.WARN and v.get('deadline_misses') == '3'
    )
    assert float(values['latency_max_us']) >= LATE_S * 1e6
    assert float(values['deadline_s']) == 0.2 and values['deadline_checked'] == 'true'
    assert not peer.node.deadline_monitor.faulted
    status = next(s for s in reversed(peer.statuses) if s.deadline_miss_count == 3)
    assert status.phase != AbsStatus.PHASE_FAULT and status.fault_code == AbsStatus.FAULT_NONE

    peer.send(step, start_s - LATE_S + step * 1e-3)  # the fourth: misses persist
    step += 1
    assert peer.node.deadline_monitor.faulted
    values = peer.diagnostic(lambda s, v: s.level == DiagnosticStatus.ERROR)
    assert values['fault'] == 'DEADLINE_MISSED'
    faulted = next(
        s for s in reversed(peer.statuses) if s.fault_code == AbsStatus.FAULT_DEADLINE_MISSED
    )
    assert faulted.phase == AbsStatus.PHASE_FAULT and faulted.deadline_miss_count == 4
    assert 'later than deadline_s 0.2' in faulted.fault_text
    # while faulted: APPLY whatever the wheel does (a hard deceleration would release)
    decelerating = [19.7 - 0.4 * k for k in range(24)]
    commands = []
    for omega in decelerating:
        commands.append(peer.send(step, time.time(), omega).command)
        step += 1
        if not peer.node.deadline_monitor.faulted:
            break
    assert commands[0] == ValveCommand.APPLY
    # on-time samples push the misses out of the window: the fault clears at the WARN threshold
    assert not peer.node.deadline_monitor.faulted
    # misses 1 and 2 leave the 10-sample window with on-time samples 7 and 8, once they count:
    # the first on-time samples lead the newest accepted (late) stamp by 2 s and are refused as
    # out of order until the sender's new time base is adopted (fault_recovery_samples)
    assert 8 <= len(commands) <= 8 + 2 * FAULT_RECOVERY_SAMPLES
    assert all(command == ValveCommand.APPLY for command in commands[:-1])
    for _ in range(2 * FAULT_RECOVERY_SAMPLES):  # and the stamp fault clears too
        peer.send(step, time.time())
        step += 1
    cleared = peer.diagnostic(
        lambda s, v: v.get('fault') == 'NONE' and v.get('deadline_misses') == '4'
    )
    assert cleared['deadline_window_misses'] in ('0', '1', '2')


def test_diagnostics_carry_the_deadline_keys_with_numbers(deadline_node):
    peer = deadline_node(surface='dry', status_rate_hz=50.0)
    for step in range(20):
        peer.send(step, time.time())
    values = peer.diagnostic(lambda s, v: v.get('last_step') == '19')
    for key in DEADLINE_KEYS:
        assert key in values, key
        assert float(values[key]) >= 0.0, (key, values[key])
    assert float(values['deadline_s']) == 0.001  # default: one sample period
    assert float(values['latency_p50_us']) <= float(values['latency_p99_us'])
    assert float(values['latency_p99_us']) <= float(values['latency_max_us'])
    assert float(values['interarrival_p99_us']) > 0.0


def test_sim_time_measures_but_checks_no_deadline(deadline_node):
    peer = deadline_node(
        surface='wet',
        use_sim_time=True,
        deadline_window_samples=10,
        deadline_warn_misses=1,
        deadline_fault_misses=1,
    )
    for step in range(5):  # stamps in simulated seconds, "decades" before the wall clock
        assert peer.send(step, step * 1e-3).command == ValveCommand.APPLY
    monitor = peer.node.deadline_monitor
    assert monitor.miss_count == 0 and not monitor.faulted and not monitor.check_deadline
    # what it records is the node's own part: receipt to command, well under a second
    assert monitor.statistics().latency_max_us < 1e6


def test_hot_path_freezes_gc_and_collects_on_its_schedule(deadline_node):
    peer = deadline_node(surface='wet', gc_collect_period_s=0.05)
    assert gc.isenabled()
    peer.node.enter_hot_path()
    try:
        assert not gc.isenabled() and gc.get_freeze_count() > 0
        for step in range(3):
            peer.send(step, time.time())
        assert spin_until(peer.executor, lambda: peer.node.gc_schedule.collections >= 2, 5.0)
    finally:
        peer.node.gc_schedule.stop()
    assert gc.isenabled()


def test_a_status_due_while_samples_come_follows_the_next_command(deadline_node):
    """Building and publishing the status costs ~0.7 ms: it goes into the gap after a command,
    never between a sample's arrival and its command; with no samples, the timer publishes it."""
    peer = deadline_node(surface='wet')
    node = peer.node
    (status_timer,) = [t for t in node.timers if t.callback == node._status_job.tick]
    status_timer.cancel()  # its ticks are called here, in a known order
    published: list[str] = []
    for name, publisher in (
        ('command', node._command_publisher),
        ('status', node._status_publisher),
    ):
        original = publisher.publish
        publisher.publish = lambda message, name=name, original=original: (
            published.append(name),
            original(message),
        )
    peer.send(0, time.time())
    node._status_job.tick()  # due while samples come
    assert published == ['command']
    peer.send(1, time.time())
    assert published == ['command', 'command', 'status']
    peer.send(2, time.time())
    assert published == ['command', 'command', 'status', 'command']  # published once
    node._status_job.tick()  # a sample came since the last tick: due
    node._status_job.tick()  # none since: published by the timer
    assert published[4:] == ['status']


def test_start_up_parameters_are_read_only_and_checked(deadline_node, ros_context):
    peer = deadline_node(surface='wet')
    (result,) = peer.node.set_parameters([Parameter('deadline_s', value=0.005)])
    assert not result.successful
    with pytest.raises(ConfigError, match='deadline_warn_misses 20 must not exceed'):
        CbmNode(
            context=ros_context,
            parameter_overrides=[
                Parameter('deadline_warn_misses', value=20),
                Parameter('deadline_fault_misses', value=10),
            ],
        )
    with pytest.raises(ConfigError, match="cpu_affinity 'x'"):
        CbmNode(context=ros_context, parameter_overrides=[Parameter('cpu_affinity', value='x')])
