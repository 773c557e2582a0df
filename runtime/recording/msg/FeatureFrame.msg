# What the loop read from one board in one cycle: a feature frame, or none.
std_msgs/Header header   # stamp: the cycle's nominal time on the run's clock; frame_id: VIEW_camera
uint64 cycle             # the loop's cycle index
bool present             # false: no new frame this cycle (frame_id, exposure_time 0, no windows)
int64 frame_id
float64 exposure_time    # s, the run's clock
Window[] windows
