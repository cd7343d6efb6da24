"""One controller step for every controller kind: the kernel the batch runner and the nodes call.

:func:`controller_step` takes one wheel-speed sample per wheel of episode ``i`` and returns the
valve command of the selected controller. The batch runner calls it from inside its jitted loop
over N episodes, a node through :class:`Controller` (N = 1): the same compiled code.

Kinds (``ControllerParams.kind``) and modes:

``cbm`` with ``mode: bike`` (the default): the bike controller, one pipeline per sample, each
    stage a core of its own module:

    1. plausibility gate of each wheel's sample (:mod:`~ebike_abs_controller.plausibility_gate`):
       a glitch never reaches the estimate, a persisting one is a fault (APPLY);
    2. speed and acceleration of each wheel from its tooth-edge timing
       (:mod:`~ebike_abs_controller.edge_timing_estimator`; ideal samples directly);
    3. reference speed (the rear wheel when its stream is present and plausible, else the
       front-only bound), slip estimate and bike deceleration
       (:mod:`~ebike_abs_controller.reference_speed`); a sound rear stream that stops turning
       with the bike (locked by the rider's rear brake, or lifted) is a *departed* rear wheel,
       for which the lift-off protection keeps its deceleration limit
       (:mod:`~ebike_abs_controller.brake_supervisor`);
    4. CBM gains scheduled on the friction estimate of the previous sample
       (:mod:`~ebike_abs_controller.gain_schedule`; an explicit surface fixes them);
    5. the CBM boundaries of table 3.1 (:mod:`~ebike_abs_controller.cbm`), then the slip safety
       net and the lift-off protection (:mod:`~ebike_abs_controller.brake_supervisor`); below
       ``min_active_speed_mps`` of the reference speed: passive (APPLY);
    6. the friction estimate (:mod:`~ebike_abs_controller.friction_estimator`), told whether a
       release started (the front wheel ran away).
``cbm`` with ``mode: thesis``: table 3.1 alone on the front wheel (thesis section 3.1.1) with a
    fixed surface's gains and round 1's least-squares estimator
    (:mod:`~ebike_abs_controller.acceleration_estimator`): round 1 exactly.
``none`` (ABS off: APPLY), ``bangbang`` (eq. 2.17) and ``oracle``
    (:mod:`~ebike_abs_controller.baselines`; both read the true slip, simulation only).

Parameters and state are numpy structured arrays: a 0-d record of
:data:`CONTROLLER_PARAMS_DTYPE` (:meth:`ControllerParams.as_array`; stacked to (N,) for a batch)
and an (N,) array of :data:`CONTROLLER_STATE_DTYPE` (:func:`initial_controller_state`), each
stage's fields a nested record of that stage's module. The table-3.1 cores keep their float
vectors (fields ``estimator``/``cbm`` and ``thesis_estimator``/``thesis_cbm``), so thesis mode
runs the very code of round 1.

The settings of a controller (the ``cbm`` node's ROS parameters) are a flat
:class:`ControllerSettings`; :meth:`ControllerSettings.controller_params` resolves the gain table
(``config/cbm_gains.yaml`` for the bike, ``config/cbm_gains_round1.yaml`` for the thesis mode),
the bike geometry and wheel radii (``config/bike.yaml``) and the tyres (``config/tyres.yaml``)
into :class:`ControllerParams`. Their values have one home, ``config/cbm.params.yaml``:
:func:`load_controller_settings` reads it for the batch runner and the nodes declare their
parameters with its values, so :class:`ControllerSettings` holds ranges and types only.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ebike_abs_controller.acceleration_estimator import (
    E_ESTIMATE_TIME_S,
    E_LATEST_TIME_S,
    E_OMEGA_DDOT,
    E_OMEGA_DOT,
    E_OMEGA_HAT,
    ESTIMATOR_PARAM_COUNT,
    ESTIMATOR_STATE_COUNT,
    MAX_WINDOW_SAMPLES,
    EstimatorParams,
    estimator_update_row,
    initial_estimator_state,
)
from ebike_abs_controller.baselines import (
    BASELINE_PARAM_COUNT,
    BaselineParams,
    bangbang_command,
    oracle_command,
)
from ebike_abs_controller.bike_parameters import load_bike_params
from ebike_abs_controller.brake_supervisor import (
    CAUSE_NONE,
    CAUSE_P_BOUNDARY,
    SUPERVISOR_PARAMS_DTYPE,
    SUPERVISOR_STATE_DTYPE,
    SupervisorParams,
    initial_supervisor_state,
    reset_supervisor,
    supervise,
)
from ebike_abs_controller.cbm import (
    B_PHASE,
    B_REFERENCE_SPEED_MPS,
    B_RELEASE_COUNT,
    BP_K1_MPS2,
    BP_K3_MPS2,
    BP_MIN_ACTIVE_SPEED_MPS,
    BP_RELEASE_DELAY_S,
    CBM_PARAM_COUNT,
    CBM_STATE_COUNT,
    CbmParams,
    cbm_update_row,
    initial_cbm_state,
    reset_cbm_row,
)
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
from ebike_abs_controller.config import ConfigError, bounded, config_path, from_mapping, load_yaml
from ebike_abs_controller.deadline_monitor import DeadlineSettings
from ebike_abs_controller.edge_timing_estimator import (
    EDGE_PARAMS_DTYPE,
    EDGE_STATE_DTYPE,
    EdgeEstimatorParams,
    reset_estimate,
    update_estimate,
)
from ebike_abs_controller.friction_estimator import (
    FRICTION_PARAMS_DTYPE,
    FRICTION_STATE_DTYPE,
    FrictionParams,
    update_friction,
)
from ebike_abs_controller.gain_schedule import (
    SCHEDULE_PARAMS_DTYPE,
    nearest_entry,
    schedule_entries,
    schedule_record,
    scheduled_gains,
    scheduled_peak_slip,
)
from ebike_abs_controller.gain_table import (
    PACKAGE,
    SurfaceGains,
    check_fields,
    gains_for_surface,
    load_gain_table,
)
from ebike_abs_controller.hot_path import HotPathSettings
from ebike_abs_controller.jit import njit
from ebike_abs_controller.plausibility_gate import (
    GATE_PARAMS_DTYPE,
    GATE_STATE_DTYPE,
    SAMPLE_ACCEPTED,
    GateParams,
    gate_sample,
    reset_gate,
)
from ebike_abs_controller.reference_speed import (
    REFERENCE_PARAMS_DTYPE,
    REFERENCE_STATE_DTYPE,
    ReferenceParams,
    update_reference,
)
from ebike_abs_controller.tyre import load_tyre_table, tyre_for_surface
from ebike_abs_controller.wheel_sample import empty_samples

KINDS = ('none', 'cbm', 'bangbang', 'oracle')
MODES = ('bike', 'thesis')
AUTO_SURFACE = 'auto'
KIND_NONE = 0
KIND_CBM = 1  # thesis mode: table 3.1 alone
KIND_BANGBANG = 2
KIND_ORACLE = 3
KIND_BIKE = 4  # cbm in bike mode: the whole pipeline

# the gains of the gain table (thesis table 3.4), overridable one by one
GAIN_NAMES = ('k1_mps2', 'k3_mps2', 'release_delay_s')
# the controller nodes' ROS parameters file: every default of ControllerSettings and the nodes
CONTROLLER_PARAMS_FILE = 'cbm.params.yaml'
ROUND1_GAIN_TABLE = 'cbm_gains_round1.yaml'
# keys of config/cbm.params.yaml that configure the node around the controller, not the controller
NODE_SETTINGS = (
    'sensor_timeout_s',
    'fault_recovery_samples',
    'status_rate_hz',
    'use_sim_time',
    'rear_timeout_s',
    'rear_wait_s',
    *(field.name for field in dataclasses.fields(DeadlineSettings)),
    *(field.name for field in dataclasses.fields(HotPathSettings)),
)
# a tone-wheel sample whose speed is not pitch / max(period, time since the edge) within this
# fraction (plus 0.01 rad/s) contradicts itself
SELF_CONSISTENCY_FRACTION = 0.01
# the rear wheel, unbraked, turns at least this fraction of the front wheel's rim speed (less than
# 1 m/s below it): otherwise its stream does not describe the bike and the front-only bound is used
REAR_PLAUSIBLE_FRACTION = 0.8

CONTROLLER_PARAMS_DTYPE = np.dtype(
    [
        ('kind', np.int64),
        ('estimator', np.float64, (ESTIMATOR_PARAM_COUNT,)),
        ('cbm', np.float64, (CBM_PARAM_COUNT,)),
        ('baseline', np.float64, (BASELINE_PARAM_COUNT,)),
        ('front_radius_m', np.float64),
        ('rear_radius_m', np.float64),
        ('gate', GATE_PARAMS_DTYPE),
        ('edge', EDGE_PARAMS_DTYPE),
        ('rear_edge', EDGE_PARAMS_DTYPE),
        ('reference', REFERENCE_PARAMS_DTYPE),
        ('friction', FRICTION_PARAMS_DTYPE),
        ('schedule', SCHEDULE_PARAMS_DTYPE),
        ('supervisor', SUPERVISOR_PARAMS_DTYPE),
    ]
)

CONTROLLER_STATE_DTYPE = np.dtype(
    [
        ('thesis_estimator', np.float64, (ESTIMATOR_STATE_COUNT,)),  # round 1's estimator
        ('thesis_cbm', np.float64, (CBM_STATE_COUNT,)),  # the table-3.1 state machine
        (
            'working_cbm',
            np.float64,
            (CBM_PARAM_COUNT,),
        ),  # bike: CBM parameters with scheduled gains
        ('front_gate', GATE_STATE_DTYPE),
        ('rear_gate', GATE_STATE_DTYPE),
        ('front', EDGE_STATE_DTYPE),
        ('rear', EDGE_STATE_DTYPE),
        ('reference', REFERENCE_STATE_DTYPE),
        ('friction', FRICTION_STATE_DTYPE),
        ('supervisor', SUPERVISOR_STATE_DTYPE),
        ('rear_ok', np.bool_),  # the reference came from the rear wheel at the last sample
        ('phase', np.int64),  # AbsStatus PHASE_* (PASSIVE for kind none)
        ('command', np.int64),  # last command
        ('release_count', np.int64),  # commands that switched to RELEASE
        ('release_cause', np.int64),  # cause of the last switch to RELEASE (RELEASE_CAUSE_*)
        ('cause', np.int64),  # cause of the current command
    ]
)


@dataclass(frozen=True)
class BikePipeline:
    """Settings of the bike pipeline's stages (``mode: bike``); see the stage modules."""

    gate: GateParams
    edge: EdgeEstimatorParams
    rear_edge: EdgeEstimatorParams
    reference: ReferenceParams
    friction: FrictionParams
    supervisor: SupervisorParams
    # 0-d SCHEDULE_PARAMS_DTYPE record, built from the fields below (compared through them)
    schedule: np.ndarray = field(repr=False, compare=False)
    entries: tuple[tuple[str, float, SurfaceGains], ...] = ()  # the schedule's entries
    schedule_auto: bool = True  # the gains follow the friction estimate
    fixed_surface: str = ''  # the surface whose entry is used without auto
    rear_radius_m: float = 0.0


