"""Braking dynamics of the e-bike: the 9-state model of thesis chapter 2, and a pitch model.

State (eq. 2.1), one row per episode, columns ``S_*``::

    x, v_x, omega, z_s, z_u, v_s, v_u, kappa (relaxed slip), P_caliper, wheel angle,
    rear wheel speed, rear wheel angle, pitch angle, pitch rate, rear relaxed slip,
    rear caliper pressure

The wheel angle (the integral of omega) is not one of the thesis's 9 states; it is carried along
because a tone-wheel sensor sees the wheel's angle, not its speed. Two models (``P_TWO_WHEEL`` of
the parameter vector, ``Scenario.model``):

``single_wheel`` (the thesis, bit for bit)
    Only the front brake acts and the rear wheel rolls with the bike, unbraked and without slip:
    its speed is ``v_x / R_rear`` and its angle ``x / R_rear`` (``rear_wheel_radius_m``). It only
    feeds the rear wheel-speed sensor. The rear normal load (output ``O_REAR_FZ``) is the
    quasi-static ``m g (1 - lambda) - dF_z`` of eq. 2.8, floored at 0; the bike does not pitch.
``two_wheel`` (issue 11)
    The same while the rear wheel is on the ground (eq. 2.8 is the quasi-static pitch balance of
    the two contacts). When that balance would need a negative rear load, i.e. beyond the
    deceleration ``g (1 - lambda) L / h_G``, the rear lifts and bike + rider (one rigid body of
    mass m, pitch inertia ``I_G`` about the centre of mass G) rotate forward by theta about the
    front contact P. G lies ``c2 = d cos(theta) - h sin(theta)`` behind and
    ``c1 = d sin(theta) + h cos(theta)`` above P (``d = (1 - lambda) L``). With the front tyre
    force F_x at P, Newton for G's horizontal motion and the moment balance about P (in P's frame,
    which decelerates at ``a_P = dv_x/dt``; P's vertical motion is neglected) give::

        theta'' = (-m g c2 - c1 F_x + m c1 c2 theta'^2) / (I_G + m c2^2)
        a_P     = F_x / m - c1 theta'' - c2 theta'^2

    (at theta = 0 the rear lifts exactly when ``-F_x h > m g d``, eq. 2.8's zero rear load). The
    front load the suspension carries is the whole weight plus G's vertical acceleration,
    ``dF_z = m g (1 - lambda) + m (c2 theta'' - c1 theta'^2)`` (continuous at lift-off). The rear
    contact is ``L sin(theta)`` above the road (``O_REAR_LIFT``); landing is plastic (theta and its
    rate reset to 0). A lifted, unbraked rear wheel spins down by its axle damping and bearing
    drag only (``J_r omega_r' = -b_r omega_r - M_b tanh(omega_r / omega_s)``); on the ground it
    rolls with the bike. The point of no return is theta = ``atan(d / h)``
    (:func:`ebike_abs_controller.bike_parameters.pitch_over_angle`), G above P: the episode has
    pitched over (:func:`pitched_over`) and is not advanced further. A bike that comes to rest
    with its rear in the air keeps rotating about the (now fixed) front contact,
    ``(I_G + m (d^2 + h^2)) theta'' = -m g c2``, until the rear lands or it pitches over.

    **Rear brake** (optional): the rear lever pressure ``P_r`` (an input like the front lever;
    0 by default) acts on the rear caliper directly, no valves: ``T_r = c_Tr P_r`` (eq. 2.16
    with the rear disc, ``P_REAR_TORQUE_PER_BAR``). A braked rear wheel turns by its own eq. 2.4,
    ``J_r omega_r' = -b_r omega_r - F_xr R_r - (M_b + T_r) tanh(omega_r / omega_s)``, with the
    rear tyre force ``F_xr = F_zr mu(kappa_r)`` of the same Magic Formula (the surface under the
    rear contact, L behind the front one) on the rear's relaxed slip kappa_r (eq. 2.10-2.11).
    The rear load comes from the moment balance about the front contact, in which F_xr (at road
    level) has no arm: ``F_zr L = m g d + h (F_x + F_xr)``, i.e. with ``F_xr = mu_r F_zr``::

        F_zr = (m g d + h F_x) / (L - h mu_r)

    and the bike decelerates by ``(F_x + F_xr) / m`` (eq. 2.3 with both tyres), whose load
    transfer eq. 2.8 puts on the front suspension. The rear still lifts exactly when
    ``m g d + h F_x < 0`` (F_zr, hence F_xr, reaches 0 there), so the pitch model is unchanged;
    a lifted rear wheel has no tyre force and a braked one stops within milliseconds
    (``T_r / J_r``; its relaxed slip, a property of the contact patch, is kept while lifted and
    relaxes again once the rear lands). Unbraked (``P_r = 0``) the rear wheel on the ground
    rolls with the bike without slip, as before, so every front-only number is unchanged (its
    slip under the bearing drag alone, ``M_b / (R_r F_zr)`` ~ 1e-4, is neglected).

Sign convention (the thesis mixes signs; this is the one used throughout the project):

* x and v_x point forward; braking makes ``F_x < 0`` and ``a_x = dv_x/dt < 0`` (eq. 2.3).
* Kinematic slip ``s = (omega R - v_x) / v_x`` (eq. 2.9) is negative when braking, -1 when locked.
* Wheel, eq. 2.4: ``J domega/dt = -b_r omega - (F_x R + M_r) + T_b tanh(-omega / omega_s)``:
  a braking ``F_x < 0`` spins the wheel up, the brake torque ``T_b = c_T P`` (eq. 2.16) spins it
  down. ``omega_s`` (1 rad/s, the thesis's implicit scale) smooths the torque near standstill, so a
  "locked" wheel creeps at a fraction of a rad/s instead of reaching exactly 0.
* z is up, measured from static equilibrium. Quasi-static load transfer
  ``dF_z = h_G m (-a_x) / L`` (eq. 2.8, ``= h_G m |a_x| / L`` when braking) pushes the sprung mass
  down (eq. 2.5); it reaches the tyre only through the suspension and the tyre spring, so the
  normal load is ``F_z = max(0, m g lambda + k_t (z_r - z_u))`` (eq. 2.7, 2.14-2.15: the thesis's
  ``k_t (z_u - z_r)`` with compression counted positive). It is counted once, never added to F_z
  directly as well. In steady braking ``z_u`` sinks by ``dF_z / k_t`` and F_z grows by dF_z.
* Relaxed slip (eq. 2.10-2.11): ``dkappa/dt = (s - kappa) / tau`` with ``tau = L_rel / v_x``.
  The thesis writes ``tau = L_rel / (omega R)``; that is the same at free rolling (0.14 ms at
  25 km/h) but infinite for a locked wheel, which would freeze the tyre force at lock-up. The
  relaxation length is a distance travelled by the contact patch over the road, so v_x is used.

The model is written once, as :func:`state_derivative` (``dxi/dt = f(xi, u)``, the form a
general ODE solver such as ``scipy.integrate.solve_ivp`` takes). The fixed-step integrator below
uses that same right-hand side. Integration, one fixed step ``h`` (a divisor of the control
period):

* relaxed slip: exact exponential update toward the new kinematic slip, stable for any h;
* wheel speed: linearly implicit Euler on the stiff terms (brake-torque smoothing, axle damping and
  the tyre-force slope seen through the relaxed slip), explicit in the rest;
* speed, position, suspension: semi-implicit (symplectic) Euler; caliper pressure:
  :func:`ebike_abs_plant.hydraulics.caliper_pressure_step`.

The bike is at rest once v_x reaches 0 (the tyre cannot push it backwards).
"""

