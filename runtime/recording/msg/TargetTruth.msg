# The simulator's true target at one time (never seen by the tracker).
std_msgs/Header header   # stamp: time; frame_id: rig
float64 time             # s, the run's clock
float64[3] position      # m, rig frame
float64[3] axis          # unit symmetry axis, rig frame
float64[2] semi_axes     # m
