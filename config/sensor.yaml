# Wheel-speed sensor of each wheel (front and rear: same settings, own noise seed).
# mode: tone_wheel (the default: a real sensor, speed from tooth-edge timing, quantised, with
# latency and edge-timing noise) or ideal (the thesis's clean signal: thesis comparison only).
mode: tone_wheel
sample_rate_hz: 1000.0              # one sample per control period
teeth_per_revolution: 48            # tone-wheel tooth count
edge_timer_resolution_s: 1.0e-6     # timestamp resolution of a tooth edge (1 MHz capture timer)
# Standard deviation of the tooth-edge time noise. 5 us is ~0.08 % of the tooth period at 25 km/h
# (6.6 ms with 48 teeth and R = 0.35 m) and ~0.02 % at 8 km/h (21 ms): the order of the phase
# jitter that Hall-effect wheel-speed sensor ICs state at a nominal air gap (about 0.1 % of the
# period), plus interrupt latency of the capture. At 25 km/h it alone makes the speed of one tooth
# period scatter by ~0.1 % (1.4 x 5 us / 6.6 ms). Tooth-pitch errors of the ring are not modelled.
edge_jitter_s: 5.0e-6
latency_s: 0.0                      # delay from measurement to output (whole sample periods)
speed_noise_radps: 0.0             # ideal mode: white noise on the speed (standard deviation)
