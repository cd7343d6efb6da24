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
  # Two-wheel pitch model (issue 11; not in the thesis). The centre of mass lies
  # (1 - lambda) L = 0.75 m behind the front contact and h_G = 1.0 m up (table 2.3), so the rear
  # unloads at g (1 - lambda) L / h_G = 7.35 m/s^2 and the point of no return is
  # atan(0.75 / 1.0) = 36.9 deg of forward pitch.
  # Pitch inertia of bike + rider about their centre of mass: the Whipple benchmark bicycle
  # (Meijaard et al. 2007, Proc. R. Soc. A 463) has I_yy = 11 kg m^2 for its rear frame with the
  # rider (85 kg), i.e. a radius of gyration of 0.36 m; scaled to 108.8 kg: 14 kg m^2.
  # Sensitivity (25 km/h, dry, 70 bar, ABS off): see README "Two-wheel pitch model".
  pitch_inertia_kgm2: 14.0
  rear_wheel_inertia_kgm2: 0.157    # taken equal to the front's J_omega (benchmark rear wheel: 0.12)
  # Drag of the rear hub (bearings, freewheel) on a lifted, unbraked rear wheel: an estimate of
  # the order of a hub's no-load drag (0.02-0.1 N m); it only sets how fast a lifted rear wheel
  # spins down (0.05 N m / 0.157 kg m^2 = 0.3 rad/s^2, i.e. it hardly does within a stop).
  rear_bearing_torque_nm: 0.05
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
# Rear brake (two-wheel model; issue 11, not in the thesis): a caliper driven directly by the rear
# lever (no ABS valves on the rear, as Bosch's eBike ABS modulates the front only), so the rear
# caliper pressure is the rear lever pressure of the scenario (rear_lever_pressure_bar, default
# 0: no rear brake, every front-only number unchanged). Eq. 2.16 with the front's caliper and pads
# and a smaller rear disc: e-bikes commonly run a 203 mm front and a 180 mm rear rotor, i.e. the
# pad centre 75 mm from the axle instead of the front's 86 mm: 5.45 N m/bar (front 6.25 N m/bar).
# Sensitivity: the rear pressure at which the rear wheel locks scales with 1 / (torque per bar).
# The rear brake unloads its own wheel (F_zr = m g d / (L + h mu), 364 N at dry's peak mu 1.0
# instead of the static 666 N), so the rear alone locks on dry at about 23 bar, and at far less
# while the front brake unloads the rear too (README "Rear brake").
rear_brake:
  piston_radius_m: 0.034            # B_a, as the front caliper
  disc_effective_radius_m: 0.075    # R_m of a 180 mm rear rotor
  pad_friction: 0.4                 # mu, as the front pads
  pad_count: 2                      # N_pads
