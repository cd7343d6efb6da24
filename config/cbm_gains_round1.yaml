# Round-1 CBM gain table (frozen copy of cbm_gains.yaml as shipped in round 1): the gains of
# `mode: thesis` (table 3.1 alone, fixed surface), which reproduces round 1 exactly.
# GA-tuned in this model (25 -> 8 km/h, 70 bar step, class A road, seed 0), written by:
#   tune --surfaces dry,wet,snow,ice --seed 0 --population 50 --generations 30 --output runs/tune-0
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
