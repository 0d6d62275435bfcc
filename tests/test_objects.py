"""Object models: units, diameter, bbox, surface points, symmetries, textures, bad files."""
from __future__ import annotations

import json
import os
import warnings

import numpy as np
import pytest
import trimesh
from PIL import Image

from cir.data.bop import write_models
from cir.data.objects import hull_points, load_object, load_objects, make_object, mesh_diameter
from cir.data.ply import write_ply
from cir.data.procedural import KINDS, procedural_objects


def write_mm_box(path: str, size_mm=(100.0, 60.0, 40.0)) -> trimesh.Trimesh:
    box = trimesh.creation.box(size_mm)
    box.apply_translation([5.0, -3.0, 2.0])
    box.visual.vertex_colors = [10, 200, 30, 255]
    write_ply(path, box)
    return box


def test_bop_model_is_converted_to_metres(tmp_path):
    path = str(tmp_path / "obj_000001.ply")
    box = write_mm_box(path)
    obj = load_object(path, 1)
    np.testing.assert_allclose(obj.mesh.vertices, box.vertices * 0.001, atol=1e-7)
    np.testing.assert_allclose(obj.diameter, np.linalg.norm([0.1, 0.06, 0.04]), rtol=1e-6)
    np.testing.assert_allclose(obj.bbox_min, [-0.045, -0.033, -0.018], atol=1e-7)
    np.testing.assert_allclose(obj.bbox_size, [0.1, 0.06, 0.04], atol=1e-7)
    assert obj.bbox_corners.shape == (8, 3)
    assert obj.mesh.visual.kind == "vertex"
    np.testing.assert_array_equal(obj.mesh.visual.vertex_colors[0, :3], [10, 200, 30])
    # Surface points lie on the box surface and cover all six faces.
    p = obj.points.astype(np.float64)
    assert p.shape == (2000, 3) and obj.points.dtype == np.float32
    lo, hi = obj.bbox_min, obj.bbox_min + obj.bbox_size
    on_face = np.minimum(np.abs(p - lo), np.abs(p - hi)).min(1)
    assert on_face.max() < 1e-6
    faces_hit = {(axis, side) for axis in range(3) for side, bound in ((0, lo), (1, hi)) if np.any(np.abs(p[:, axis] - bound[axis]) < 1e-6)}
    assert len(faces_hit) == 6
    # Deterministic sampling.
    np.testing.assert_array_equal(load_object(path, 1).points, obj.points)


def test_diameter_is_largest_vertex_distance():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(500, 3)) * [3.0, 1.0, 0.5]
    brute = max(np.linalg.norm(pts[i] - pts, axis=1).max() for i in range(len(pts)))
    assert mesh_diameter(pts) == pytest.approx(brute, rel=1e-12)


def test_diameter_searches_the_hull_only():
    # Points inside a unit sphere plus 300 on it: the diameter's search keeps the 300.
    rng = np.random.default_rng(1)
    inner = rng.normal(size=(3000, 3))
    inner *= (rng.random((3000, 1)) * 0.9 / np.linalg.norm(inner, axis=1, keepdims=True))
    shell = rng.normal(size=(300, 3))
    shell /= np.linalg.norm(shell, axis=1, keepdims=True)
    pts = np.concatenate([inner, shell])
    hull = hull_points(pts)
    assert len(hull) == 300
    np.testing.assert_allclose(np.linalg.norm(hull, axis=1), 1.0)
    brute = max(np.linalg.norm(pts[i] - pts, axis=1).max() for i in range(len(pts)))
    assert mesh_diameter(pts) == pytest.approx(brute, rel=1e-12)
    flat = np.c_[rng.normal(size=(400, 2)), np.zeros(400)]  # no volume: a plane's hull, or every point
    brute = max(np.linalg.norm(flat[i] - flat, axis=1).max() for i in range(len(flat)))
    assert mesh_diameter(flat) == pytest.approx(brute, rel=1e-12)


