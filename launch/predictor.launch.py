"""Launch the pcpnet_ros predictor (apt-installed ROS 2 Jazzy).

    ros2 launch pcpnet_ros predictor.launch.py input_topic:=/points model_path:=/models/pcpnet.pt
    ros2 launch pcpnet_ros predictor.launch.py params_file:=my_predictor.yaml

params_file: the parameter file (default: the installed config/predictor.yaml; copy it to change
device, precision...). input_topic and model_path, when given, override whatever the file says,
however it names the node. dds_profile: the Fast DDS profile of the node's process (default: the
shipped large-data profile; empty: the environment's, else the shipped one).
"""

from pathlib import Path

from ament_index_python.packages import get_package_share_directory
from launch import LaunchContext, LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch_ros.actions import Node

PACKAGE = "pcpnet_ros"
OVERRIDES = ("input_topic", "model_path")
PROFILE_VARIABLES = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")


def _predictor(context: LaunchContext) -> list[Node]:
    """The node, with the chosen arguments as `-p` overrides: they win over the parameter file
    however it names the node (a parameter dict would not: launch_ros writes it for `/**`, and a
    file's node-specific entry beats a wildcard one)."""
    arguments = context.launch_configurations
    overrides = [
        item
        for name in OVERRIDES
        if arguments.get(name)
        for item in ("-p", f"{name}:={arguments[name]}")
    ]
    profile = arguments.get("dds_profile", "")
    return [
        Node(
            package=PACKAGE,
            executable="predictor",
            name="pcpnet_predictor",
            output="screen",
            parameters=[arguments["params_file"]],
            ros_arguments=overrides,
            additional_env=dict.fromkeys(PROFILE_VARIABLES, profile) if profile else {},
        )
    ]


def generate_launch_description() -> LaunchDescription:
    """Arguments params_file, input_topic, model_path, dds_profile; then the predictor."""
    share = Path(get_package_share_directory(PACKAGE))
    return LaunchDescription(
        [
            DeclareLaunchArgument(
                "params_file",
                default_value=str(share / "config" / "predictor.yaml"),
                description="parameter file of the predictor",
            ),
            DeclareLaunchArgument(
                "input_topic",
                default_value="",
                description="PointCloud2 topic; overrides the parameter file when given",
            ),
            DeclareLaunchArgument(
                "model_path",
                default_value="",
                description="TorchScript model; overrides the parameter file when given",
            ),
            DeclareLaunchArgument(
                "dds_profile",
                default_value=str(share / "config" / "fastdds_large_data.xml"),
                description="Fast DDS profile for the node ('' = the environment's)",
            ),
            OpaqueFunction(function=_predictor),
        ]
    )
