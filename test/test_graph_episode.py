"""graph_episode: one episode on the real node graph (separate processes, DDS, rosbag2).

Every graph test runs a short wet episode (a fraction of a second simulated) and checks that no
process of the episode's namespace is left afterwards, whatever the outcome.
"""

import math
import os
import signal
from pathlib import Path

import numpy as np
import pytest

from ebike_abs_controller.config import ConfigError
from ebike_abs_plant.scenario import load_simulation_settings
from ebike_abs_tuner import graph_episode as ge
from ebike_abs_tuner.bag_io import PLANT_STATE_TYPE, read_bag, read_run_trace
from ebike_abs_tuner.kpis import APPLY

SHORT_S = 0.3  # simulated seconds of the short episodes (the wet stop takes ~0.95 s)


def wet(**changes):
    return load_simulation_settings().default_scenario.with_changes(surface='wet', **changes)


def episode_pids(namespace: str, executable: str = '') -> list[int]:
    """PIDs of live processes started with ``-r __ns:=<namespace>`` (and ``executable``)."""
    pids = []
    for entry in Path('/proc').iterdir():
        if not entry.name.isdigit():
            continue
        try:
            arguments = (entry / 'cmdline').read_bytes().split(b'\0')
        except OSError:
            continue
        if f'__ns:={namespace}'.encode() in arguments and (
            not executable or any(a.endswith(f'/{executable}'.encode()) for a in arguments)
        ):
            pids.append(int(entry.name))
    return pids


@pytest.mark.parametrize(
    ('value', 'text'),
    [
        (25.0, 'x:=25.0'),
        (1e-05, 'x:=1.0e-05'),
        (2.5e20, 'x:=2.5e+20'),
        (3, 'x:=3'),
        (True, 'x:=true'),
        ('wet', 'x:=wet'),
        (('clock', 'plant/state'), 'x:=[clock, plant/state]'),
    ],
)
def test_parameter_arguments_keep_their_type(value, text):
    assert ge.parameter_argument('x', value) == text


def test_non_finite_parameter_is_refused():
    with pytest.raises(ConfigError, match='x: nan'):
        ge.parameter_argument('x', math.nan)


@pytest.mark.parametrize(
    ('changes', 'message'),
    [
        ({'controller': 'pid'}, "unknown controller 'pid'"),
        ({'gains': {'k4_mps2': 1.0}}, "unknown gain 'k4_mps2'"),
        ({'gains': {'k1_mps2': math.inf}}, 'gain k1_mps2: expected a finite number'),
        ({'window_s': 0.0}, 'window_s must be a finite number > 0'),
        ({'namespace': '/two/tokens'}, 'namespace'),
        ({'namespace': 'relative'}, 'namespace'),
    ],
)
def test_bad_requests_are_refused(changes, message):
    with pytest.raises(ConfigError, match=message):
        ge.EpisodeRequest(wet(), **changes)


def test_existing_bag_path_is_refused(tmp_path):
    with pytest.raises(ConfigError, match='exists already'):
        ge.EpisodeRequest(wet(), bag_path=tmp_path)


def test_missing_executable_is_named():
    with pytest.raises(ge.GraphEpisodeError, match='no_such_node of ebike_abs_plant not found'):
        ge.resolve_executable('ebike_abs_plant', 'no_such_node')
    with pytest.raises(ge.GraphEpisodeError, match='no_such_package is not installed'):
        ge.resolve_executable('no_such_package', 'plant')


def test_every_node_is_found_where_ros2_run_looks():
    request = ge.EpisodeRequest(wet(), bag_path=Path('/nonexistent/bag'))
    for controller in ge.CONTROLLERS:
        launches = ge.episode_launches(
            ge.EpisodeRequest(wet(), controller=controller, bag_path=request.bag_path),
            expected_state_subscribers=3,
        )
        for launch in launches:
            path = ge.resolve_executable(launch.package, launch.executable)
            assert path.parts[-3:] == ('lib', launch.package, launch.executable)