from __future__ import annotations

import math

import numpy as np

from ebike_abs_controller.bike_parameters import (
    P_AXLE_DAMPING,
    P_COG_HEIGHT,
    P_DAMPING,
    P_GRAVITY,
    P_INERTIA,
    P_MASS,
    P_PITCH_INERTIA,
    P_PRESSURE_RATE,
    P_RADIUS,
    P_REAR_BEARING_TORQUE,
    P_REAR_INERTIA,
    P_REAR_RADIUS,
    P_REAR_TORQUE_PER_BAR,
    P_RELAXATION,
    P_ROLLING_TORQUE,
    P_SMOOTHING,
    P_SPRING,
    P_SPRUNG_MASS,
    P_STATIC_LOAD,
    P_TORQUE_PER_BAR,
    P_TWO_WHEEL,
    P_TYRE_STIFFNESS,
    P_UNSPRUNG_MASS,
    P_WHEELBASE,
)
from ebike_abs_controller.jit import njit
from ebike_abs_controller.tyre import friction_and_slope, friction_coefficient
from ebike_abs_plant.hydraulics import caliper_pressure_step
from ebike_abs_plant.road import height_at
from ebike_abs_plant.road_surface import segment_index

# state columns
S_POSITION = 0
S_SPEED = 1
S_WHEEL_SPEED = 2
S_SPRUNG_Z = 3
S_UNSPRUNG_Z = 4
S_SPRUNG_V = 5
S_UNSPRUNG_V = 6
S_RELAXED_SLIP = 7
S_PRESSURE = 8
S_WHEEL_ANGLE = 9
S_REAR_WHEEL_SPEED = 10
S_REAR_WHEEL_ANGLE = 11
S_PITCH = 12  # forward pitch about the front contact (rear up), rad
S_PITCH_RATE = 13
S_REAR_RELAXED_SLIP = 14  # kappa_r of the rear tyre (two-wheel model; 0 while rolling unbraked)
S_REAR_PRESSURE = 15  # rear caliper pressure = rear lever pressure (no valves), bar
STATE_COUNT = 16

