"""Braking scenarios: what one episode simulates (``config/simulation.yaml``).

A scenario fixes the surface, the road, the rider's lever input and when the episode ends. The
lever pressure is a ramp from 0 to ``lever_pressure_bar`` over ``lever_rise_time_s`` (a step when
0, as in the thesis) applied at t = 0. ``rear_sensor`` says whether the bike has a rear
wheel-speed sensor (False: the controller gets no rear stream). ``mu_jumps`` changes the surface
along the road: ``((x_m, surface), ...)``, the surface from each x on
(:mod:`ebike_abs_plant.road_surface`; x increasing, > 0). ``model`` is the plant model:
``two_wheel`` (rear wheel and pitch, issue 11; the default of ``config/simulation.yaml``) or
``single_wheel`` (the thesis's front wheel, reproducing it and round 1 exactly).
``rear_lever_pressure_bar`` is the rider's rear lever (two-wheel model only): the same ramp over
``rear_lever_rise_time_s``, acting on the rear caliper directly (no ABS valves on the rear);
0, the default, is no rear brake.

For the robust tuner's scenario distribution (batch runner only; the plant node always runs
the defaults): ``mass_scale`` scales the bike + rider mass (total and sprung mass and the pitch
inertia; the unsprung wheel stays), ``sensor_seed`` (-1: ``seed``) seeds the wheel-speed
sensors' edge noise apart from the road, and ``front_wheel_phase_rad`` / ``rear_wheel_phase_rad``
set where the tone wheels start relative to their sensors (the wheels' initial angles).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

from ebike_abs_controller.config import (
    ConfigError,
    bounded,
    check_ranges,
    config_path,
    from_mapping,
    load_yaml,
)
from ebike_abs_controller.jit import njit
from ebike_abs_controller.tyre import SURFACES
from ebike_abs_plant.road import FLAT, ROAD_CLASSES
from ebike_abs_plant.road_surface import MuJumps, check_mu_jumps

PACKAGE = 'ebike_abs_plant'
KMH_PER_MPS = 3.6
MODELS = ('two_wheel', 'single_wheel')


def _range(minimum: float | None, maximum: float | None) -> dict[str, object]:
    """Range metadata of :func:`~ebike_abs_controller.config.bounded`, for a field with default."""
    return {'minimum': minimum, 'maximum': maximum, 'strict_min': False}


@dataclass(frozen=True)
class Scenario:
    """One braking episode's conditions."""

    surface: str
    road_class: str
    seed: int = bounded(0)
    initial_speed_kmh: float = bounded(0.0, 120.0, strict_min=True)
    lever_pressure_bar: float = bounded(0.0, 300.0)
    lever_rise_time_s: float = bounded(0.0, 10.0)
    stop_speed_kmh: float = bounded(0.0, 120.0)
    max_duration_s: float = bounded(0.0, 600.0, strict_min=True)
    rear_sensor: bool = True
    mu_jumps: MuJumps = ()
    model: str = 'two_wheel'
    mass_scale: float = field(default=1.0, metadata=_range(0.5, 2.0))
    sensor_seed: int = field(default=-1, metadata=_range(-1, None))
    front_wheel_phase_rad: float = field(default=0.0, metadata=_range(0.0, 2.0 * math.pi))
    rear_wheel_phase_rad: float = field(default=0.0, metadata=_range(0.0, 2.0 * math.pi))
    rear_lever_pressure_bar: float = field(default=0.0, metadata=_range(0.0, 300.0))
    rear_lever_rise_time_s: float = field(default=0.0, metadata=_range(0.0, 10.0))

    def __post_init__(self) -> None:
        check_ranges(self)
        if self.model not in MODELS:
            raise ConfigError(f'unknown plant model {self.model!r}; known: {list(MODELS)}')
        if self.rear_lever_pressure_bar > 0.0 and self.model != 'two_wheel':
            raise ConfigError(
                f'rear_lever_pressure_bar {self.rear_lever_pressure_bar}: the rear brake needs '
                f"model two_wheel ({self.model!r} is the thesis's front wheel alone)"
            )
        # a frozen dataclass: normalise YAML lists / "x:surface" strings once, here
        object.__setattr__(self, 'mu_jumps', check_mu_jumps(self.mu_jumps))
        if self.surface not in SURFACES:
            raise ConfigError(f'unknown surface {self.surface!r}; known: {list(SURFACES)}')
        if self.road_class not in (FLAT, *ROAD_CLASSES):
            raise ConfigError(
                f'unknown road class {self.road_class!r}; known: {[FLAT, *ROAD_CLASSES]}'
            )
        if self.stop_speed_kmh >= self.initial_speed_kmh:
            raise ConfigError(
                f'stop_speed_kmh {self.stop_speed_kmh} must be below initial_speed_kmh '
                f'{self.initial_speed_kmh}'
            )

    @property
    def noise_seed(self) -> int:
        """Seed of the wheel-speed sensors' noise: ``sensor_seed``, or ``seed`` when -1."""
        return self.seed if self.sensor_seed < 0 else self.sensor_seed

    @property
    def initial_speed_mps(self) -> float:
        """Initial speed in m/s."""
        return self.initial_speed_kmh / KMH_PER_MPS

    @property
    def two_wheel(self) -> bool:
        """The two-wheel pitch model is selected."""
        return self.model == 'two_wheel'

    @property
    def surfaces(self) -> tuple[str, ...]:
        """Every surface of the episode: the initial one, then those of the μ-jumps."""
        return (self.surface, *(surface for _, surface in self.mu_jumps))

    @property
    def stop_speed_mps(self) -> float:
        """Stop speed in m/s."""
        return self.stop_speed_kmh / KMH_PER_MPS

    def with_changes(self, **changes) -> Scenario:
        """A copy with some fields changed (validated again)."""
        return replace(self, **changes)


