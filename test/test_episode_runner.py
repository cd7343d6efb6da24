"""episode_runner: the RunEpisode action server, as a process, driven by an in-test client.

The runner is started where ``ros2 run ebike_abs_tuner episode_runner`` finds it, in a namespace
of its own; the client lives in a private rclpy context.
"""

import math
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest
from action_msgs.msg import GoalStatus
from ament_index_python.packages import get_package_prefix
from rclpy.action import ActionClient
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node

from ebike_abs_msgs.action import RunEpisode
from ebike_abs_tuner.bag_io import read_run_trace
from ebike_abs_tuner.episode_runner_node import goal_controller, goal_gains, goal_scenario
from ros_helpers import private_context, spin_until

SERVER_TIMEOUT_S = 30.0
RESULT_TIMEOUT_S = 120.0
EXIT_TIMEOUT_S = 20.0


def make_goal(**changes) -> RunEpisode.Goal:
    goal = RunEpisode.Goal(
        surface='wet',
        road_class='A',
        seed=0,
        initial_speed_mps=25.0 / 3.6,
        lever_pressure_bar=70.0,
        lever_rise_time_s=0.0,
        abs_enabled=True,
        controller='cbm',
        stop_speed_mps=8.0 / 3.6,
        max_duration_s=0.3,
    )
    for name, value in changes.items():
        setattr(goal, name, value)
    return goal


