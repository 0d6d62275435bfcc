import pytest
import torch

from cir.ops import backends

requires_native = pytest.mark.skipif(not backends()["native"], reason="native extension not built")


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


@pytest.fixture(scope="module")
def one_torch_thread():
    """One torch thread for a module: the CI machine's two cores are shared, and
    OpenMP threads spin-waiting against other work slow the refinement loop down."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def synth_dataset(tmp_path_factory, name: str, **kwargs):
    """A tiny synthetic BOP dataset in a fresh temporary folder (quiet; kwargs go to cir.data.synth.generate)."""
    from cir.data.bop import BopDataset
    from cir.data.synth import generate

    root = tmp_path_factory.mktemp(name)
    generate(root, scenes=1, progress=False, **kwargs)
    return BopDataset(root)