@dataclass(frozen=True)
class ControllerParams:
    """Resolved settings of one controller; :meth:`as_array` gives the kernel's record.

    ``mode`` matters for ``kind`` cbm only; ``bike`` must then be given (the pipeline).
    """

    kind: str
    estimator: EstimatorParams
    cbm: CbmParams
    baseline: BaselineParams
    mode: str = 'thesis'
    bike: BikePipeline | None = None

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ConfigError(f'controller kind {self.kind!r} is not one of {list(KINDS)}')
        if self.mode not in MODES:
            raise ConfigError(f'controller mode {self.mode!r} is not one of {list(MODES)}')
        if self.kind == 'cbm' and self.mode == 'bike' and self.bike is None:
            raise ConfigError('mode bike needs the bike pipeline settings')

    @property
    def kind_index(self) -> int:
        """Kind as the kernel sees it (KIND_*)."""
        if self.kind == 'cbm' and self.mode == 'bike':
            return KIND_BIKE
        return KINDS.index(self.kind)

    def as_array(self) -> np.ndarray:
        """0-d record of CONTROLLER_PARAMS_DTYPE for :func:`controller_step`."""
        values = np.zeros((), dtype=CONTROLLER_PARAMS_DTYPE)
        values['kind'] = self.kind_index
        values['estimator'] = self.estimator.as_array()
        values['cbm'] = self.cbm.as_array()
        values['baseline'] = self.baseline.as_array()
        values['front_radius_m'] = self.cbm.wheel_radius_m
        values['rear_radius_m'] = self.cbm.wheel_radius_m
        if self.bike is not None:
            values['rear_radius_m'] = self.bike.rear_radius_m or self.cbm.wheel_radius_m
            values['gate'] = self.bike.gate.record()
            values['edge'] = self.bike.edge.record()
            values['rear_edge'] = self.bike.rear_edge.record()
            values['reference'] = self.bike.reference.record()
            values['friction'] = self.bike.friction.record()
            values['schedule'] = self.bike.schedule
            values['supervisor'] = self.bike.supervisor.record()
        return values

    def surface_name(self, friction_estimate: float) -> str:
        """Gain-table entry in use: the fixed surface, or the one the schedule is nearest to."""
        if self.bike is None or not bool(self.bike.schedule['auto']):
            return ''
        return nearest_entry(list(self.bike.entries), friction_estimate)


