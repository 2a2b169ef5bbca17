import pytest
import torch

torch.set_num_threads(1)


def pytest_collection_modifyitems(config, items):
    pass


@pytest.fixture(params=["cpu"] + (["cuda"] if torch.cuda.is_available() else []))
def device(request):
    return request.param


requires_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine")
