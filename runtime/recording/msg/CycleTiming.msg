# How one cycle went against the clock.
std_msgs/Header header   # stamp: the cycle's nominal time
uint64 cycle
int64 lateness_ns        # wake-up minus nominal start
int64 compute_ns         # the tracking compute
int64 cycle_ns           # read to record
bool missed_deadline     # the work ended after the next cycle's start
