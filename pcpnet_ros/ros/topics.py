"""Topic names shared by the node and the tools that talk to it, importable without rclpy (a
command-line tool that only needs a default for an option must not load ROS)."""

from __future__ import annotations

__all__ = ["DEFAULT_TOPIC", "OUTPUT_NAMESPACE"]

DEFAULT_TOPIC = "/kitti/velo/pointcloud"
"""The predictor node's default input topic (KITTI's Velodyne point clouds)."""

OUTPUT_NAMESPACE = "pcpnet"
"""The node's outputs are relative names (pcpnet/future_cloud_t<k>): a node started in a
namespace keeps its outputs apart from another predictor's."""
