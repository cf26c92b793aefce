"""How the node sizes its networks' threads: the setting, or one per core but one."""

from __future__ import annotations

import os
from collections.abc import Iterator

import pytest
import torch

from pcpnet_ros.ros.node_settings import PredictorSettings
from pcpnet_ros.ros.startup import network_threads, open_models


def test_zero_leaves_one_core_to_the_intake_and_kiss_icp() -> None:
    assert network_threads(0, 2) == 1
    assert network_threads(0, 16) == 15
    assert network_threads(0, 1) == 1  # never none
    assert network_threads(3, 2) == 3  # a setting is taken as it is


@pytest.fixture
def torch_threads_restored() -> Iterator[None]:
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


@pytest.mark.usefixtures("torch_threads_restored")
def test_every_node_of_a_process_counts_the_cores_not_the_threads_set_before() -> None:
    settings = PredictorSettings(semantics=False)
    expected = network_threads(0, len(os.sched_getaffinity(0)))
    for _ in range(2):  # the second node of a process sees the first one's torch setting
        open_models(settings, lambda _: None, lambda _: None)
        assert torch.get_num_threads() == expected
    torch.set_num_threads(expected + 3)
    open_models(settings, lambda _: None, lambda _: None)
    assert torch.get_num_threads() == expected