# derived-output columns
O_KINEMATIC_SLIP = 0
O_FX = 1
O_FZ = 2
O_LOAD_TRANSFER = 3
O_TORQUE = 4
O_ROAD_HEIGHT = 5
O_ACCELERATION = 6
O_REAR_FZ = 7
O_PEAK_FRICTION = 8
O_REAR_LIFT = 9
O_REAR_FX = 10  # rear tyre longitudinal force, negative when braking
O_REAR_KINEMATIC_SLIP = 11  # (omega_r R_r - v_x) / v_x
O_REAR_TORQUE = 12  # rear brake torque
OUTPUT_COUNT = 13

SPEED_FLOOR_MPS = 0.1  # denominators of slip and tau never go below this
REAR_LOAD_DENOMINATOR_FLOOR = 0.1  # of L: floor of L - h mu_r in the rear load (module docstring)


def initial_state(
    speeds_mps: np.ndarray,
    wheel_radius_m: float,
    road_height_m: np.ndarray | None = None,
    rear_wheel_radius_m: float | None = None,
) -> np.ndarray:
    """State of shape (N, STATE_COUNT): free rolling at ``speeds_mps`` (N,), no pressure.

    The suspension starts at rest on the road: both masses sit ``road_height_m`` (N,) (the road
    height at x = 0, default 0) above their flat-road equilibrium, so the tyre starts with its
    static load m g lambda. Both wheels roll freely (rear radius default: the front's).
    """
    speeds = np.asarray(speeds_mps, dtype=float).reshape(-1)
    rear_radius = wheel_radius_m if rear_wheel_radius_m is None else rear_wheel_radius_m
    state = np.zeros((speeds.size, STATE_COUNT))
    state[:, S_SPEED] = speeds
    state[:, S_WHEEL_SPEED] = speeds / wheel_radius_m
    state[:, S_REAR_WHEEL_SPEED] = speeds / rear_radius
    if road_height_m is not None:
        state[:, S_SPRUNG_Z] = road_height_m
        state[:, S_UNSPRUNG_Z] = road_height_m
    return state


@njit
def kinematic_slip(wheel_speed_radps: float, speed_mps: float, radius_m: float) -> float:
    """Eq. 2.9, ``(omega R - v_x) / v_x``, with v_x floored at SPEED_FLOOR_MPS."""
    return (wheel_speed_radps * radius_m - speed_mps) / max(speed_mps, SPEED_FLOOR_MPS)


@njit
def rear_lifted(state_row) -> bool:
    """The rear wheel is off the ground (two-wheel model): pitched forward or pitching up."""
    return state_row[S_PITCH] > 0.0 or state_row[S_PITCH_RATE] > 0.0


@njit
def pitched_over(state_row, params) -> bool:
    """The centre of mass has passed over the front contact (the point of no return)."""
    if state_row[S_PITCH] <= 0.0:
        return False  # the angle of no return is positive: no arc tangent on the ground
    front_fraction = params[P_STATIC_LOAD] / (params[P_MASS] * params[P_GRAVITY])
    rear_distance = (1.0 - front_fraction) * params[P_WHEELBASE]
    return state_row[S_PITCH] >= math.atan2(rear_distance, params[P_COG_HEIGHT])


