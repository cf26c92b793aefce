"""Launch the pcpnet_ros predictor with a parameter file (apt-installed ROS 2 Jazzy).

    ros2 launch pcpnet_ros predictor.launch.py input_topic:=/points params_file:=my_predictor.yaml

params_file defaults to the installed config/predictor.yaml; copy it to set model_path, device...
"""

from pathlib import Path

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

PACKAGE = "pcpnet_ros"
DEFAULT_TOPIC = "/kitti/velo/pointcloud"


def generate_launch_description() -> LaunchDescription:
    """The predictor node with its parameter file and the input topic remapped."""
    parameters = Path(get_package_share_directory(PACKAGE)) / "config" / "predictor.yaml"
    input_topic = LaunchConfiguration("input_topic")
    return LaunchDescription(
        [
            DeclareLaunchArgument("input_topic", default_value=DEFAULT_TOPIC),
            DeclareLaunchArgument("params_file", default_value=str(parameters)),
            Node(
                package=PACKAGE,
                executable="predictor",
                name="pcpnet_predictor",
                output="screen",
                parameters=[LaunchConfiguration("params_file")],
                remappings=[(DEFAULT_TOPIC, input_topic)],
            ),
        ]
    )
