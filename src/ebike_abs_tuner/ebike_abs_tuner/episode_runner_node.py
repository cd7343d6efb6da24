"""ROS 2 node ``episode_runner``: serves ``ebike_abs_msgs/action/RunEpisode`` on the node graph.

Action ``run_episode`` (relative to the node's namespace, so several runners on one ROS domain
are told apart by namespace: ``-r __ns:=/runner1`` serves ``/runner1/run_episode``). Each goal is
one episode run by :func:`ebike_abs_tuner.graph_episode.run_graph_episode`: its own plant,
sensor, valve actuator and controller processes (and recorder, with ``record_bag``) in a namespace
of their own. Feedback: simulated time and bike speed, about every 0.1 s of wall time. Result: the
KPIs and, when recorded, the bag's absolute path (``<runs_dir>/<episode>/bag``, the processes'
output next to it in ``logs/``).

Goals are accepted and queued; ``max_parallel_episodes`` of them run at once (the others wait in
the queue without holding an executor thread). A goal that cannot be run ends with
``success = false`` and an ``error`` naming the bad value or what went wrong (status ABORTED, or
CANCELED after a cancel request); the node keeps serving.

Goal conventions: ``controller`` '' means ``cbm``; with ``abs_enabled`` false the controller is
ignored (the valves stay in APPLY). ``k1_mps2``, ``k3_mps2`` and ``release_delay_s`` all 0 take
the surface's entry of the gain table (``config/cbm_gains.yaml``); otherwise all three are used as
given. ``k2_per_s`` and ``k5_mps2`` at 0 take ``config/cbm.params.yaml``'s values.

Parameters: ``runs_dir`` (default ``runs/episodes``, relative to the working directory),
``max_parallel_episodes`` (1), ``startup_timeout_s`` (60), ``lockstep_timeout_s`` (10),
``wall_timeout_s`` (0: automatic, see :class:`~ebike_abs_tuner.graph_episode.EpisodeRequest`).
"""

from __future__ import annotations

import collections
import itertools
import math
import os
import signal
import sys
import threading
import traceback
from datetime import UTC, datetime
from pathlib import Path

import rclpy
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.action import ActionServer, CancelResponse
from rclpy.action.server import ServerGoalHandle
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.node import Node

from ebike_abs_controller.config import ConfigError
from ebike_abs_controller.node_params import SEED_MAX, SPIN_TIMEOUT_S
from ebike_abs_controller.tyre import SURFACES
from ebike_abs_msgs.action import RunEpisode
from ebike_abs_plant.road import FLAT, ROAD_CLASSES
from ebike_abs_plant.scenario import KMH_PER_MPS, Scenario
from ebike_abs_tuner.graph_episode import (
    EpisodeCancelledError,
    EpisodeRequest,
    EpisodeResult,
    GraphEpisodeError,
    run_graph_episode,
)

NODE_NAME = 'episode_runner'
ACTION_NAME = 'run_episode'
ABS_CONTROLLERS = ('cbm', 'bangbang', 'oracle')
MAX_SPEED_MPS = 120.0 / KMH_PER_MPS  # the plant's range of initial_speed_kmh
MAX_LEVER_PRESSURE_BAR = 300.0
MAX_RISE_TIME_S = 10.0
MAX_DURATION_S = 600.0
MAX_GAIN = 1000.0
MAX_RELEASE_DELAY_S = 10.0
STOP_WAIT_S = 60.0  # at shutdown: wait this long for running episodes to stop their processes
EXIT_BAD_PARAMETER = 2
_bag_counter = itertools.count(1)


def _finite(name: str, value: float) -> float:
    if not math.isfinite(value):
        raise ConfigError(f'goal.{name} = {value!r} is not a finite number')
    return value


def _in_range(name: str, value: float, low: float, high: float, *, low_open: bool) -> float:
    """``value`` if low < value <= high (low_open) or low <= value <= high, else ConfigError."""
    _finite(name, value)
    if (value <= low if low_open else value < low) or value > high:
        bracket = '(' if low_open else '['
        raise ConfigError(f'goal.{name} = {value!r} is outside {bracket}{low}, {high}]')
    return value


