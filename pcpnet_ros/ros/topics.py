"""Topic names shared by the node and the tools that talk to it, importable without rclpy (a
command-line tool that only needs a default for an option must not load ROS)."""

from __future__ import annotations

__all__ = ["DEFAULT_TOPIC"]

DEFAULT_TOPIC = "/kitti/velo/pointcloud"
"""The predictor node's default input topic (KITTI's Velodyne point clouds)."""