@dataclass(frozen=True, kw_only=True)
class ControllerSettings:
    """Flat controller settings: the controller nodes' parameters.

    Every field without a default must be given; the values are those of
    ``config/cbm.params.yaml`` (:func:`load_controller_settings`), where each one is explained.
    Gains left ``None`` come from the ``surface`` entry of the gain table (table 3.4);
    ``wheel_radius_m`` and ``rear_wheel_radius_m`` left ``None`` come from ``config/bike.yaml``.
    Empty file names mean the installed files.
    """

    mode: str
    surface: str
    gain_table_file: str
    thesis_gain_table_file: str
    tyre_table_file: str
    k2_per_s: float = bounded(0.0, 1000.0, strict_min=True)
    k5_mps2: float = bounded(-1000.0, 1000.0)
    p_boundary: str
    r_boundaries: tuple[str, ...]
    hold_time_s: float = bounded(0.0, 10.0)
    min_active_speed_mps: float = bounded(0.0, 100.0)
    reference_decel_mps2: float = bounded(0.0, 100.0, strict_min=True)
    evaluation_period_s: float = bounded(0.0, 1.0)
    estimator_window_samples: int = bounded(3, MAX_WINDOW_SAMPLES)
    reference_slip: float = bounded(-1.0, 0.0)
    oracle_band: float = bounded(0.0, 0.5)
    # bike pipeline: plausibility gate
    plausibility_max_rim_accel_mps2: float = bounded(10.0, 1e5)
    plausibility_max_speed_mps: float = bounded(1.0, 200.0)
    plausibility_tolerance_mps: float = bounded(0.0, 10.0)
    plausibility_fault_after_s: float = bounded(0.0, 10.0, strict_min=True)
    plausibility_recovery_s: float = bounded(0.0, 10.0)
    # edge-timing estimator
    edge_window_s: float = bounded(0.0, 0.5, strict_min=True)
    ideal_window_s: float = bounded(0.0, 0.5, strict_min=True)
    edge_min_points: int = bounded(2, 32)
    edge_consistency_fraction: float = bounded(0.0, 1.0)
    edge_consistency_accel_mps2: float = bounded(0.0, 1e4)
    edge_overdue_factor: float = bounded(1.0, 100.0)
    rear_edge_window_s: float = bounded(0.0, 0.5, strict_min=True)
    # reference speed
    decel_filter_s: float = bounded(0.0, 1.0)
    grip_fraction: float = bounded(0.0, 1.0)
    sync_spin_up_mps2: float = bounded(0.0, 1000.0, strict_min=True)
    sync_end_mps2: float = bounded(-1000.0, 1000.0)
    sync_end_fraction: float = bounded(0.0, 1.0)
    sync_min_interval_s: float = bounded(0.0, 10.0)
    sync_settle_s: float = bounded(0.0, 10.0, strict_min=True)
    sync_decel_margin_mps2: float = bounded(0.0, 100.0)
    # friction estimate
    friction_initial: float = bounded(0.0, 2.0, strict_min=True)
    friction_min: float = bounded(0.0, 2.0, strict_min=True)
    friction_max: float = bounded(0.0, 2.0, strict_min=True)
    friction_runaway_margin: float = bounded(0.5, 2.0)
    friction_evaluation_delay_s: float = bounded(0.0, 1.0)
    friction_probe_delay_s: float = bounded(0.0, 10.0)
    friction_probe_rate_per_s: float = bounded(0.0, 100.0)
    # slip safety net and lift-off protection
    slip_safety_net: bool
    slip_safety_net_factor: float = bounded(0.0, 10.0)
    slip_safety_net_time_s: float = bounded(0.0, 1.0)
    slip_safety_net_recover_factor: float = bounded(0.0, 10.0)
    slip_safety_net_hold_factor: float = bounded(0.0, 10.0)
    slip_release_gate_factor: float = bounded(0.0, 10.0)
    slip_safety_net_min_release_s: float = bounded(0.0, 1.0)
    slip_hold_low_speed_mps: float = bounded(0.0, 100.0)
    slip_hold_low_speed_factor: float = bounded(0.0, 10.0)
    front_only_safety_net: bool
    front_only_safety_net_factor: float = bounded(0.0, 10.0)
    front_only_safety_net_max_release_s: float = bounded(0.0, 10.0)
    front_only_safety_net_hold_factor: float = bounded(0.0, 10.0)
    lift_off_protection: bool
    lift_off_hold_fraction: float = bounded(0.0, 2.0)
    lift_off_release_fraction: float = bounded(0.0, 2.0)
    lift_off_rear_drop_mps2: float = bounded(0.0, 100.0)
    lift_off_release_s: float = bounded(0.0, 1.0)
    k1_mps2: float | None = None
    k3_mps2: float | None = None
    release_delay_s: float | None = None
    wheel_radius_m: float | None = None
    rear_wheel_radius_m: float | None = None

    def __post_init__(self) -> None:
        check_fields(self, 'controller settings')
        for name in (
            'mode',
            'surface',
            'gain_table_file',
            'thesis_gain_table_file',
            'tyre_table_file',
            'p_boundary',
        ):
            if not isinstance(getattr(self, name), str):
                raise ConfigError(f'{name}: expected a string, got {getattr(self, name)!r}')
        for name in ('slip_safety_net', 'front_only_safety_net', 'lift_off_protection'):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f'{name}: expected true/false, got {getattr(self, name)!r}')
        if self.mode not in MODES:
            raise ConfigError(f'mode {self.mode!r} is not one of {list(MODES)}')
        if isinstance(self.r_boundaries, (list, tuple)):
            object.__setattr__(self, 'r_boundaries', tuple(self.r_boundaries))
        if not self.friction_min <= self.friction_initial <= self.friction_max:
            raise ConfigError(
                f'friction_initial {self.friction_initial} must lie within [friction_min '
                f'{self.friction_min}, friction_max {self.friction_max}]'
            )

    @property
    def surface_auto(self) -> bool:
        """The surface is not given: the bike schedules its gains (``surface: auto``)."""
        return self.surface == AUTO_SURFACE

    def _gain_table(self, mode: str) -> dict[str, SurfaceGains]:
        if mode == 'thesis':
            return load_gain_table(
                self.thesis_gain_table_file or config_path(PACKAGE, ROUND1_GAIN_TABLE)
            )
        return load_gain_table(self.gain_table_file or None)

    def controller_params(self, kind: str) -> ControllerParams:
        """Resolve gains, radii, geometry and tyres into :class:`ControllerParams`.

        Raises :class:`ConfigError` for an unknown surface or kind, ``surface: auto`` where a
        fixed surface is needed (thesis mode, the oracle), or an invalid value.
        """
        mode = self.mode
        auto = self.surface_auto
        if auto and (kind == 'oracle' or (kind == 'cbm' and mode == 'thesis')):
            what = 'the oracle' if kind == 'oracle' else 'mode thesis'
            raise ConfigError(f'{what} needs a surface (surface: dry, wet, snow or ice), not auto')
        tyres = load_tyre_table(self.tyre_table_file or None)
        gains = {name: getattr(self, name) for name in GAIN_NAMES}
        if None in gains.values():
            table = self._gain_table(mode)
        else:  # every gain given: the table is not read; a one-entry schedule of the surface
            if auto:
                name = min(tyres, key=lambda t: abs(tyres[t].D - self.friction_initial))
            else:
                name = self.surface
                tyre_for_surface(name, tyres)
            table = {name: SurfaceGains(**gains)}
        if None in gains.values():
            if auto:
                entries = schedule_entries(table, tyres)
                # the entry the schedule starts from: nearest to the initial friction estimate
                entry = gains_for_surface(nearest_entry(entries, self.friction_initial), table)
            else:
                entry = gains_for_surface(self.surface, table)
            gains = {
                name: getattr(entry, name) if value is None else value
                for name, value in gains.items()
            }
        bike_params = load_bike_params()
        vehicle = bike_params.vehicle
        radius_m = (
            self.wheel_radius_m if self.wheel_radius_m is not None else vehicle.wheel_radius_m
        )
        rear_radius_m = self.rear_wheel_radius_m
        if rear_radius_m is None:
            rear_radius_m = vehicle.rear_wheel_radius_m
        # the baselines' tyre (the oracle's peak slip): the surface's, with auto the initial one
        tyre_surface = self.surface
        if auto:
            tyre_surface = nearest_entry(schedule_entries(table, tyres), self.friction_initial)
        baseline = BaselineParams.for_tyre(
            tyre_for_surface(tyre_surface, tyres), self.reference_slip, self.oracle_band
        )
        cbm = CbmParams(
            **gains,
            k2_per_s=self.k2_per_s,
            k5_mps2=self.k5_mps2,
            hold_time_s=self.hold_time_s,
            min_active_speed_mps=self.min_active_speed_mps,
            reference_decel_mps2=self.reference_decel_mps2,
            evaluation_period_s=self.evaluation_period_s,
            wheel_radius_m=radius_m,
            p_boundary=self.p_boundary,
            r_boundaries=self.r_boundaries,
        )
        estimator = EstimatorParams(window_samples=self.estimator_window_samples)
        bike = None
        if mode == 'bike':
            bike = self._bike_pipeline(table, tyres, auto, bike_params, rear_radius_m)
        return ControllerParams(
            kind=kind, estimator=estimator, cbm=cbm, baseline=baseline, mode=mode, bike=bike
        )

    def _bike_pipeline(self, table, tyres, auto, bike_params, rear_radius_m) -> BikePipeline:
        vehicle = bike_params.vehicle
        pitch_limit = bike_params.pitch_limit_mps2
        gate = GateParams(
            max_rim_accel_mps2=self.plausibility_max_rim_accel_mps2,
            max_speed_mps=self.plausibility_max_speed_mps,
            tolerance_mps=self.plausibility_tolerance_mps,
            fault_after_s=self.plausibility_fault_after_s,
            recovery_s=self.plausibility_recovery_s,
        )
        edge = EdgeEstimatorParams(
            window_s=self.edge_window_s,
            ideal_window_s=self.ideal_window_s,
            min_points=self.edge_min_points,
            consistency_fraction=self.edge_consistency_fraction,
            consistency_accel_mps2=self.edge_consistency_accel_mps2,
            overdue_factor=self.edge_overdue_factor,
        )
        rear_edge = dataclasses.replace(edge, window_s=self.rear_edge_window_s)
        reference = ReferenceParams(
            fallback_decel_mps2=self.reference_decel_mps2,
            decel_filter_s=self.decel_filter_s,
            grip_fraction=self.grip_fraction,
            sync_spin_up_mps2=self.sync_spin_up_mps2,
            sync_end_mps2=self.sync_end_mps2,
            sync_end_fraction=self.sync_end_fraction,
            sync_min_interval_s=self.sync_min_interval_s,
            sync_settle_s=self.sync_settle_s,
            sync_decel_margin_mps2=self.sync_decel_margin_mps2,
        )
        friction = FrictionParams(
            gravity_mps2=vehicle.gravity_mps2,
            front_weight_fraction=vehicle.front_weight_fraction,
            cog_height_m=vehicle.cog_height_m,
            wheelbase_m=vehicle.wheelbase_m,
            initial_mu=self.friction_initial,
            mu_min=self.friction_min,
            mu_max=self.friction_max,
            runaway_margin=self.friction_runaway_margin,
            evaluation_delay_s=self.friction_evaluation_delay_s,
            probe_delay_s=self.friction_probe_delay_s,
            probe_rate_per_s=self.friction_probe_rate_per_s,
        )
        supervisor = SupervisorParams(
            net_enabled=self.slip_safety_net,
            net_slip_factor=self.slip_safety_net_factor,
            net_time_s=self.slip_safety_net_time_s,
            net_recover_factor=self.slip_safety_net_recover_factor,
            net_hold_factor=self.slip_safety_net_hold_factor,
            release_gate_factor=self.slip_release_gate_factor,
            net_min_release_s=self.slip_safety_net_min_release_s,
            front_net_enabled=self.front_only_safety_net,
            front_net_slip_factor=self.front_only_safety_net_factor,
            front_net_max_release_s=self.front_only_safety_net_max_release_s,
            front_net_hold_factor=self.front_only_safety_net_hold_factor,
            low_speed_mps=self.slip_hold_low_speed_mps,
            low_speed_hold_factor=self.slip_hold_low_speed_factor,
            lift_enabled=self.lift_off_protection,
            pitch_limit_mps2=min(pitch_limit, 100.0),
            hold_fraction=self.lift_off_hold_fraction,
            release_fraction=self.lift_off_release_fraction,
            rear_drop_mps2=self.lift_off_rear_drop_mps2,
            lift_release_s=self.lift_off_release_s,
        )
        schedule_auto = auto and all(getattr(self, name) is None for name in GAIN_NAMES)
        return BikePipeline(
            gate=gate,
            edge=edge,
            rear_edge=rear_edge,
            reference=reference,
            friction=friction,
            supervisor=supervisor,
            schedule=schedule_record(table, tyres, schedule_auto, '' if auto else self.surface),
            entries=tuple(schedule_entries(table, tyres)),
            schedule_auto=schedule_auto,
            fixed_surface='' if auto else self.surface,
            rear_radius_m=float(rear_radius_m),
        )


