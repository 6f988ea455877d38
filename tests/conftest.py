"""Suite-wide settings."""

import pytest
import torch as th


@pytest.fixture(autouse=True)
def one_torch_thread():
    """One torch thread for every test: on a loaded 2-core machine, small ops on two OpenMP threads stall
    (up to 100x slower) while the other core is busy. train() sets its own count, so restore it after."""
    threads = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(threads)
