"""One braking episode on the node graph: separate processes talking over real DDS topics.

:func:`run_graph_episode` starts the installed executables the way ``ros2 run`` finds them
(``<ament prefix of PKG>/lib/PKG/EXE``), each as its own process:

* ``ebike_abs_plant plant`` (``autostart: false``, the scenario as parameters),
  ``wheel_speed_sensor`` and ``valve_actuator``;
* the controller: ``ebike_abs_controller cbm`` for ``cbm`` (gains from the surface's entry of the
  gain table unless given) and for ``none`` (ABS off, see :data:`CONTROLLER_NODES`), or
  ``reference_controller`` for ``bangbang`` and ``oracle``;
* optionally ``ebike_abs_tuner recorder``, writing the episode's rosbag2 (:data:`RECORDED_TOPICS`)
  under the canonical topic names (``/plant/state``, ``/wheel/speed``, ``/abs/valve_command``, ...,
  without the episode's namespace), with the namespace, the scenario, the controller kind and
  the controller node's parameters in the bag's ``custom_data`` (:func:`episode_metadata`), so
  ``replay`` can re-run the controller with the settings the episode ran with.

Every process gets ``--ros-args -p use_sim_time:=true -r __ns:=/<ns> -r /clock:=/<ns>/clock
-r /diagnostics:=/<ns>/diagnostics`` with a namespace unique to the episode, so several episodes
share one ROS domain without hearing each other. An observer node in this process (a private
rclpy context) waits until every publisher and subscription of the loop (and of the recorder; the
controller's ``/clock`` subscription too) is in the ROS graph, its own and the recorder's
subscriptions have matched their publishers and the plant's ``~/start`` service is there; it
then starts the episode, follows ``plant/state`` and ``abs/valve_command`` to collect the trace,
and reports progress through a callback. When the
plant reports ``finished`` (and, when recording, the recorder's status shows it has written every
state), the processes are stopped (SIGINT, then SIGTERM and SIGKILL after timeouts; always, also
on errors) and the KPIs are computed with :func:`ebike_abs_tuner.kpis.compute_kpis`. The recorder
is never killed while it is closing its bag: after its SIGINT it gets as long as it keeps using
CPU (up to :data:`RECORDER_CLOSE_LIMIT_S`); only one that stalls for
:data:`RECORDER_STALL_S` is killed (its bag then holds everything up to its last flush, a second
before, and ``repair_bag`` rebuilds it).

Process death: every node process gets ``PR_SET_PDEATHSIG`` = SIGTERM (:func:`die_with_parent`):
if the process that started it dies in any way, SIGKILL included, the kernel sends it SIGTERM, so
no node outlives its episode (the recorder closes its bag on that SIGTERM).

The observer subscribes ``plant/state`` with the reliability the plant offers. Best effort
(DESIGN.md's sensor-data QoS), a subscriber that falls far behind (CPU starvation) loses states:
the loop's nodes cannot (the plant sends state k again until it is answered), the observer counts
what it missed (:attr:`EpisodeResult.missing_states`) and a bag may lack some.

Failures raise :class:`GraphEpisodeError` with a message that says what happened: a process that
exits early (with the last lines of its output), a lock-step timeout of the plant, a graph that does
not connect, or the overall wall-clock timeout. Nothing here waits without a bound.
"""

from __future__ import annotations

import ctypes
import dataclasses
import itertools
import json
import math
import os
import secrets
import shutil
import signal
import subprocess
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import rclpy
from ament_index_python.packages import PackageNotFoundError, get_package_prefix
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.context import Context
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile
from std_srvs.srv import Trigger

from ebike_abs_controller.config import ConfigError, config_path
from ebike_abs_controller.controller import load_ros_parameters
from ebike_abs_controller.node_params import CHECK_CONFIG_FLAG, STREAM_DEPTH
from ebike_abs_msgs.msg import PlantState, ValveCommand
from ebike_abs_plant.road_surface import format_mu_jumps
from ebike_abs_plant.scenario import Scenario
from ebike_abs_plant.wheel_speed_sensor import MODES as SENSOR_MODES
from ebike_abs_tuner.kpis import APPLY, DEFAULT_WINDOW_S, compute_kpis, pitch_kpis

PLANT_PACKAGE = 'ebike_abs_plant'
CONTROLLER_PACKAGE = 'ebike_abs_controller'
TUNER_PACKAGE = 'ebike_abs_tuner'
PLANT_NODE = 'plant'
CONTROLLERS = ('none', 'cbm', 'bangbang', 'oracle')  # none: ABS off
GAIN_NAMES = ('k1_mps2', 'k2_per_s', 'k3_mps2', 'k5_mps2', 'release_delay_s')

STATE_TOPIC = 'plant/state'
SPEED_TOPIC = 'wheel/speed'
REAR_SPEED_TOPIC = 'rear_wheel/speed'  # published before wheel/speed by the same sensor node
COMMAND_TOPIC = 'abs/valve_command'
VALVE_TOPIC = 'abs/valve_state'
STATUS_TOPIC = 'abs/status'
CLOCK_TOPIC = 'clock'  # /clock, remapped into the episode's namespace
DIAGNOSTICS_TOPIC = 'diagnostics'  # /diagnostics, remapped likewise
#: what the recorder writes: the loop and the controller's status. Not /clock (the states carry
#: the same stamps; ``ros2 bag play --clock`` makes one), /diagnostics (the status again, as text)
#: or brake/lever_pressure (no publisher: the lever input is the scenario's); fewer messages per
#: period keep the recorder from falling behind on a loaded machine.
#: rear_wheel/speed only when the scenario has a rear sensor.
RECORDED_TOPICS = (
    STATE_TOPIC,
    REAR_SPEED_TOPIC,
    SPEED_TOPIC,
    COMMAND_TOPIC,
    VALVE_TOPIC,
    STATUS_TOPIC,
)
#: keys of the episode's bag metadata (``custom_data``; the recorder adds ``namespace``)
METADATA_SCENARIO = 'ebike_abs.scenario'  # JSON of the Scenario fields
METADATA_CONTROLLER = 'ebike_abs.controller'  # one of CONTROLLERS
METADATA_CONTROLLER_NODE = 'ebike_abs.controller_node'  # executable of the controller process
METADATA_CONTROLLER_PARAMETERS = 'ebike_abs.controller_parameters'  # JSON: params file + -p
METADATA_FILE_NAME = 'bag_metadata.json'  # in the episode's log directory, read by the recorder