def controller_params_path() -> Path:
    """Path of the installed controller parameters file, ``config/cbm.params.yaml``."""
    return config_path(PACKAGE, CONTROLLER_PARAMS_FILE)


def load_ros_parameters(path: str | Path | None = None) -> dict[str, Any]:
    """The ``ros__parameters`` mapping of a controller parameters file, as written.

    Parameters
    ----------
    path : str or Path, optional
        A ROS 2 parameters file; default :func:`controller_params_path`. Its ``/**`` section
        (or, without one, its ``cbm`` section) is read.

    Raises
    ------
    ConfigError
        The file is missing, not YAML, or has no such section (the message names the file).
    """
    path = Path(path) if path is not None else controller_params_path()
    data = load_yaml(path)
    section = data.get('/**', data.get('cbm'))
    if not isinstance(section, dict) or not isinstance(section.get('ros__parameters'), dict):
        raise ConfigError(f'{path}: expected "/**: ros__parameters: {{...}}" (or "cbm:")')
    return dict(section['ros__parameters'])


def settings_from_parameters(
    parameters: Mapping[str, Any], source: str, **overrides: Any
) -> ControllerSettings:
    """:class:`ControllerSettings` from a ``ros__parameters`` mapping, every value checked.

    The node-only keys :data:`NODE_SETTINGS` are left out and ``overrides`` applied; a missing,
    unknown or invalid key is a :class:`ConfigError` naming ``source``, the key and the value.
    """
    values = {key: value for key, value in parameters.items() if key not in NODE_SETTINGS}
    values.update(overrides)
    return from_mapping(ControllerSettings, values, source)


