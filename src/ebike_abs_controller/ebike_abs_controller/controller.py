"""One controller step for every controller kind: the kernel the batch runner and the nodes call.

:func:`controller_step` takes one wheel-speed sample of episode ``i``, updates the acceleration
estimate (:mod:`~ebike_abs_controller.acceleration_estimator`) and returns the valve command of the
selected controller: ``none`` (ABS off: APPLY), ``cbm`` (:mod:`~ebike_abs_controller.cbm`, thesis
section 3.1.1), ``bangbang`` (eq. 2.17) or ``oracle`` (:mod:`~ebike_abs_controller.baselines`; both
read the true slip). The batch runner calls it from inside its jitted loop over N episodes, a node
through :class:`Controller` (N = 1): the same compiled code.

Parameter vector (shape (CONTROLLER_PARAM_COUNT,), :meth:`ControllerParams.as_array`)::

    [CP_KIND]                          kind index into KINDS (0 none, 1 cbm, 2 bangbang, 3 oracle)
    [CP_ESTIMATOR : CP_CBM]            EstimatorParams.as_array()  (indices EP_*)
    [CP_CBM : CP_BASELINE]             CbmParams.as_array()        (indices BP_*)
    [CP_BASELINE : CONTROLLER_PARAM_COUNT]  BaselineParams.as_array()  (indices LP_*)

State (shape (N, CONTROLLER_STATE_COUNT), :func:`initial_controller_state`)::

    [:, K_ESTIMATOR : K_CBM]           estimator state (columns E_*)
    [:, K_CBM : K_PHASE]               CBM state (columns B_*)
    [:, K_PHASE]                       phase (AbsStatus PHASE_*; PASSIVE for kind none)
    [:, K_COMMAND]                     last command
    [:, K_RELEASE_COUNT]               commands that switched to RELEASE (= RELEASE phases entered)

The settings of a controller (the ``cbm`` node's ROS parameters) are a flat
:class:`ControllerSettings`; :meth:`ControllerSettings.controller_params` resolves the surface's
gains (``config/cbm_gains.yaml``), the wheel radius (``config/bike.yaml``) and the tyre's peak slip
(``config/tyres.yaml``) into :class:`ControllerParams`. Their values have one home,
``config/cbm.params.yaml``: :func:`load_controller_settings` reads it for the batch runner and the
nodes declare their parameters with its values, so :class:`ControllerSettings` holds ranges and
types only (no default values besides "unset").
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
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
    estimator_update,
    initial_estimator_state,
)
from ebike_abs_controller.baselines import (
    BASELINE_PARAM_COUNT,
    BaselineParams,
    bangbang_command,
    oracle_command,
)
from ebike_abs_controller.bike_parameters import load_bike_params
from ebike_abs_controller.cbm import (
    B_PHASE,
    B_REFERENCE_SPEED_MPS,
    CBM_PARAM_COUNT,
    CBM_STATE_COUNT,
    CbmParams,
    cbm_update,
    initial_cbm_state,
)
from ebike_abs_controller.commands import (
    COMMAND_APPLY,
    COMMAND_HOLD,
    COMMAND_RELEASE,
    PHASE_APPLY,
    PHASE_HOLD,
    PHASE_PASSIVE,
    PHASE_RELEASE,
)
from ebike_abs_controller.config import ConfigError, bounded, config_path, from_mapping, load_yaml
from ebike_abs_controller.deadline_monitor import DeadlineSettings
from ebike_abs_controller.gain_table import (
    PACKAGE,
    check_fields,
    gains_for_surface,
    load_gain_table,
)
from ebike_abs_controller.hot_path import HotPathSettings
from ebike_abs_controller.jit import njit
from ebike_abs_controller.tyre import load_tyre_table, tyre_for_surface
from ebike_abs_controller.wheel_sample import empty_samples

KINDS = ('none', 'cbm', 'bangbang', 'oracle')
KIND_NONE = 0
KIND_CBM = 1
KIND_BANGBANG = 2
KIND_ORACLE = 3

# parameter vector layout
CP_KIND = 0
CP_ESTIMATOR = 1
CP_CBM = CP_ESTIMATOR + ESTIMATOR_PARAM_COUNT
CP_BASELINE = CP_CBM + CBM_PARAM_COUNT
CONTROLLER_PARAM_COUNT = CP_BASELINE + BASELINE_PARAM_COUNT

# state layout
K_ESTIMATOR = 0
K_CBM = ESTIMATOR_STATE_COUNT
K_PHASE = K_CBM + CBM_STATE_COUNT
K_COMMAND = K_PHASE + 1
K_RELEASE_COUNT = K_PHASE + 2
CONTROLLER_STATE_COUNT = K_PHASE + 3

# the gains of the gain table (thesis table 3.4), overridable one by one
GAIN_NAMES = ('k1_mps2', 'k3_mps2', 'release_delay_s')
# the controller nodes' ROS parameters file: every default of ControllerSettings and the nodes
CONTROLLER_PARAMS_FILE = 'cbm.params.yaml'
# keys of config/cbm.params.yaml that configure the node around the controller, not the controller
NODE_SETTINGS = (
    'sensor_timeout_s',
    'fault_recovery_samples',
    'status_rate_hz',
    'use_sim_time',
    *(field.name for field in dataclasses.fields(DeadlineSettings)),
    *(field.name for field in dataclasses.fields(HotPathSettings)),
)


@dataclass(frozen=True)
class ControllerParams:
    """Resolved settings of one controller; :meth:`as_array` gives the kernel's vector."""

    kind: str
    estimator: EstimatorParams
    cbm: CbmParams
    baseline: BaselineParams

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ConfigError(f'controller kind {self.kind!r} is not one of {list(KINDS)}')

    def as_array(self) -> np.ndarray:
        """Parameter vector of shape (CONTROLLER_PARAM_COUNT,) for :func:`controller_step`."""
        values = np.zeros(CONTROLLER_PARAM_COUNT)
        values[CP_KIND] = KINDS.index(self.kind)
        values[CP_ESTIMATOR:CP_CBM] = self.estimator.as_array()
        values[CP_CBM:CP_BASELINE] = self.cbm.as_array()
        values[CP_BASELINE:] = self.baseline.as_array()
        return values


