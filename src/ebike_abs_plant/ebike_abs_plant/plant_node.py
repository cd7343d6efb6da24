"""ROS 2 node ``plant``: the simulated e-bike front-wheel braking plant (thesis chapter 2).

A thin wrapper around the cores (:mod:`ebike_abs_plant.bike_dynamics` for the 9-state model of
eq. 2.1-2.16, :mod:`ebike_abs_plant.road` for the ISO 8608 profile of eq. 2.12,
:mod:`ebike_abs_plant.scenario` for the lever input); all physics is theirs.

Topics (names relative to the node's namespace, except ``/clock``)

* publishes ``/clock`` (rosgraph_msgs/Clock, reliable depth 10; lock-step mode only) and
  ``plant/state`` (ebike_abs_msgs/PlantState, QoS below) every control period;
* subscribes ``abs/valve_state`` (ebike_abs_msgs/ValveState, reliable depth 10) and
  ``brake/lever_pressure`` (std_msgs/Float64 [bar], reliable transient-local depth 1): the latest
  value received replaces the lever target (as does a later change of ``lever_pressure_bar``);
* serves ``~/start`` (std_srvs/Trigger): starts an episode when none is running. A plant never
  waits forever: without an episode (no ``~/start``, or its subscribers missing) for
  ``start_timeout_s`` of wall-clock time it logs an ERROR and exits with code 1.

Lock-step mode (``mode: lockstep``, deterministic, the default). Period ``k`` has the simulated time
``t_k = k T + time_offset_s`` with ``T = control_period_s`` of ``config/simulation.yaml``:

1. publish ``Clock(t_k)``, then ``PlantState`` k stamped ``t_k``;
2. the wheel-speed sensor samples state k at ``t_k``, the controller answers, the valve actuator
   updates the valve timing at ``t_k`` and publishes the ``ValveState`` with ``step == k``;
3. only then advance the core from k to k+1 with those valve states and
   ``lever_pressure_at(k T, ...)``, held over the period (``substeps_per_period`` of the surface),
   exactly the order of the batch runner.

QoS of ``plant/state`` (:func:`stream_qos`): RELIABLE, keep-last :data:`STREAM_DEPTH`, volatile in
lock-step mode with ``reliable_streams: true`` (the default): a simulation has nothing real-time
about it, and a reliable subscriber (the recorder, like rosbag2, adapts to the offered QoS) gets
every state unless it falls more than the depth behind. The loop's nodes subscribe with
sensor-data QoS (best effort), which a reliable publisher serves as well. With
``reliable_streams: false``, and always in real-time mode (a late sample is worthless to a
real-time loop), it is DESIGN.md's sensor-data QoS (best effort, keep-last 5). A change of
``mode`` or ``reliable_streams`` between episodes re-creates the publisher with its new QoS.

While the ValveState for step k has not come, state k is published again every
``retransmit_period_s`` (wall clock; a best-effort subscriber may have lost it). No progress for
``lockstep_timeout_s`` (wall clock) logs an ERROR naming the step waited on, publishes nothing
more and exits with :data:`EXIT_LOCKSTEP_TIMEOUT`. The episode ends with the first state at or
below the stop speed or at ``max_duration_s``; that state is published :data:`FINISHED_REPEATS`
times with ``finished = true``.

Real-time mode (``mode: realtime``): a wall-clock timer at the control period advances the plant
with the latest valve state received (no handshake) and stamps with the node clock, as hardware
would; run every node with ``use_sim_time: false`` then.

Scenario and run parameters can change only between episodes; a change while one runs is refused
with the reason.
"""

from __future__ import annotations

import enum
import math
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from builtin_interfaces.msg import Time
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.publisher import Publisher
from rclpy.qos import (
    DurabilityPolicy,
    QoSProfile,
    ReliabilityPolicy,
)
from rclpy.timer import Timer
from rosgraph_msgs.msg import Clock as ClockMessage
from std_msgs.msg import Float64, Header
from std_srvs.srv import Trigger

