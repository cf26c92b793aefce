"""rosbag2 bags: the pinned message types and conversions (`messages`). Reading bags as scans is
`pcpnet_ros.sources.bag`, writing KITTI sequences as bags `pcpnet_ros.kitti_to_bag`. Errors are
`BagError`."""

from pcpnet_ros.bags.errors import BagError

__all__ = ["BagError"]
