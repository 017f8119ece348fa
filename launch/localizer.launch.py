"""ros2 launch gabl_ros localizer.launch.py prior:=PRIOR.npz [model:=MODEL_DIR] [publish_tf:=true] [qos_reliability:=reliable]

The localizer with config/localizer.yaml, for users with a full ROS 2 install (launch is not on PyPI).
"""
from pathlib import Path

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description():
    config = Path(get_package_share_directory("gabl_ros")) / "config" / "localizer.yaml"
    args = [
        DeclareLaunchArgument("prior", description="the patient's prior bundle (.npz), required"),
        DeclareLaunchArgument("model", default_value="", description="model folder ('' = the shipped one)"),
        DeclareLaunchArgument("publish_tf", default_value="false", description="broadcast ct -> the camera frame (the images' frame_id)"),
        DeclareLaunchArgument("qos_reliability", default_value="best_effort",
                              description="image QoS: best_effort (sensor data) or reliable"),
    ]
    node = Node(package="gabl_ros", executable="localizer", name="localizer", output="screen",
                parameters=[str(config), {name.name: LaunchConfiguration(name.name) for name in args}])
    return LaunchDescription([*args, node])
