# Scenario matrix of the braking_test main job (thesis section 3.3). Every run uses the scenario
# defaults of simulation.yaml (25 km/h, 70 bar step, stop at 8 km/h, ISO 8608 class A road) with
# the surface changed; ABS-on runs use the surface's entry of the gain table (cbm_gains.yaml).
braking_test:
  surfaces: [dry, wet, snow, ice]
  abs_modes: [on, off]
  reference_controller: oracle      # ideal peak-slip oracle per surface: the physical limit
  window_s: 0.85                    # thesis table 3.3 reports the distance covered in 0.85 s
  model: two_wheel                  # plant model of the surface runs; single_wheel: the thesis's
  # Extra scenarios, each run with ABS on and off (no oracle) after the surface runs (not with
  # --surfaces). A name holds no bare surface word (the thesis table reads surfaces from run
  # labels). Keys: surface, initial_speed_kmh, lever_pressure_bar, mu_jumps, model, road_class.
  extra:
    # mu-jumps (issue 9): the surface changes 2 m after the lever is pulled (~0.3 s)
    - {name: mujump-wet2ice-2m, surface: wet, mu_jumps: [[2.0, ice]]}
    - {name: mujump-ice2wet-2m, surface: ice, mu_jumps: [[2.0, wet]]}
    # rear-wheel lift-off (issue 11): the front brake alone exceeds the 7.35 m/s^2 pitch limit.
    # 25 km/h with 70 bar on dry and wet are the surface runs above (model two_wheel).
    - {name: liftoff-dry45-100bar, surface: dry, initial_speed_kmh: 45.0, lever_pressure_bar: 100.0}
    - {name: liftoff-wet45-100bar, surface: wet, initial_speed_kmh: 45.0, lever_pressure_bar: 100.0}

# Thesis table 3.3: braking distance in 0.85 s of simulated time [m], for comparison.
thesis_table_3_3_m:
  dry:  {abs_on: 3.94, abs_off: 3.94}
  wet:  {abs_on: 4.22, abs_off: 4.50}
  snow: {abs_on: 5.44, abs_off: 5.45}
  ice:  {abs_on: 5.49, abs_off: 5.49}
