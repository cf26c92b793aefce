"""How the node sizes its networks' threads: the setting, or one per core but one."""

from __future__ import annotations

from pcpnet_ros.ros.startup import network_threads


def test_zero_leaves_one_core_to_the_intake_and_kiss_icp() -> None:
    assert network_threads(0, 2) == 1
    assert network_threads(0, 16) == 15
    assert network_threads(0, 1) == 1  # never none
    assert network_threads(3, 2) == 3  # a setting is taken as it is