def load_controller_settings(
    path: str | Path | None = None, **overrides: Any
) -> ControllerSettings:
    """Settings from a controller parameters file (default: installed ``cbm.params.yaml``).

    Reads the file's ``ros__parameters`` (:func:`load_ros_parameters`), leaves out the node-only
    keys :data:`NODE_SETTINGS`, applies ``overrides`` and checks every value, so the batch
    runner uses exactly the settings the graph's controller nodes get.
    """
    path = Path(path) if path is not None else controller_params_path()
    return settings_from_parameters(
        load_ros_parameters(path), f'{path}:ros__parameters', **overrides
    )


def initial_controller_state(n: int) -> np.ndarray:
    """(n,) controller states of CONTROLLER_STATE_DTYPE: nothing measured, PASSIVE, APPLY."""
    state = np.zeros(n, dtype=CONTROLLER_STATE_DTYPE)
    state['thesis_estimator'] = initial_estimator_state(n)
    state['thesis_cbm'] = initial_cbm_state(n)
    state['supervisor'] = initial_supervisor_state(n)
    state['phase'] = PHASE_PASSIVE
    state['command'] = COMMAND_APPLY
    return state


@njit
def _self_consistent(sample):
    """A tone-wheel sample's speed is the pitch over its own tooth period (or time since edge)."""
    teeth = sample.teeth_per_revolution
    if teeth <= 0.0 or sample.last_tooth_period_s <= 0.0:
        return True
    period_s = max(sample.last_tooth_period_s, sample.time_since_last_edge_s)
    expected = 2.0 * math.pi / teeth / period_s
    return abs(sample.speed_radps - expected) <= SELF_CONSISTENCY_FRACTION * expected + 0.01


