"""pcpnet_ros: PCPNet LiDAR point-cloud prediction for ROS 2 Jazzy."""

__version__ = "0.1.0"
