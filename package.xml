<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>gabl_ros</name>
  <version>0.1.0</version>
  <description>GABL: geometry-aware camera localization for bronchoscopy. A real-time ROS 2 node that
    publishes the bronchoscope camera pose in the CT frame from video alone, plus the airway prior
    builder, a virtual bronchoscopy simulator, training and ONNX export.</description>
  <maintainer email="dev@gabl-ros.invalid">gabl_ros developers</maintainer>
  <license>Apache-2.0</license>

  <!-- What the node, replay, record and the launch file import at run time (rosdep keys). The PyPI-only
       ones (onnxruntime, rosbags, and the offline tools' torch, trimesh, pyrender) are in
       requirements.txt: `make setup` installs them into .venv. -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>tf2_ros_py</exec_depend>   <!-- the Python tf2_ros module (publish_tf) -->
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-networkx</exec_depend>
  <exec_depend>python3-opencv</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
