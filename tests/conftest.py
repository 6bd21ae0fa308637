"""Test-session setup: passive OpenMP waiting (set before torch loads), as the CLI does, so timing-bound tests
(the one-minute overfit) are not starved by spinning threads on a shared machine; shared fixtures."""

import os

import pytest

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
# tests never depend on what catalogues this machine has installed: `synth --style auto` is procedural unless a
# test points SEQPLANES_ASSETS (or --assets) at the tiny catalogue it writes itself (tests/_catalog_fixture.py)
os.environ["SEQPLANES_ASSETS"] = "none"
# nor write models into this machine's cache (tests/test_synth_assets.py points it at a temporary folder)
os.environ["SEQPLANES_MODEL_CACHE"] = "off"


@pytest.fixture(scope="session")
def tiny_catalog(tmp_path_factory):
    """Path of the tiny Sweet Home 3D catalogue archive the tests write (tests/_catalog_fixture.py)."""
    from _catalog_fixture import write_tiny_catalog

    return write_tiny_catalog(tmp_path_factory.mktemp("catalog"))


@pytest.fixture
def one_thread():
    """torch on one thread for the test: small tensors on a shared 2-core machine run faster without OpenMP
    contention (measured 5x faster)."""
    import torch  # here, not at the top: the environment above must be set before torch loads

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
