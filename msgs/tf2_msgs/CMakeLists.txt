cmake_minimum_required(VERSION 3.16)
project(tf2_msgs)

# Only the message AutoMerge publishes (/tf); ROS's tf2_msgs also has TF2Error, the
# FrameGraph service and the LookupTransform action, which nothing here uses.
find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(geometry_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/TFMessage.msg"
  DEPENDENCIES geometry_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
