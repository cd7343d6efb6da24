# ROS 2 parameters of the `plant` node:
#   ros2 run ebike_abs_plant plant --ros-args --params-file plant.params.yaml
# The scenario parameters (surface, road_class, seed, initial_speed_kmh, lever_pressure_bar,
# lever_rise_time_s, stop_speed_kmh, max_duration_s, model: two_wheel | single_wheel,
# rear_lever_pressure_bar and rear_lever_rise_time_s (the rear brake, two_wheel only), and
# mu_jumps, e.g. "2.0:ice,6.0:wet") default to config/simulation.yaml and the
# physics comes from bike.yaml, tyres.yaml and road.yaml: set them here only to override those.
/**:
  ros__parameters:
    mode: lockstep                  # lockstep (deterministic handshake) or realtime (wall clock)
    lockstep_timeout_s: 10.0        # wall-clock time without progress before failing (exit 1)
    retransmit_period_s: 0.02       # wall-clock period of re-sending a state still unanswered
    autostart: true                 # false: wait for the ~/start service (std_srvs/Trigger)
    wait_for_subscribers: 1         # plant/state subscriptions to wait for before step 0
    exit_on_finish: false           # shut down once the episode has finished
    start_timeout_s: 300.0          # wall-clock wait without an episode (no ~/start) before exit 1
    # QoS of plant/state: true, in lockstep mode: RELIABLE keep-last 5000 (a recorder, adapting to
    # the offered QoS, writes every state; best-effort subscribers still match); false, and always
    # in realtime mode: DESIGN.md's sensor-data QoS (best effort, keep-last 5)
    reliable_streams: true
    time_offset_s: 0.0              # simulated time of step 0
