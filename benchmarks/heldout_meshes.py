"""A held-out test set of third-party meshes: the object assets that ``pybullet`` ships.

No ``cir`` model trained on these meshes: they come from another source than the
procedural generator, so they catch what the procedural held-out sets miss. The
set mixes textured shapes whose geometry is symmetric but whose appearance is not
(a cube, a sphere, a ball, a domino, a jenga block), organic shapes (a duck, a
teddy, a bunny), a mug, a lego brick, a torus, a tray and robot links, each scaled
to a tabletop size. Meshes without a texture get the colour their URDF names
(or a grey).

    pip install pybullet            # only for its data folder; nothing imports it
    python benchmarks/heldout_meshes.py OUT [--seed 5] [--scenes 2] [--images 5]

writes ``OUT/models_src`` (a BOP models folder, millimetres) and ``OUT`` as a
``cir synth`` dataset of those objects (``--pybullet-data DIR`` names the data
folder instead of finding it through the installed package). ``bench_refine.py
--data OUT`` then refines on it.
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import os
import sys

import numpy as np

# (file inside pybullet_data, diameter in metres, colour for an untextured mesh); the cube's texture
# has no .mtl (pybullet finds cube.png by name): the whole labelled atlas on every face
MESHES = (
    ("duck.obj", 0.12, None),
    ("cube.obj", 0.10, "cube.png"),
    ("objects/mug.obj", 0.13, (1.0, 0.2, 0.2)),
    ("lego/lego.obj", 0.09, (0.9, 0.8, 0.1)),
    ("soccerball.obj", 0.11, None),
    ("torus/torus_textured.obj", 0.14, (0.3, 0.6, 0.9)),
    ("textured_sphere_smooth.obj", 0.10, None),
    ("jenga/jenga.obj", 0.09, None),
    ("domino/domino.obj", 0.08, None),
    ("teddy2_VHACD_CHs.obj", 0.15, (0.6, 0.4, 0.2)),
    ("bunny.obj", 0.13, (0.8, 0.8, 0.75)),
    ("tray/tray_textured.obj", 0.18, None),
    ("franka_panda/meshes/visual/link4.obj", 0.16, (0.85, 0.85, 0.85)),
    ("kuka_iiwa/meshes/link_2.obj", 0.16, (1.0, 0.42, 0.04)),
)

# shapes with rotational symmetries that their textures break: only appearance tells their rotations apart
SHAPE_SYMMETRIC_TEXTURED = ("cube.obj", "soccerball.obj", "textured_sphere_smooth.obj", "jenga/jenga.obj",
                            "domino/domino.obj", "tray/tray_textured.obj")


def pybullet_data_dir() -> str:
    spec = importlib.util.find_spec("pybullet_data")
    if spec is None or not spec.submodule_search_locations:
        raise SystemExit("heldout_meshes: the pybullet_data folder was not found; `pip install pybullet` "
                         "or pass --pybullet-data DIR")
    return list(spec.submodule_search_locations)[0]


def load_meshes(data_dir: str) -> dict:
    """{obj_id: cir ObjectModel} of MESHES, centred and scaled to their diameters (metres)."""
    import trimesh

    from cir.data.objects import make_object, mesh_diameter

    out = {}
    for obj_id, (name, diameter, colour) in enumerate(MESHES, start=1):
        path = os.path.join(data_dir, name)
        if not os.path.isfile(path):
            raise SystemExit(f"heldout_meshes: {path} is missing from the pybullet data folder")
        mesh = trimesh.load(path, force="mesh")
        if isinstance(colour, str):
            from PIL import Image

            mesh.visual = trimesh.visual.TextureVisuals(uv=mesh.visual.uv, image=Image.open(os.path.join(data_dir, colour)))
        textured = mesh.visual.kind == "texture" and getattr(mesh.visual.material, "image", None) is not None
        if not textured:
            mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=np.array(
                [*(np.array(colour or (0.6, 0.6, 0.6)) * 255), 255], np.uint8))
        mesh.apply_translation(-(mesh.bounds[0] + mesh.bounds[1]) / 2)
        mesh.apply_scale(diameter / mesh_diameter(mesh.vertices))
        out[obj_id] = make_object(mesh, obj_id, path=path)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out")
    ap.add_argument("--pybullet-data", default=None)
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--scenes", type=int, default=2)
    ap.add_argument("--images", type=int, default=5)
    args = ap.parse_args()
    from cir.data.bop_writer import write_models
    from cir.data.synth import generate

    models = os.path.join(args.out, "models_src")
    write_models(models, load_meshes(args.pybullet_data or pybullet_data_dir()))
    summary = generate(args.out, objects=models, scenes=args.scenes, images=args.images, seed=args.seed,
                       progress=False)
    with open(os.path.join(args.out, "shape_symmetric_textured.json"), "w") as f:
        json.dump([i for i, (name, *_) in enumerate(MESHES, start=1) if name in SHAPE_SYMMETRIC_TEXTURED], f)
    print(f"wrote {summary.images} images ({summary.instances} instances) of {len(MESHES)} pybullet meshes "
          f"to {summary.root}", file=sys.stderr)


if __name__ == "__main__":
    main()
