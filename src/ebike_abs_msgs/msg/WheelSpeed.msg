# Wheel angular speed as the wheel-speed sensor measures it: the controller's only input.

std_msgs/Header header                # stamp: time the sample was taken (sensor clock)
uint64 step                           # sample index (the plant's control-period index in simulation)
float64 wheel_speed_radps             # measured wheel angular speed
bool valid                            # false when the sensor cannot give a speed (e.g. no edge yet)

# raw tone-wheel fields (zero in the ideal sensor mode)
uint32 teeth_per_revolution           # tooth count of the tone wheel
uint64 edge_count                     # tooth edges counted since start
float64 last_tooth_period_s           # time between the last two tooth edges
float64 time_since_last_edge_s        # time from the last tooth edge to the sample