from ebike_abs_controller.bike_parameters import BikeParams, load_bike_params
from ebike_abs_controller.config import ConfigError
from ebike_abs_controller.node_params import (
    NS_PER_S,
    SEED_MAX,
    STREAM_DEPTH,
    ParameterError,
    ParameterSpec,
    ParameterValue,
    accept,
    changed_values,
    dataclass_specs,
    declare_parameters,
    refuse,
    request_stop,
    run_node,
    stream_qos,
)
from ebike_abs_controller.tyre import SURFACES, TyreCoefficients, load_tyre_table
from ebike_abs_msgs.msg import PlantState, ValveState
from ebike_abs_plant import bike_dynamics as bd
from ebike_abs_plant.road import (
    FLAT,
    ROAD_CLASSES,
    RoadSettings,
    generate_profile,
    load_road_config,
)
from ebike_abs_plant.road_surface import format_mu_jumps, parse_mu_jumps, segment_table
from ebike_abs_plant.scenario import (
    KMH_PER_MPS,
    MODELS,
    Scenario,
    SimulationSettings,
    lever_pressure_at,
    load_simulation_settings,
)

NODE_NAME = 'plant'
LOCKSTEP = 'lockstep'
REALTIME = 'realtime'
MODES = (LOCKSTEP, REALTIME)
FINISHED_REPEATS = 3  # the final state is sent this often (best-effort subscribers may lose it)
EXIT_LOCKSTEP_TIMEOUT = 1
EXIT_START_TIMEOUT = 1
START_CHECK_PERIOD_S = 0.5  # wall-clock period of the start-timeout check
SUBSCRIBER_POLL_S = 0.02  # wall-clock poll period while waiting for subscribers
WAIT_LOG_PERIOD_S = 5.0

SCENARIO_DESCRIPTIONS = {
    'surface': 'road surface, selects the Pacejka coefficients (config/tyres.yaml)',
    'road_class': 'ISO 8608 road class of the profile (eq. 2.12), or flat',
    'seed': 'road-profile seed',
    'initial_speed_kmh': 'bike speed when the lever is pulled, km/h (> 0)',
    'lever_pressure_bar': "rider's lever (master) pressure target, bar",
    'lever_rise_time_s': 'lever pressure ramp time from 0 to the target, s (0 = step)',
    'stop_speed_kmh': 'the episode ends at or below this speed, km/h (below initial_speed_kmh)',
    'max_duration_s': 'the episode ends at this simulated time, s (> 0)',
    'model': 'plant model: two_wheel (rear wheel, rear lift-off, pitch about the front contact, '
    "pitch-over ends the episode) or single_wheel (the thesis's front-wheel model)",
    'rear_lever_pressure_bar': "rider's rear lever pressure target, bar, on the rear caliper "
    'directly (no ABS valves on the rear; model two_wheel only); 0 = no rear brake',
    'rear_lever_rise_time_s': 'rear lever pressure ramp time from 0 to the target, s (0 = step)',
}
MU_JUMPS = 'mu_jumps'
MU_JUMPS_DESCRIPTION = (
    'surface changes along the road: comma-separated X_M:SURFACE (e.g. "2.0:ice,6.0:wet": ice '
    'from 2 m, wet from 6 m; positions increasing, > 0); empty: the surface all the way'
)
RUN_SPECS = (
    ParameterSpec(
        'mode',
        LOCKSTEP,
        'lockstep: deterministic handshake in simulated time; '
        'realtime: paced by the wall clock, no handshake',
        choices=MODES,
    ),
    ParameterSpec(
        'lockstep_timeout_s',
        10.0,
        'wall-clock time without progress before the plant gives up (ERROR, non-zero exit), s',
        0.01,
        3600.0,
    ),
    ParameterSpec(
        'retransmit_period_s',
        0.02,
        'wall-clock period of re-sending state k while its ValveState has not come, s',
        0.001,
        10.0,
    ),
    ParameterSpec('autostart', True, 'start an episode at launch; if false wait for ~/start'),
    ParameterSpec(
        'wait_for_subscribers',
        1,
        'number of plant/state subscriptions to wait for before step 0 (in lock-step, when > 0, '
        'also for a publisher of abs/valve_state)',
        0,
        1000,
    ),
    ParameterSpec('exit_on_finish', False, 'shut the node down when the episode has finished'),
    ParameterSpec(
        'start_timeout_s',
        300.0,
        'wall-clock time the plant waits without an episode (for ~/start, or for its '
        'subscribers) before it gives up (ERROR, exit code 1): no plant waits forever, s',
        1.0,
        86400.0,
    ),
    ParameterSpec(
        'reliable_streams',
        True,
        f'lock-step mode: publish plant/state reliable (keep-last {STREAM_DEPTH}) so that a '
        "recorder gets every state; false, and always in real-time mode: DESIGN.md's sensor-data "
        'QoS (best effort)',
    ),
    ParameterSpec('time_offset_s', 0.0, 'simulated time of step 0, s', 0.0, 1.0e6),
)