@njit
def _fault_reset(row):
    reset_estimate(row.front)
    reset_supervisor(row.supervisor)
    reset_cbm_row(row.thesis_cbm)


@njit
def _bike_step(row, time_s, front, rear, params):
    """The bike pipeline (module docstring); returns (command, phase, cause)."""
    front_radius = params.front_radius_m
    rear_radius = params.rear_radius_m
    rear_ok = False
    if rear.present:
        rear_result = gate_sample(
            row.rear_gate,
            time_s,
            rear.speed_radps,
            rear.valid,
            _self_consistent(rear),
            rear_radius,
            params.gate,
        )
        if row.rear_gate.fault:
            reset_estimate(row.rear)
        elif rear_result == SAMPLE_ACCEPTED:
            update_estimate(row.rear, time_s, rear, rear_radius, params.rear_edge)
        rear_ok = row.rear.valid and not row.rear_gate.fault
    else:
        reset_gate(row.rear_gate)
        reset_estimate(row.rear)
    front_result = gate_sample(
        row.front_gate,
        time_s,
        front.speed_radps,
        front.valid,
        _self_consistent(front),
        front_radius,
        params.gate,
    )
    if row.front_gate.fault:
        _fault_reset(row)
        return COMMAND_APPLY, PHASE_FAULT, CAUSE_NONE
    if front_result != SAMPLE_ACCEPTED:
        return row.command, row.phase, row.cause  # a glitch changes nothing
    update_estimate(row.front, time_s, front, front_radius, params.edge)
    if not row.front.valid:
        return COMMAND_APPLY, PHASE_PASSIVE, CAUSE_NONE
    front_speed = row.front.omega_now_radps * front_radius
    front_accel = row.front.omega_dot_radps2 * front_radius
    rear_speed = row.rear.omega_now_radps * rear_radius
    rear_ok = rear_ok and rear_speed >= REAR_PLAUSIBLE_FRACTION * front_speed - 1.0
    row.rear_ok = rear_ok
    # a sound rear stream that no longer turns with the bike: locked by the rear brake, or lifted
    rear_departed = rear.present and not row.rear_gate.fault and not rear_ok
    reference_mps = update_reference(
        row.reference,
        time_s,
        front_speed,
        front_accel,
        rear_ok,
        rear_speed,
        row.rear.omega_dot_radps2 * rear_radius,
        row.command == COMMAND_RELEASE,
        params.reference,
    )
    working = row.working_cbm
    working[:] = params.cbm
    working[BP_MIN_ACTIVE_SPEED_MPS] = 0.0  # the passive check below uses the reference speed
    mu = row.friction.mu_hat if row.friction.started else params.friction.initial_mu
    peak_slip = scheduled_peak_slip(params.schedule, mu)
    if params.schedule.auto:
        k1, k3, delay = scheduled_gains(params.schedule, mu)
        working[BP_K1_MPS2] = k1
        working[BP_K3_MPS2] = k3
        working[BP_RELEASE_DELAY_S] = delay
    releases_before = row.thesis_cbm[B_RELEASE_COUNT]
    command = cbm_update_row(
        row.thesis_cbm,
        time_s,
        row.front.omega_now_radps,
        row.front.omega_dot_radps2,
        row.front.omega_ddot_radps3,
        working,
    )
    runaway = row.thesis_cbm[B_RELEASE_COUNT] > releases_before
    cause = CAUSE_P_BOUNDARY if command == COMMAND_RELEASE else CAUSE_NONE
    net_was_active = row.supervisor.net_active
    final, supervisor_cause = supervise(
        row.supervisor,
        time_s,
        command,
        rear_ok,
        row.reference.slip,
        peak_slip,
        row.reference.decel_mps2,
        row.rear.omega_dot_radps2 * rear_radius,
        params.supervisor,
        rear_departed,
        reference_mps,
        row.reference.sync_count,
        row.reference.spinning_up,
        row.reference.sync_decel_count > 0,
    )
    if supervisor_cause != CAUSE_NONE:
        cause = supervisor_cause
    runaway = runaway or (row.supervisor.net_active and not net_was_active)
    update_friction(
        row.friction,
        time_s,
        row.reference.decel_mps2,
        runaway,
        row.supervisor.slip_hold and final == COMMAND_HOLD,
        final == COMMAND_HOLD or not rear_ok,
        params.friction,
    )
    if reference_mps < params.cbm[BP_MIN_ACTIVE_SPEED_MPS]:
        reset_supervisor(row.supervisor)
        return COMMAND_APPLY, PHASE_PASSIVE, CAUSE_NONE
    if final == COMMAND_RELEASE:
        phase = PHASE_RELEASE
    elif final == COMMAND_HOLD:
        phase = PHASE_HOLD
    else:
        phase = PHASE_APPLY
        cause = CAUSE_NONE
    return final, phase, cause


