import pytest
import torch

import torch_svdjac


@pytest.fixture
def gen():
    """A seeded generator: every randomised test is reproducible."""
    return torch.Generator().manual_seed(20001)


@pytest.fixture(autouse=True)
def _restore_threads():
    n = torch.get_num_threads()
    yield
    torch.set_num_threads(n)


@pytest.fixture(autouse=True, params=["auto", "lapack"])
def kernel_path(request):
    """Every test runs on both CPU paths: fused small-matrix kernels and LAPACK + BLAS."""
    before = torch_svdjac.get_path()
    torch_svdjac.set_path(request.param)
    yield request.param
    torch_svdjac.set_path(before)
