# CBM gain table in use (the cbm node's and the batch runner's default).
# Initially the thesis values of cbm_gains_thesis.yaml (table 3.4; dry = the wet gains, N/A in the
# thesis), to be replaced by the GA-tuned table (seed 0). Same format as cbm_gains_thesis.yaml;
# written by ebike_abs_controller.gain_table.save_gain_table.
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
