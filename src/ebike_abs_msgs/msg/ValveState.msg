# Physical state of the modulator's two solenoid valves, after switching-rate limits and delays.

std_msgs/Header header                # stamp: time the state applies from
uint64 step                           # step of the command this state answers
uint8 command                         # the ValveCommand constant last received
bool hold_valve_open                  # normally open inlet valve between lever and caliper
bool release_valve_open               # normally closed outlet valve between caliper and accumulator
builtin_interfaces/Time hold_valve_last_switch      # when the hold valve last changed state
builtin_interfaces/Time release_valve_last_switch   # when the release valve last changed state
uint32 switch_count                   # valve state changes since start (both valves)
uint32 refused_switch_count           # commanded changes delayed by the switching-rate limit
bool fail_safe                        # de-energised (hold open, release closed): no command in time