@njit
def _pitch_balance(state_row, fx, rear_friction, params):
    """Two-wheel model: (a_P, dF_z, theta'', F_zr) (module docstring; F_zr 0 when lifted).

    ``fx`` is the front tyre force, ``rear_friction`` the rear tyre's F_xr / F_zr (0 for a rear
    wheel rolling unbraked).
    """
    mass = params[P_MASS]
    weight = mass * params[P_GRAVITY]
    height = params[P_COG_HEIGHT]
    rear_distance = (1.0 - params[P_STATIC_LOAD] / weight) * params[P_WHEELBASE]
    theta = state_row[S_PITCH]
    rate = state_row[S_PITCH_RATE]
    if theta == 0.0:  # on the ground (most of every stop): sin 0 = 0, cos 0 = 1 exactly
        up, behind = height, rear_distance
    else:
        up = rear_distance * math.sin(theta) + height * math.cos(theta)  # c1
        behind = rear_distance * math.cos(theta) - height * math.sin(theta)  # c2
    if state_row[S_SPEED] <= 0.0:
        # at rest: the front contact holds (static friction), gravity alone acts about it
        if not rear_lifted(state_row):
            return 0.0, 0.0, 0.0, 0.0
        pivot_inertia = params[P_PITCH_INERTIA] + mass * (rear_distance**2 + height**2)
        pitch_accel = -weight * behind / pivot_inertia
        transfer = weight - params[P_STATIC_LOAD] + mass * (behind * pitch_accel - up * rate * rate)
        return 0.0, transfer, pitch_accel, 0.0
    pitch_accel = (-weight * behind - up * fx + mass * up * behind * rate * rate) / (
        params[P_PITCH_INERTIA] + mass * behind * behind
    )
    if not rear_lifted(state_row) and pitch_accel <= 0.0:
        # both wheels on the ground: eq. 2.3 and eq. 2.8 with both tyre forces; the rear load
        # F_zr = (m g d + h F_x) / (L - h mu_r) (a driving rear tyre, mu_r > 0, is floored so that
        # the denominator stays positive)
        wheelbase = params[P_WHEELBASE]
        denominator = max(
            wheelbase - height * rear_friction, REAR_LOAD_DENOMINATOR_FLOOR * wheelbase
        )
        rear_load = (weight * rear_distance + height * fx) / denominator
        accel = (fx + rear_friction * rear_load) / mass
        return accel, height * mass * (-accel) / wheelbase, 0.0, rear_load
    accel = fx / mass - up * pitch_accel - behind * rate * rate
    transfer = weight - params[P_STATIC_LOAD] + mass * (behind * pitch_accel - up * rate * rate)
    return accel, transfer, pitch_accel, 0.0


@njit
def _normal_load(state_row, road_profile, road_spacing_m, params):
    """F_z (eq. 2.7, 2.14-2.15) and the road height under the tyre."""
    road = height_at(state_row[S_POSITION], road_profile, road_spacing_m)
    deflection_force = params[P_TYRE_STIFFNESS] * (road - state_row[S_UNSPRUNG_Z])
    return max(0.0, params[P_STATIC_LOAD] + deflection_force), road


