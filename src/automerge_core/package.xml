<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>automerge_core</name>
  <version>0.1.0</version>
  <description>AutoMerge algorithms as a pure Python library (no ROS imports).</description>
  <maintainer email="maintainers@automerge.dev">AutoMerge maintainers</maintainer>
  <license>Apache-2.0</license>

  <!-- The Python dependencies of setup.py (install_requires), by rosdep key where one exists;
       rosbags, kiss-icp and zstandard come from pip (requirements.lock), as do the extras torch and open3d. -->
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>gtsam</exec_depend>
  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