TRACE_FIELDS = (
    'step',
    'time_s',
    'position_m',
    'speed_mps',
    'wheel_speed_radps',
    'slip',
    'caliper_pressure_bar',
    'fx_n',
    'fz_n',
    'finished',
    'rear_normal_force_n',
    'pitch_angle_rad',
    'rear_lift_m',
    'pitched_over',
)

OUTPUT_TAIL_LINES = 15
SIGINT_TIMEOUT_S = 3.0  # per group of processes, then SIGTERM
SIGTERM_TIMEOUT_S = 2.0  # then SIGKILL
RECORDER_DRAIN_TIMEOUT_S = 10.0  # after the finished state: for the recorder to write the rest
RECORDER_STALL_S = 10.0  # a closing recorder without CPU progress for this long is hung
RECORDER_CLOSE_LIMIT_S = 300.0  # the longest a recorder that keeps working may take to close
PR_SET_PDEATHSIG = 1  # prctl(2) option, <linux/prctl.h>
START_TIMEOUT_MARGIN_S = 60.0  # the plant waits for ~/start this much beyond the start-up bound
POLL_PERIOD_S = 0.1  # wall-clock period of process checks while spinning
SPIN_STEP_S = 0.05
FEEDBACK_PERIOD_S = 0.1  # at most this often (wall clock), plus the final state
STATE_QUEUE_DEPTH = STREAM_DEPTH  # as deep as the publishers: an observer that falls behind
COMMAND_QUEUE_DEPTH = STREAM_DEPTH  # loses nothing
DIAGNOSTICS_QUEUE_DEPTH = 10
# keys of the recorder's status per topic: '<topic> publishers' (matched), '<topic> messages'
RECORDER_PUBLISHERS_SUFFIX = ' publishers'
RECORDER_MESSAGES_SUFFIX = ' messages'
_episode_counter = itertools.count(1)

FeedbackCallback = Callable[[float, float], None]  # (sim_time_s, speed_mps)
ParameterValue = bool | int | float | str | tuple[str, ...]


class GraphEpisodeError(RuntimeError):
    """The episode could not be run on the graph; the message says why."""


class EpisodeCancelledError(GraphEpisodeError):
    """The caller asked to stop the episode (``should_stop`` returned True)."""


@dataclass(frozen=True)
class NodeLaunch:
    """One node process of the episode.

    Attributes
    ----------
    package, executable : str
        What ``ros2 run`` would be given.
    node_name : str
        Name of the node the process creates (readiness checks look for it).
    parameters : dict
        ``-p name:=value`` arguments.
    params_file : Path or None
        ``--params-file`` given before the parameters (the node's file of ``config/``).
    subscribes, publishes : tuple of str
        Topics (relative to the episode namespace) the node must have in the graph before the
        episode starts.
    """

    package: str
    executable: str
    node_name: str
    parameters: dict[str, ParameterValue] = field(default_factory=dict)
    params_file: Path | None = None
    subscribes: tuple[str, ...] = ()
    publishes: tuple[str, ...] = ()


@dataclass(frozen=True)
class ControllerNode:
    """How one controller kind runs on the graph: executable (= node name) and fixed parameters."""

    executable: str
    parameters: dict[str, ParameterValue]
    subscribes: tuple[str, ...]


#: The controller process per kind. ABS off (``none``) is the ``cbm`` node held in its PASSIVE
#: phase (rider braking only: APPLY for every sample, the valves never move) by the largest
#: ``min_active_speed_mps`` it accepts, 100 m/s (a wheel speed no scenario reaches: at most
#: 120 km/h): the same commands as the batch runner's ``none`` controller, from the node a bike
#: runs with ABS switched off.
CONTROLLER_NODES: dict[str, ControllerNode] = {
    'cbm': ControllerNode('cbm', {}, (SPEED_TOPIC,)),
    'none': ControllerNode('cbm', {'min_active_speed_mps': 100.0}, (SPEED_TOPIC,)),
    'bangbang': ControllerNode('reference_controller', {'controller': 'bangbang'}, (STATE_TOPIC,)),
    'oracle': ControllerNode('reference_controller', {'controller': 'oracle'}, (STATE_TOPIC,)),
}
CONTROLLER_PARAMS_FILE = 'cbm.params.yaml'  # read by the batch runner too


