"""rosbag2 bags: the pinned message types and conversions (`messages`), KITTI sequences written
as bags (`kitti`). Reading bags as scans is `pcpnet_ros.sources.bag`. Errors are `BagError`."""

from pcpnet_ros.bags.errors import BagError

__all__ = ["BagError"]
