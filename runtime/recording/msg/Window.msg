# One self-window's features as the board computed them on chip.
int64 m00
int64 m10
int64 m01
int64 m20
int64 m11
int64 m02
uint32 flags        # window flags: 1 saturated, 2 lost, 4 masked, 8 reacquiring
bool has_frontier   # false: the board sent no frontier points (the four below are -1)
int32 f_max_u
int32 f_max_v
int32 f_min_u
int32 f_min_v