@njit
def controller_step(i, ctrl_state, time_s, front, rear, true_slip, params):
    """One control step of episode ``i``; returns the valve command.

    Parameters
    ----------
    i : int
        Episode (row of ``ctrl_state``).
    ctrl_state : (N,) CONTROLLER_STATE_DTYPE
        From :func:`initial_controller_state`, updated in place.
    time_s : float
        Time stamp of the wheel-speed samples (strictly increasing per episode).
    front : record of WHEEL_SAMPLE_DTYPE
        Front wheel sample (:mod:`~ebike_abs_controller.wheel_sample`).
    rear : record of WHEEL_SAMPLE_DTYPE
        Rear wheel sample of the same instant (``present`` False: no rear sensor).
    true_slip : float
        Slip the baselines act on (the plant's relaxed slip, eq. 2.10; ignored by the others).
    params : record of CONTROLLER_PARAMS_DTYPE
        From :meth:`ControllerParams.as_array`.

    Returns
    -------
    int
        COMMAND_APPLY, COMMAND_HOLD or COMMAND_RELEASE.
    """
    row = ctrl_state[i]
    kind = params.kind
    cause = CAUSE_NONE
    if kind == KIND_BIKE:
        command, phase, cause = _bike_step(row, time_s, front, rear, params)
    else:
        estimate = row.thesis_estimator
        estimator_update_row(estimate, time_s, front.speed_radps, front.valid, params.estimator)
        if kind == KIND_CBM:
            command = cbm_update_row(
                row.thesis_cbm,
                time_s,
                estimate[E_OMEGA_HAT],
                estimate[E_OMEGA_DOT],
                estimate[E_OMEGA_DDOT],
                params.cbm,
            )
            phase = int(row.thesis_cbm[B_PHASE])
            if command == COMMAND_RELEASE:
                cause = CAUSE_P_BOUNDARY
        else:
            if kind == KIND_BANGBANG:
                command = bangbang_command(true_slip, params.baseline)
            elif kind == KIND_ORACLE:
                command = oracle_command(true_slip, params.baseline)
            else:
                command = COMMAND_APPLY
            if kind == KIND_NONE:
                phase = PHASE_PASSIVE
            elif command == COMMAND_RELEASE:
                phase = PHASE_RELEASE
            elif command == COMMAND_HOLD:
                phase = PHASE_HOLD
            else:
                phase = PHASE_APPLY
    if command == COMMAND_RELEASE and row.command != COMMAND_RELEASE:
        row.release_count += 1
        row.release_cause = cause
    row.phase = phase
    row.command = command
    row.cause = cause
    return command


