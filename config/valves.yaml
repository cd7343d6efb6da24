# Hydraulic modulator valves: thesis section 2.5.
max_switch_rate_hz: 50.0            # each valve changes state at most this often (min 1/f between changes)
hold_close_delay_s: 0.003           # hold (inlet) valve closing time
hold_open_delay_s: 0.0              # not given in the thesis
release_open_delay_s: 0.001         # release (outlet) valve opening time
release_close_delay_s: 0.0          # not given in the thesis