@pytest.fixture(scope='module')
def runner(tmp_path_factory):
    """An episode_runner process serving /<namespace>/run_episode, stopped with SIGINT."""
    runs_dir = tmp_path_factory.mktemp('episodes')
    namespace = f'/test_runner_{os.getpid()}'
    executable = Path(get_package_prefix('ebike_abs_tuner')) / 'lib/ebike_abs_tuner/episode_runner'
    log = (runs_dir / 'runner.log').open('w')
    process = subprocess.Popen(
        [str(executable), '--ros-args', '-r', f'__ns:={namespace}', '-p', f'runs_dir:={runs_dir}'],
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    try:
        yield namespace, runs_dir, process
    finally:
        if process.poll() is None:
            process.send_signal(signal.SIGINT)
            try:
                process.wait(timeout=EXIT_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
        log.close()


@pytest.fixture(scope='module')
def client(runner):
    namespace, _, _ = runner
    with private_context() as context:
        node = Node('test_episode_client', context=context)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        action_client = ActionClient(node, RunEpisode, f'{namespace}/run_episode')
        try:
            assert spin_until(executor, action_client.server_is_ready, SERVER_TIMEOUT_S), (
                f'no {namespace}/run_episode server within {SERVER_TIMEOUT_S} s'
            )
            yield executor, action_client
        finally:
            action_client.destroy()
            executor.shutdown(timeout_sec=1.0)
            node.destroy_node()


def send(client, goal, *, on_feedback=None, cancel_after_feedback=False):
    """Send ``goal``; returns (status, result, feedback list)."""
    executor, action_client = client
    feedback = []

    def record(message):
        feedback.append(message.feedback)
        if on_feedback is not None:
            on_feedback(message.feedback)

    sent = action_client.send_goal_async(goal, feedback_callback=record)
    assert spin_until(executor, sent.done, SERVER_TIMEOUT_S), 'goal not answered'
    handle = sent.result()
    assert handle.accepted, 'goal rejected'
    if cancel_after_feedback:
        assert spin_until(executor, lambda: bool(feedback), RESULT_TIMEOUT_S), 'no feedback'
        handle.cancel_goal_async()
    result = handle.get_result_async()
    assert spin_until(executor, result.done, RESULT_TIMEOUT_S), 'no result'
    return result.result().status, result.result().result, feedback


def test_recorded_episode_gives_feedback_kpis_and_a_bag(client, runner):
    _, runs_dir, _ = runner
    status, result, feedback = send(client, make_goal(record_bag=True))
    assert status == GoalStatus.STATUS_SUCCEEDED, result.error
    assert result.success and result.error == ''
    assert feedback, 'no feedback'
    times = [f.sim_time_s for f in feedback]
    assert times == sorted(times) and times[-1] == pytest.approx(0.3)
    assert 0.0 < feedback[-1].speed_mps < 25.0 / 3.6
    assert not result.stopped and math.isnan(result.stop_time_s)  # 0.3 s: still braking
    assert 1.0 < result.braking_distance_m < 0.3 * 25.0 / 3.6
    bag = Path(result.bag_path)
    assert bag.is_absolute() and runs_dir in bag.parents
    trace = read_run_trace(bag)
    assert trace.position_m[-1] == pytest.approx(result.braking_distance_m)
    assert (bag.parent / 'logs' / 'plant.log').is_file()


def test_unknown_surface_fails_with_a_clear_error(client):
    status, result, _ = send(client, make_goal(surface='mud'))
    assert status == GoalStatus.STATUS_ABORTED
    assert not result.success
    assert "goal.surface 'mud' is not one of" in result.error
    assert result.bag_path == ''


def test_stop_speed_above_initial_speed_fails(client):
    status, result, _ = send(client, make_goal(stop_speed_mps=10.0))
    assert status == GoalStatus.STATUS_ABORTED and not result.success
    assert 'goal.stop_speed_mps = 10.0 must be below goal.initial_speed_mps' in result.error


def test_cancel_ends_the_episode(client):
    started = time.monotonic()
    status, result, _ = send(
        client, make_goal(surface='ice', max_duration_s=20.0), cancel_after_feedback=True
    )
    assert status == GoalStatus.STATUS_CANCELED
    assert not result.success and result.error == 'cancelled'
    assert time.monotonic() - started < 60.0


def test_runner_still_serves_and_a_sigint_stops_it_with_its_episode(client, runner):
    status, result, _ = send(client, make_goal(abs_enabled=False, controller=''))
    assert status == GoalStatus.STATUS_SUCCEEDED and result.release_cycles == 0
    executor, action_client = client
    _, _, process = runner
    feedback = []
    action_client.send_goal_async(
        make_goal(surface='ice', max_duration_s=20.0), feedback_callback=feedback.append
    )
    assert spin_until(executor, lambda: bool(feedback), RESULT_TIMEOUT_S), 'no feedback'
    process.send_signal(signal.SIGINT)
    assert process.wait(timeout=EXIT_TIMEOUT_S) == 0
    left = [
        entry.name
        for entry in Path('/proc').iterdir()
        if entry.name.isdigit() and _started_by(entry, process.pid)
    ]
    assert not left, f'episode processes of the runner left running: {left}'


def _started_by(entry: Path, runner_pid: int) -> bool:
    """Whether /proc/<pid> is an episode process of the runner (its namespaces name its pid)."""
    try:
        return f'__ns:=/ebike_episode_{runner_pid}_'.encode() in (entry / 'cmdline').read_bytes()
    except OSError:
        return False


@pytest.mark.parametrize(
    ('changes', 'message'),
    [
        ({'road_class': 'Z'}, "goal.road_class 'Z' is not one of"),
        ({'controller': 'pid'}, "goal.controller 'pid' is not one of"),
        ({'initial_speed_mps': 0.0}, 'goal.initial_speed_mps = 0.0 is outside (0.0'),
        ({'initial_speed_mps': math.nan}, 'goal.initial_speed_mps = nan is not a finite number'),
        ({'lever_pressure_bar': -1.0}, 'goal.lever_pressure_bar = -1.0 is outside (0.0, 300.0]'),
        ({'max_duration_s': 0.0}, 'goal.max_duration_s = 0.0 is outside (0.0, 600.0]'),
        ({'seed': 2**31}, 'goal.seed = 2147483648 is above'),
    ],
)
def test_goal_validation_names_the_bad_value(changes, message):
    goal = make_goal(**changes)
    with pytest.raises(ValueError, match=message.replace('(', r'\(').replace('[', r'\[')):
        goal_controller(goal)
        goal_scenario(goal)


def test_goal_gains():
    assert goal_gains(make_goal()) == {}  # all zero: the gain table's entry
    assert goal_gains(make_goal(k1_mps2=20.0, k3_mps2=15.0, release_delay_s=0.01)) == {
        'k1_mps2': 20.0,
        'k3_mps2': 15.0,
        'release_delay_s': 0.01,
    }
    with pytest.raises(ValueError, match='goal.k1_mps2 = 0.0 is outside'):
        goal_gains(make_goal(k3_mps2=15.0))
    assert goal_controller(make_goal(abs_enabled=False)) == 'none'
    assert goal_controller(make_goal(controller='')) == 'cbm'
