# ROS 2 parameters of the controller nodes cbm and reference_controller
# (--ros-args --params-file cbm.params.yaml). The single source of their defaults: the nodes
# declare every parameter with the value here (read from the installed file), and the batch
# runner reads the same file (ebike_abs_controller.controller.load_controller_settings), so graph
# and batch runs use the same controller. Every key below must be present. Units in key names.
/**:
  ros__parameters:
    # bike: the bike controller (plausibility gate, edge-timing estimator, rear-wheel reference,
    # friction estimate, gain schedule, CBM boundaries, slip safety net, lift-off protection);
    # thesis: table 3.1 alone on the front wheel with a fixed surface (round 1 exactly)
    mode: bike                        # bike | thesis
    # auto: the gains follow the friction estimate between the gain-table entries (each tied to
    # its surface's peak friction D of tyres.yaml). A surface name fixes that entry's gains
    # (mode thesis needs one). Setting k1_mps2, k3_mps2 or release_delay_s here (or with -p)
    # overrides the table.
    surface: auto                     # auto | dry | wet | snow | ice (entries of the gain table)
    gain_table_file: ''               # '' = installed config/cbm_gains.yaml (mode bike)
    thesis_gain_table_file: ''        # '' = installed config/cbm_gains_round1.yaml (mode thesis)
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
    estimator_window_samples: 5       # mode thesis: least-squares window, lag (M-1)/2 samples
    # wheel_radius_m, rear_wheel_radius_m: default from config/bike.yaml
    # --- mode bike -----------------------------------------------------------------------------
    # plausibility gate (issue 14): a sample whose rim speed differs from the last accepted one
    # by more than max_rim_accel x elapsed + tolerance, or exceeds max_speed, is rejected and
    # never reaches the estimate; implausible for fault_after_s: fault (APPLY), cleared after
    # recovery_s plausible. A locking wheel decelerates at 100-300 m/s^2 at the rim; this bike's
    # wheel at most ~950 m/s^2 (brake torque at 70 bar on ice), spin-up at most ~950 m/s^2 (dry)
    plausibility_max_rim_accel_mps2: 1500.0
    plausibility_max_speed_mps: 40.0  # 144 km/h
    plausibility_tolerance_mps: 0.05
    plausibility_fault_after_s: 0.02
    plausibility_recovery_s: 0.01
    # edge-timing estimator: a line fitted to the tooth-edge measurements of the last window
    edge_window_s: 0.02               # tone wheel (lag about half of it + half a tooth period)
    ideal_window_s: 0.004             # ideal sensor: samples of this window (lag 2 ms)
    edge_min_points: 3                # at least this many edges, however old (low speed)
    edge_consistency_fraction: 0.03   # an edge off the line by more than this fraction ...
    edge_consistency_accel_mps2: 100.0  # ... plus this rim acceleration x period is held back
    edge_overdue_factor: 2.5          # periods without an edge before pitch/tau enters the fit
    rear_edge_window_s: 0.05          # the rear (reference) wheel: a longer window, less noise
    # reference speed: the rear wheel; without it the bound of reference_decel_mps2 above
    decel_filter_s: 0.01              # low-pass of the bike deceleration
    grip_fraction: 0.95               # front-only: the front wheel grips above this x v_ref
    # front-only sync points: a spin-up (rim acceleration above spin_up) that ends (at or below
    # end_mps2 and end_fraction x its peak) is a sync point, the wheel at the bike's speed; two at
    # least min_interval_s apart give the bike deceleration, and v_ref then falls at it + margin
    # instead of reference_decel_mps2 (while the valves release: at most at the margin)
    sync_spin_up_mps2: 5.0
    sync_end_mps2: 0.0
    sync_end_fraction: 0.5
    sync_min_interval_s: 0.05
    sync_settle_s: 0.1                # released this long without a spin-up: a sync point too
    sync_decel_margin_mps2: 0.5
    # friction estimate mu = a / (g lambda + a h_G / L) (table 2.3); schedules the gains
    friction_initial: 0.82            # before the first release (the wet entry)
    friction_min: 0.05
    friction_max: 1.0
    friction_runaway_margin: 1.05     # at the peak (run-away, slip hold): this x mu(a)
    friction_evaluation_delay_s: 0.035  # a run-away is evaluated this long after (filter lag)
    friction_probe_delay_s: 0.1       # no run-away for this long: the estimate probes upward ...
    friction_probe_rate_per_s: 0.5    # ... at this rate
    # slip safety net (rear reference only): slip beyond factor x the tyre's peak slip (scheduled
    # like the gains: wet -0.12, snow -0.31, ice -0.39) for time_s -> RELEASE until above
    # recover_factor x the peak slip and at least min_release_s; beyond hold_factor x the peak slip
    # APPLY becomes HOLD (the pressure stops rising near the tyre's peak)
    slip_safety_net: true
    slip_safety_net_factor: 1.5
    slip_safety_net_time_s: 0.01
    slip_safety_net_recover_factor: 1.0   # session 7: 0.8 -> 1.0, chosen on training roads (README)
    slip_safety_net_hold_factor: 0.7
    # a CBM release while the slip is within this x the peak slip becomes HOLD (0: never)
    slip_release_gate_factor: 0.5
    slip_safety_net_min_release_s: 0.01
    # below slip_hold_low_speed_mps (reference speed), once the tyre has limited the pressure in
    # this stop (a hold at the peak or a safety-net release), the slip hold acts at
    # low_speed_factor x the peak slip instead: a margin for load dips that the 48-tooth wheel
    # reports late at low speed (chosen on training roads, README "Running cbm on a bike";
    # factor = hold factor: off)
    slip_hold_low_speed_mps: 5.0
    slip_hold_low_speed_factor: 0.3
    # front-only safety net (no rear reference): slip estimate (front-only v_ref) beyond factor x
    # the peak slip for slip_safety_net_time_s -> RELEASE until the next sync point (at least
    # slip_safety_net_min_release_s), at most max_release_s. The sync-point settings above and
    # these: chosen on training roads (`python bench/selection_score.py --front-only`; README
    # "Running cbm on a bike")
    front_only_safety_net: true
    front_only_safety_net_factor: 2.0
    front_only_safety_net_max_release_s: 0.3
    # beyond hold_factor x the peak slip APPLY becomes HOLD, once v_ref falls at a measured
    # deceleration (0: off)
    front_only_safety_net_hold_factor: 0.2
    # lift-off protection (issue 11; rear reference only): bike deceleration against the pitch
    # limit g (1 - lambda) L / h_G = 7.35 m/s^2: HOLD at hold_fraction of it, RELEASE at
    # release_fraction; a rear wheel decelerating rear_drop_mps2 less than the bike near the
    # limit (lifting) releases for release_s. false: no limit (expert mode)
    # The four thresholds: tuned by the GA, `tune --surfaces lift_off --seed 0 --population 24
    # --generations 12` (config/ga.yaml lift_off, with issue 11's flat stops as constrained
    # training stops); test-split fitness 6.013 against 6.283 of the hand-set 0.85, 1.0, 4.0,
    # 0.03, flat acceptance 1.025-1.047 x the pitch-safe bound (README "The lift-off thresholds
    # through the GA")
    lift_off_protection: true
    lift_off_hold_fraction: 0.8332
    lift_off_release_fraction: 1.0142
    lift_off_rear_drop_mps2: 7.4967
    lift_off_release_s: 0.0466
    # reference controllers (reference_controller node, batch runner's bangbang/oracle; they read
    # the plant's true slip, simulation only)
    tyre_table_file: ''               # '' = installed config/tyres.yaml (oracle: the force peak)
    reference_slip: -0.1              # bang-bang sigma_r of eq. 2.17 (thesis section 2.5)
    oracle_band: 0.01                 # oracle HOLD band half-width around the peak slip
    # fail-safe (node only): APPLY while the wheel-speed stream is faulty
    sensor_timeout_s: 0.05            # no valid sample for longer than this: fault
    rear_timeout_s: 0.05              # no rear sample for this long: front-only (rear absent)
    rear_wait_s: 0.2                  # lock-step: a front sample waits this long for its rear (wall clock)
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
