"""Test-session setup: passive OpenMP waiting (set before torch loads), as the CLI does, so timing-bound tests
(the one-minute overfit) are not starved by spinning threads on a shared machine; shared fixtures."""

import os

import pytest

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


@pytest.fixture
def one_thread():
    """torch on one thread for the test: small tensors on a shared 2-core machine run faster without OpenMP
    contention (measured 5x faster)."""
    import torch  # here, not at the top: the environment above must be set before torch loads

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