@dataclass(frozen=True)
class SimulationSettings:
    """Integration settings and scenario defaults of ``config/simulation.yaml``."""

    control_period_s: float
    default_scenario: Scenario
    substeps_per_period: dict[str, int]

    def substeps_for(self, scenario: Scenario) -> int:
        """Integration steps per period of ``scenario``: the most any of its surfaces needs."""
        return max(self.substeps(surface) for surface in scenario.surfaces)

    def substeps(self, surface: str) -> int:
        """Plant integration steps per control period on ``surface``."""
        try:
            return self.substeps_per_period[surface]
        except KeyError:
            raise ConfigError(
                f'no substeps_per_period for surface {surface!r} in simulation config'
            ) from None


def load_simulation_settings(path: str | Path | None = None) -> SimulationSettings:
    """Load :class:`SimulationSettings` (default: the installed ``config/simulation.yaml``)."""
    path = Path(path) if path is not None else config_path(PACKAGE, 'simulation.yaml')
    data = load_yaml(path)
    substeps = data.pop('substeps_per_period', None)
    period = data.pop('control_period_s', None)
    if period is None:
        raise ConfigError(f'{path}: missing key control_period_s')
    if not isinstance(substeps, dict) or set(substeps) != set(SURFACES):
        raise ConfigError(f'{path}: substeps_per_period must give surfaces {list(SURFACES)}')
    for surface, count in substeps.items():
        if isinstance(count, bool) or not isinstance(count, int) or not 1 <= count <= 1000:
            raise ConfigError(
                f'{path}: substeps_per_period.{surface} = {count!r} must be a whole number 1-1000'
            )
    if (
        isinstance(period, bool)
        or not isinstance(period, (int, float))
        or not 1e-5 <= period <= 0.1
    ):
        raise ConfigError(f'{path}: control_period_s = {period!r} must be 1e-5 to 0.1 s')
    scenario = from_mapping(Scenario, data, str(path))
    return SimulationSettings(float(period), scenario, dict(substeps))


@njit
def lever_pressure_at(time_s: float, target_bar: float, rise_time_s: float) -> float:
    """Lever pressure [bar] at ``time_s``: a ramp to ``target_bar`` over ``rise_time_s``."""
    if time_s < 0.0:
        return 0.0
    if rise_time_s <= 0.0 or time_s >= rise_time_s:
        return target_bar
    return target_bar * time_s / rise_time_s
