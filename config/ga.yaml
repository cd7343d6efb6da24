# Genetic-algorithm tuner of the CBM gains: thesis section 3.1.2 and table 3.2. Units in key names.
# The `ga:` section maps one to one onto ebike_abs_tuner.genetic_algorithm.GaSettings.
ga:
  population_size: 50               # table 3.2
  generations: 30                   # table 3.2 (maximum generations)
  crossover_fraction: 0.8           # table 3.2: of the non-elite children, 80 % by crossover
  tournament_size: 2                # table 3.2: tournament selection
  elite_count: 3                    # ceil(0.05 * population_size), MATLAB ga's default
  crossover: intermediate           # intermediate | scattered
  mutation_scale_initial: 0.5       # table 3.2 "adaptive feasible"-style mutation: step as a
  mutation_scale_final: 0.02        #   fraction of each gain's range, shrinking over generations
  seed: 0                           # same seed, same result

# Search space (thesis section 3.1.1: P1 threshold k1, R2 fixed delay, R3 threshold k3). Genes
# are controller settings (fields of ControllerSettings, the cbm node's parameters, e.g. also
# hold_time_s, k5_mps2, reference_decel_mps2, estimator_window_samples), each with bounds; one
# whose ControllerParams field is named otherwise gets its path in params.
search:
  genes: [k1_mps2, release_delay_s, k3_mps2]
  params: {estimator_window_samples: estimator.window_samples}
  tie_k1_k3: true                   # thesis table 3.4 reports k1 = k3: tune them as one gene
  bounds:                           # [lower, upper]
    k1_mps2: [1.0, 100.0]
    release_delay_s: [0.001, 0.2]
    k3_mps2: [1.0, 100.0]

# tune --surfaces auto: the settings every surface shares (one value for the whole gain schedule),
# the controller running as a bike runs it (surface auto), scored on the training scenarios of
# all these surfaces at once. Genes are controller settings as above; params: their paths.
shared:
  surfaces: [dry, wet, snow, ice]
  genes: [slip_safety_net_hold_factor, slip_safety_net_factor, slip_safety_net_time_s,
          slip_safety_net_recover_factor, slip_release_gate_factor, friction_runaway_margin,
          slip_hold_low_speed_mps, slip_hold_low_speed_factor]
  params:
    slip_safety_net_hold_factor: bike.supervisor.net_hold_factor
    slip_safety_net_factor: bike.supervisor.net_slip_factor
    slip_safety_net_time_s: bike.supervisor.net_time_s
    slip_safety_net_recover_factor: bike.supervisor.net_recover_factor
    slip_release_gate_factor: bike.supervisor.release_gate_factor
    friction_runaway_margin: bike.friction.runaway_margin
    slip_hold_low_speed_mps: bike.supervisor.low_speed_mps
    slip_hold_low_speed_factor: bike.supervisor.low_speed_hold_factor
  bounds:
    slip_safety_net_hold_factor: [0.3, 1.0]
    slip_safety_net_factor: [1.0, 3.0]
    slip_safety_net_time_s: [0.0, 0.03]
    slip_safety_net_recover_factor: [0.2, 1.2]
    slip_release_gate_factor: [0.0, 0.9]
    friction_runaway_margin: [0.9, 1.15]
    slip_hold_low_speed_mps: [0.0, 8.0]
    slip_hold_low_speed_factor: [0.1, 1.0]

# tune --surfaces lift_off: the lift-off protection's thresholds (issue 11), one value for every
# surface, the controller as a bike runs it (surface auto, two-wheel model: the pitch-safe supply
# bound and pitch_over_penalty in the score), on the training scenarios of dry and wet, where the
# pitch limit g (1 - lambda) L / h_G binds. Bounds: hold below 0.5 x the limit gives away a third
# of the deceleration; above 1.3 it no longer protects (the bike tips at 1.0).
lift_off:
  surfaces: [dry, wet]
  genes: [lift_off_hold_fraction, lift_off_release_fraction, lift_off_rear_drop_mps2,
          lift_off_release_s]
  params:
    lift_off_hold_fraction: bike.supervisor.hold_fraction
    lift_off_release_fraction: bike.supervisor.release_fraction
    lift_off_rear_drop_mps2: bike.supervisor.rear_drop_mps2
    lift_off_release_s: bike.supervisor.lift_release_s
  bounds:
    lift_off_hold_fraction: [0.5, 1.0]
    lift_off_release_fraction: [0.7, 1.3]
    lift_off_rear_drop_mps2: [0.5, 10.0]
    lift_off_release_s: [0.005, 0.1]
  seed_with_base: true              # the thresholds of config/cbm.params.yaml (the hand-set
                                    # ones, until a run was shipped) are an individual of the
                                    # first generation
  # issue 11's flat acceptance as constrained training stops (the flat road is a training road,
  # as in bench/acceptance_bike.py; the test split is unchanged): each stop on the flat road, lever
  # step, on dry and wet, scored like the other training scenarios, plus `penalty` when it is
  # longer than bound_ratio_limit x its pitch-safe supply bound, pitches over or lifts the rear
  # more than fitness.rear_lift_limit_m. 50: after the CVaR (worst 5 of 22 per surface) and the
  # mean over the 2 surfaces one broken stop adds ~5 to the fitness, more than the ~2.4 the
  # unconstrained runs gained over the hand-set thresholds.
  flat_constraint:
    stops: [[25.0, 70.0], [45.0, 100.0]]  # [initial speed km/h, lever step bar]
    bound_ratio_limit: 1.05               # distance / pitch-safe supply bound
    penalty: 50.0