@njit
def state_derivative(
    state_row,
    lever_bar,
    hold_open,
    release_open,
    tyre,
    road_profile,
    road_spacing_m,
    params,
    derivative,
    rear_lever_bar,
    rear_tyre,
):
    """Right-hand side ``dxi/dt = f(xi, u)`` of eq. 2.1-2.11 for one episode.

    Parameters
    ----------
    state_row : (STATE_COUNT,) state of one episode
    lever_bar, hold_open, release_open : inputs u (P_master and the valve states)
    tyre : (4,) Magic Formula coefficients; road_profile : (M,) heights every road_spacing_m
    params : (BIKE_PARAM_COUNT,)
    derivative : (STATE_COUNT,) filled with d(state)/dt
    rear_lever_bar : input u, the rear lever (= rear caliper) pressure (two-wheel model)
    rear_tyre : (4,) Magic Formula coefficients under the rear contact

    Returns
    -------
    (F_x, F_z, load transfer, road height, stiffness, brake stiffness, F_xr, rear stiffness)
    where ``stiffness`` >= 0 is -d(omega_dot)/d(omega) of the stiff wheel terms (brake-torque
    smoothing, axle damping and the tyre-force slope; the tyre term enters the integrator
    weighted by the relaxation), ``brake stiffness`` its part without the tyre, ``F_xr`` the
    rear tyre force and ``rear stiffness`` the same for the rear wheel (rear brake-torque
    smoothing and rear tyre slope; 0 unbraked).
    """
    speed = state_row[S_SPEED]
    omega = state_row[S_WHEEL_SPEED]
    relaxed = state_row[S_RELAXED_SLIP]
    pressure = state_row[S_PRESSURE]
    fz, road = _normal_load(state_row, road_profile, road_spacing_m, params)
    mu, mu_slope = friction_and_slope(relaxed, tyre)
    fx = fz * mu
    torque = params[P_TORQUE_PER_BAR] * pressure
    accel = fx / params[P_MASS] if speed > 0.0 else 0.0
    load_transfer = params[P_COG_HEIGHT] * params[P_MASS] * (-accel) / params[P_WHEELBASE]
    two_wheel = params[P_TWO_WHEEL] > 0.5
    pitch_accel = 0.0
    rear_friction = 0.0
    rear_load = 0.0
    rear_relaxed = state_row[S_REAR_RELAXED_SLIP]
    if two_wheel and (speed > 0.0 or rear_lifted(state_row)):
        # a rear tyre that rolls without slip (unbraked, on the ground) has no force: sin 0 = 0
        if rear_relaxed != 0.0:
            rear_friction = friction_coefficient(rear_relaxed, rear_tyre)
        accel, load_transfer, pitch_accel, rear_load = _pitch_balance(
            state_row, fx, rear_friction, params
        )
    rear_fx = rear_friction * rear_load
    radius = params[P_RADIUS]
    inertia = params[P_INERTIA]

    smoothing = math.tanh(-omega / params[P_SMOOTHING])
    derivative[S_POSITION] = speed
    derivative[S_SPEED] = accel
    derivative[S_WHEEL_SPEED] = (
        -params[P_AXLE_DAMPING] * omega
        - (fx * radius + params[P_ROLLING_TORQUE])
        + torque * smoothing
    ) / inertia
    suspension = params[P_SPRING] * (state_row[S_SPRUNG_Z] - state_row[S_UNSPRUNG_Z]) + params[
        P_DAMPING
    ] * (state_row[S_SPRUNG_V] - state_row[S_UNSPRUNG_V])
    tyre_spring = params[P_TYRE_STIFFNESS] * (state_row[S_UNSPRUNG_Z] - road)
    derivative[S_SPRUNG_Z] = state_row[S_SPRUNG_V]
    derivative[S_UNSPRUNG_Z] = state_row[S_UNSPRUNG_V]
    derivative[S_SPRUNG_V] = (-suspension - load_transfer) / params[P_SPRUNG_MASS]
    derivative[S_UNSPRUNG_V] = (suspension - tyre_spring) / params[P_UNSPRUNG_MASS]
    slip_speed = max(speed, SPEED_FLOOR_MPS)
    target = kinematic_slip(omega, speed, radius)
    derivative[S_RELAXED_SLIP] = (target - relaxed) * speed / params[P_RELAXATION]
    rate = params[P_PRESSURE_RATE]
    if release_open:
        derivative[S_PRESSURE] = -rate if pressure > 0.0 else 0.0
    elif hold_open and pressure < lever_bar:
        derivative[S_PRESSURE] = rate
    else:
        derivative[S_PRESSURE] = 0.0
    derivative[S_WHEEL_ANGLE] = omega
    derivative[S_REAR_WHEEL_SPEED] = accel / params[P_REAR_RADIUS]
    derivative[S_REAR_WHEEL_ANGLE] = speed / params[P_REAR_RADIUS]
    derivative[S_PITCH] = state_row[S_PITCH_RATE]
    derivative[S_PITCH_RATE] = pitch_accel
    derivative[S_REAR_RELAXED_SLIP] = 0.0
    derivative[S_REAR_PRESSURE] = 0.0  # follows the rear lever, an input (no valves)
    rear_stiffness = 0.0
    if two_wheel:
        rear_omega = state_row[S_REAR_WHEEL_SPEED]
        rear_radius = params[P_REAR_RADIUS]
        derivative[S_REAR_WHEEL_ANGLE] = rear_omega
        rear_torque = params[P_REAR_TORQUE_PER_BAR] * rear_lever_bar
        if rear_lifted(state_row) or rear_lever_bar > 0.0:
            derivative[S_REAR_WHEEL_SPEED] = rear_wheel_accel(
                rear_omega, rear_fx, rear_torque, params
            )
        if not rear_lifted(state_row) and rear_lever_bar > 0.0:
            rear_target = kinematic_slip(rear_omega, speed, rear_radius)
            derivative[S_REAR_RELAXED_SLIP] = (
                (rear_target - rear_relaxed) * speed / params[P_RELAXATION]
            )
        if rear_lever_bar > 0.0:
            rear_smoothing = math.tanh(rear_omega / params[P_SMOOTHING])
            rear_slope = (
                max(friction_and_slope(rear_relaxed, rear_tyre)[1], 0.0)
                * rear_load
                * rear_radius
                * rear_radius
                / slip_speed
            )
            rear_stiffness = (
                rear_torque * (1.0 - rear_smoothing * rear_smoothing) / params[P_SMOOTHING]
                + rear_slope
            ) / params[P_REAR_INERTIA]

    tyre_slope = max(mu_slope, 0.0) * fz * radius * radius / slip_speed
    brake_terms = (
        params[P_AXLE_DAMPING] + torque * (1.0 - smoothing * smoothing) / params[P_SMOOTHING]
    )
    stiffness = (brake_terms + tyre_slope) / inertia
    brake_stiffness = brake_terms / inertia
    return fx, fz, load_transfer, road, stiffness, brake_stiffness, rear_fx, rear_stiffness


