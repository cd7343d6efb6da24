# CBM gain table in use: the default of the cbm node, simulate and braking_test (gain_table_file '').
# The bike controller schedules these entries on its friction estimate (surface auto).
# Still round 1's table (the same entries as cbm_gains_round1.yaml): GA-tuned for the round-1 CBM
# with the ideal sensor on one road (25 -> 8 km/h, 70 bar step, class A road, seed 0), written by:
#   tune --surfaces dry,wet,snow,ice --seed 0 --population 50 --generations 30 --output runs/tune-0
# Not re-tuned for the bike controller: round 2's GA runs on it (README "Tuning": robust CVaR,
# training split of ga.yaml, 16 x 6, seed 0) were not better on issue 9's held-out roads.
# The thesis's own table 3.4 is kept beside it in cbm_gains_thesis.yaml for comparison.
surfaces:
  dry:
    k1_mps2: 64.059
    k3_mps2: 64.059
    release_delay_s: 0.0547
    source: GA (ebike_abs_tuner tune)
    seed: 0
    fitness: 3.9389
  wet:
    k1_mps2: 17.599
    k3_mps2: 17.599
    release_delay_s: 0.1179
    source: GA (ebike_abs_tuner tune)
    seed: 0
    fitness: 4.1505
  snow:
    k1_mps2: 50.49
    k3_mps2: 50.49
    release_delay_s: 0.0856
    source: GA (ebike_abs_tuner tune)
    seed: 0
    fitness: 15.5452
  ice:
    k1_mps2: 39.858
    k3_mps2: 39.858
    release_delay_s: 0.0741
    source: GA (ebike_abs_tuner tune)
    seed: 0
    fitness: 57.7941
