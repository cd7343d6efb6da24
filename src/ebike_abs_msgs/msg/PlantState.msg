# Full state of the simulated front-wheel braking plant (thesis eq. 2.1) and derived signals.
# Sign convention: x forward, z up; braking force and deceleration are negative.

std_msgs/Header header                # stamp: simulated time of this state
uint64 step                           # control-period index k of the lock-step handshake

# the 9 states of eq. 2.1
float64 position_m                    # x: distance travelled since the start of the episode
float64 speed_mps                     # v_x: bike speed
float64 wheel_speed_radps             # omega: front wheel angular speed
float64 sprung_displacement_m         # z_s: sprung mass, from static equilibrium, up positive
float64 unsprung_displacement_m       # z_u: unsprung mass, from static equilibrium, up positive
float64 sprung_velocity_mps           # v_s = dz_s/dt
float64 unsprung_velocity_mps         # v_u = dz_u/dt
float64 relaxed_slip                  # kappa: relaxed longitudinal slip (eq. 2.10), -1 = locked
float64 caliper_pressure_bar          # P_caliper

# derived signals
float64 wheel_angle_rad               # integral of omega since the start (drives the tone wheel)
float64 kinematic_slip                # (omega R - v_x) / v_x (eq. 2.9)
float64 longitudinal_force_n          # F_x (eq. 2.13), negative when braking
float64 normal_force_n                # F_z_total (eq. 2.15), never negative
float64 load_transfer_n               # Delta F_z (eq. 2.8), positive when braking
float64 brake_torque_nm               # T_brake (eq. 2.16)
float64 road_height_m                 # z_r under the tyre
float64 lever_pressure_bar            # P_master: the rider's lever (master cylinder) pressure
float64 acceleration_mps2             # dv_x/dt
bool hold_valve_open                  # valve states the plant integrated over the last period
bool release_valve_open
bool finished                         # stop speed reached or max duration elapsed

# rear wheel and pitch (model two_wheel; in single_wheel the rear wheel rolls with the bike and
# the bike does not pitch)
float64 rear_wheel_speed_radps        # rear wheel angular speed (drives the rear tone wheel)
float64 rear_wheel_angle_rad          # integral of the rear wheel speed since the start
float64 rear_normal_force_n           # rear tyre normal load, never negative
float64 pitch_angle_rad               # forward pitch of bike + rider about the front contact (nose down > 0)
float64 pitch_rate_radps
float64 rear_lift_m                   # height of the rear contact above the road (0: on the ground)
bool pitched_over                     # the centre of mass passed over the front contact
float64 peak_friction                 # peak friction coefficient of the surface under the front tyre

# rear brake (model two_wheel; appended, older bags lack these fields)
float64 rear_brake_pressure_bar       # rear lever = rear caliper pressure (no ABS valves on the rear); 0: no rear brake
float64 rear_relaxed_slip             # kappa_r of the rear tyre (0 while the rear wheel rolls unbraked)
float64 rear_kinematic_slip           # (omega_r R_r - v_x) / v_x
float64 rear_longitudinal_force_n     # rear tyre F_x, negative when braking