@njit
def rear_wheel_accel(rear_omega, rear_fx, rear_torque_nm, params):
    """omega_r' of the rear wheel's eq. 2.4 (module docstring), lifted or braked.

    ``J_r omega_r' = -b_r omega_r - F_xr R_r - (M_b + T_r) tanh(omega_r / omega_s)``: axle
    damping, the rear tyre force (0 when lifted), bearing drag and the rear brake torque.
    """
    drag = params[P_AXLE_DAMPING] * rear_omega + rear_fx * params[P_REAR_RADIUS]
    drag += (params[P_REAR_BEARING_TORQUE] + rear_torque_nm) * math.tanh(
        rear_omega / params[P_SMOOTHING]
    )
    return -drag / params[P_REAR_INERTIA]


@njit
def _substep(
    state_row,
    lever_bar,
    hold_open,
    release_open,
    segments,
    road_profile,
    spacing,
    p,
    h,
    derivative,
    rear_lever_bar,
):
    """Advance one episode by one integration step ``h`` (see the module docstring).

    The tyre coefficients are those of the surface segments under the front contact and under
    the rear contact (L behind it) at the start of the step (:mod:`ebike_abs_plant.road_surface`).
    """
    tyre = segments[segment_index(segments, state_row[S_POSITION])].tyre
    rear_tyre = segments[segment_index(segments, state_row[S_POSITION] - p[P_WHEELBASE])].tyre
    state_row[S_REAR_PRESSURE] = rear_lever_bar  # the rear caliper follows its lever directly
    speed = state_row[S_SPEED]
    omega = state_row[S_WHEEL_SPEED]
    relaxed = state_row[S_RELAXED_SLIP]
    _, _, _, _, stiffness, brake_stiffness, rear_fx, rear_stiffness = state_derivative(
        state_row,
        lever_bar,
        hold_open,
        release_open,
        tyre,
        road_profile,
        spacing,
        p,
        derivative,
        rear_lever_bar,
        rear_tyre,
    )
    # wheel: linearly implicit Euler; the tyre part of the stiffness acts through the relaxed
    # slip, of which a fraction 1 - exp(-h v / L_rel) follows omega within the step
    relax_fraction = 1.0 - math.exp(-h * max(speed, SPEED_FLOOR_MPS) / p[P_RELAXATION])
    effective = brake_stiffness + (stiffness - brake_stiffness) * relax_fraction
    new_omega = omega + h * derivative[S_WHEEL_SPEED] / (1.0 + h * effective)
    # longitudinal motion; at rest the tyre cannot push the bike backwards
    new_speed = max(speed + h * derivative[S_SPEED], 0.0)
    state_row[S_POSITION] += 0.5 * h * (speed + new_speed)
    state_row[S_WHEEL_ANGLE] += 0.5 * h * (omega + new_omega)
    # suspension: symplectic Euler
    state_row[S_SPRUNG_V] += h * derivative[S_SPRUNG_V]
    state_row[S_UNSPRUNG_V] += h * derivative[S_UNSPRUNG_V]
    state_row[S_SPRUNG_Z] += h * state_row[S_SPRUNG_V]
    state_row[S_UNSPRUNG_Z] += h * state_row[S_UNSPRUNG_V]
    # relaxed slip: exact exponential toward the new kinematic slip
    target = kinematic_slip(new_omega, new_speed, p[P_RADIUS])
    decay = math.exp(-h * new_speed / p[P_RELAXATION])
    state_row[S_RELAXED_SLIP] = target + (relaxed - target) * decay
    state_row[S_SPEED] = new_speed
    state_row[S_WHEEL_SPEED] = new_omega
    state_row[S_PRESSURE] = caliper_pressure_step(
        state_row[S_PRESSURE], lever_bar, hold_open, release_open, p[P_PRESSURE_RATE], h
    )
    if p[P_TWO_WHEEL] <= 0.5:
        # rear wheel: rolls with the bike (single-wheel model, unbraked, no slip)
        state_row[S_REAR_WHEEL_SPEED] = new_speed / p[P_REAR_RADIUS]
        state_row[S_REAR_WHEEL_ANGLE] = state_row[S_POSITION] / p[P_REAR_RADIUS]
        return
    # pitch: symplectic Euler; a rear wheel coming down lands (plastic contact)
    rate = state_row[S_PITCH_RATE] + h * derivative[S_PITCH_RATE]
    pitch = state_row[S_PITCH] + h * rate
    if pitch <= 0.0:
        pitch = 0.0
        rate = 0.0
    state_row[S_PITCH] = pitch
    state_row[S_PITCH_RATE] = rate
    rear_omega = state_row[S_REAR_WHEEL_SPEED]
    if pitch > 0.0 or rear_lever_bar > 0.0:
        # lifted or braked: the rear wheel's own eq. 2.4, linearly implicit Euler on its stiff
        # terms (rear brake-torque smoothing, rear tyre slope through the relaxation) as the
        # front's; lifted and unbraked none is stiff (explicit Euler)
        rear_relaxed = state_row[S_REAR_RELAXED_SLIP]
        rear_accel = rear_wheel_accel(
            rear_omega, rear_fx, p[P_REAR_TORQUE_PER_BAR] * rear_lever_bar, p
        )
        rear_brake_stiffness = (
            p[P_REAR_TORQUE_PER_BAR]
            * rear_lever_bar
            * (1.0 - math.tanh(rear_omega / p[P_SMOOTHING]) ** 2)
            / p[P_SMOOTHING]
        ) / p[P_REAR_INERTIA]
        rear_effective = (
            rear_brake_stiffness + (rear_stiffness - rear_brake_stiffness) * relax_fraction
        )
        new_rear_omega = rear_omega + h * rear_accel / (1.0 + h * rear_effective)
        if pitch <= 0.0:
            # the relaxed slip is the contact patch's: it relaxes on the road, not in the air
            rear_target = kinematic_slip(new_rear_omega, new_speed, p[P_REAR_RADIUS])
            state_row[S_REAR_RELAXED_SLIP] = rear_target + (rear_relaxed - rear_target) * decay
    else:
        new_rear_omega = new_speed / p[P_REAR_RADIUS]  # on the ground, unbraked: rolls
        state_row[S_REAR_RELAXED_SLIP] = 0.0
    state_row[S_REAR_WHEEL_ANGLE] += 0.5 * h * (rear_omega + new_rear_omega)
    state_row[S_REAR_WHEEL_SPEED] = new_rear_omega


