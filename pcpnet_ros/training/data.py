"""The former home of PCPNet's training data, now training/pcpnet/data.py: these names stay
importable from here for the modules that still name it."""

from pcpnet_ros.training.pcpnet.data import WindowSet, cached_source, network_input

__all__ = ["WindowSet", "cached_source", "network_input"]