@dataclass(frozen=True)
class EpisodeRequest:
    """What to run.

    Attributes
    ----------
    scenario : Scenario
        Surface, road, lever input and end conditions (validated by :class:`Scenario`).
    controller : str
        One of :data:`CONTROLLERS`; ``none`` is ABS off.
    gains : mapping
        CBM gain overrides (names of :data:`GAIN_NAMES`); the others come from the surface's entry
        of the gain table (k1, k3, release delay) and ``config/cbm.params.yaml`` (k2, k5).
    bag_path : Path or None
        Record a rosbag2 there (the directory must not exist yet); None: no recording.
    log_dir : Path or None
        Where each process's output goes (``<node>.log``); None: a temporary directory, removed
        after a successful episode and kept (and named in the error) after a failed one.
    window_s : float
        Window of the "distance within T" KPI (thesis table 3.3: 0.85 s).
    startup_timeout_s : float
        Wall-clock bound for the processes to start and connect.
    lockstep_timeout_s : float
        The plant's ``lockstep_timeout_s``: wall-clock time without progress before it gives up.
    wall_timeout_s : float or None
        Overall wall-clock bound; None: ``startup_timeout_s + 30 s + 20 * max_duration_s``.
    namespace : str or None
        ROS namespace of the episode (``/name``); None: a unique one.
    sensor_mode : str or None
        Wheel-speed sensor mode of both wheels (``tone_wheel``, or ``ideal`` for a thesis
        comparison); None: ``config/sensor.yaml`` (the tone wheel).
    controller_parameters : mapping
        Further parameters of the controller node, applied last (e.g. ``{'surface': 'auto'}``:
        the controller is not told the surface; ``{'mode': 'thesis'}``: table 3.1 alone).
    """

    scenario: Scenario
    controller: str = 'cbm'
    gains: Mapping[str, float] = field(default_factory=dict)
    bag_path: Path | None = None
    log_dir: Path | None = None
    window_s: float = DEFAULT_WINDOW_S
    startup_timeout_s: float = 60.0
    lockstep_timeout_s: float = 10.0
    wall_timeout_s: float | None = None
    namespace: str | None = None
    sensor_mode: str | None = None
    controller_parameters: Mapping[str, ParameterValue] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.sensor_mode is not None and self.sensor_mode not in SENSOR_MODES:
            raise ConfigError(
                f'unknown sensor mode {self.sensor_mode!r}; known: {list(SENSOR_MODES)}'
            )
        if self.controller not in CONTROLLERS:
            raise ConfigError(f'unknown controller {self.controller!r}; known: {list(CONTROLLERS)}')
        for name, value in self.gains.items():
            if name not in GAIN_NAMES:
                raise ConfigError(f'unknown gain {name!r}; known: {list(GAIN_NAMES)}')
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ConfigError(f'gain {name}: expected a number, got {value!r}')
            if not math.isfinite(value):
                raise ConfigError(f'gain {name}: expected a finite number, got {value!r}')
        for name in ('window_s', 'startup_timeout_s', 'lockstep_timeout_s'):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ConfigError(f'{name} must be a finite number > 0, got {value!r}')
        if self.wall_timeout_s is not None and not self.wall_timeout_s > 0.0:
            raise ConfigError(f'wall_timeout_s must be > 0, got {self.wall_timeout_s!r}')
        if self.bag_path is not None and Path(self.bag_path).exists():
            raise ConfigError(f'bag path {self.bag_path} exists already: choose a new one')
        if self.namespace is not None:
            check_namespace(self.namespace)

    @property
    def overall_timeout_s(self) -> float:
        """The wall-clock bound of the whole episode."""
        if self.wall_timeout_s is not None:
            return self.wall_timeout_s
        return self.startup_timeout_s + 30.0 + 20.0 * self.scenario.max_duration_s


@dataclass(frozen=True)
class EpisodeResult:
    """What a graph episode gave.

    Attributes
    ----------
    kpis : dict
        :func:`ebike_abs_tuner.kpis.compute_kpis` of the trace.
    trace : dict of np.ndarray
        :data:`TRACE_FIELDS` and ``valve_command``, one entry per plant state received (shape
        (T,), in step order).
    bag_path : Path or None
        The rosbag2 written, if recorded.
    namespace : str
        ROS namespace the episode ran in.
    wall_time_s : float
        Wall-clock time from ``~/start`` to the finished state.
    total_wall_time_s : float
        Wall-clock time of the whole call, start-up and shut-down included.
    missing_states : int
        Plant states (steps) the observer did not receive.
    """

    kpis: dict[str, float | int | bool | str | None]
    trace: dict[str, np.ndarray]
    bag_path: Path | None
    namespace: str
    wall_time_s: float
    total_wall_time_s: float
    missing_states: int

    @property
    def sim_time_s(self) -> float:
        """Simulated time of the last state."""
        return float(self.trace['time_s'][-1])

    @property
    def real_time_factor(self) -> float:
        """Simulated time per wall-clock time of the stepping (> 1: faster than real time)."""
        return self.sim_time_s / max(self.wall_time_s, 1e-9)

    @property
    def braking_distance_m(self) -> float:
        """Distance to the stop speed, or covered until the end when it was not reached."""
        distance = self.kpis['braking_distance_m']
        return float(distance if distance is not None else self.kpis['distance_m'])

    def summary(self) -> dict[str, float | int | bool | str | None]:
        """The ``RunEpisode`` result fields (and the run's timing) as a JSON-ready dict."""
        kpis = self.kpis
        return {
            'braking_distance_m': self.braking_distance_m,
            'stop_time_s': kpis['stop_time_s'],
            'stopped': kpis['stopped'],
            'locked': kpis['locked'],
            'min_slip': kpis['min_slip'],
            'release_cycles': kpis['release_cycles'],
            'peak_fx_n': kpis['peak_fx_n'],
            'mean_decel_mps2': kpis['mean_decel_mps2'],
            'window_distance_m': kpis['window_distance_m'],
            'bag_path': str(self.bag_path) if self.bag_path is not None else '',
            'sim_time_s': self.sim_time_s,
            'wall_time_s': self.wall_time_s,
            'real_time_factor': self.real_time_factor,
            'missing_states': self.missing_states,
        }


def check_namespace(namespace: str) -> None:
    """Raise ConfigError unless ``namespace`` is an absolute ROS namespace of one token."""
    token = namespace[1:]
    if not (
        namespace.startswith('/')
        and token
        and (token[0].isalpha() or token[0] == '_')
        and all(c.isalnum() or c == '_' for c in token)
        and token.isascii()
    ):
        raise ConfigError(
            f'namespace {namespace!r} must be "/" and one token of letters, digits and "_" '
            '(not starting with a digit)'
        )


def unique_namespace(prefix: str = 'ebike_episode') -> str:
    """A namespace no other episode (of this or another process) uses."""
    return f'/{prefix}_{os.getpid()}_{next(_episode_counter)}_{secrets.token_hex(3)}'


