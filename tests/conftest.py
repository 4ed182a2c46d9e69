import pytest
import torch

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.fixture(autouse=True)
def seeded():
    """Every test starts from the same state of torch's global generator: a test that draws from it
    (``torch.randn`` without a generator) gives the same numbers whatever ran before it."""
    torch.manual_seed(0)


@pytest.fixture(params=DEVICES)
def device(request):
    return torch.device(request.param)
