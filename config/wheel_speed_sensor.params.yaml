# ROS 2 parameters of the `wheel_speed_sensor` node:
#   ros2 run ebike_abs_plant wheel_speed_sensor --ros-args --params-file wheel_speed_sensor.params.yaml
# The sensor model (mode, sample_rate_hz, teeth_per_revolution, edge_timer_resolution_s,
# edge_jitter_s, latency_s, speed_noise_radps; the same for both wheels) defaults to
# config/sensor.yaml, `seed` (the front sensor's; the rear one's is derived from it) and
# `rear_sensor` (publish rear_wheel/speed before wheel/speed; read-only) to config/simulation.yaml:
# set them here only to override those.
/**:
  ros__parameters:
    use_sim_time: true              # the plant's /clock (lock-step simulation)
    # QoS of wheel/speed (read-only): true: RELIABLE keep-last 5000, for a plant in lockstep mode (a
    # recorder, adapting to the offered QoS, writes every sample; best-effort subscribers such as
    # the cbm node still match); false: DESIGN.md's sensor-data QoS, for a plant in realtime mode
    reliable_streams: true