def resolve_executable(package: str, executable: str) -> Path:
    """``<ament prefix of package>/lib/<package>/<executable>``, as ``ros2 run`` resolves it.

    Raises
    ------
    GraphEpisodeError
        The package is not in the ament index or has no such executable.
    """
    try:
        prefix = Path(get_package_prefix(package))
    except (PackageNotFoundError, ValueError):
        raise GraphEpisodeError(
            f'package {package} is not installed: run `make build` and `source install/setup.bash`'
        ) from None
    path = prefix / 'lib' / package / executable
    if not (path.is_file() and os.access(path, os.X_OK)):
        raise GraphEpisodeError(
            f'executable {executable} of {package} not found at {path}: is it built '
            f'(console_scripts of src/{package}/setup.py, then `make build`)?'
        )
    return path


def parameter_argument(name: str, value: ParameterValue) -> str:
    """``name:=value`` typed as the node declares it: 25.0 stays a double, a tuple is a list."""
    if isinstance(value, tuple):
        text = '[' + ', '.join(value) + ']'
    elif isinstance(value, bool):
        text = 'true' if value else 'false'
    elif isinstance(value, int):
        text = str(value)
    elif isinstance(value, float):
        if not math.isfinite(value):
            raise ConfigError(f'parameter {name}: {value!r} is not a finite number')
        text = repr(value)
        mantissa, _, exponent = text.partition('e')
        if exponent and '.' not in mantissa:
            text = f'{mantissa}.0e{exponent}'  # 1e-05 would be read as a string
    else:
        text = str(value)
    return f'{name}:={text}'


def episode_launches(
    request: EpisodeRequest,
    *,
    expected_state_subscribers: int,
    metadata_file: Path | None = None,
) -> list[NodeLaunch]:
    """The node processes of ``request``, plant first, recorder (if any) last.

    ``metadata_file``: JSON the recorder puts into the bag's ``custom_data``
    (:func:`write_episode_metadata`).
    """
    scenario = request.scenario
    controller = CONTROLLER_NODES[request.controller]
    plant = NodeLaunch(
        PLANT_PACKAGE,
        'plant',
        PLANT_NODE,
        {
            'surface': scenario.surface,
            'road_class': scenario.road_class,
            'seed': int(scenario.seed),
            'initial_speed_kmh': float(scenario.initial_speed_kmh),
            'lever_pressure_bar': float(scenario.lever_pressure_bar),
            'lever_rise_time_s': float(scenario.lever_rise_time_s),
            'rear_lever_pressure_bar': float(scenario.rear_lever_pressure_bar),
            'rear_lever_rise_time_s': float(scenario.rear_lever_rise_time_s),
            'stop_speed_kmh': float(scenario.stop_speed_kmh),
            'max_duration_s': float(scenario.max_duration_s),
            'model': scenario.model,
            **({'mu_jumps': format_mu_jumps(scenario.mu_jumps)} if scenario.mu_jumps else {}),
            'mode': 'lockstep',
            'lockstep_timeout_s': float(request.lockstep_timeout_s),
            'autostart': False,
            'wait_for_subscribers': expected_state_subscribers,
            'exit_on_finish': False,  # stopped here once its last states are received
            # the observer calls ~/start once the graph connected (within startup_timeout_s)
            'start_timeout_s': float(request.startup_timeout_s + START_TIMEOUT_MARGIN_S),
        },
        config_path(PLANT_PACKAGE, 'plant.params.yaml'),
        subscribes=(VALVE_TOPIC,),
        publishes=(STATE_TOPIC, CLOCK_TOPIC),
    )
    sensor = NodeLaunch(
        PLANT_PACKAGE,
        'wheel_speed_sensor',
        'wheel_speed_sensor',
        {
            'seed': int(scenario.seed),
            'rear_sensor': bool(scenario.rear_sensor),
            **({'mode': request.sensor_mode} if request.sensor_mode is not None else {}),
        },
        config_path(PLANT_PACKAGE, 'wheel_speed_sensor.params.yaml'),
        subscribes=(STATE_TOPIC,),
        publishes=(REAR_SPEED_TOPIC, SPEED_TOPIC) if scenario.rear_sensor else (SPEED_TOPIC,),
    )
    recorded = tuple(
        topic for topic in RECORDED_TOPICS if scenario.rear_sensor or topic != REAR_SPEED_TOPIC
    )
    actuator = NodeLaunch(
        PLANT_PACKAGE,
        'valve_actuator',
        'valve_actuator',
        {},
        config_path(PLANT_PACKAGE, 'valve_actuator.params.yaml'),
        subscribes=(COMMAND_TOPIC,),
        publishes=(VALVE_TOPIC,),
    )
    parameters: dict[str, ParameterValue] = {'surface': scenario.surface}
    if request.controller == 'cbm':
        parameters.update({name: float(value) for name, value in request.gains.items()})
    parameters.update(controller.parameters)
    parameters.update(request.controller_parameters)
    control = NodeLaunch(
        CONTROLLER_PACKAGE,
        controller.executable,
        controller.executable,
        parameters,
        config_path(CONTROLLER_PACKAGE, CONTROLLER_PARAMS_FILE),
        # its clock too: a controller whose /clock comes after its samples runs on a clock at 0
        subscribes=(*controller.subscribes, CLOCK_TOPIC),
        publishes=(COMMAND_TOPIC, STATUS_TOPIC),
    )
    launches = [plant, sensor, actuator, control]
    if request.bag_path is not None:
        recorder_parameters: dict[str, ParameterValue] = {
            'output_path': str(request.bag_path),
            'topics': recorded,
            'canonical_names': True,
        }
        if metadata_file is not None:
            recorder_parameters['metadata_file'] = str(metadata_file)
        launches.append(
            NodeLaunch(
                TUNER_PACKAGE,
                'recorder',
                'recorder',
                recorder_parameters,
                subscribes=recorded,
            )
        )
    return launches


