"""Typed model parameters of the e-bike (thesis table 2.3) loaded from ``config/bike.yaml``.

The numerical kernels take parameters as one float64 vector; :meth:`BikeParams.as_array` builds it
and the ``P_*`` constants index it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ebike_abs_controller.config import (
    ConfigError,
    bounded,
    config_path,
    from_mapping,
    load_yaml,
)

PACKAGE = 'ebike_abs_controller'


@dataclass(frozen=True)
class VehicleParams:
    """Mass, geometry and wheel of the bike with its rider (table 2.3)."""

    total_mass_kg: float = bounded(0.0, strict_min=True)
    gravity_mps2: float = bounded(0.0, strict_min=True)
    front_weight_fraction: float = bounded(0.0, 1.0, strict_min=True)
    sprung_mass_kg: float = bounded(0.0, strict_min=True)
    unsprung_mass_kg: float = bounded(0.0, strict_min=True)
    cog_height_m: float = bounded(0.0)
    wheelbase_m: float = bounded(0.0, strict_min=True)
    wheel_radius_m: float = bounded(0.0, strict_min=True)
    rear_wheel_radius_m: float = bounded(0.0, strict_min=True)
    wheel_inertia_kgm2: float = bounded(0.0, strict_min=True)
    rolling_torque_nm: float = bounded(0.0)
    axle_damping_nms: float = bounded(0.0)
    torque_smoothing_radps: float = bounded(0.0, strict_min=True)
    pitch_inertia_kgm2: float = bounded(0.0, strict_min=True)
    rear_wheel_inertia_kgm2: float = bounded(0.0, strict_min=True)
    rear_bearing_torque_nm: float = bounded(0.0)

    def __post_init__(self) -> None:
        # the front quarter car's masses (eqs. 2.5-2.6) are parts of the bike's total mass
        front_masses_kg = self.sprung_mass_kg + self.unsprung_mass_kg
        if isinstance(front_masses_kg, (int, float)) and front_masses_kg > self.total_mass_kg:
            raise ConfigError(
                f'sprung_mass_kg {self.sprung_mass_kg!r} + unsprung_mass_kg '
                f'{self.unsprung_mass_kg!r} exceed total_mass_kg {self.total_mass_kg!r}: the '
                'front quarter-car masses are part of the total'
            )


@dataclass(frozen=True)
class SuspensionParams:
    """Quarter-car suspension, tyre vertical stiffness and tyre relaxation (eq. 2.5-2.6, 2.11)."""

    spring_stiffness_npm: float = bounded(0.0, strict_min=True)
    damping_nspm: float = bounded(0.0)
    tyre_stiffness_npm: float = bounded(0.0, strict_min=True)
    relaxation_length_m: float = bounded(0.0, strict_min=True)


def caliper_torque_per_bar(
    piston_radius_m: float, disc_effective_radius_m: float, pad_friction: float, pad_count: int
) -> float:
    """Brake torque per bar of caliper pressure [N m/bar], eq. 2.16: 1e5 mu pi B_a^2 R_m N / 4."""
    return (
        1e5
        * pad_friction
        * math.pi
        * piston_radius_m**2
        * disc_effective_radius_m
        * pad_count
        / 4.0
    )


@dataclass(frozen=True)
class CaliperParams:
    """A hydraulic caliper and its pads (eq. 2.16)."""

    piston_radius_m: float = bounded(0.0, strict_min=True)
    disc_effective_radius_m: float = bounded(0.0, strict_min=True)
    pad_friction: float = bounded(0.0, strict_min=True)
    pad_count: int = bounded(1)

    @property
    def torque_per_bar_nm(self) -> float:
        """Brake torque per bar of caliper pressure (eq. 2.16, :func:`caliper_torque_per_bar`)."""
        return caliper_torque_per_bar(
            self.piston_radius_m, self.disc_effective_radius_m, self.pad_friction, self.pad_count
        )


@dataclass(frozen=True)
class BrakeParams(CaliperParams):
    """Hydraulic caliper and pads of the front brake, behind the ABS valves (eq. 2.16)."""

    pressure_rate_barps: float = bounded(0.0, strict_min=True)


@dataclass(frozen=True)
class RearBrakeParams(CaliperParams):
    """The rear caliper (two-wheel model): no ABS valves, its pressure is the rear lever's.

    Eq. 2.16 with the rear disc; the rear lever pressure of the scenario
    (``rear_lever_pressure_bar``) reaches the caliper directly, as on e-bikes whose ABS
    modulates the front brake only.
    """


def pitch_limit_deceleration(
    gravity_mps2: float, front_weight_fraction: float, wheelbase_m: float, cog_height_m: float
) -> float:
    """Deceleration [m/s^2, > 0] at which the rear normal load reaches zero: g (1 - lambda) L / h.

    Moment balance about the front contact with the quasi-static load transfer of eq. 2.8: the
    rear load ``m g (1 - lambda) - m a h / L`` is zero at ``a = g (1 - lambda) L / h`` (the centre
    of mass lies ``(1 - lambda) L`` behind the front contact). Table 2.3: 7.35 m/s^2. Beyond it
    the bike pitches forward about the front contact. Infinite for a zero centre-of-mass height.
    """
    if cog_height_m <= 0.0:
        return math.inf
    return gravity_mps2 * (1.0 - front_weight_fraction) * wheelbase_m / cog_height_m


def pitch_over_angle(
    front_weight_fraction: float, wheelbase_m: float, cog_height_m: float
) -> float:
    """Pitch angle [rad] of no return: the centre of mass passes over the front contact.

    The centre of mass lies ``d = (1 - lambda) L`` behind and ``h`` above the front contact;
    pitched forward by theta about that contact its horizontal distance behind it is
    ``d cos(theta) - h sin(theta)``, zero at ``atan(d / h)`` (table 2.3: 36.9 deg). Beyond it
    gravity pitches the bike further over even without braking.
    """
    return math.atan2((1.0 - front_weight_fraction) * wheelbase_m, cog_height_m)


# indices into BikeParams.as_array()
P_MASS = 0
P_GRAVITY = 1
P_STATIC_LOAD = 2
P_SPRUNG_MASS = 3
P_UNSPRUNG_MASS = 4
P_COG_HEIGHT = 5
P_WHEELBASE = 6
P_RADIUS = 7
P_INERTIA = 8
P_ROLLING_TORQUE = 9
P_AXLE_DAMPING = 10
P_SMOOTHING = 11
P_SPRING = 12
P_DAMPING = 13
P_TYRE_STIFFNESS = 14
P_RELAXATION = 15
P_PRESSURE_RATE = 16
P_TORQUE_PER_BAR = 17
P_REAR_RADIUS = 18
P_PITCH_INERTIA = 19
P_REAR_INERTIA = 20
P_REAR_BEARING_TORQUE = 21
P_TWO_WHEEL = 22  # 1.0: the two-wheel pitch model (issue 11), 0.0: the thesis's single wheel
P_REAR_TORQUE_PER_BAR = 23  # rear brake torque per bar of rear lever pressure (two-wheel model)
BIKE_PARAM_COUNT = 24


@dataclass(frozen=True)
class BikeParams:
    """All plant parameters of table 2.3."""

    vehicle: VehicleParams
    suspension: SuspensionParams
    brake: BrakeParams
    rear_brake: RearBrakeParams

    @property
    def static_front_load_n(self) -> float:
        """Static front normal load F_z0 = m g lambda (eq. 2.7)."""
        v = self.vehicle
        return v.total_mass_kg * v.gravity_mps2 * v.front_weight_fraction

    @property
    def static_rear_load_n(self) -> float:
        """Static rear normal load m g (1 - lambda)."""
        v = self.vehicle
        return v.total_mass_kg * v.gravity_mps2 * (1.0 - v.front_weight_fraction)

    @property
    def pitch_limit_mps2(self) -> float:
        """Deceleration at which the rear wheel unloads: :func:`pitch_limit_deceleration`."""
        v = self.vehicle
        return pitch_limit_deceleration(
            v.gravity_mps2, v.front_weight_fraction, v.wheelbase_m, v.cog_height_m
        )

    @property
    def pitch_over_angle_rad(self) -> float:
        """Pitch angle at which the centre of mass passes over the front contact: atan(d / h)."""
        v = self.vehicle
        return pitch_over_angle(v.front_weight_fraction, v.wheelbase_m, v.cog_height_m)

    def as_array(self, two_wheel: bool = False) -> np.ndarray:
        """Parameters as the float64 vector of shape (BIKE_PARAM_COUNT,) the kernels read.

        ``two_wheel`` selects the plant's two-wheel pitch model (default: the thesis's single
        front wheel).
        """
        v, s, b = self.vehicle, self.suspension, self.brake
        values = np.zeros(BIKE_PARAM_COUNT)
        values[P_MASS] = v.total_mass_kg
        values[P_GRAVITY] = v.gravity_mps2
        values[P_STATIC_LOAD] = self.static_front_load_n
        values[P_SPRUNG_MASS] = v.sprung_mass_kg
        values[P_UNSPRUNG_MASS] = v.unsprung_mass_kg
        values[P_COG_HEIGHT] = v.cog_height_m
        values[P_WHEELBASE] = v.wheelbase_m
        values[P_RADIUS] = v.wheel_radius_m
        values[P_INERTIA] = v.wheel_inertia_kgm2
        values[P_ROLLING_TORQUE] = v.rolling_torque_nm
        values[P_AXLE_DAMPING] = v.axle_damping_nms
        values[P_SMOOTHING] = v.torque_smoothing_radps
        values[P_SPRING] = s.spring_stiffness_npm
        values[P_DAMPING] = s.damping_nspm
        values[P_TYRE_STIFFNESS] = s.tyre_stiffness_npm
        values[P_RELAXATION] = s.relaxation_length_m
        values[P_PRESSURE_RATE] = b.pressure_rate_barps
        values[P_TORQUE_PER_BAR] = b.torque_per_bar_nm
        values[P_REAR_RADIUS] = v.rear_wheel_radius_m
        values[P_PITCH_INERTIA] = v.pitch_inertia_kgm2
        values[P_REAR_INERTIA] = v.rear_wheel_inertia_kgm2
        values[P_REAR_BEARING_TORQUE] = v.rear_bearing_torque_nm
        values[P_TWO_WHEEL] = 1.0 if two_wheel else 0.0
        values[P_REAR_TORQUE_PER_BAR] = self.rear_brake.torque_per_bar_nm
        return values


def load_bike_params(path: str | Path | None = None) -> BikeParams:
    """Load :class:`BikeParams` from ``path`` (default: the installed ``config/bike.yaml``)."""
    path = Path(path) if path is not None else config_path(PACKAGE, 'bike.yaml')
    return from_mapping(BikeParams, load_yaml(path), str(path))
