# One cycle's 3D estimate of the spheroid target.
std_msgs/Header header          # stamp: the estimate's time; frame_id: rig
uint64 cycle
float64 time                    # s, mean exposure time of the two frames
float64[3] position             # m, rig frame
float64 ray_gap                 # m, closest distance of the two viewing rays
float64[2] semi_axes            # m, (a_s along the axis, b_s), this pair alone
float64[3] axis_cam1            # unit symmetry axis, camera-1 frame, this pair alone
float64[3] filtered_axis        # unit symmetry axis, rig frame, low-passed
float64[2] filtered_semi_axes   # m, low-passed
uint32 filtered_samples
float64[4] centroids_px         # u1 v1 u2 v2 of the two views' ellipses
bool has_covariance             # the newest first-order covariance (the fields below)
float64 covariance_time         # s, time of the estimate it was computed for
float64[3] covariance_position  # m, that estimate's position
float64[9] position_covariance  # m^2, row-major 3 x 3, rig frame
