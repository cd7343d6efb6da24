# CBM gains per surface as published: thesis table 3.4 (GA-optimised, P1 + (R2 or R3)).
# k1_mps2: P1 threshold -omega_dot R > k1; k3_mps2: R3 threshold omega_dot R > k3 (the thesis
# reports k1 = k3); release_delay_s: R2 fixed delay after a release starts (the thesis's kappa_2).
# dry: the thesis gives N/A (ABS not triggered on dry asphalt within its 0.85 s run). This entry
# uses the wet gains, the lowest thresholds of the table: the most sensitive setting, so that an
# unexpected lock-up on a dry road is still caught rather than left to the rider.
surfaces:
  dry:
    k1_mps2: 16.38
    k3_mps2: 16.38
    release_delay_s: 0.001
    source: wet gains of thesis table 3.4 (N/A for dry in the thesis)
  wet:
    k1_mps2: 16.38
    k3_mps2: 16.38
    release_delay_s: 0.001
    source: thesis table 3.4
  snow:
    k1_mps2: 30.43
    k3_mps2: 30.43
    release_delay_s: 0.027
    source: thesis table 3.4
  ice:
    k1_mps2: 51.59
    k3_mps2: 51.59
    release_delay_s: 0.056
    source: thesis table 3.4
