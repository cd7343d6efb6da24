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

# Search space (thesis section 3.1.1: P1 threshold k1, R2 fixed delay, R3 threshold k3).
search:
  tie_k1_k3: true                   # thesis table 3.4 reports k1 = k3: tune them as one gene
  bounds:                           # [lower, upper]
    k1_mps2: [1.0, 100.0]
    release_delay_s: [0.001, 0.2]
    k3_mps2: [1.0, 100.0]

# Fitness of one candidate (smaller is better).
fitness:
  kind: stop_distance               # stop_distance: braking distance to the stop speed (thesis);
                                    # window_distance: distance covered within window_s
  window_s: 0.85                    # thesis table 3.3
  lock_penalty_m: 50.0              # added when the wheel locks (relaxed slip < -0.9 for > 50 ms)
