"""Network sizes for fast model tests."""

from pcpnet_ros.model.config import PCPNetConfig
from pcpnet_ros.range_image import SensorGeometry

TINY = PCPNetConfig(
    channels=(4,),
    skip_if_channel_size=(),
    transformer_h_layers=1,
    transformer_w_layers=1,
    feedforward=32,
    geometry=SensorGeometry(16, 128, 3.0, -25.0, 1.0, 85.0),
)
"""No encoder DownBlocks at a small 16 x 128 geometry, for fast tests."""

TINY_TRAINING_SPEC = "sim:seed=0,scans=14"
"""The drive the `tiny_conditioned_checkpoint` fixture trains on (five windows)."""
