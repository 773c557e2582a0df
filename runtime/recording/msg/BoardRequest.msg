# What the loop sent to one board in one cycle.
std_msgs/Header header   # stamp: the cycle's nominal time; frame_id: VIEW_camera
uint64 cycle
bool reacquire           # reset the self-window to the whole frame
bool has_mask            # a 3D self-window mask for the next frame (the fields below)
float64[2] epipole       # px
float64[3] line1         # a b c of a u + b v + c = 0, px
float64[3] line2
uint8 dilation_px