class Controller:
    """One episode (N = 1) of :func:`controller_step`, for the nodes.

    Parameters
    ----------
    params : ControllerParams
        Settings; :meth:`set_params` replaces them at run time.
    """

    def __init__(self, params: ControllerParams) -> None:
        self._params = params
        self._vector = params.as_array().reshape(1)
        self._state = initial_controller_state(1)
        self._no_rear = empty_samples(1)

    @property
    def params(self) -> ControllerParams:
        """Settings in use."""
        return self._params

    def set_params(self, params: ControllerParams) -> None:
        """Use ``params`` from the next sample on; a change of kind or mode resets the state."""
        if params.kind_index != self._params.kind_index:
            self.reset()
        self._params = params
        self._vector = params.as_array().reshape(1)

    def reset(self) -> None:
        """Forget all samples and return to PASSIVE (the counts restart at 0)."""
        self._state = initial_controller_state(1)

    def step(
        self,
        time_s: float,
        front: np.ndarray,
        rear: np.ndarray | None = None,
        true_slip: float = math.nan,
    ) -> int:
        """Answer one wheel-speed sample with a valve command (see :func:`controller_step`).

        ``front`` and ``rear`` are (1,) arrays of WHEEL_SAMPLE_DTYPE
        (:func:`~ebike_abs_controller.wheel_sample.wheel_sample`); ``rear`` None: no rear sensor.
        """
        if rear is None:
            rear = self._no_rear
        return int(
            controller_step(
                0, self._state, float(time_s), front[0], rear[0], float(true_slip), self._vector[0]
            )
        )

    @property
    def state(self) -> np.ndarray:
        """The (1,) state record (read-only use)."""
        return self._state

    @property
    def bike_mode(self) -> bool:
        """The bike pipeline runs (kind cbm, mode bike)."""
        return self._params.kind_index == KIND_BIKE

    @property
    def phase(self) -> int:
        """Phase (``ebike_abs_msgs/AbsStatus`` PHASE_* constant)."""
        return int(self._state[0]['phase'])

    @property
    def command(self) -> int:
        """Last valve command."""
        return int(self._state[0]['command'])

    @property
    def release_count(self) -> int:
        """RELEASE phases entered since the last reset."""
        return int(self._state[0]['release_count'])

    @property
    def last_release_cause(self) -> int:
        """AbsStatus RELEASE_CAUSE_* of the last switch to RELEASE (NONE before the first)."""
        return int(self._state[0]['release_cause'])

    @property
    def omega_hat_radps(self) -> float:
        """Estimated front wheel speed."""
        if self.bike_mode:
            return float(self._state[0]['front']['omega_now_radps'])
        return float(self._state[0]['thesis_estimator'][E_OMEGA_HAT])

    @property
    def omega_dot_radps2(self) -> float:
        """Estimated front wheel angular acceleration."""
        if self.bike_mode:
            return float(self._state[0]['front']['omega_dot_radps2'])
        return float(self._state[0]['thesis_estimator'][E_OMEGA_DOT])

    @property
    def omega_ddot_radps3(self) -> float:
        """Estimated front wheel angular jerk."""
        if self.bike_mode:
            return float(self._state[0]['front']['omega_ddot_radps3'])
        return float(self._state[0]['thesis_estimator'][E_OMEGA_DDOT])

    @property
    def wheel_deceleration_mps2(self) -> float:
        """``-omega_dot R``: estimated circumferential deceleration (positive when braking)."""
        return -self.omega_dot_radps2 * self._params.cbm.wheel_radius_m

    @property
    def reference_speed_mps(self) -> float:
        """Bike-speed estimate: the bike pipeline's reference, or the thesis CBM's ``v_ref``.

        NaN for the other kinds, which have no reference.
        """
        if self.bike_mode:
            return float(self._state[0]['reference']['speed_mps'])
        if self._params.kind != 'cbm':
            return math.nan
        return float(self._state[0]['thesis_cbm'][B_REFERENCE_SPEED_MPS])

    @property
    def rear_reference(self) -> bool:
        """The reference speed came from the rear wheel at the last sample."""
        return self.bike_mode and bool(self._state[0]['rear_ok'])

    @property
    def slip_estimate(self) -> float:
        """Front-wheel slip estimate (bike mode; NaN otherwise)."""
        return float(self._state[0]['reference']['slip']) if self.bike_mode else math.nan

    @property
    def bike_deceleration_mps2(self) -> float:
        """Filtered bike deceleration estimate (bike mode; NaN otherwise)."""
        return float(self._state[0]['reference']['decel_mps2']) if self.bike_mode else math.nan

    @property
    def friction_estimate(self) -> float:
        """Peak friction estimate (bike mode; NaN otherwise or before the first sample)."""
        friction = self._state[0]['friction']
        return float(friction['mu_hat']) if self.bike_mode and friction['started'] else math.nan

    @property
    def surface(self) -> str:
        """Gain-table entry in use: the schedule's nearest, else '' (a fixed surface)."""
        return self._params.surface_name(self.friction_estimate)

    @property
    def lift_off_protection_active(self) -> bool:
        """The lift-off protection limits the front pressure now."""
        return self.bike_mode and bool(self._state[0]['supervisor']['lift_active'])

    @property
    def implausible_sample_count(self) -> int:
        """Samples (both wheels) rejected by the plausibility gate since the last reset."""
        row = self._state[0]
        return int(row['front_gate']['rejected_count'] + row['rear_gate']['rejected_count'])

    @property
    def implausible_fault(self) -> bool:
        """The front stream stays implausible: the controller commands APPLY."""
        return self.bike_mode and bool(self._state[0]['front_gate']['fault'])

    @property
    def estimate_lag_s(self) -> float:
        """How far the estimates lag the newest sample (the estimator's group delay)."""
        row = self._state[0]
        if self.bike_mode:
            return float(row['front']['latest_time_s'] - row['front']['estimate_time_s'])
        estimate = row['thesis_estimator']
        return float(estimate[E_LATEST_TIME_S] - estimate[E_ESTIMATE_TIME_S])