@njit
def front_tyre_force(state_row, segments, road_profile, road_spacing_m, params) -> float:
    """F_x = F_z mu(kappa) of the front tyre at the state (eq. 2.12-2.13), as ``O_FX``."""
    tyre = segments[segment_index(segments, state_row[S_POSITION])].tyre
    fz, _ = _normal_load(state_row, road_profile, road_spacing_m, params)
    return fz * friction_coefficient(state_row[S_RELAXED_SLIP], tyre)


@njit
def rear_lift_m(state_row, params) -> float:
    """Height of the rear contact above the road, ``L sin(theta)`` (``O_REAR_LIFT``)."""
    return params[P_WHEELBASE] * math.sin(state_row[S_PITCH])


@njit
def update_outputs(i, state, outputs, surfaces, road_profiles, road_spacing_m, params):
    """Derived signals of episode ``i`` (columns ``O_*``) from its current state.

    ``surfaces`` is the (N, S) segment table of :mod:`ebike_abs_plant.road_surface`.
    """
    _fill_outputs(
        state[i],
        outputs[i],
        surfaces[i],
        road_profiles[i],
        road_spacing_m,
        params,
        np.empty(STATE_COUNT),
    )


@njit
def _fill_outputs(row, outputs_row, segments, road_profile, road_spacing_m, params, derivative):
    """:func:`update_outputs` of one episode's rows; ``derivative`` is a scratch (STATE_COUNT,)."""
    segment = segments[segment_index(segments, row[S_POSITION])]
    rear_segment = segments[segment_index(segments, row[S_POSITION] - params[P_WHEELBASE])]
    fx, fz, load_transfer, road, _, _, rear_fx, _ = state_derivative(
        row,
        0.0,
        False,
        False,
        segment.tyre,
        road_profile,
        road_spacing_m,
        params,
        derivative,
        row[S_REAR_PRESSURE],
        rear_segment.tyre,
    )
    outputs_row[O_KINEMATIC_SLIP] = kinematic_slip(
        row[S_WHEEL_SPEED], row[S_SPEED], params[P_RADIUS]
    )
    outputs_row[O_FX] = fx
    outputs_row[O_FZ] = fz
    outputs_row[O_LOAD_TRANSFER] = load_transfer
    outputs_row[O_TORQUE] = params[P_TORQUE_PER_BAR] * row[S_PRESSURE]
    outputs_row[O_ROAD_HEIGHT] = road
    outputs_row[O_ACCELERATION] = derivative[S_SPEED]
    rear_load = params[P_MASS] * params[P_GRAVITY] - params[P_STATIC_LOAD] - load_transfer
    outputs_row[O_REAR_FZ] = 0.0 if rear_lifted(row) else max(0.0, rear_load)
    outputs_row[O_PEAK_FRICTION] = segment.peak_friction
    outputs_row[O_REAR_LIFT] = rear_lift_m(row, params)
    outputs_row[O_REAR_FX] = rear_fx
    outputs_row[O_REAR_KINEMATIC_SLIP] = kinematic_slip(
        row[S_REAR_WHEEL_SPEED], row[S_SPEED], params[P_REAR_RADIUS]
    )
    outputs_row[O_REAR_TORQUE] = params[P_REAR_TORQUE_PER_BAR] * row[S_REAR_PRESSURE]


