# Braking scenario defaults (thesis chapter 3) and the integration settings of the plant.
control_period_s: 0.001             # controller / sensor / valve update period (1 kHz)
initial_speed_kmh: 25.0             # bike speed when the lever is pulled
lever_pressure_bar: 70.0            # rider's master pressure (thesis: 70 bar step)
lever_rise_time_s: 0.0              # 0 = step, as in the thesis
# rear lever (model two_wheel): pressure on the rear caliper, no ABS valves; 0 = no rear brake
rear_lever_pressure_bar: 0.0
rear_lever_rise_time_s: 0.0         # ramp time of the rear lever, 0 = step
stop_speed_kmh: 8.0                 # the thesis stops its simulations below 8 km/h
max_duration_s: 20.0                # an ice stop from 25 to 8 km/h takes ~12.3 s
road_class: A                       # ISO 8608 class A (urban), as in the thesis; or flat
surface: wet                        # default surface of a single run
seed: 0                             # road-profile and sensor-noise seed
rear_sensor: true                   # the bike has a rear wheel-speed sensor (false: front only)
# plant model: two_wheel (rear wheel, its load and lift-off, pitch about the front contact,
# pitch-over; issue 11) or single_wheel (the thesis's front-wheel model: thesis comparison)
model: two_wheel
# plant integration steps per control period, per surface; each was checked by halving the step
# (test_bike_dynamics.py::test_step_halving_converges, bench/bench_plant.py prints the table)
substeps_per_period:
  dry: 10
  wet: 10
  snow: 10
  ice: 4
