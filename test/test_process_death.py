"""No node process outlives what started it: SIGKILL and SIGHUP of braking_test, SIGKILL of a
graph episode and of episode_runner; a plant that gets no ~/start gives up (issue 14 item 4).
Real processes."""

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from ament_index_python.packages import get_package_prefix
from rclpy.action import ActionClient
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node

from ebike_abs_msgs.action import RunEpisode
from ros_helpers import private_context, spin_until

START_TIMEOUT_S = 240.0  # config check and node start-up on a loaded 2-core machine
GONE_TIMEOUT_S = 20.0  # "a few seconds": SIGTERM handling plus interpreter exit, generous


def executable(package: str, name: str) -> str:
    return str(Path(get_package_prefix(package)) / 'lib' / package / name)


def children(pid: int) -> dict[int, str]:
    """Live (non-zombie) child processes of ``pid``: pid -> command line."""
    found = {}
    for entry in Path('/proc').iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / 'stat').read_text().rsplit(')', 1)[1].split()
            command = (entry / 'cmdline').read_bytes().replace(b'\0', b' ').decode()
        except OSError:
            continue
        if stat[0] != 'Z' and int(stat[1]) == pid:
            found[int(entry.name)] = command
    return found


def alive(pids) -> list[int]:
    """The pids of ``pids`` still running (zombies count as gone)."""
    running = []
    for pid in pids:
        try:
            state = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()[0]
        except OSError:
            continue
        if state != 'Z':
            running.append(pid)
    return running


def wait_for_nodes(parent: subprocess.Popen, wanted: tuple[str, ...]) -> dict[int, str]:
    """Wait until ``parent`` runs node processes whose command lines contain every ``wanted``."""
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline:
        assert parent.poll() is None, f'the parent exited early with {parent.returncode}'
        nodes = {
            pid: command
            for pid, command in children(parent.pid).items()
            if '--check-config' not in command
        }
        if all(any(name in command for command in nodes.values()) for name in wanted):
            return nodes
        time.sleep(0.2)
    raise AssertionError(f'the node processes {wanted} did not start')


def assert_gone(pids) -> None:
    deadline = time.monotonic() + GONE_TIMEOUT_S
    while alive(pids) and time.monotonic() < deadline:
        time.sleep(0.1)
    left = alive(pids)
    for pid in left:  # do not leave them behind for the next test
        os.kill(pid, signal.SIGKILL)
    assert not left, f'node processes still running {GONE_TIMEOUT_S} s after their parent died'


NODES = (
    'lib/ebike_abs_plant/plant',
    'wheel_speed_sensor',
    'valve_actuator',
    'lib/ebike_abs_controller/cbm',
)


@pytest.fixture
def braking_test(tmp_path):
    process = subprocess.Popen(
        [executable('ebike_abs_tuner', 'braking_test'), '--surfaces', 'ice', '--no-oracle',
         '--jobs', '1', '--runs-dir', str(tmp_path), '--name', 'killed'],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        env=dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST'),
        start_new_session=True,  # its own terminal session, as a shell gives it
    )  # fmt: skip
    try:
        yield process
    finally:
        if process.poll() is None:
            process.kill()
        process.wait()


def test_braking_test_killed_with_sigkill_takes_its_nodes_along(braking_test):
    nodes = wait_for_nodes(braking_test, (*NODES, 'recorder'))
    braking_test.send_signal(signal.SIGKILL)
    braking_test.wait(timeout=10)
    assert_gone(nodes)


def test_braking_test_sighup_stops_like_ctrl_c(braking_test):
    nodes = wait_for_nodes(braking_test, NODES)
    braking_test.send_signal(signal.SIGHUP)  # the terminal closed
    _, error = braking_test.communicate(timeout=60)
    assert braking_test.returncode == 130, error
    assert 'interrupted; every episode process was stopped' in error.decode()
    assert 'Traceback' not in error.decode()
    assert_gone(nodes)


EPISODE_SCRIPT = textwrap.dedent(
    """
    from ebike_abs_plant.scenario import load_simulation_settings
    from ebike_abs_tuner.graph_episode import EpisodeRequest, run_graph_episode
    scenario = load_simulation_settings().default_scenario.with_changes(surface='ice')
    run_graph_episode(EpisodeRequest(scenario=scenario, controller='cbm'))
    """
)


def test_a_graph_episode_whose_process_is_killed_leaves_no_node():
    process = subprocess.Popen(
        [sys.executable, '-c', EPISODE_SCRIPT],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST'),
    )
    try:
        nodes = wait_for_nodes(process, NODES)
        process.send_signal(signal.SIGKILL)
        process.wait(timeout=10)
        assert_gone(nodes)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()


def test_a_plant_without_a_start_request_gives_up(tmp_path):
    done = subprocess.run(
        [executable('ebike_abs_plant', 'plant'), '--ros-args', '-p', 'autostart:=false',
         '-p', 'start_timeout_s:=2.0', '-r', '__ns:=/plant_start_timeout_test'],
        capture_output=True,
        text=True,
        timeout=120,
        env=dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST'),
    )  # fmt: skip
    assert done.returncode == 1, done.stderr
    assert 'start_timeout_s 2): waited for a ~/start request; exiting' in done.stderr
    assert 'Traceback' not in done.stderr


def test_an_episode_runner_killed_mid_episode_leaves_no_node(tmp_path):

    namespace = f'/killed_runner_{os.getpid()}'
    runner = subprocess.Popen(
        [executable('ebike_abs_tuner', 'episode_runner'), '--ros-args', '-r', f'__ns:={namespace}',
         '-p', f'runs_dir:={tmp_path}'],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST'),
    )  # fmt: skip
    try:
        with private_context() as context:
            node = Node('killed_runner_client', context=context)
            executor = SingleThreadedExecutor(context=context)
            executor.add_node(node)
            client = ActionClient(node, RunEpisode, f'{namespace}/run_episode')
            assert spin_until(executor, client.server_is_ready, START_TIMEOUT_S), 'no server'
            goal = RunEpisode.Goal(
                surface='ice', road_class='A', initial_speed_mps=25.0 / 3.6,
                lever_pressure_bar=70.0, abs_enabled=True, controller='cbm',
                stop_speed_mps=8.0 / 3.6, max_duration_s=20.0,
            )  # fmt: skip
            client.send_goal_async(goal)
            executor.spin_once(timeout_sec=0.1)
            nodes = wait_for_nodes(runner, NODES)
            runner.send_signal(signal.SIGKILL)
            runner.wait(timeout=10)
            client.destroy()
            executor.shutdown(timeout_sec=1.0)
            node.destroy_node()
        assert_gone(nodes)
    finally:
        if runner.poll() is None:
            runner.kill()
            runner.wait()