def goal_gains(goal: RunEpisode.Goal) -> dict[str, float]:
    """CBM gain overrides of ``goal`` (see the module docstring); ConfigError naming a bad one."""
    gains: dict[str, float] = {}
    table = (goal.k1_mps2, goal.k3_mps2, goal.release_delay_s)
    for name, value in zip(('k1_mps2', 'k3_mps2', 'release_delay_s'), table, strict=True):
        _finite(name, value)
    if any(value != 0.0 for value in table):
        gains['k1_mps2'] = _in_range('k1_mps2', goal.k1_mps2, 0.0, MAX_GAIN, low_open=True)
        gains['k3_mps2'] = _in_range('k3_mps2', goal.k3_mps2, -MAX_GAIN, MAX_GAIN, low_open=False)
        gains['release_delay_s'] = _in_range(
            'release_delay_s', goal.release_delay_s, 0.0, MAX_RELEASE_DELAY_S, low_open=False
        )
    if goal.k2_per_s != 0.0:
        gains['k2_per_s'] = _in_range('k2_per_s', goal.k2_per_s, 0.0, MAX_GAIN, low_open=True)
    if goal.k5_mps2 != 0.0:
        gains['k5_mps2'] = _in_range('k5_mps2', goal.k5_mps2, -MAX_GAIN, MAX_GAIN, low_open=False)
    return gains


def goal_scenario(goal: RunEpisode.Goal) -> Scenario:
    """The scenario of ``goal``; ConfigError naming the first bad value."""
    if goal.surface not in SURFACES:
        raise ConfigError(f'goal.surface {goal.surface!r} is not one of {list(SURFACES)}')
    road_classes = (FLAT, *ROAD_CLASSES)
    if goal.road_class not in road_classes:
        raise ConfigError(f'goal.road_class {goal.road_class!r} is not one of {list(road_classes)}')
    if goal.seed > SEED_MAX:
        raise ConfigError(f'goal.seed = {goal.seed} is above {SEED_MAX}')
    initial = _in_range(
        'initial_speed_mps', goal.initial_speed_mps, 0.0, MAX_SPEED_MPS, low_open=True
    )
    stop = _in_range('stop_speed_mps', goal.stop_speed_mps, 0.0, MAX_SPEED_MPS, low_open=True)
    if stop >= initial:
        raise ConfigError(
            f'goal.stop_speed_mps = {stop!r} must be below goal.initial_speed_mps = {initial!r}'
        )
    return Scenario(
        surface=goal.surface,
        road_class=goal.road_class,
        seed=int(goal.seed),
        initial_speed_kmh=initial * KMH_PER_MPS,
        lever_pressure_bar=_in_range(
            'lever_pressure_bar', goal.lever_pressure_bar, 0.0, MAX_LEVER_PRESSURE_BAR,
            low_open=True,
        ),
        lever_rise_time_s=_in_range(
            'lever_rise_time_s', goal.lever_rise_time_s, 0.0, MAX_RISE_TIME_S, low_open=False
        ),
        stop_speed_kmh=stop * KMH_PER_MPS,
        max_duration_s=_in_range(
            'max_duration_s', goal.max_duration_s, 0.0, MAX_DURATION_S, low_open=True
        ),
    )  # fmt: skip


def goal_controller(goal: RunEpisode.Goal) -> str:
    """Controller kind of ``goal`` ('none' with ABS off); ConfigError for an unknown one."""
    if goal.controller not in ('', *ABS_CONTROLLERS):
        raise ConfigError(
            f'goal.controller {goal.controller!r} is not one of {list(ABS_CONTROLLERS)} '
            "(or '' for cbm)"
        )
    if not goal.abs_enabled:
        return 'none'
    return goal.controller or 'cbm'


def result_message(result: EpisodeResult) -> RunEpisode.Result:
    """The RunEpisode result of a successful episode (NaN where a KPI does not apply)."""
    kpis = result.kpis

    def number(name: str) -> float:
        value = kpis[name]
        return math.nan if value is None else float(value)

    return RunEpisode.Result(
        success=True,
        braking_distance_m=result.braking_distance_m,
        stop_time_s=number('stop_time_s'),
        stopped=bool(kpis['stopped']),
        locked=bool(kpis['locked']),
        min_slip=number('min_slip'),
        release_cycles=int(kpis['release_cycles']),
        peak_fx_n=number('peak_fx_n'),
        mean_decel_mps2=number('mean_decel_mps2'),
        bag_path=str(result.bag_path) if result.bag_path is not None else '',
    )


