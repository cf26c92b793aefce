"""The ROS 2 shell: nodes, parameters, QoS, publishers. The only place that imports rclpy."""
