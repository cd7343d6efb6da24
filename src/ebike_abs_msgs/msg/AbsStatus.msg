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