@dataclass(frozen=True, kw_only=True)
class ControllerSettings:
    """Flat controller settings: the controller nodes' parameters (thesis table 3.1 boundaries).

    Every field without a default must be given; the values are those of
    ``config/cbm.params.yaml`` (:func:`load_controller_settings`), where each one is explained.
    Gains left ``None`` come from the ``surface`` entry of the gain table (table 3.4);
    ``wheel_radius_m`` left ``None`` comes from ``config/bike.yaml``. Empty file names mean the
    installed files. Ranges are those of :class:`CbmParams`, :class:`EstimatorParams`,
    :class:`BaselineParams`.
    """

    surface: str
    gain_table_file: str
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
    k1_mps2: float | None = None
    k3_mps2: float | None = None
    release_delay_s: float | None = None
    wheel_radius_m: float | None = None

    def __post_init__(self) -> None:
        check_fields(self, 'controller settings')
        for name in ('surface', 'gain_table_file', 'tyre_table_file', 'p_boundary'):
            if not isinstance(getattr(self, name), str):
                raise ConfigError(f'{name}: expected a string, got {getattr(self, name)!r}')
        if isinstance(self.r_boundaries, (list, tuple)):
            object.__setattr__(self, 'r_boundaries', tuple(self.r_boundaries))

    def controller_params(self, kind: str) -> ControllerParams:
        """Resolve gains, wheel radius and peak slip into :class:`ControllerParams`.

        Raises :class:`ConfigError` for an unknown surface or kind, or an invalid value.
        """
        gains = {name: getattr(self, name) for name in GAIN_NAMES}
        if None in gains.values():
            entry = gains_for_surface(self.surface, load_gain_table(self.gain_table_file or None))
            gains = {
                name: getattr(entry, name) if value is None else value
                for name, value in gains.items()
            }
        radius_m = self.wheel_radius_m
        if radius_m is None:
            radius_m = load_bike_params().vehicle.wheel_radius_m
        tyres = load_tyre_table(self.tyre_table_file or None)
        baseline = BaselineParams.for_tyre(
            tyre_for_surface(self.surface, tyres), self.reference_slip, self.oracle_band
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
        return ControllerParams(kind=kind, estimator=estimator, cbm=cbm, baseline=baseline)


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
    """Controller state of shape (n, CONTROLLER_STATE_COUNT): nothing measured, APPLY."""
    state = np.zeros((n, CONTROLLER_STATE_COUNT))
    state[:, K_ESTIMATOR:K_CBM] = initial_estimator_state(n)
    state[:, K_CBM:K_PHASE] = initial_cbm_state(n)
    state[:, K_PHASE] = PHASE_PASSIVE
    state[:, K_COMMAND] = COMMAND_APPLY
    return state


@njit
def controller_step(i, ctrl_state, time_s, front, rear, true_slip, params):
    """One control step of episode ``i``; returns the valve command.

    Parameters
    ----------
    i : int
        Episode (row of ``ctrl_state``).
    ctrl_state : (N, CONTROLLER_STATE_COUNT) float64
        From :func:`initial_controller_state`, updated in place.
    time_s : float
        Time stamp of the wheel-speed samples (strictly increasing per episode).
    front : record of WHEEL_SAMPLE_DTYPE
        Front wheel sample (:mod:`~ebike_abs_controller.wheel_sample`); invalid samples do not
        enter the estimate.
    rear : record of WHEEL_SAMPLE_DTYPE
        Rear wheel sample of the same instant (``present`` False: no rear sensor).
    true_slip : float
        Slip the baselines act on (the plant's relaxed slip, eq. 2.10; ignored by none and cbm).
    params : (CONTROLLER_PARAM_COUNT,) float64
        From :meth:`ControllerParams.as_array`.

    Returns
    -------
    int
        COMMAND_APPLY, COMMAND_HOLD or COMMAND_RELEASE.
    """
    estimator_state = ctrl_state[:, K_ESTIMATOR:K_CBM]
    estimator_update(
        i,
        estimator_state,
        time_s,
        front.speed_radps,
        front.valid,
        params[CP_ESTIMATOR:CP_CBM],
    )
    kind = int(params[CP_KIND])
    if kind == KIND_CBM:
        cbm_state = ctrl_state[:, K_CBM:K_PHASE]
        command = cbm_update(
            i,
            cbm_state,
            time_s,
            estimator_state[i, E_OMEGA_HAT],
            estimator_state[i, E_OMEGA_DOT],
            estimator_state[i, E_OMEGA_DDOT],
            params[CP_CBM:CP_BASELINE],
        )
        phase = cbm_state[i, B_PHASE]
    else:
        if kind == KIND_BANGBANG:
            command = bangbang_command(true_slip, params[CP_BASELINE:])
        elif kind == KIND_ORACLE:
            command = oracle_command(true_slip, params[CP_BASELINE:])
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
    if command == COMMAND_RELEASE and ctrl_state[i, K_COMMAND] != COMMAND_RELEASE:
        ctrl_state[i, K_RELEASE_COUNT] += 1.0
    ctrl_state[i, K_PHASE] = phase
    ctrl_state[i, K_COMMAND] = command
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
        self._vector = params.as_array()
        self._state = initial_controller_state(1)
        self._no_rear = empty_samples(1)

    @property
    def params(self) -> ControllerParams:
        """Settings in use."""
        return self._params

    def set_params(self, params: ControllerParams) -> None:
        """Use ``params`` from the next sample on; a change of kind also resets the state."""
        if params.kind != self._params.kind:
            self.reset()
        self._params = params
        self._vector = params.as_array()

    def reset(self) -> None:
        """Forget all samples and return to PASSIVE (the release count restarts at 0)."""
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
                0, self._state, float(time_s), front[0], rear[0], float(true_slip), self._vector
            )
        )

    @property
    def phase(self) -> int:
        """Phase (``ebike_abs_msgs/AbsStatus`` PHASE_* constant)."""
        return int(self._state[0, K_PHASE])

    @property
    def command(self) -> int:
        """Last valve command."""
        return int(self._state[0, K_COMMAND])

    @property
    def release_count(self) -> int:
        """RELEASE phases entered since the last reset."""
        return int(self._state[0, K_RELEASE_COUNT])

    @property
    def omega_hat_radps(self) -> float:
        """Estimated wheel speed."""
        return float(self._state[0, K_ESTIMATOR + E_OMEGA_HAT])

    @property
    def omega_dot_radps2(self) -> float:
        """Estimated wheel angular acceleration."""
        return float(self._state[0, K_ESTIMATOR + E_OMEGA_DOT])

    @property
    def omega_ddot_radps3(self) -> float:
        """Estimated wheel angular jerk."""
        return float(self._state[0, K_ESTIMATOR + E_OMEGA_DDOT])

    @property
    def wheel_deceleration_mps2(self) -> float:
        """``-omega_dot R``: estimated circumferential deceleration (positive when braking)."""
        return -self.omega_dot_radps2 * self._params.cbm.wheel_radius_m

    @property
    def reference_speed_mps(self) -> float:
        """CBM reference speed ``v_ref``, the bike-speed estimate of the passive check.

        See :mod:`ebike_abs_controller.cbm`; NaN for the other kinds, which have no passive check.
        """
        if self._params.kind != KINDS[KIND_CBM]:
            return math.nan
        return float(self._state[0, K_CBM + B_REFERENCE_SPEED_MPS])

    @property
    def estimate_lag_s(self) -> float:
        """How far the estimates lag the newest sample (the estimator's group delay)."""
        row = self._state[0]
        return float(row[K_ESTIMATOR + E_LATEST_TIME_S] - row[K_ESTIMATOR + E_ESTIMATE_TIME_S])