@njit
def advance_episode(
    i,
    state,
    outputs,
    lever_bar,
    hold_open,
    release_open,
    surfaces,
    road_profiles,
    spacing,
    params,
    period_s,
    substeps,
    rear_lever_bar=0.0,
    fill_outputs=True,
):
    """Advance episode ``i`` over one control period of ``substeps`` equal steps.

    The inputs (lever pressure, valve states, rear lever pressure: default 0, no rear brake)
    are held over the period, as the lock-step graph and the batch runner both do. A bike at
    rest with both wheels down, or pitched over, stays so; one that came to rest with its rear
    wheel in the air goes on pitching about the front contact until the rear lands or it pitches
    over. ``fill_outputs`` False leaves ``outputs[i]`` as it was: a caller that needs only some
    of them (the batch runner's KPIs: :func:`front_tyre_force`, :func:`rear_lift_m`) saves an
    evaluation of the right-hand side per period.
    """
    row = state[i]
    derivative = np.empty(STATE_COUNT)
    if (row[S_SPEED] > 0.0 or rear_lifted(row)) and not pitched_over(row, params):
        h = period_s / substeps
        for _ in range(substeps):
            _substep(
                row,
                lever_bar,
                hold_open,
                release_open,
                surfaces[i],
                road_profiles[i],
                spacing,
                params,
                h,
                derivative,
                rear_lever_bar,
            )
            if (row[S_SPEED] <= 0.0 and not rear_lifted(row)) or pitched_over(row, params):
                break
    if fill_outputs:
        _fill_outputs(row, outputs[i], surfaces[i], road_profiles[i], spacing, params, derivative)


@njit
def advance(
    state,
    outputs,
    active,
    lever_bar,
    hold_open,
    release_open,
    surfaces,
    road_profiles,
    spacing,
    params,
    period_s,
    substeps,
    rear_lever_bar,
):
    """Advance every active episode over one control period.

    Parameters
    ----------
    state : (N, STATE_COUNT) float64, updated in place
    outputs : (N, OUTPUT_COUNT) float64, updated in place
    active : (N,) bool, episodes to advance
    lever_bar, hold_open, release_open : (N,) lever pressure [bar] and valve states
    surfaces : (N, S) surface segments per episode (``road_surface.SURFACE_SEGMENT_DTYPE``)
    road_profiles : (N, M) road heights [m] every ``spacing`` metres
    params : (BIKE_PARAM_COUNT,) from :meth:`BikeParams.as_array`
    period_s : control period; substeps : integration steps per period
    rear_lever_bar : (N,) rear lever (= rear caliper) pressure [bar], two-wheel model
    """
    for i in range(state.shape[0]):
        if active[i]:
            advance_episode(
                i,
                state,
                outputs,
                lever_bar[i],
                hold_open[i],
                release_open[i],
                surfaces,
                road_profiles,
                spacing,
                params,
                period_s,
                substeps,
                rear_lever_bar[i],
            )
