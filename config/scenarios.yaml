# Scenario matrix of the braking_test main job (thesis section 3.3). Every run uses the scenario
# defaults of simulation.yaml (25 km/h, 70 bar step, stop at 8 km/h, ISO 8608 class A road) with
# the surface changed; ABS-on runs use the surface's entry of the gain table (cbm_gains.yaml).
braking_test:
  surfaces: [dry, wet, snow, ice]
  abs_modes: [on, off]
  reference_controller: oracle      # ideal peak-slip oracle per surface: the physical limit
  window_s: 0.85                    # thesis table 3.3 reports the distance covered in 0.85 s

# Thesis table 3.3: braking distance in 0.85 s of simulated time [m], for comparison.
thesis_table_3_3_m:
  dry:  {abs_on: 3.94, abs_off: 3.94}
  wet:  {abs_on: 4.22, abs_off: 4.50}
  snow: {abs_on: 5.44, abs_off: 5.45}
  ice:  {abs_on: 5.49, abs_off: 5.49}
