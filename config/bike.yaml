# E-bike and brake parameters: thesis table 2.3 (values as published). Units in key names.
vehicle:
  total_mass_kg: 108.8              # m, rider + bike
  gravity_mps2: 9.8                 # g
  front_weight_fraction: 0.375      # lambda, static front load F_z0 = m g lambda (eq. 2.7)
  sprung_mass_kg: 40.8              # m_s = m * lambda
  unsprung_mass_kg: 12.0            # m_u
  cog_height_m: 1.0                 # h_G, load transfer (eq. 2.8)
  wheelbase_m: 1.2                  # L
  wheel_radius_m: 0.3517            # R_wheel (front)
  rear_wheel_radius_m: 0.3517       # rear wheel; not in the thesis: taken equal to the front's
  wheel_inertia_kgm2: 0.1570        # J_omega
  rolling_torque_nm: 0.0            # M_r (neglected in the thesis)
  axle_damping_nms: 0.001           # b_r, N m s/rad
  torque_smoothing_radps: 1.0       # omega scale of the tanh(-omega) brake-torque smoothing (eq. 2.4)
suspension:
  spring_stiffness_npm: 13341.0     # k_s
  damping_nspm: 2000.0              # c_s
  tyre_stiffness_npm: 100000.0      # k_t
  relaxation_length_m: 0.001        # L_rel (eq. 2.11)
brake:
  pressure_rate_barps: 110.0        # caliper pressure rise/fall rate through the valves
  piston_radius_m: 0.034            # B_a
  disc_effective_radius_m: 0.086    # R_m
  pad_friction: 0.4                 # mu
  pad_count: 2                      # N_pads