@dataclass(frozen=True)
class PlantModels:
    """Everything an episode needs from ``config/``: bike, tyres, road spectrum, integration."""

    bike: BikeParams
    tyres: dict[str, TyreCoefficients]
    road: RoadSettings
    road_psd_m3: dict[str, float]
    simulation: SimulationSettings

    @classmethod
    def load(cls) -> PlantModels:
        """Load the installed ``bike``, ``tyres``, ``road`` and ``simulation`` YAML files."""
        road, psd = load_road_config()
        return cls(load_bike_params(), load_tyre_table(), road, psd, load_simulation_settings())


@dataclass(frozen=True)
class PlantSettings:
    """Validated parameters of the plant node: the scenario and how to run it."""

    scenario: Scenario
    mode: str
    lockstep_timeout_s: float
    retransmit_period_s: float
    autostart: bool
    wait_for_subscribers: int
    exit_on_finish: bool
    start_timeout_s: float
    reliable_streams: bool
    time_offset_s: float

    @classmethod
    def from_values(cls, values: Mapping[str, ParameterValue]) -> PlantSettings:
        """Build from parameter values, raising ConfigError naming a bad value."""
        scenario = Scenario(
            **{name: values[name] for name in SCENARIO_DESCRIPTIONS},
            mu_jumps=parse_mu_jumps(values[MU_JUMPS]),
        )
        run = {spec.name: values[spec.name] for spec in RUN_SPECS}
        return cls(scenario=scenario, **run)

    @property
    def reliable_state(self) -> bool:
        """``plant/state`` is published RELIABLE: in lock-step mode with ``reliable_streams``."""
        return self.reliable_streams and self.mode == LOCKSTEP