def episode_metadata(request: EpisodeRequest, control: NodeLaunch) -> dict[str, str]:
    """What an episode's bag records about how it ran (string pairs for ``custom_data``).

    The scenario (JSON of :class:`Scenario`), the controller kind, the controller executable and
    its parameters as the process gets them: the ``ros__parameters`` of its ``--params-file``
    with the ``-p`` overrides applied (without ``use_sim_time``), as JSON.
    """
    parameters: dict[str, object] = {}
    if control.params_file is not None:
        parameters.update(load_ros_parameters(control.params_file))
    parameters.update(
        {
            name: list(value) if isinstance(value, tuple) else value
            for name, value in control.parameters.items()
        }
    )
    return {
        METADATA_SCENARIO: json.dumps(dataclasses.asdict(request.scenario), sort_keys=True),
        METADATA_CONTROLLER: request.controller,
        METADATA_CONTROLLER_NODE: control.executable,
        METADATA_CONTROLLER_PARAMETERS: json.dumps(parameters, sort_keys=True),
    }


def write_episode_metadata(request: EpisodeRequest, log_dir: Path) -> Path:
    """Write :func:`episode_metadata` to ``<log_dir>/bag_metadata.json``; returns the path."""
    launches = episode_launches(request, expected_state_subscribers=0)
    path = log_dir / METADATA_FILE_NAME
    path.write_text(json.dumps(episode_metadata(request, launches[3]), indent=2) + '\n')
    return path


def state_subscribers(request: EpisodeRequest) -> int:
    """plant/state subscriptions the plant waits for: sensor, observer, recorder, controller."""
    count = 2
    if request.bag_path is not None:
        count += 1
    if STATE_TOPIC in CONTROLLER_NODES[request.controller].subscribes:
        count += 1
    return count


def node_command(launch: NodeLaunch, namespace: str, *, check_only: bool = False) -> list[str]:
    """The command line of ``launch`` in ``namespace`` (``--check-config``: only check it)."""
    command = [str(resolve_executable(launch.package, launch.executable))]
    if check_only:
        command.append(CHECK_CONFIG_FLAG)
    command.append('--ros-args')
    if launch.params_file is not None:
        command += ['--params-file', str(launch.params_file)]
    command += [
        '-p', 'use_sim_time:=true',
        '-r', f'__ns:={namespace}',
        '-r', f'/clock:={namespace}/{CLOCK_TOPIC}',
        '-r', f'/diagnostics:={namespace}/{DIAGNOSTICS_TOPIC}',
    ]  # fmt: skip
    for name, value in launch.parameters.items():
        command += ['-p', parameter_argument(name, value)]
    return command


def node_environment(log_dir: Path) -> dict[str, str]:
    """Environment of a node process: loopback discovery unless chosen, plain logs in log_dir."""
    environment = dict(os.environ)
    environment.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    environment['RCUTILS_COLORIZED_OUTPUT'] = '0'
    environment['ROS_LOG_DIR'] = str(log_dir / 'ros')
    return environment


def check_configuration(requests: list[EpisodeRequest], timeout_s: float = 120.0) -> None:
    """Build each node executable of ``requests`` once, in check-only mode, before any episode.

    Each node process is started with ``--check-config`` (:func:`node_params.run_node`): it
    reads its parameters file, its overrides and the config files behind them exactly as in an
    episode, then exits. The recorder is not checked (its parameters are this module's).

    Raises
    ------
    ConfigError
        A node refused its configuration: ``<executable>: <its one-line reason>``.
    GraphEpisodeError
        An executable is missing, or the check did not end within ``timeout_s``.
    """
    launches: dict[tuple[str, str], NodeLaunch] = {}
    for request in requests:
        for launch in episode_launches(request, expected_state_subscribers=1):
            if launch.executable != 'recorder':
                launches.setdefault((launch.package, launch.executable), launch)
    namespace = unique_namespace('ebike_config_check')
    with tempfile.TemporaryDirectory(prefix='ebike_config_check_') as log_dir:
        checks = [
            (
                launch,
                subprocess.Popen(
                    node_command(launch, namespace, check_only=True),
                    stdin=subprocess.DEVNULL,
                    stdout=subprocess.PIPE,
                    stderr=subprocess.STDOUT,
                    env=node_environment(Path(log_dir)),
                    preexec_fn=die_with_parent(),
                ),
            )
            for launch in launches.values()
        ]
        deadline_s = time.monotonic() + timeout_s
        failures: dict[str, list[str]] = {}  # reason -> executables
        try:
            for launch, process in checks:
                try:
                    output, _ = process.communicate(timeout=max(0.0, deadline_s - time.monotonic()))
                except subprocess.TimeoutExpired:
                    raise GraphEpisodeError(
                        f'checking the configuration of {launch.executable} took over '
                        f'{timeout_s:g} s'
                    ) from None
                if process.returncode != 0:
                    failures.setdefault(_refusal(output), []).append(launch.executable)
        finally:
            for _, process in checks:
                if process.poll() is None:
                    process.kill()
                    process.wait()
    if failures:
        raise ConfigError(
            '; '.join(f'{", ".join(nodes)}: {reason}' for reason, nodes in failures.items())
        )


def _refusal(output: bytes) -> str:
    """The reason line of a node that refused to start (``cannot start: ...``)."""
    lines = output.decode(errors='replace').strip().splitlines()
    for line in lines:
        if 'cannot start: ' in line:
            return line.split('cannot start: ', 1)[1]
    return lines[-1] if lines else 'exited without output'