# Fitness of one candidate (smaller is better).
fitness:
  kind: stop_distance               # stop_distance: braking distance to the stop speed (thesis);
                                    # window_distance: distance covered within window_s
  window_s: 0.85                    # thesis table 3.3
  lock_penalty_m: 50.0              # added when the wheel locks (relaxed slip < -0.9 for > 50 ms)
  # robust: none (the default scenario of simulation.yaml only, fitness in metres) or, over the
  # training scenarios below, mean | worst | cvar of the per-scenario score
  #   d / supply bound + deep_slip_penalty * (time at deep slip) / (stop time)
  #                    + abs_off_penalty * max(0, d / ABS off - 1) (+ pitch_over_penalty)
  #                    (+ rear_lift_penalty if the rear wheel lifted more than rear_lift_limit_m)
  # deep slip: below -0.5 on dry and wet, below -0.9 on snow and ice (issue 10).
  # cvar: the mean of the worst cvar_fraction of the scenarios (see tuning.py for why).
  robust: cvar
  cvar_fraction: 0.2
  # per unit fraction of the stop (10 % at deep slip: +0.8). Round 2 measured 2.0 too weak:
  # locking candidates won (a locked wet or snow stop is barely longer than a modulated one)
  deep_slip_penalty: 8.0
  abs_off_penalty: 5.0              # per unit longer than ABS off (5 % longer: +0.25)
  pitch_over_penalty: 10.0          # a rider thrown over the bar (two-wheel model)
  rear_lift_penalty: 5.0            # a rear wheel lifted beyond issue 11's limit ...
  rear_lift_limit_m: 0.05           # ... of 5 cm (a pitch-over lifts it too: 10 + 5)
  cut_locked_after_s: 0.2           # hopeless candidates: cut once locked this long ...
  distance_cap_factor: 2.0          # ... or beyond this factor of max(ABS off, supply bound)

# Scenario distribution of the robust tuner (ebike_abs_tuner.scenario_distribution): each split
# is drawn with its own seed, per surface, reproducibly. The test split is never scored during
# the search: other sampling seed, road seeds from a disjoint range, road classes and lever rise
# times not in training, and issue 9's acceptance roads (flat, then acceptance_seeds seeds per
# class at 25 km/h and a 70 bar step). Ranges are [low, high].
scenarios:
  train:
    seed: 0
    per_surface: 20                 # issue 10: >= 20 scenarios per surface and candidate
    road_classes: [A, B, C]
    road_seeds: [0, 10000]          # profile seeds drawn from [low, high)
    lever_pressure_bar: [40.0, 100.0]
    lever_rise_time_s: [0.0, 0.3]
    initial_speed_kmh: [15.0, 45.0] # S-pedelecs reach 45 km/h
    mass_scale: [0.7, 1.3]          # bike + rider mass +-30 %
    mu_jump_probability: 0.25       # one jump to another surface (high->low or low->high) ...
    mu_jump_position_m: [0.5, 6.0]  # ... this far into the stop
  test:
    seed: 1
    per_surface: 20
    road_classes: [flat, A, B, C, D]  # flat and D: classes not in training
    road_seeds: [10000, 20000]        # never a training road
    lever_pressure_bar: [40.0, 100.0]
    lever_rise_time_s: [0.3, 0.6]     # slower lever pulls than in training
    initial_speed_kmh: [15.0, 45.0]
    mass_scale: [0.7, 1.3]
    mu_jump_probability: 0.25
    mu_jump_position_m: [0.5, 6.0]
    acceptance_classes: [A, B]        # plus issue 9's acceptance scenarios
    acceptance_seeds: 10