def test_symmetries_from_models_info(tmp_path):
    objs = procedural_objects(8, seed=2)
    write_models(str(tmp_path), objs)
    info = json.load(open(tmp_path / "models_info.json"))
    loaded = load_objects(str(tmp_path))
    assert sorted(loaded) == sorted(objs)
    n_symmetric = 0
    for obj_id, obj in loaded.items():
        entry = info[str(obj_id)]
        assert entry["diameter"] == pytest.approx(obj.diameter * 1000, rel=1e-5)
        n_discrete = len(entry.get("symmetries_discrete", []))
        if entry.get("symmetries_continuous"):
            assert len(obj.symmetries) == (1 + n_discrete) * int(np.ceil(np.pi / 0.01))
        else:
            assert len(obj.symmetries) == 1 + n_discrete
        np.testing.assert_array_equal(obj.symmetries[0], np.eye(4))
        if len(obj.symmetries) > 1:
            n_symmetric += 1
            # A symmetry maps the surface onto itself (translations are in metres).
            S = obj.symmetries[len(obj.symmetries) // 2]
            moved = obj.points[:300].astype(np.float64) @ S[:3, :3].T + S[:3, 3]
            _, dist, _ = trimesh.proximity.closest_point(obj.mesh, moved)
            assert dist.max() < 1e-3 * obj.diameter
    assert n_symmetric >= 2


def test_procedural_objects_are_varied_and_sized():
    objs = procedural_objects(8, seed=0)
    kinds = {o.info["kind"] for o in objs.values()}
    assert kinds == set(KINDS)
    assert {o.mesh.visual.kind for o in objs.values()} == {"texture", "vertex"}
    for o in objs.values():
        assert 0.05 - 1e-9 <= o.diameter <= 0.30 + 1e-9
        assert o.mesh.volume > 0  # consistently oriented outwards
    again = procedural_objects(8, seed=0)
    for k in objs:
        np.testing.assert_array_equal(objs[k].mesh.vertices, again[k].mesh.vertices)


def test_texture_survives_write_and_load(tmp_path):
    tex = (np.random.default_rng(0).random((16, 16, 3)) * 255).astype(np.uint8)
    m = trimesh.creation.box((0.1, 0.1, 0.1))
    m = trimesh.Trimesh(m.vertices[m.faces].reshape(-1, 3), np.arange(36).reshape(-1, 3), process=False)
    uv = np.random.default_rng(1).random((len(m.vertices), 2))
    m.visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(tex))
    write_models(str(tmp_path), {3: make_object(m, 3)})
    header = open(tmp_path / "obj_000003.ply", "rb").read(400)
    assert b"comment TextureFile obj_000003.png" in header and b"property float texture_u" in header
    obj = load_objects(str(tmp_path))[3]
    assert obj.mesh.visual.kind == "texture"
    np.testing.assert_array_equal(np.asarray(obj.mesh.visual.material.image.convert("RGB")), tex)
    np.testing.assert_allclose(obj.mesh.visual.uv, uv, atol=1e-6)
    np.testing.assert_allclose(obj.mesh.vertices, m.vertices, atol=1e-7)


@pytest.mark.parametrize("ext", ["obj", "glb"])
def test_obj_and_glb_load(tmp_path, ext):
    m = trimesh.creation.icosphere(2, radius=0.05)
    path = str(tmp_path / f"sphere.{ext}")
    m.export(path)
    obj = load_object(path, 5, scale=1.0)
    assert obj.diameter == pytest.approx(0.1, rel=1e-3)
    assert len(obj.mesh.faces) == len(m.faces)


def test_units_sanity_warning_names_the_file(tmp_path):
    path = str(tmp_path / "huge.ply")
    write_mm_box(path, size_mm=(20000.0, 100.0, 100.0))
    with pytest.warns(UserWarning, match="huge.ply.*diameter"):
        load_object(path)
    tiny = str(tmp_path / "tiny.ply")
    write_mm_box(tiny, size_mm=(0.5, 0.2, 0.2))
    with pytest.warns(UserWarning, match="tiny.ply"):
        load_object(tiny)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_object(str(tmp_path / "huge.ply"), scale=1e-5)  # 0.2 m: fine


def test_bad_model_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.ply"):
        load_object(str(tmp_path / "missing.ply"))
    cloud = tmp_path / "cloud.ply"
    cloud.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n1 0 0\n0 1 0\n")
    with pytest.raises(ValueError, match="cloud.ply.*no faces"):
        load_object(str(cloud))
    with pytest.raises(ValueError, match="no faces"):
        make_object(trimesh.Trimesh(np.zeros((3, 3)), np.zeros((0, 3), int)), 1)
    models = tmp_path / "models"
    models.mkdir()
    with pytest.raises(FileNotFoundError, match="models_info.json"):
        load_objects(str(models))
    write_mm_box(str(models / "obj_000001.ply"))
    (models / "models_info.json").write_text(json.dumps({"1": {"diameter": 123.0}}))
    with pytest.raises(KeyError, match=r"obj_id 9 .*models_info.json"):
        load_objects(str(models), obj_ids=[9])
    (models / "models_info.json").write_text(json.dumps({"1": {"symmetries_continuous": [{"axis": [0, 0, 1]}]}}))
    with pytest.raises(ValueError, match="offset"):
        load_objects(str(models))
    (models / "models_info.json").write_text("{not json")
    with pytest.raises(ValueError, match="models_info.json.*JSON"):
        load_objects(str(models))
    assert os.path.exists(models / "obj_000001.ply")