class PlantEpisode:
    """One braking episode of a single bike (N = 1 in the cores), advanced one period at a time.

    Parameters
    ----------
    scenario : Scenario
        Surface, road, lever input and end conditions.
    models : PlantModels
        Parameters from ``config/``.
    lever_target_bar : float
        Lever pressure target (the scenario's, or the last one received on the lever topic).
        The rear lever follows the scenario's ``rear_lever_pressure_bar`` ramp.
    """

    def __init__(self, scenario: Scenario, models: PlantModels, lever_target_bar: float) -> None:
        self.scenario = scenario
        self.lever_target_bar = lever_target_bar
        self.period_s = models.simulation.control_period_s
        self.substeps = models.simulation.substeps_for(scenario)
        self.step = 0
        # the batch runner's count: periods 0 .. max_steps - 1 are advanced at most
        self.max_steps = math.ceil(scenario.max_duration_s / self.period_s - 1e-9)
        # valve states integrated over the last period: before step 0 the modulator is at rest
        self.hold_valve_open = True
        self.release_valve_open = False
        self._params = models.bike.as_array(two_wheel=scenario.two_wheel)
        self._surfaces = segment_table([(scenario.surface, scenario.mu_jumps)], models.tyres)
        self._road_spacing_m = models.road.spacing_m
        self._profiles = generate_profile(
            scenario.road_class, scenario.seed, models.road, models.road_psd_m3
        )[None, :]
        self.state = bd.initial_state(
            np.array([scenario.initial_speed_mps]),
            models.bike.vehicle.wheel_radius_m,
            road_height_m=self._profiles[:, 0],
            rear_wheel_radius_m=models.bike.vehicle.rear_wheel_radius_m,
        )
        self.outputs = np.zeros((1, bd.OUTPUT_COUNT))
        bd.update_outputs(
            0,
            self.state,
            self.outputs,
            self._surfaces,
            self._profiles,
            self._road_spacing_m,
            self._params,
        )

    @property
    def time_s(self) -> float:
        """Episode time of the current state, ``t_k = k T`` [s] (without ``time_offset_s``)."""
        return self.step * self.period_s

    @property
    def lever_pressure_bar(self) -> float:
        """Lever pressure at the current state's time (the ramp of ``lever_pressure_at``)."""
        return lever_pressure_at(
            self.time_s, self.lever_target_bar, self.scenario.lever_rise_time_s
        )

    @property
    def rear_lever_pressure_bar(self) -> float:
        """Rear lever pressure at the current state's time (two-wheel model; 0: no rear brake)."""
        return lever_pressure_at(
            self.time_s,
            self.scenario.rear_lever_pressure_bar,
            self.scenario.rear_lever_rise_time_s,
        )

    @property
    def stopped(self) -> bool:
        """The speed is at or below the scenario's stop speed."""
        return bool(self.state[0, bd.S_SPEED] <= self.scenario.stop_speed_mps)

    @property
    def pitched_over(self) -> bool:
        """The centre of mass passed over the front contact (two-wheel model)."""
        return bool(bd.pitched_over(self.state[0], self._params))

    @property
    def finished(self) -> bool:
        """Stop speed reached with both wheels down, pitched over, or max duration elapsed.

        As in the batch runner, a stop speed reached with the rear wheel in the air (two-wheel
        model) goes on until the rear lands or the bike pitches over.
        """
        landed = not bd.rear_lifted(self.state[0])
        return (self.stopped and landed) or self.pitched_over or self.step >= self.max_steps

    def advance(self, hold_valve_open: bool, release_valve_open: bool) -> None:
        """Advance from state k to k+1 (eq. 2.1-2.16, :func:`bike_dynamics.advance_episode`).

        Parameters
        ----------
        hold_valve_open, release_valve_open : bool
            Valve states held over the period (section 2.5); the lever pressures (front and
            rear) are those at t_k.
        """
        bd.advance_episode(
            0,
            self.state,
            self.outputs,
            self.lever_pressure_bar,
            hold_valve_open,
            release_valve_open,
            self._surfaces,
            self._profiles,
            self._road_spacing_m,
            self._params,
            self.period_s,
            self.substeps,
            self.rear_lever_pressure_bar,
        )
        self.hold_valve_open = hold_valve_open
        self.release_valve_open = release_valve_open
        self.step += 1

    def message(self, stamp: Time) -> PlantState:
        """The current state (the 9 states of eq. 2.1, the rear wheel and the derived signals).

        Parameters
        ----------
        stamp : builtin_interfaces.msg.Time
            Header stamp: ``t_k`` in lock-step mode, the node clock in real-time mode.
        """
        state, outputs = self.state[0], self.outputs[0]
        return PlantState(
            header=Header(stamp=stamp),
            step=self.step,
            position_m=float(state[bd.S_POSITION]),
            speed_mps=float(state[bd.S_SPEED]),
            wheel_speed_radps=float(state[bd.S_WHEEL_SPEED]),
            sprung_displacement_m=float(state[bd.S_SPRUNG_Z]),
            unsprung_displacement_m=float(state[bd.S_UNSPRUNG_Z]),
            sprung_velocity_mps=float(state[bd.S_SPRUNG_V]),
            unsprung_velocity_mps=float(state[bd.S_UNSPRUNG_V]),
            relaxed_slip=float(state[bd.S_RELAXED_SLIP]),
            caliper_pressure_bar=float(state[bd.S_PRESSURE]),
            wheel_angle_rad=float(state[bd.S_WHEEL_ANGLE]),
            kinematic_slip=float(outputs[bd.O_KINEMATIC_SLIP]),
            longitudinal_force_n=float(outputs[bd.O_FX]),
            normal_force_n=float(outputs[bd.O_FZ]),
            load_transfer_n=float(outputs[bd.O_LOAD_TRANSFER]),
            brake_torque_nm=float(outputs[bd.O_TORQUE]),
            road_height_m=float(outputs[bd.O_ROAD_HEIGHT]),
            lever_pressure_bar=float(self.lever_pressure_bar),
            acceleration_mps2=float(outputs[bd.O_ACCELERATION]),
            hold_valve_open=self.hold_valve_open,
            release_valve_open=self.release_valve_open,
            finished=self.finished,
            # rear wheel and pitch (all 0 but the rear wheel in the single-wheel model)
            rear_wheel_speed_radps=float(state[bd.S_REAR_WHEEL_SPEED]),
            rear_wheel_angle_rad=float(state[bd.S_REAR_WHEEL_ANGLE]),
            rear_normal_force_n=float(outputs[bd.O_REAR_FZ]),
            pitch_angle_rad=float(state[bd.S_PITCH]),
            pitch_rate_radps=float(state[bd.S_PITCH_RATE]),
            rear_lift_m=float(outputs[bd.O_REAR_LIFT]),
            pitched_over=self.pitched_over,
            peak_friction=float(outputs[bd.O_PEAK_FRICTION]),
            rear_brake_pressure_bar=float(state[bd.S_REAR_PRESSURE]),
            rear_relaxed_slip=float(state[bd.S_REAR_RELAXED_SLIP]),
            rear_kinematic_slip=float(outputs[bd.O_REAR_KINEMATIC_SLIP]),
            rear_longitudinal_force_n=float(outputs[bd.O_REAR_FX]),
        )