class _NodeProcess:
    """A running node process with its output in ``<log_dir>/<node>.log``."""

    def __init__(self, launch: NodeLaunch, namespace: str, log_dir: Path) -> None:
        self.launch = launch
        self.log_path = log_dir / f'{launch.node_name}.log'
        command = node_command(launch, namespace)
        self.command = command
        environment = node_environment(log_dir)
        with self.log_path.open('wb') as output:
            # a session of its own: a Ctrl-C of the terminal reaches the caller only, which then
            # stops the processes in order (the recorder last, closing its bag)
            self.popen = subprocess.Popen(
                command,
                stdin=subprocess.DEVNULL,
                stdout=output,
                stderr=subprocess.STDOUT,
                env=environment,
                start_new_session=True,
                preexec_fn=die_with_parent(),
            )

    @property
    def name(self) -> str:
        """The node's name."""
        return self.launch.node_name

    def poll(self) -> int | None:
        """Exit code, or None while running."""
        return self.popen.poll()

    def output_tail(self, lines: int = OUTPUT_TAIL_LINES) -> str:
        """The last ``lines`` lines of the process's output, indented for an error message."""
        try:
            text = self.log_path.read_text(errors='replace')
        except OSError:
            return '    (no output)'
        tail = text.strip().splitlines()[-lines:]
        return '\n'.join(f'    {line}' for line in tail) or '    (no output)'

    def died_message(self, what: str) -> str:
        """Why the episode failed when this process exited early."""
        return (
            f'{self.name} ({self.launch.package} {self.launch.executable}) exited with code '
            f'{self.poll()} {what}; last lines of its output ({self.log_path}):\n'
            f'{self.output_tail()}'
        )


def die_with_parent() -> Callable[[], None]:
    """A ``preexec_fn`` that makes the child get SIGTERM when this process dies (Linux).

    ``prctl(PR_SET_PDEATHSIG, SIGTERM)`` in the child, then a check that the parent did not die
    before it (the child then exits at once). The death signal comes when the *thread* that
    started the child ends: episodes start their processes from the thread that waits for them.
    libc is looked up here, in the parent, so the child only makes the call.
    """
    prctl = ctypes.CDLL(None, use_errno=True).prctl
    parent_pid = os.getpid()

    def preexec() -> None:
        prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
        if os.getppid() != parent_pid:
            os._exit(1)

    return preexec


def cpu_time_s(pid: int) -> float | None:
    """CPU time (user + system) used by process ``pid`` so far, s; None when it is gone."""
    try:
        fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    except (OSError, IndexError):
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def _stop_recorder(processes: list[_NodeProcess]) -> None:
    """SIGINT the recorder and wait while it closes its bag; kill it only if it stalls.

    Waits as long as the process keeps using CPU (closing a bag is writing), up to
    :data:`RECORDER_CLOSE_LIMIT_S`; a recorder without progress for :data:`RECORDER_STALL_S` is
    hung and gets SIGKILL (its bag then ends at its last flush: ``repair_bag``).
    """
    for process in processes:
        if process.poll() is not None:
            continue
        try:
            process.popen.send_signal(signal.SIGINT)
        except ProcessLookupError:
            continue
        started_s = progress_s = time.monotonic()
        used_s = cpu_time_s(process.popen.pid)
        while process.poll() is None:
            try:
                process.popen.wait(timeout=POLL_PERIOD_S * 5)
                break
            except subprocess.TimeoutExpired:
                pass
            now_s, now_used_s = time.monotonic(), cpu_time_s(process.popen.pid)
            if now_used_s is not None and used_s is not None and now_used_s > used_s:
                progress_s, used_s = now_s, now_used_s
            if now_s - progress_s > RECORDER_STALL_S or now_s - started_s > RECORDER_CLOSE_LIMIT_S:
                process.popen.kill()
                process.popen.wait()


def stop_processes(processes: Sequence[subprocess.Popen], sigint_timeout_s: float) -> None:
    """SIGINT, then SIGTERM and SIGKILL to the processes still running after each timeout.

    ``sigint_timeout_s`` after SIGINT, SIGTERM_TIMEOUT_S after each of the others.
    """
    for sig, timeout_s in (
        (signal.SIGINT, sigint_timeout_s),
        (signal.SIGTERM, SIGTERM_TIMEOUT_S),
        (signal.SIGKILL, SIGTERM_TIMEOUT_S),
    ):
        running = [p for p in processes if p.poll() is None]
        if not running:
            return
        for process in running:
            try:
                process.send_signal(sig)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + timeout_s
        for process in running:
            try:
                process.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass


