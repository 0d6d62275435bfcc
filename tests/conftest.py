import os

import pytest
import torch

from cir.ops import backends

# Tests of the native kernels. Without the extension they are skipped, except
# in CI (CI=true), where the extension must have been built: there they error.
requires_native = pytest.mark.requires_native


def pytest_configure(config):
    config.addinivalue_line("markers", "requires_native: needs cir's native extension (an error in CI without it)")


def pytest_runtest_setup(item):
    if item.get_closest_marker("requires_native") is None or backends()["native"]:
        return
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail("cir's native extension is not built, and CI=true requires it", pytrace=False)
    pytest.skip("native extension not built")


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
    generate(root, **{"scenes": 1, "progress": False, **kwargs})
    return BopDataset(root)


def load_benchmark(name: str):
    """A script of benchmarks/ as a module (its own helpers such as _report importable while it loads)."""
    import importlib.util
    import sys

    folder = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks")
    sys.path.insert(0, folder)
    try:
        spec = importlib.util.spec_from_file_location(name, os.path.join(folder, f"{name}.py"))
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    finally:
        sys.path.remove(folder)
    return module
