# Command from the ABS controller to the hydraulic modulator.

uint8 APPLY=0                         # hold valve open, release valve closed: pressure follows the lever
uint8 HOLD=1                          # both valves closed: caliper pressure held
uint8 RELEASE=2                       # hold valve closed, release valve open: pressure falls

std_msgs/Header header                # stamp: time of the wheel-speed sample the command answers
uint64 step                           # step of that wheel-speed sample
uint8 command                         # APPLY, HOLD or RELEASE
