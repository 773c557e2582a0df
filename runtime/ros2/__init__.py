"""ROS 2 without a ROS installation: a run's topics published in rmw_zenoh's wire format (docs/ros2.md)."""
