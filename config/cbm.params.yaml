# ROS 2 parameters of the cbm node (--ros-args --params-file cbm.params.yaml). The batch runner
# reads the same file (ebike_abs_controller.controller.load_controller_settings), so graph and
# batch runs use the same controller. Units in key names.
/**:
  ros__parameters:
    # gains: from the surface's entry of the gain table (thesis table 3.4). Setting k1_mps2,
    # k3_mps2 or release_delay_s here (or with -p) overrides that entry.
    surface: dry                      # dry | wet | snow | ice (entries of the gain table)
    gain_table_file: ''               # '' = installed config/cbm_gains.yaml
    # boundaries of table 3.1: one P, any R (a release ends when any selected R holds)
    p_boundary: P1                    # P1 | P2 | P3 (thesis: P1)
    r_boundaries: [R2, R3]            # from R1..R5 (thesis: R2 or R3)
    k2_per_s: 2.5                     # P2: -omega_dot/omega > k2 (not in the thesis: k1 / 6.9 m/s)
    k5_mps2: 5.0                      # R5: omega_ddot < 0 and omega_dot R < k5 (not in the thesis)
    hold_time_s: 0.0                  # HOLD after a release before APPLY (0: straight to APPLY)
    min_active_speed_mps: 1.0         # below this omega R the CBM is passive (APPLY)
    evaluation_period_s: 0.0          # evaluate the boundaries at most this often (0: every sample)
    estimator_window_samples: 5       # least-squares window, lag (M-1)/2 samples; tone wheel: ~21
    # wheel_radius_m: default vehicle.wheel_radius_m of config/bike.yaml
    # fail-safe (node only): APPLY while the wheel-speed stream is faulty
    sensor_timeout_s: 0.05            # no valid sample for longer than this: fault
    fault_recovery_samples: 5         # consecutive valid samples that clear a fault
    status_rate_hz: 50.0              # /abs/status and /diagnostics
