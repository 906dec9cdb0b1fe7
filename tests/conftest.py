import pytest
import torch


@pytest.fixture
def gen():
    """A seeded generator: every randomised test is reproducible."""
    return torch.Generator().manual_seed(20001)


@pytest.fixture(autouse=True)
def _restore_threads():
    n = torch.get_num_threads()
    yield
    torch.set_num_threads(n)
