# ROS 2 parameters of the `valve_actuator` node:
#   ros2 run ebike_abs_plant valve_actuator --ros-args --params-file valve_actuator.params.yaml
# The valve timing (max_switch_rate_hz, hold_close_delay_s, hold_open_delay_s,
# release_open_delay_s, release_close_delay_s) defaults to config/valves.yaml: set it here only to
# override that.
/**:
  ros__parameters:
    use_sim_time: true              # the plant's /clock (lock-step simulation); false on a bike
    # modulator fail-safe, wall-clock mode (use_sim_time false) only: no valid command for this
    # long de-energises both valves (hold open, release closed: plain rider braking)
    command_timeout_s: 0.010