class EpisodeRunner(Node):
    """The ``episode_runner`` node (see the module docstring).

    Parameters
    ----------
    **node_options
        Passed to :class:`rclpy.node.Node` (``context``, ``namespace``, ``parameter_overrides``).

    Raises
    ------
    ConfigError
        A parameter is out of range.
    """

    def __init__(self, **node_options) -> None:
        super().__init__(NODE_NAME, **node_options)
        self.runs_dir = Path(self._declare('runs_dir', 'runs/episodes', 'directory of the bags'))
        self.max_parallel = self._declare(
            'max_parallel_episodes', 1, 'episodes run at once; further goals wait in a queue'
        )
        self.startup_timeout_s = self._declare(
            'startup_timeout_s', 60.0, 'wall-clock bound for the nodes to start and connect, s'
        )
        self.lockstep_timeout_s = self._declare(
            'lockstep_timeout_s', 10.0, "the plant's wall-clock bound without progress, s"
        )
        self.wall_timeout_s = self._declare(
            'wall_timeout_s', 0.0, 'wall-clock bound of one episode, s (0: automatic)'
        )
        if self.max_parallel < 1:
            raise ConfigError(f'max_parallel_episodes = {self.max_parallel} must be at least 1')
        for name in ('startup_timeout_s', 'lockstep_timeout_s'):
            if not getattr(self, name) > 0.0:
                raise ConfigError(f'{name} = {getattr(self, name)} must be > 0')
        if not self.wall_timeout_s >= 0.0:
            raise ConfigError(f'wall_timeout_s = {self.wall_timeout_s} must be >= 0')
        self._lock = threading.Lock()
        self._idle = threading.Condition(self._lock)
        self._queue: collections.deque[ServerGoalHandle] = collections.deque()
        self._running = 0
        self._stopping = threading.Event()
        self._server = ActionServer(
            self,
            RunEpisode,
            ACTION_NAME,
            self._execute,
            callback_group=ReentrantCallbackGroup(),
            handle_accepted_callback=self._on_accepted,
            cancel_callback=lambda _goal_handle: CancelResponse.ACCEPT,
        )
        self.get_logger().info(
            f'serving {self.resolve_topic_name(ACTION_NAME)} (up to {self.max_parallel} '
            f'episode(s) at once, bags under {self.runs_dir})'
        )

    def _declare(self, name: str, default: str | int | float, description: str):
        descriptor = ParameterDescriptor(description=description, read_only=True)
        try:
            return self.declare_parameter(name, default, descriptor).value
        except ParameterException as error:
            raise ConfigError(f'parameter {name}: {error}') from None

    # ------------------------------------------------------------------ queue
    def _on_accepted(self, goal_handle: ServerGoalHandle) -> None:
        with self._lock:
            self._queue.append(goal_handle)
        self._dispatch()

    def _dispatch(self) -> None:
        """Start queued goals while fewer than ``max_parallel_episodes`` run."""
        while True:
            with self._lock:
                if self._running >= self.max_parallel or not self._queue:
                    return
                goal_handle = self._queue.popleft()
                self._running += 1
            goal_handle.execute()

    def stop(self, timeout_s: float = STOP_WAIT_S) -> bool:
        """Stop the running episodes (their processes) and wait for them; False on timeout."""
        self._stopping.set()
        with self._idle:
            return self._idle.wait_for(lambda: self._running == 0, timeout=timeout_s)

    # ------------------------------------------------------------------ episodes
    def _execute(self, goal_handle: ServerGoalHandle) -> RunEpisode.Result:
        try:
            return self._serve(goal_handle)
        finally:
            with self._idle:
                self._running -= 1
                self._idle.notify_all()
            if not self._stopping.is_set():
                self._dispatch()

    def _serve(self, goal_handle: ServerGoalHandle) -> RunEpisode.Result:
        goal = goal_handle.request
        if goal_handle.is_cancel_requested:
            return self._fail(goal_handle, 'cancelled before it started')
        try:
            request = self.episode_request(goal)
        except ConfigError as error:
            return self._fail(goal_handle, f'invalid goal: {error}')
        scenario = request.scenario
        self.get_logger().info(
            f'episode: {scenario.surface}, road {scenario.road_class}, seed {scenario.seed}, '
            f'{request.controller}, {scenario.initial_speed_kmh:.4g} -> '
            f'{scenario.stop_speed_kmh:.4g} km/h'
            + (f', bag {request.bag_path}' if request.bag_path else '')
        )

        def feedback(sim_time_s: float, speed_mps: float) -> None:
            goal_handle.publish_feedback(
                RunEpisode.Feedback(sim_time_s=sim_time_s, speed_mps=speed_mps)
            )

        def should_stop() -> bool:
            return goal_handle.is_cancel_requested or self._stopping.is_set()

        try:
            outcome = run_graph_episode(request, on_feedback=feedback, should_stop=should_stop)
        except EpisodeCancelledError:
            return self._fail(
                goal_handle,
                'cancelled'
                if goal_handle.is_cancel_requested
                else 'the episode runner is shutting down',
            )
        except (GraphEpisodeError, ConfigError, OSError) as error:
            return self._fail(goal_handle, str(error))
        except Exception as error:  # the runner keeps serving whatever one episode does
            self.get_logger().error(f'episode failed unexpectedly:\n{traceback.format_exc()}')
            return self._fail(goal_handle, f'internal error: {type(error).__name__}: {error}')
        result = result_message(outcome)
        self.get_logger().info(
            f'episode done: braking distance {result.braking_distance_m:.4f} m, '
            f'{outcome.sim_time_s:.3f} s simulated in {outcome.wall_time_s:.2f} s '
            f'(real-time factor {outcome.real_time_factor:.2f})'
        )
        goal_handle.succeed()
        return result

    def _fail(self, goal_handle: ServerGoalHandle, error: str) -> RunEpisode.Result:
        """End the goal (CANCELED after a cancel request, else ABORTED) with ``error``."""
        self.get_logger().error(f'episode failed: {error}')
        if goal_handle.is_cancel_requested:
            goal_handle.canceled()
        else:
            goal_handle.abort()
        return RunEpisode.Result(success=False, error=error)

    def episode_request(self, goal: RunEpisode.Goal) -> EpisodeRequest:
        """The :class:`EpisodeRequest` of ``goal``; ConfigError naming the first bad value."""
        controller = goal_controller(goal)
        scenario = goal_scenario(goal)
        gains = goal_gains(goal) if controller == 'cbm' else {}
        bag_path = log_dir = None
        if goal.record_bag:
            stamp = datetime.now(UTC).strftime('%Y%m%dT%H%M%SZ')
            name = f'{stamp}_{scenario.surface}_{controller}_{os.getpid()}_{next(_bag_counter)}'
            episode_dir = self.runs_dir.resolve() / name
            bag_path, log_dir = episode_dir / 'bag', episode_dir / 'logs'
        return EpisodeRequest(
            scenario=scenario,
            controller=controller,
            gains=gains,
            bag_path=bag_path,
            log_dir=log_dir,
            startup_timeout_s=self.startup_timeout_s,
            lockstep_timeout_s=self.lockstep_timeout_s,
            wall_timeout_s=self.wall_timeout_s or None,
        )


def main(args: list[str] | None = None) -> int:
    """Run the episode runner until shutdown; returns the exit code (2 on bad parameters)."""
    rclpy.init(args=args)
    # SIGHUP (a closed terminal) as Ctrl-C: the episodes stop their processes (SIGTERM comes
    # through rclpy's handler); a SIGKILL takes them along by their PR_SET_PDEATHSIG
    signal.signal(signal.SIGHUP, _interrupt)
    node = None
    code = 0
    try:
        node = EpisodeRunner()
        executor = MultiThreadedExecutor(num_threads=node.max_parallel + 2)
        executor.add_node(node)
        while rclpy.ok():
            executor.spin_once(timeout_sec=SPIN_TIMEOUT_S)  # Python signal handlers run between
    except ConfigError as error:
        print(f'{NODE_NAME}: error: {error}', file=sys.stderr)
        code = EXIT_BAD_PARAMETER
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.stop()
            node.destroy_node()
        rclpy.try_shutdown()
    return code


def _interrupt(signum: int, frame: object) -> None:
    """SIGHUP handler: unwind as a Ctrl-C does."""
    raise KeyboardInterrupt


if __name__ == '__main__':
    sys.exit(main())
