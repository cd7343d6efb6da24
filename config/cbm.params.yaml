# ROS 2 parameters of the controller nodes cbm and reference_controller
# (--ros-args --params-file cbm.params.yaml). The single source of their defaults: the nodes
# declare every parameter with the value here (read from the installed file), and the batch
# runner reads the same file (ebike_abs_controller.controller.load_controller_settings), so graph
# and batch runs use the same controller. Every key below must be present. Units in key names.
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
    min_active_speed_mps: 1.0         # below this reference speed v_ref the CBM is passive (APPLY)
    # v_ref = max(omega_hat R, v_ref(t_prev) - a (t - t_prev)): the bike speed estimated from the
    # wheel speed alone, so a wheel locking at speed keeps the CBM active. a = this bound of the
    # bike's deceleration, about 1.2 g (the bike pitches over at 0.75 g, dry tyre peak mu 1.0);
    # larger: passive sooner after a lock-up, smaller: active longer after a genuine stop
    reference_decel_mps2: 12.0
    evaluation_period_s: 0.0          # evaluate the boundaries at most this often (0: every sample)
    estimator_window_samples: 5       # least-squares window, lag (M-1)/2 samples; tone wheel: ~21
    # wheel_radius_m: default vehicle.wheel_radius_m of config/bike.yaml
    # reference controllers (reference_controller node, batch runner's bangbang/oracle; they read
    # the plant's true slip, simulation only)
    tyre_table_file: ''               # '' = installed config/tyres.yaml (oracle: the force peak)
    reference_slip: -0.1              # bang-bang sigma_r of eq. 2.17 (thesis section 2.5)
    oracle_band: 0.01                 # oracle HOLD band half-width around the peak slip
    # fail-safe (node only): APPLY while the wheel-speed stream is faulty
    sensor_timeout_s: 0.05            # no valid sample for longer than this: fault
    fault_recovery_samples: 5         # consecutive valid samples that clear a fault
    status_rate_hz: 50.0              # /abs/status and /diagnostics (read-only)
    # deadline watch (node only, read-only): latency from a sample's stamp to its command
    deadline_s: 0.001                 # later than this is a miss (one sample period at 1 kHz)
    deadline_window_samples: 1000     # percentiles and windowed misses over the last second
    deadline_warn_misses: 10          # misses within the window: /diagnostics WARN
    deadline_fault_misses: 100        # misses within the window: fault, fail-safe APPLY, ERROR
    # hot path (node only, read-only): start-up measures of the process
    gc_collect_period_s: 1.0          # gc frozen after start-up, own collections this often (0: automatic gc)
    cpu_affinity: ''                  # CPUs of all its threads, e.g. '1' ('' = any)
    realtime_priority: 0              # SCHED_FIFO priority 1-99 of its threads (0: normal scheduling)
