"""The package's layering: no module imports from a layer above its own; fixtures stay out of `import cir`."""
import ast
import os
import subprocess
import sys

import pytest

import cir

ROOT = os.path.dirname(cir.__file__)
# lower number = lower layer; a module may import from its own layer or below
LAYERS = {
    "geometry": 0, "render": 0, "_native": 0, "io": 0,
    "ops": 1, "data": 1, "correspondence": 1, "distributed": 2, "dataset_run": 2,
    "model": 2, "eval": 2,
    "refine": 3,
    "estimate": 4, "train": 4, "testing": 4, "track": 4,  # the Estimator runs a Refiner; the Tracker both
    "cli": 5, "demo": 5, "__init__": 5, "__main__": 5,
}


def _top(module_file: str) -> str:
    rel = os.path.relpath(module_file, ROOT)
    return rel.split(os.sep)[0].removesuffix(".py")


def _imports(path: str):
    """(line, top-level cir package imported) of every import in the file, function-local ones included."""
    tree = ast.parse(open(path, encoding="utf-8").read(), path)
    package = os.path.relpath(os.path.dirname(path), os.path.dirname(ROOT)).split(os.sep)  # e.g. ["cir", "refine"]
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                parts = base + (node.module.split(".") if node.module else [])
                names = [parts + [a.name] for a in node.names] if len(parts) == 1 else [parts]
            else:
                names = [node.module.split(".")] if node.module else []
            for parts in names:
                if parts[0] == "cir" and len(parts) > 1:
                    yield node.lineno, parts[1]
        elif isinstance(node, ast.Import):
            for a in node.names:
                parts = a.name.split(".")
                if parts[0] == "cir" and len(parts) > 1:
                    yield node.lineno, parts[1]


def _modules():
    for folder, _, files in os.walk(ROOT):
        for f in files:
            if f.endswith(".py"):
                yield os.path.join(folder, f)


def test_every_top_level_part_has_a_layer():
    tops = {_top(p) for p in _modules()}
    assert tops <= set(LAYERS), tops - set(LAYERS)


def test_no_module_imports_from_a_layer_above_it():
    upward = []
    for path in _modules():
        own = LAYERS[_top(path)]
        for line, imported in _imports(path):
            if LAYERS.get(imported, -1) > own:
                upward.append(f"{os.path.relpath(path, ROOT)}:{line} imports cir.{imported}")
    assert not upward, "\n".join(upward)


def _is_cli(path: str) -> bool:
    name = os.path.basename(path).removesuffix(".py")
    return name == "cli" or name.startswith("cli_") or name == "__main__"


def _imported_modules(path: str):
    """(line, dotted cir module) of every import in the file, function-local ones included."""
    tree = ast.parse(open(path, encoding="utf-8").read(), path)
    package = os.path.relpath(os.path.dirname(path), os.path.dirname(ROOT)).split(os.sep)
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            base = package[: len(package) - node.level + 1] if node.level else []
            parts = base + (node.module.split(".") if node.module else [])
            for a in node.names:
                yield node.lineno, ".".join(parts + [a.name])
                yield node.lineno, ".".join(parts)
        elif isinstance(node, ast.Import):
            for a in node.names:
                yield node.lineno, a.name


def test_library_code_never_imports_a_command_line_module():
    found = []
    for path in _modules():
        if _is_cli(path):
            continue
        for line, module in _imported_modules(path):
            last = module.split(".")[-1]
            if module.startswith("cir.") and (last == "cli" or last.startswith("cli_")):
                found.append(f"{os.path.relpath(path, ROOT)}:{line} imports {module}")
    assert not found, "\n".join(sorted(set(found)))


def test_the_cli_check_sees_a_library_module_importing_a_command(tmp_path, monkeypatch):
    bad = tmp_path / "cir" / "train"
    bad.mkdir(parents=True)
    (bad / "validate.py").write_text("def f():\n    from ..refine.cli_refine import refine_estimates\n")
    monkeypatch.setattr(sys.modules[__name__], "ROOT", str(tmp_path / "cir"))
    assert (2, "cir.refine.cli_refine") in set(_imported_modules(str(bad / "validate.py")))
    assert not _is_cli(str(bad / "validate.py")) and _is_cli("cir/estimate/cli_estimate.py")


def test_the_layer_check_sees_an_upward_import(tmp_path, monkeypatch):
    # a check that can fail: a model module importing the refine layer is caught
    bad = tmp_path / "cir" / "model"
    bad.mkdir(parents=True)
    (bad / "x.py").write_text("def f():\n    from ..refine import loop\n")
    monkeypatch.setattr(sys.modules[__name__], "ROOT", str(tmp_path / "cir"))
    assert list(_imports(str(bad / "x.py"))) == [(2, "refine")]


def test_import_cir_loads_no_fixtures_and_the_oracle_registers_with_cir_testing():
    code = ("import sys, cir; cir.Refiner; cir.Objects\n"
            "assert not [m for m in sys.modules if m.startswith('cir.testing')], 'fixtures imported'\n"
            "from cir.refine.estimators import make_estimator\n"
            "try:\n    make_estimator('oracle', true_poses=[[[1.0]]])\nexcept ValueError as e:\n"
            "    assert 'unknown estimator' in str(e)\nelse:\n    raise AssertionError('oracle without cir.testing')\n"
            "import cir.testing, torch\n"
            "est = make_estimator('oracle', true_poses=torch.eye(4)[None])\n"
            "assert type(est).__name__ == 'OracleEstimator'\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr


def test_make_estimator_names_the_registered_ones():
    from cir.refine.estimators import make_estimator

    with pytest.raises(ValueError, match="unknown estimator 'raft'; registered: .*dis.*network"):
        make_estimator("raft")


def test_synth_and_a_bare_import_do_not_load_torch():
    """cir synth needs numpy, trimesh and the renderer only: importing torch would cost it a second."""
    code = ("import sys, cir, cir.data.synth, cir.data.objects, cir.geometry.symmetry; "
            "assert 'torch' not in sys.modules, 'torch imported'; "
            "cir.geometry.se3_inv; assert 'torch' in sys.modules")  # and the torch parts still load on use
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr[-2000:]
