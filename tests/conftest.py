"""Fixtures shared by the test files."""

import pytest
import torch


@pytest.fixture
def one_thread():
    """One intra-op thread: these batches are tiny, and on a loaded 2-core machine torch's
    extra threads only add wake-up latency (a reduction over 6 x 4 values took 10 ms with 2)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