class _Observer:
    """The episode's observer node in a private rclpy context (see the module docstring)."""

    def __init__(self, namespace: str, on_feedback: FeedbackCallback | None) -> None:
        self.namespace = namespace
        self._on_feedback = on_feedback
        self.context = Context()
        rclpy.init(args=[], context=self.context)
        try:
            self.node = Node(
                'episode_observer',
                namespace=namespace,
                context=self.context,
                start_parameter_services=False,
                enable_rosout=False,
            )
            self.executor = EventsExecutor(context=self.context)
            self.executor.add_node(self.node)
        except BaseException:
            self.context.try_shutdown()
            raise
        self.rows: list[tuple[float, ...]] = []
        self.commands: dict[int, int] = {}
        self.finished = False
        self.finished_wall_s = math.nan
        self._last_step = -1
        self._last_feedback_s = -math.inf
        self._recorder_publishers: dict[str, int] = {}
        self.recorder_states: list[int] = []  # plant/state messages written, per status received
        # plant/state is subscribed once the plant's publisher shows its QoS (see missing_endpoints)
        self._subscriptions = [
            self.node.create_subscription(
                ValveCommand, COMMAND_TOPIC, self._on_command, COMMAND_QUEUE_DEPTH
            ),
        ]
        self._state_subscribed = False
        self.node.create_subscription(
            DiagnosticArray, DIAGNOSTICS_TOPIC, self._on_diagnostics, DIAGNOSTICS_QUEUE_DEPTH
        )
        self.start_client = self.node.create_client(Trigger, 'plant/start')

    def close(self) -> None:
        """Destroy the node and shut the private context down."""
        try:
            self.executor.shutdown(timeout_sec=1.0)
            self.node.destroy_node()
        finally:
            self.context.try_shutdown()

    def spin(self, duration_s: float) -> None:
        """Process callbacks for about ``duration_s`` of wall time."""
        deadline = time.monotonic() + duration_s
        while self.context.ok():
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                return
            self.executor.spin_once(timeout_sec=min(SPIN_STEP_S, remaining))
        raise GraphEpisodeError('interrupted: the observer context was shut down')

    def missing_endpoints(self, launches: list[NodeLaunch]) -> list[str]:
        """Publishers and subscriptions of ``launches`` not (yet) in the ROS graph."""
        missing = []
        for launch in launches:
            wanted = [('subscription', topic) for topic in launch.subscribes]
            wanted += [('publisher', topic) for topic in launch.publishes]
            for kind, topic in wanted:
                name = self.topic_name(topic)
                if kind == 'subscription':
                    infos = self.node.get_subscriptions_info_by_topic(name)
                else:
                    infos = self.node.get_publishers_info_by_topic(name)
                if not any(
                    (info.node_name, info.node_namespace) == (launch.node_name, self.namespace)
                    for info in infos
                ):
                    missing.append(f'{launch.node_name} {kind} of {name}')
        if not self._state_subscribed:
            self._subscribe_states()
        # A subscription can be in the graph while its own side has not matched the publisher
        # yet (discovery is two-sided): best-effort samples sent before then are lost to it. The
        # loop's nodes get state k again until they answer; the observer and the recorder do not.
        for subscription in self._subscriptions:
            if subscription.get_publisher_count() < 1:
                missing.append(f'observer match of {subscription.topic_name}')
        for launch in launches:
            if launch.package == TUNER_PACKAGE and launch.executable == 'recorder':
                missing += [
                    f'recorder match of {name}'
                    for name in map(self.topic_name, launch.subscribes)
                    if self._recorder_publishers.get(name, 0) < 1
                ]
        if not self.start_client.service_is_ready():
            missing.append(f'service {self.namespace}/plant/start')
        return missing

    def _subscribe_states(self) -> None:
        """Subscribe plant/state with the reliability the plant offers, once it is known.

        Reliable when the plant offers it (every state, unless the observer falls more than the
        queue behind), else best effort (DESIGN.md's sensor-data stream).
        """
        offers = [
            info.qos_profile.reliability
            for info in self.node.get_publishers_info_by_topic(self.topic_name(STATE_TOPIC))
            if (info.node_name, info.node_namespace) == (PLANT_NODE, self.namespace)
        ]
        if not offers:
            return
        self._subscriptions.append(
            self.node.create_subscription(
                PlantState,
                STATE_TOPIC,
                self._on_state,
                QoSProfile(depth=STATE_QUEUE_DEPTH, reliability=offers[0]),
            )
        )
        self._state_subscribed = True

    def topic_name(self, topic: str) -> str:
        """Absolute name of ``topic`` in the episode's namespace."""
        return f'{self.namespace}/{topic}'

    def _on_state(self, message: PlantState) -> None:
        step = message.step
        if step <= self._last_step:
            return  # a retransmit (or the finished state repeated)
        self._last_step = step
        stamp = message.header.stamp
        time_s = stamp.sec + stamp.nanosec * 1e-9
        self.rows.append(
            (
                step,
                time_s,
                message.position_m,
                message.speed_mps,
                message.wheel_speed_radps,
                message.relaxed_slip,
                message.caliper_pressure_bar,
                message.longitudinal_force_n,
                message.normal_force_n,
                message.finished,
                message.rear_normal_force_n,
                message.pitch_angle_rad,
                message.rear_lift_m,
                message.pitched_over,
            )
        )
        now = time.monotonic()
        if message.finished:
            self.finished = True
            self.finished_wall_s = now
        if self._on_feedback is not None and (
            message.finished or now - self._last_feedback_s >= FEEDBACK_PERIOD_S
        ):
            self._last_feedback_s = now
            self._on_feedback(time_s, message.speed_mps)

    @property
    def state_count(self) -> int:
        """Plant states received so far (retransmits not counted)."""
        return len(self.rows)

    def _on_command(self, message: ValveCommand) -> None:
        self.commands[message.step] = message.command

    def _on_diagnostics(self, message: DiagnosticArray) -> None:
        """Keep the recorder's matched publishers and written states (its status, every second)."""
        for status in message.status:
            if status.name != f'{self.namespace}/recorder':
                continue
            values = {item.key: item.value for item in status.values}
            self._recorder_publishers = {
                key.removesuffix(RECORDER_PUBLISHERS_SUFFIX): int(value)
                for key, value in values.items()
                if key.endswith(RECORDER_PUBLISHERS_SUFFIX)
            }
            written = values.get(self.topic_name(STATE_TOPIC) + RECORDER_MESSAGES_SUFFIX)
            if written is not None:
                self.recorder_states.append(int(written))

    def trace(self) -> dict[str, np.ndarray]:
        """The collected trace, one row per step received, with the valve command per step."""
        columns = np.array(self.rows, dtype=float).reshape(-1, len(TRACE_FIELDS))
        trace = {name: columns[:, c] for c, name in enumerate(TRACE_FIELDS)}
        trace['step'] = trace['step'].astype(np.int64)
        trace['finished'] = trace['finished'] > 0.5
        command, commands = APPLY, []
        for step in trace['step']:
            command = self.commands.get(int(step), command)  # a missed one: the previous holds
            commands.append(command)
        trace['valve_command'] = np.array(commands, dtype=np.int64)
        return trace