class Phase(enum.Enum):
    """Life cycle of the plant node."""

    IDLE = 'idle'  # no episode: waiting for ~/start (or done)
    WAITING = 'waiting'  # an episode is requested: waiting for plant/state subscribers
    RUNNING = 'running'  # stepping the episode
    FINISHING = 'finishing'  # re-sending the finished state
    FAILED = 'failed'  # lock-step timeout: publishes nothing more


class PlantNode(Node):
    """The ``plant`` node (see the module docstring).

    Parameters
    ----------
    **node_options
        Passed to :class:`rclpy.node.Node` (``context``, ``namespace``, ``parameter_overrides``,
        ``cli_args``...).

    Raises
    ------
    ConfigError
        A config file or a parameter is invalid (the message names the value).
    """

    def __init__(self, **node_options) -> None:
        super().__init__(NODE_NAME, **node_options)
        self.exit_code = 0
        self._models = PlantModels.load()
        default = self._models.simulation.default_scenario
        specs = [
            *dataclass_specs(
                Scenario,
                default,
                SCENARIO_DESCRIPTIONS,
                maxima={'seed': SEED_MAX},
                choices={
                    'surface': SURFACES,
                    'road_class': (FLAT, *ROAD_CLASSES),
                    'model': MODELS,
                },
            ),
            ParameterSpec(MU_JUMPS, format_mu_jumps(default.mu_jumps), MU_JUMPS_DESCRIPTION),
            *RUN_SPECS,
        ]
        self._specs = {spec.name: spec for spec in specs}
        values = declare_parameters(self, specs)
        self._settings = PlantSettings.from_values(values)
        self._check_clock_mode(self._settings.mode, self.get_parameter('use_sim_time').value)
        self._lever_target_bar = self._settings.scenario.lever_pressure_bar
        self._period_ns = round(self._models.simulation.control_period_s * NS_PER_S)

        self._phase = Phase.IDLE
        self._episode: PlantEpisode | None = None
        self._episode_count = 0
        self._valves = (True, False)  # latest valve states received (real-time mode)
        self._last_valve_step: int | None = None
        self._last_message: PlantState | None = None
        self._last_publish_s = 0.0
        self._last_progress_s = 0.0
        self._started_s = 0.0
        self._retransmit_count = 0
        self._finished_repeats_left = 0
        self._wait_logged_s = -math.inf
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._poll_timer: Timer | None = None
        self._watchdog_timer: Timer | None = None
        self._tick_timer: Timer | None = None

        # compile the kernels now, not in the first period of the handshake
        PlantEpisode(default, self._models, default.lever_pressure_bar).advance(True, False)

        self._clock_pub = self.create_publisher(ClockMessage, '/clock', 10)
        self._state_pub = self._create_state_publisher()
        self._valve_sub = self.create_subscription(
            ValveState, 'abs/valve_state', self._on_valve_state, 10
        )
        lever_qos = QoSProfile(
            depth=1,
            reliability=ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.TRANSIENT_LOCAL,
        )
        self.create_subscription(Float64, 'brake/lever_pressure', self._on_lever, lever_qos)
        self.create_service(Trigger, '~/start', self._on_start)
        self.add_on_set_parameters_callback(self._check_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        self._idle_since_s = time.monotonic()
        self.create_timer(START_CHECK_PERIOD_S, self._check_start_timeout, clock=self._steady)
        if self._settings.autostart:
            self._request_episode()

    @property
    def phase(self) -> Phase:
        """Where the node is in its life cycle."""
        return self._phase

    @property
    def episode(self) -> PlantEpisode | None:
        """The current (or last) episode."""
        return self._episode

    # ------------------------------------------------------------------ parameters
    @staticmethod
    def _check_clock_mode(mode: str, use_sim_time: bool) -> None:
        if mode == REALTIME and use_sim_time:
            raise ParameterError(
                'mode realtime stamps with the node clock: run it with use_sim_time false '
                '(in real-time mode the plant publishes no /clock)'
            )

    def _create_state_publisher(self) -> Publisher:
        return self.create_publisher(
            PlantState, 'plant/state', stream_qos(self._settings.reliable_state)
        )

    def _check_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        names = [parameter.name for parameter in parameters]
        if self._phase in (Phase.RUNNING, Phase.FINISHING):
            return refuse(
                f'episode {self._episode_count} is running (step {self._episode.step}): '
                f'{", ".join(names)} can change only between episodes'
            )
        current = {name: self.get_parameter(name).value for name in self._specs}
        use_sim_time = self.get_parameter('use_sim_time').value
        try:
            changes = changed_values(parameters, self._specs)
            settings = PlantSettings.from_values({**current, **changes})
            for parameter in parameters:
                if parameter.name == 'use_sim_time':
                    use_sim_time = parameter.value
            self._check_clock_mode(settings.mode, use_sim_time)
        except ConfigError as error:
            return refuse(str(error))
        return accept()

    def _apply_parameters(self, parameters: list[Parameter]) -> None:
        values = {name: self.get_parameter(name).value for name in self._specs}
        reliable_state = self._settings.reliable_state
        self._settings = PlantSettings.from_values(values)
        if self._settings.reliable_state != reliable_state:
            # between episodes only (_check_parameters): subscribers match the new one before the
            # next episode starts (_poll_subscribers)
            self.destroy_publisher(self._state_pub)
            self._state_pub = self._create_state_publisher()
        if any(parameter.name == 'lever_pressure_bar' for parameter in parameters):
            self._lever_target_bar = self._settings.scenario.lever_pressure_bar

    # ------------------------------------------------------------------ episode life cycle
    def _on_start(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        if self._phase == Phase.IDLE:
            self._request_episode()
            response.success = True
            response.message = (
                f'episode {self._episode_count + 1} requested: starts when '
                f'{self._settings.wait_for_subscribers} plant/state subscriber(s) are there'
            )
        else:
            response.success = False
            response.message = f'cannot start an episode: the plant is {self._phase.value}'
            if self._episode is not None and self._phase != Phase.WAITING:
                response.message += f' (episode {self._episode_count}, step {self._episode.step})'
        return response

    def _request_episode(self) -> None:
        self._phase = Phase.WAITING
        self._wait_logged_s = -math.inf
        self._poll_timer = self.create_timer(
            SUBSCRIBER_POLL_S, self._poll_subscribers, clock=self._steady
        )
        self._poll_subscribers()

    def _poll_subscribers(self) -> None:
        if self._phase is not Phase.WAITING:
            # a firing the EventsExecutor had queued before the timer was dropped (seen under
            # load: it started the episode a second time 50 ms after the first)
            return
        wanted = self._settings.wait_for_subscribers
        have = self._state_pub.get_subscription_count()
        # in lock-step nothing advances without a ValveState publisher: wait for one as well
        need_valves = wanted > 0 and self._settings.mode == LOCKSTEP
        valve_publishers = self._valve_sub.get_publisher_count()
        if have < wanted or (need_valves and valve_publishers == 0):
            now = time.monotonic()
            if now - self._wait_logged_s >= WAIT_LOG_PERIOD_S:
                self._wait_logged_s = now
                self.get_logger().info(
                    f'waiting for {wanted} subscriber(s) of {self._state_pub.topic_name} '
                    f'(have {have})'
                    + (
                        f' and a publisher of {self._valve_sub.topic_name} (have '
                        f'{valve_publishers})'
                        if need_valves
                        else ''
                    )
                )
            return
        self._poll_timer = self._drop_timer(self._poll_timer)
        self._start_episode()

    def _start_episode(self) -> None:
        settings = self._settings
        scenario = settings.scenario
        self._episode = PlantEpisode(scenario, self._models, self._lever_target_bar)
        self._episode_count += 1
        self._valves = (True, False)
        self._retransmit_count = 0
        self._phase = Phase.RUNNING
        self._started_s = self._last_progress_s = time.monotonic()
        self.get_logger().info(
            f'episode {self._episode_count} ({settings.mode}, {scenario.model}): '
            f'{scenario.surface}'
            + (f' (mu jumps {format_mu_jumps(scenario.mu_jumps)})' if scenario.mu_jumps else '')
            + ', road '
            f'{scenario.road_class}, seed {scenario.seed}, {scenario.initial_speed_kmh} -> '
            f'{scenario.stop_speed_kmh} km/h, lever {self._lever_target_bar} bar '
            f'(rise {scenario.lever_rise_time_s} s), '
            + (
                f'rear lever {scenario.rear_lever_pressure_bar} bar '
                f'(rise {scenario.rear_lever_rise_time_s} s), '
                if scenario.rear_lever_pressure_bar > 0.0
                else ''
            )
            + f'max {scenario.max_duration_s} s, '
            f'{self._episode.substeps} substeps per {self._episode.period_s} s'
        )
        if settings.mode == LOCKSTEP:
            self._watchdog_timer = self.create_timer(
                settings.retransmit_period_s, self._watchdog, clock=self._steady
            )
        else:
            self._tick_timer = self.create_timer(
                self._episode.period_s, self._tick, clock=self._steady
            )
        self._publish_state()

    def _publish_state(self) -> None:
        episode = self._episode
        if self._settings.mode == LOCKSTEP:
            offset_ns = round(self._settings.time_offset_s * NS_PER_S)
            stamp_ns = offset_ns + episode.step * self._period_ns
            stamp = Time(sec=stamp_ns // NS_PER_S, nanosec=stamp_ns % NS_PER_S)
            self._clock_pub.publish(ClockMessage(clock=stamp))
        else:
            stamp = self.get_clock().now().to_msg()
        self._last_message = episode.message(stamp)
        self._state_pub.publish(self._last_message)
        self._last_publish_s = time.monotonic()
        if self._last_message.finished:
            self._enter_finishing()

    def _republish(self) -> None:
        if self._settings.mode == LOCKSTEP:
            self._clock_pub.publish(ClockMessage(clock=self._last_message.header.stamp))
        self._state_pub.publish(self._last_message)
        self._last_publish_s = time.monotonic()

    def _on_valve_state(self, message: ValveState) -> None:
        self._last_valve_step = message.step
        if self._phase != Phase.RUNNING:
            return
        if self._settings.mode == REALTIME:
            self._valves = (message.hold_valve_open, message.release_valve_open)
            return
        if message.step != self._episode.step:
            return  # a duplicate answer to a retransmitted state, or a stale one
        self._episode.advance(message.hold_valve_open, message.release_valve_open)
        self._last_progress_s = time.monotonic()
        self._publish_state()

    def _tick(self) -> None:
        if self._phase == Phase.RUNNING:
            self._episode.advance(*self._valves)
            self._publish_state()

    def _on_lever(self, message: Float64) -> None:
        value = message.data
        maximum = self._specs['lever_pressure_bar'].maximum
        if not math.isfinite(value) or not 0.0 <= value <= maximum:
            self.get_logger().warning(
                f'ignored lever pressure {value!r} bar on brake/lever_pressure: '
                f'must be within [0, {maximum}] bar'
            )
            return
        self._lever_target_bar = value
        if self._phase == Phase.RUNNING:
            self._episode.lever_target_bar = value
        self.get_logger().info(f'lever pressure target {value} bar (brake/lever_pressure)')

    def _watchdog(self) -> None:
        now = time.monotonic()
        if self._phase == Phase.RUNNING:
            if now - self._last_progress_s >= self._settings.lockstep_timeout_s:
                self._fail()
            elif now - self._last_publish_s >= self._settings.retransmit_period_s:
                self._retransmit_count += 1
                self.get_logger().debug(f'no ValveState for step {self._episode.step} yet: resent')
                self._republish()
        elif self._phase == Phase.FINISHING:
            self._republish()
            self._finished_repeats_left -= 1
            if self._finished_repeats_left <= 0:
                self._end_episode()

    def _enter_finishing(self) -> None:
        episode = self._episode
        self._phase = Phase.FINISHING
        self._finished_repeats_left = FINISHED_REPEATS - 1
        self._tick_timer = self._drop_timer(self._tick_timer)
        if self._watchdog_timer is None:
            self._watchdog_timer = self.create_timer(
                self._settings.retransmit_period_s, self._watchdog, clock=self._steady
            )
        wall_s = time.monotonic() - self._started_s
        reason = (
            'stop speed reached'
            if episode.stopped
            else 'PITCHED OVER'
            if episode.pitched_over
            else 'max duration elapsed'
        )
        self.get_logger().info(
            f'episode {self._episode_count} finished at step {episode.step} '
            f'(t = {episode.time_s:.3f} s, {reason}): braking distance '
            f'{episode.state[0, bd.S_POSITION]:.4f} m, speed '
            f'{episode.state[0, bd.S_SPEED] * KMH_PER_MPS:.2f} km/h; wall {wall_s:.2f} s, '
            f'real-time factor {episode.time_s / max(wall_s, 1e-9):.2f}, '
            f'{self._retransmit_count} retransmit(s)'
        )

    def _check_start_timeout(self) -> None:
        """Give up after ``start_timeout_s`` without an episode (never wait forever)."""
        if self._phase not in (Phase.IDLE, Phase.WAITING):
            return
        waited_s = time.monotonic() - self._idle_since_s
        timeout_s = self._settings.start_timeout_s
        if waited_s < timeout_s:
            return
        waiting_for = (
            'a ~/start request' if self._phase == Phase.IDLE else 'its plant/state subscribers'
        )
        self.get_logger().error(
            f'no episode for {waited_s:.1f} s (start_timeout_s {timeout_s:g}): waited for '
            f'{waiting_for}; exiting'
        )
        self._phase = Phase.FAILED
        request_stop(self, EXIT_START_TIMEOUT)

    def _end_episode(self) -> None:
        self._watchdog_timer = self._drop_timer(self._watchdog_timer)
        self._phase = Phase.IDLE
        self._idle_since_s = time.monotonic()
        if self._settings.exit_on_finish:
            request_stop(self, 0)

    def _fail(self) -> None:
        episode = self._episode
        last = 'none' if self._last_valve_step is None else f'step {self._last_valve_step}'
        self.get_logger().error(
            f'lock-step timeout: no ValveState for step {episode.step} '
            f'(t = {episode.time_s:.3f} s) on {self._valve_sub.topic_name} within '
            f'{self._settings.lockstep_timeout_s} s (last ValveState received: {last}); '
            'publishing nothing more and exiting'
        )
        self._phase = Phase.FAILED
        self._watchdog_timer = self._drop_timer(self._watchdog_timer)
        request_stop(self, EXIT_LOCKSTEP_TIMEOUT)

    def _drop_timer(self, timer: Timer | None) -> None:
        """Destroy ``timer`` if there is one; returns None for the attribute that held it."""
        if timer is not None:
            self.destroy_timer(timer)


def main(args: list[str] | None = None) -> int:
    """Run the plant node; returns its exit code (0, 1 on lock-step timeout, 2 on bad input)."""
    return run_node(PlantNode, NODE_NAME, args)


if __name__ == '__main__':
    sys.exit(main())
