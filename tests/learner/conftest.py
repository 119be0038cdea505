"""Learner tests run torch on one thread: on a small shared machine, two contended intra-op threads made
the small MLP here about 15 times slower than one."""

import pytest
import torch


@pytest.fixture(autouse=True, scope="session")
def _one_torch_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