def run_graph_episode(
    request: EpisodeRequest,
    *,
    on_feedback: FeedbackCallback | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> EpisodeResult:
    """Run ``request`` on the node graph and return its KPIs and trace (module docstring).

    Parameters
    ----------
    request : EpisodeRequest
        The episode.
    on_feedback : callable, optional
        Called with ``(sim_time_s, speed_mps)`` as the episode runs (at most every
        :data:`FEEDBACK_PERIOD_S` of wall time, and for the finished state).
    should_stop : callable, optional
        Polled while waiting; True stops the processes and raises :class:`EpisodeCancelledError`.

    Raises
    ------
    GraphEpisodeError
        The episode could not be run (the message says why).
    """
    started_s = time.monotonic()
    deadline_s = started_s + request.overall_timeout_s
    namespace = request.namespace or unique_namespace()
    own_log_dir = request.log_dir is None
    log_dir = Path(tempfile.mkdtemp(prefix='ebike_episode_')) if own_log_dir else request.log_dir
    log_dir.mkdir(parents=True, exist_ok=True)
    metadata_file = None
    if request.bag_path is not None:
        metadata_file = write_episode_metadata(request, log_dir)
    launches = episode_launches(
        request,
        expected_state_subscribers=state_subscribers(request),
        metadata_file=metadata_file,
    )
    for launch in launches:
        resolve_executable(launch.package, launch.executable)
    if request.bag_path is not None:
        Path(request.bag_path).parent.mkdir(parents=True, exist_ok=True)
    processes: list[_NodeProcess] = []
    observer = _Observer(namespace, on_feedback)
    failed = True  # keep a temporary log directory only when something went wrong
    try:
        for launch in launches:
            processes.append(_NodeProcess(launch, namespace, log_dir))
        runner = _EpisodeLoop(request, observer, processes, deadline_s, should_stop)
        runner.connect()
        start_wall_s = runner.start()
        runner.follow()
        if request.bag_path is not None:
            runner.drain_recorder()
        trace = observer.trace()
        failed = False
    except EpisodeCancelledError:
        failed = False
        raise
    finally:
        try:
            stop_processes([process.popen for process in processes[:4]], SIGINT_TIMEOUT_S)
            _stop_recorder(processes[4:])
        finally:
            observer.close()
            if own_log_dir and not failed:
                shutil.rmtree(log_dir, ignore_errors=True)
    recorder = processes[4:]
    if recorder and recorder[0].poll() != 0:
        raise GraphEpisodeError(recorder[0].died_message('while closing its bag'))
    if trace['step'].size < 2 or trace['step'][0] != 0:
        raise GraphEpisodeError(
            f'the observer received {trace["step"].size} plant state(s) from step '
            f'{trace["step"][:1]}: the KPIs need the episode from step 0'
        )
    kpis = compute_kpis(
        trace['time_s'],
        trace['speed_mps'],
        trace['position_m'],
        trace['slip'],
        trace['caliper_pressure_bar'],
        trace['fx_n'],
        trace['fz_n'],
        trace['valve_command'],
        stop_speed_mps=request.scenario.stop_speed_mps,
        window_s=request.window_s,
    )
    kpis.update(
        pitch_kpis(
            trace['time_s'], trace['pitch_angle_rad'], trace['rear_lift_m'], trace['pitched_over']
        )
    )
    steps = trace['step']
    return EpisodeResult(
        kpis=kpis,
        trace=trace,
        bag_path=Path(request.bag_path) if request.bag_path is not None else None,
        namespace=namespace,
        wall_time_s=observer.finished_wall_s - start_wall_s,
        total_wall_time_s=time.monotonic() - started_s,
        missing_states=int(steps[-1] - steps[0] + 1 - steps.size),
    )


class _EpisodeLoop:
    """The waiting steps of :func:`run_graph_episode`, each bounded and checking the processes."""

    def __init__(
        self,
        request: EpisodeRequest,
        observer: _Observer,
        processes: list[_NodeProcess],
        deadline_s: float,
        should_stop: Callable[[], bool] | None,
    ) -> None:
        self.request = request
        self.observer = observer
        self.processes = processes
        self.deadline_s = deadline_s
        self.should_stop = should_stop
        self.log_dir = processes[0].log_path.parent

    def _check(self, phase: str) -> None:
        """Raise if the caller cancelled, a process died, or the overall deadline passed."""
        if self.should_stop is not None and self.should_stop():
            raise EpisodeCancelledError(f'episode cancelled while {phase}')
        plant = self.processes[0]
        if plant.poll() is not None and 'lock-step timeout' in plant.output_tail():
            raise GraphEpisodeError(plant.died_message(f'on a lock-step timeout while {phase}'))
        for process in self.processes:
            if process.poll() is not None:
                raise GraphEpisodeError(process.died_message(f'while {phase}'))
        if time.monotonic() > self.deadline_s:
            raise GraphEpisodeError(
                f'wall-clock timeout of {self.request.overall_timeout_s:g} s while {phase} '
                f'(namespace {self.observer.namespace}, process output in {self.log_dir})'
            )

    def connect(self) -> None:
        """Wait until every endpoint of the graph is there (or the start-up timeout passes)."""
        launches = [process.launch for process in self.processes]
        limit_s = min(self.deadline_s, time.monotonic() + self.request.startup_timeout_s)
        while True:
            self._check('starting the nodes')
            missing = self.observer.missing_endpoints(launches)
            if not missing:
                return
            if time.monotonic() > limit_s:
                raise GraphEpisodeError(
                    f'the graph did not connect within {self.request.startup_timeout_s:g} s; '
                    f'missing: {", ".join(missing)} (process output in {self.log_dir})'
                )
            self.observer.spin(POLL_PERIOD_S)

    def start(self) -> float:
        """Call the plant's ``~/start``; returns the wall-clock time it answered."""
        future = self.observer.start_client.call_async(Trigger.Request())
        while not future.done():
            self._check('starting the episode')
            self.observer.spin(POLL_PERIOD_S)
        response = future.result()
        if not response.success:
            raise GraphEpisodeError(f'the plant refused to start: {response.message}')
        return time.monotonic()

    def follow(self) -> None:
        """Spin until the plant's finished state has been received."""
        while not self.observer.finished:
            self._check('running the episode')
            self.observer.spin(POLL_PERIOD_S)

    def drain_recorder(self) -> None:
        """Wait (bounded) until the recorder has written every plant state it will get.

        Done when a status after the finished state shows the same number of states written as
        the one before it, at least as many as the observer received (retransmits are written
        too). A bag that still lacks states is the caller's to judge.
        """
        states = self.observer.recorder_states
        limit_s = min(self.deadline_s, time.monotonic() + RECORDER_DRAIN_TIMEOUT_S)
        seen = len(states)
        while time.monotonic() < limit_s:
            self._check('waiting for the recorder')
            self.observer.spin(POLL_PERIOD_S)
            if len(states) > max(seen, 1) and states[-1] == states[-2] >= self.observer.state_count:
                return
