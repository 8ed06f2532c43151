# The transforms of a /tf (or /tf_static) message: ROS 2's tf2_msgs/msg/TFMessage, with the
# same package name, type name and definition, so a full ROS install's tools (tf2_ros,
# RViz, Foxglove, ros2 bag) read what AutoMerge publishes. Built only where no tf2_msgs
# exists (the PyPI wheels have none; scripts/setup.sh checks).
geometry_msgs/TransformStamped[] transforms
