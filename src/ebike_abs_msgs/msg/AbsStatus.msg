# Controller status, published at a low rate (default 50 Hz).

uint8 PHASE_PASSIVE=0                 # below the minimum active wheel speed: rider braking only
uint8 PHASE_APPLY=1
uint8 PHASE_RELEASE=2
uint8 PHASE_HOLD=3
uint8 PHASE_FAULT=4                   # fail-safe: APPLY (plain rider braking) until the fault clears

uint8 FAULT_NONE=0
uint8 FAULT_SENSOR_TIMEOUT=1          # no wheel-speed sample for longer than the timeout
uint8 FAULT_INVALID_SAMPLE=2          # NaN, inf or negative wheel speed
uint8 FAULT_OUT_OF_ORDER=3            # sample stamped earlier than the previous one
uint8 FAULT_IMPLAUSIBLE_SAMPLE=5      # wheel speeds that no wheel can reach, persisting
uint8 FAULT_DEADLINE_MISSED=6         # commands persistently later than the deadline

uint8 RELEASE_CAUSE_NONE=0            # no release yet
uint8 RELEASE_CAUSE_P_BOUNDARY=1      # the selected CBM prediction boundary (table 3.1)
uint8 RELEASE_CAUSE_SLIP_SAFETY_NET=2 # estimated slip beyond its threshold for its time
uint8 RELEASE_CAUSE_LIFT_OFF=3        # rear-wheel lift-off protection

std_msgs/Header header
uint8 phase
uint8 fault_code
string fault_text
string surface                        # gain-table entry in use
float64 wheel_speed_radps             # last accepted measurement
float64 wheel_deceleration_mps2       # -d(omega)/dt * R as estimated (positive when braking)
float64 wheel_jerk_radps3             # d2(omega)/dt2 as estimated
uint32 release_count                  # RELEASE phases entered since start
uint32 rejected_sample_count          # samples refused (invalid or out of order)
uint8 last_command                    # ValveCommand constant last published

# bike controller (mode bike; NaN or empty where a quantity is not estimated)
string mode                           # bike | thesis
bool rear_reference                   # true: reference speed from the rear wheel; false: front-only bound
float64 friction_estimate             # estimated peak friction coefficient of the road
float64 reference_speed_mps           # estimated bike speed
float64 slip_estimate                 # (omega R - v_ref) / v_ref, negative when braking
float64 bike_deceleration_mps2        # -d(v_ref)/dt (positive when braking)
uint8 last_release_cause              # RELEASE_CAUSE_*
bool lift_off_protection_active       # the lift-off protection limits the front pressure now
uint32 implausible_sample_count       # samples rejected by the plausibility gate
uint32 deadline_miss_count            # commands later than the deadline
