import pytest
import torch

from cir.ops import backends

requires_native = pytest.mark.skipif(not backends()["native"], reason="native extension not built")


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
