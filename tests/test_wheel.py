"""``pip wheel .`` builds a wheel that a user can install: the native extension and the shipped weights are
in it, and ``cir`` runs from a fresh venv outside the source tree.

The fresh venv sees this environment's site-packages (through a .pth file) for the dependencies only,
so the test downloads nothing; cir itself comes from the wheel (the script checks where it imports from).
"""
import glob
import os
import subprocess
import sys
import sysconfig
import textwrap

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

SCRIPT = textwrap.dedent("""
    import os, sys
    import numpy as np
    import cir
    from cir.data.synth import generate
    from cir.data.bop import BopDataset
    from cir.data.perturb import perturbed_ground_truth

    venv = sys.argv[1]
    assert os.path.realpath(cir.__file__).startswith(os.path.realpath(venv)), cir.__file__
    import cir._native  # the compiled kernels came with the wheel
    root = generate(os.path.join(os.getcwd(), "ds"), scenes=1, images=1, seed=5, width=320, height=240,
                    num_procedural=2, objects_per_image=(2, 2), progress=False).root
    ds = BopDataset(root)
    image = ds.image(1, 0)
    init = perturbed_ground_truth(ds, seed=0)
    objects = cir.Objects(ds.load_objects())
    ref = cir.Refiner(objects=objects, preset="fast")  # the shipped weights, from the wheel
    out = ref.refine(image.rgb(), image.depth(), image.K, [e.obj_id for e in init], np.stack([e.pose for e in init]))
    assert out.poses.shape == (2, 4, 4) and np.isfinite(out.poses).all()
    print("refined", ref.name, len(out.poses))
""")


def _site_packages() -> list[str]:
    paths = {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]}
    return sorted(p for p in paths if os.path.isdir(p))


def test_the_wheel_installs_and_refines_outside_the_source_tree(tmp_path):
    wheels = tmp_path / "wheels"
    build = subprocess.run([sys.executable, "-m", "pip", "wheel", ROOT, "--no-deps", "-q", "-w", str(wheels)],
                           capture_output=True, text=True)
    assert build.returncode == 0, build.stderr[-3000:]
    (wheel,) = glob.glob(str(wheels / "cir-*.whl"))
    import zipfile

    names = zipfile.ZipFile(wheel).namelist()
    assert any(n.startswith("cir/_native") for n in names)
    assert {"cir/model/weights/small-synth-rgbd.pth", "cir/model/weights/small-synth-rgb.pth"} <= set(names)

    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    python = str(venv / "bin" / "python")
    purelib = subprocess.run([python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                             capture_output=True, text=True, check=True).stdout.strip()
    with open(os.path.join(purelib, "zz_dependencies.pth"), "w") as f:  # after the venv's own packages
        f.write("\n".join(_site_packages()) + "\n")
    install = subprocess.run([python, "-m", "pip", "install", "--no-deps", "-q", wheel], capture_output=True,
                             text=True)
    assert install.returncode == 0, install.stderr[-3000:]

    work = tmp_path / "elsewhere"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH",)}
    env["OMP_NUM_THREADS"] = "1"
    helped = subprocess.run([str(venv / "bin" / "cir"), "--help"], cwd=work, capture_output=True, text=True, env=env)
    assert helped.returncode == 0 and "refine" in helped.stdout, helped.stderr[-2000:]
    ran = subprocess.run([python, "-c", SCRIPT, str(venv)], cwd=work, capture_output=True, text=True, env=env)
    assert ran.returncode == 0, ran.stderr[-3000:]
    assert "refined small-synth 2" in ran.stdout
