"""The valve actuator's modulator fail-safe: no command in time -> valves de-energised.

In wall-clock mode (as on a bike) a controller that falls silent leaves the modulator in plain
rider braking (hold valve open, release valve closed) within ``command_timeout_s``; in lock-step
simulation the plant's handshake covers a silent controller instead, so nothing happens there.
The last test kills a controller process during a RELEASE in a realtime-mode graph.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.parameter import Parameter
from rclpy.qos import qos_profile_sensor_data

from ebike_abs_controller.commands import COMMAND_APPLY, COMMAND_RELEASE
from ebike_abs_controller.config import ConfigError
from ebike_abs_controller.node_params import seconds_stamp, stamp_seconds
from ebike_abs_msgs.msg import PlantState, ValveCommand, ValveState
from ebike_abs_plant import valve_timing as vt
from ebike_abs_plant.valve_actuator_node import ValveActuatorNode, load_fail_safe_settings
from ebike_abs_tuner.graph_episode import stop_processes
from ros_helpers import spin_until, wait_for_match
from test_plant_graph import STOP_TIMEOUT_S, start_node, unique_namespace

REPLY_TIMEOUT_S = 5.0
KILL_TO_FAIL_SAFE_S = 0.030  # issue 12: reported within 30 ms of the controller's death


def test_default_command_timeout_is_ten_samples():
    assert load_fail_safe_settings().command_timeout_s == 0.010


def test_de_energise_opens_hold_and_closes_release_at_once():
    state = vt.initial_valve_state(1)
    params = vt.load_valve_params().as_array()
    for k in range(5):
        vt.update_valves(0, state, COMMAND_RELEASE, k * 1e-3, params)
    assert state[0, vt.V_RELEASE_OPEN] == 1.0 and state[0, vt.V_HOLD_OPEN] == 0.0
    switches = state[0, vt.V_SWITCH_COUNT]
    # 6 ms after the last change started: the 50 Hz limit would refuse a change, not this
    assert vt.de_energise_valves(0, state, 0.009) == (True, False)
    assert state[0, vt.V_HOLD_OPEN] == 1.0 and state[0, vt.V_RELEASE_OPEN] == 0.0
    assert state[0, vt.V_HOLD_SWITCHED_S] == state[0, vt.V_RELEASE_SWITCHED_S] == 0.009
    assert state[0, vt.V_SWITCH_COUNT] == switches + 2
    assert vt.de_energise_valves(0, state, 0.010) == (True, False)  # already at rest
    assert state[0, vt.V_SWITCH_COUNT] == switches + 2


class Peer:
    def __init__(self, make_node, executor):
        self.executor = executor
        self.node = make_node('fail_safe_peer')
        self.states: list[ValveState] = []
        self.diagnostics: list[DiagnosticStatus] = []
        self.node.create_subscription(ValveState, 'abs/valve_state', self.states.append, 10)
        self.node.create_subscription(
            DiagnosticArray, '/diagnostics', lambda array: self.diagnostics.extend(array.status), 10
        )
        self.commands = self.node.create_publisher(ValveCommand, 'abs/valve_command', 10)

    def send(self, step: int, command: int, stamp_s: float) -> ValveState:
        message = ValveCommand(step=step, command=command)
        message.header.stamp = seconds_stamp(stamp_s)
        message.header.frame_id = 'front_wheel'
        count = len(self.states)
        self.commands.publish(message)
        assert spin_until(
            self.executor, lambda: any(s.step == step for s in self.states[count:]), REPLY_TIMEOUT_S
        ), f'no valve state for step {step}'
        return next(s for s in self.states[count:] if s.step == step)


def actuator(ros_context, **values) -> ValveActuatorNode:
    return ValveActuatorNode(
        context=ros_context,
        parameter_overrides=[Parameter(name, value=value) for name, value in values.items()],
    )


def test_silent_controller_de_energises_and_the_next_command_resumes(
    ros_context, ros_executor, make_node
):
    peer = Peer(make_node, ros_executor)
    # a timeout longer than this test's own round trips, so only the deliberate silence trips it
    node = actuator(ros_context, use_sim_time=False, command_timeout_s=0.3)
    ros_executor.add_node(node)
    try:
        assert wait_for_match(ros_executor, peer.commands)
        stamp0_s = 100.0
        for step in range(5):
            released = peer.send(step, COMMAND_RELEASE, stamp0_s + step * 1e-3)
        assert released.release_valve_open and not released.fail_safe
        count = len(peer.states)
        silent_from = time.monotonic()
        assert spin_until(
            ros_executor, lambda: any(s.fail_safe for s in peer.states[count:]), REPLY_TIMEOUT_S
        ), 'no fail-safe ValveState'
        noticed_after_s = time.monotonic() - silent_from
        fail_safe = next(s for s in peer.states[count:] if s.fail_safe)
        assert fail_safe.hold_valve_open and not fail_safe.release_valve_open
        assert fail_safe.step == 4 and fail_safe.command == COMMAND_RELEASE  # last one received
        assert fail_safe.header.frame_id == 'front_wheel'
        # stamped in the commands' time base: the last stamp plus the silence
        delay_s = stamp_seconds(fail_safe.header.stamp) - (stamp0_s + 4e-3)
        assert 0.3 < delay_s <= noticed_after_s + 0.01
        assert stamp_seconds(fail_safe.release_valve_last_switch) == pytest.approx(
            stamp_seconds(fail_safe.header.stamp)
        )
        assert node.fail_safe and node.fail_safe_count == 1
        assert spin_until(
            ros_executor,
            lambda: any(d.level == DiagnosticStatus.ERROR for d in peer.diagnostics),
            REPLY_TIMEOUT_S,
        )
        error = next(d for d in peer.diagnostics if d.level == DiagnosticStatus.ERROR)
        assert 'fail-safe' in error.message and error.name.startswith('valve_actuator')
        assert {kv.key: kv.value for kv in error.values}['fail_safe'] == 'true'
        # a re-sent step now gets the fail-safe state
        assert peer.send(4, COMMAND_RELEASE, stamp0_s + 4e-3).fail_safe
        # the next valid command ends it
        resumed = peer.send(5, COMMAND_APPLY, stamp0_s + 0.5)
        assert not resumed.fail_safe and not node.fail_safe
        assert resumed.hold_valve_open and not resumed.release_valve_open
        errors = sum(d.level == DiagnosticStatus.ERROR for d in peer.diagnostics)
        assert spin_until(
            ros_executor,
            lambda: peer.diagnostics[-1].level == DiagnosticStatus.OK,
            REPLY_TIMEOUT_S,
        )
        assert sum(d.level == DiagnosticStatus.ERROR for d in peer.diagnostics) == errors
    finally:
        ros_executor.remove_node(node)
        node.destroy_node()


def test_lockstep_mode_has_no_command_timeout(ros_context, ros_executor, make_node):
    peer = Peer(make_node, ros_executor)
    node = actuator(ros_context, use_sim_time=True)
    ros_executor.add_node(node)
    try:
        assert wait_for_match(ros_executor, peer.commands)
        assert peer.send(0, COMMAND_RELEASE, 0.0).step == 0
        spin_until(ros_executor, lambda: False, 0.3)  # 30 command timeouts of silence
        assert not node.fail_safe and not any(s.fail_safe for s in peer.states)
    finally:
        ros_executor.remove_node(node)
        node.destroy_node()


def test_bad_command_timeout_is_refused(ros_context):
    with pytest.raises(ConfigError, match=r'command_timeout_s'):
        actuator(ros_context, use_sim_time=False, command_timeout_s=0.0)


# A controller process that answers each wheel-speed sample like the cbm node does (same header
# and step): APPLY for the first APPLY_SAMPLES samples, then RELEASE, until it is killed.
APPLY_SAMPLES = 150
CONTROLLER = textwrap.dedent(
    f"""
    import rclpy
    from rclpy.qos import qos_profile_sensor_data
    from ebike_abs_controller.node_params import make_executor, spin
    from ebike_abs_msgs.msg import ValveCommand, WheelSpeed

    rclpy.init()
    node = rclpy.create_node('release_controller')
    publisher = node.create_publisher(ValveCommand, 'abs/valve_command', 10)
    answered = [0]

    def answer(sample):
        answered[0] += 1
        command = ValveCommand.APPLY if answered[0] <= {APPLY_SAMPLES} else ValveCommand.RELEASE
        publisher.publish(ValveCommand(header=sample.header, step=sample.step, command=command))

    node.create_subscription(WheelSpeed, 'wheel/speed', answer, qos_profile_sensor_data)
    spin(node, make_executor())
    """
)


def test_killing_the_controller_during_a_release_restores_rider_braking(
    ros_context, ros_executor, make_node, tmp_path
):
    namespace = unique_namespace()
    observer = make_node('fail_safe_observer', namespace=namespace)
    states: list[tuple[float, ValveState]] = []
    plant_states: list[PlantState] = []
    observer.create_subscription(
        ValveState, 'abs/valve_state', lambda m: states.append((time.time(), m)), 100
    )
    # realtime mode: the plant offers best effort (sensor data)
    observer.create_subscription(
        PlantState, 'plant/state', plant_states.append, qos_profile_sensor_data
    )
    env = {**os.environ, 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST', 'PYTHONUNBUFFERED': '1'}
    processes = []
    try:
        processes.append(
            start_node(
                'wheel_speed_sensor_node', namespace, tmp_path / 'sensor.log', 'use_sim_time:=false'
            )
        )
        processes.append(
            start_node(
                'valve_actuator_node', namespace, tmp_path / 'actuator.log', 'use_sim_time:=false'
            )
        )
        with (tmp_path / 'controller.log').open('w') as log:
            controller = subprocess.Popen(
                [sys.executable, '-c', CONTROLLER, '--ros-args', '-r', f'__ns:={namespace}'],
                stdout=log,
                stderr=subprocess.STDOUT,
                env=env,
            )
        processes.append(controller)
        assert spin_until(
            ros_executor,
            lambda: (
                observer.count_publishers(f'{namespace}/abs/valve_command') >= 1
                and observer.count_subscribers(f'{namespace}/abs/valve_command') >= 1
                and observer.count_subscribers(f'{namespace}/wheel/speed') >= 1
            ),
            60.0,
        ), 'the controller, actuator and sensor did not come up'
        processes.append(
            start_node(
                'plant_node', namespace, tmp_path / 'plant.log',
                'mode:=realtime', 'use_sim_time:=false', 'surface:=dry', 'road_class:=flat',
                'wait_for_subscribers:=2',
            )
        )  # fmt: skip

        def releasing_for_a_while() -> bool:
            open_states = [m for _, m in states if m.release_valve_open]
            return len(open_states) >= 60  # ~60 ms of RELEASE in effect

        assert spin_until(ros_executor, releasing_for_a_while, 60.0), 'no RELEASE took effect'
        controller.send_signal(signal.SIGKILL)
        killed_s = time.time()
        controller.wait(timeout=10.0)
        assert spin_until(
            ros_executor, lambda: states and states[-1][1].fail_safe, REPLY_TIMEOUT_S
        ), f'no fail-safe ValveState:\n{(tmp_path / "actuator.log").read_text()}'
        # the fail-safe that lasts (on a loaded machine a stall of the live controller may have
        # tripped one before, which its next command ended)
        last_normal = max(k for k, (_, m) in enumerate(states) if not m.fail_safe)
        received_s, fail_safe = states[last_normal + 1]
        assert fail_safe.hold_valve_open and not fail_safe.release_valve_open
        fail_safe_s = stamp_seconds(fail_safe.header.stamp)
        print(
            f'fail-safe {1e3 * (fail_safe_s - killed_s):.1f} ms after the kill (stamp), '
            f'received {1e3 * (received_s - killed_s):.1f} ms after it'
        )
        assert fail_safe_s - killed_s <= KILL_TO_FAIL_SAFE_S

        # the plant, fed the de-energised valves, builds pressure again. Judged on its states in
        # the order they arrived, not on stamps: a plant catching up after a stall of a loaded VM
        # runs its periods back to back, its stamps behind the wall clock and the actuator's (seen
        # on CI: the fail-safe stamp 315 ms before the kill). The controller never commands APPLY
        # after its RELEASE, so only the fail-safe closes the release valve in the plant again.
        def rider_braking() -> list[PlantState]:
            releasing = [k for k, s in enumerate(plant_states) if s.release_valve_open]
            after = [] if not releasing else plant_states[releasing[-1] + 1 :]
            first = next((k for k, s in enumerate(after) if s.hold_valve_open), None)
            return [] if first is None else after[first:]  # from the hold valve's opening delay

        def pressure_built() -> bool:
            braking = rider_braking()
            return bool(braking) and (
                braking[-1].caliper_pressure_bar > braking[0].caliper_pressure_bar + 2.0
            )

        def history() -> str:  # the plant's valves and pressure, one run per change of valves
            runs: list[list] = []
            for s in plant_states:
                valves = (s.hold_valve_open, s.release_valve_open)
                if not runs or runs[-1][0] != valves:
                    runs.append([valves, 0, s.caliper_pressure_bar])
                runs[-1][1] += 1
            return '; '.join(f'hold/release {v}: {n} states from {p:.1f} bar' for v, n, p in runs)

        assert any(s.release_valve_open for s in plant_states), 'the plant never released'
        assert spin_until(ros_executor, pressure_built, REPLY_TIMEOUT_S), (
            f'no pressure rise: {history()}'
        )
        # once applied, the de-energised valves stay: nothing commands them any more
        assert all(s.hold_valve_open and not s.release_valve_open for s in rider_braking()), (
            history()
        )
    finally:
        stop_processes(processes, STOP_TIMEOUT_S)
