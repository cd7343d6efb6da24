# Wheel-speed sensor. mode: ideal (the thesis's clean signal) or tone_wheel (a real sensor:
# speed from tooth-edge timing, quantised, with latency and edge-timing noise).
mode: ideal
sample_rate_hz: 1000.0              # one sample per control period
teeth_per_revolution: 48            # tone-wheel tooth count
edge_timer_resolution_s: 1.0e-6     # timestamp resolution of a tooth edge
edge_jitter_s: 0.0                  # standard deviation of edge-time noise
latency_s: 0.0                      # delay from measurement to output (whole sample periods)
speed_noise_radps: 0.0             # ideal mode: white noise on the speed (standard deviation)