def test_recorded_abs_off_episode(tmp_path):
    namespace = ge.unique_namespace('test_graph')
    feedback = []
    request = ge.EpisodeRequest(
        wet(max_duration_s=SHORT_S),
        controller='none',
        bag_path=tmp_path / 'run' / 'bag',
        log_dir=tmp_path / 'run' / 'logs',
        namespace=namespace,
    )
    result = ge.run_graph_episode(request, on_feedback=lambda t, v: feedback.append((t, v)))
    assert not episode_pids(namespace), 'episode processes left running'

    trace = result.trace
    steps = trace['step']
    assert steps[0] == 0 and steps[-1] == round(SHORT_S / 0.001)
    assert result.missing_states == 0 and np.all(np.diff(steps) == 1)
    assert np.allclose(trace['time_s'], steps * 0.001, atol=1e-9)
    assert trace['finished'][-1] and not trace['finished'][:-1].any()
    assert np.all(trace['valve_command'] == APPLY), 'ABS off must never leave APPLY'
    assert np.all(np.diff(trace['speed_mps']) < 0.0), 'the bike must slow down'

    kpis = result.kpis
    assert not kpis['stopped'] and kpis['release_cycles'] == 0
    assert result.braking_distance_m == pytest.approx(trace['position_m'][-1])
    assert result.summary()['bag_path'] == str(tmp_path / 'run' / 'bag')
    assert 0.0 < result.real_time_factor < 100.0

    assert feedback, 'no feedback'
    times = [t for t, _ in feedback]
    assert times == sorted(times) and times[-1] == pytest.approx(SHORT_S)

    recorded = read_run_trace(tmp_path / 'run' / 'bag')
    assert np.array_equal(recorded.step, steps)
    assert np.array_equal(recorded.position_m, trace['position_m'])
    assert recorded.valve_command_source.endswith('/abs/valve_command')
    for node in ('plant', 'wheel_speed_sensor', 'valve_actuator', 'cbm', 'recorder'):
        assert (tmp_path / 'run' / 'logs' / f'{node}.log').is_file()


def test_a_node_that_dies_is_reported_with_its_output(tmp_path):
    namespace = ge.unique_namespace('test_graph')
    request = ge.EpisodeRequest(
        wet(max_duration_s=SHORT_S),
        gains={'k1_mps2': -5.0},  # outside the cbm node's range: it refuses to start
        log_dir=tmp_path,
        namespace=namespace,
    )
    with pytest.raises(ge.GraphEpisodeError) as error:
        ge.run_graph_episode(request)
    text = str(error.value)
    assert 'cbm (ebike_abs_controller cbm) exited with code 2' in text
    assert 'k1_mps2' in text and str(tmp_path / 'cbm.log') in text
    assert not episode_pids(namespace), 'episode processes left running'


def test_lockstep_timeout_is_reported_and_a_frozen_node_killed(tmp_path):
    namespace = ge.unique_namespace('test_graph')
    frozen = []

    def freeze_actuator(sim_time_s: float, speed_mps: float) -> None:
        if not frozen:
            frozen.extend(episode_pids(namespace, 'valve_actuator'))
            for pid in frozen:
                os.kill(pid, signal.SIGSTOP)

    request = ge.EpisodeRequest(
        wet(max_duration_s=5.0),
        controller='none',
        log_dir=tmp_path,
        lockstep_timeout_s=1.0,
        namespace=namespace,
    )
    with pytest.raises(ge.GraphEpisodeError, match='lock-step timeout') as error:
        ge.run_graph_episode(request, on_feedback=freeze_actuator)
    assert frozen, 'the valve actuator was not found'
    assert 'plant (ebike_abs_plant plant) exited with code 1' in str(error.value)
    assert not episode_pids(namespace), 'episode processes left running'


def test_wall_clock_timeout(tmp_path):
    namespace = ge.unique_namespace('test_graph')
    request = ge.EpisodeRequest(
        wet(max_duration_s=SHORT_S), wall_timeout_s=0.5, log_dir=tmp_path, namespace=namespace
    )
    with pytest.raises(ge.GraphEpisodeError, match='wall-clock timeout of 0.5 s while starting'):
        ge.run_graph_episode(request)
    assert not episode_pids(namespace), 'episode processes left running'


def test_cancel_stops_the_processes(tmp_path):
    namespace = ge.unique_namespace('test_graph')
    running = []
    request = ge.EpisodeRequest(
        wet(max_duration_s=10.0),
        controller='none',
        bag_path=tmp_path / 'bag',
        log_dir=tmp_path / 'logs',
        namespace=namespace,
    )
    # the first state can reach the observer before the plant's answer to ~/start does: the
    # cancel then comes while starting the episode (seen on a loaded CI machine)
    with pytest.raises(ge.EpisodeCancelledError, match='while (starting|running) the episode'):
        ge.run_graph_episode(
            request, on_feedback=lambda t, v: running.append(t), should_stop=lambda: bool(running)
        )
    assert not episode_pids(namespace), 'episode processes left running'
    # the recorder closed a readable bag (cancelled early, it may hold a single state)
    states = [s for s in read_bag(tmp_path / 'bag').values() if s.msgtype == PLANT_STATE_TYPE]
    assert len(states) == 1 and len(states[0]) >= 1
