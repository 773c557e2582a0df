# What the loop read from one pan-tilt head in one cycle.
std_msgs/Header header   # stamp: the cycle's nominal time; frame_id: VIEW_head
uint64 cycle
float64 stamp            # s, the run's clock: when the encoders were sampled
float64 pan_position     # rad
float64 pan_velocity     # rad/s
float64 tilt_position    # rad
float64 tilt_velocity    # rad/s
bool has_fault
string fault             # what the drive reports, when has_fault
