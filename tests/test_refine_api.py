"""cir.Refiner / cir.Objects: the public API and its input checks."""
import numpy as np
import pytest
import trimesh

import cir
from cir.refine.validate import check_depth, check_K, check_rgb, pose_problem


pytestmark = pytest.mark.usefixtures("one_torch_thread")

K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
SIZE = (480, 640)


@pytest.fixture(scope="module")
def objects():
    box = trimesh.creation.box((0.08, 0.06, 0.04))
    return cir.Objects.from_meshes({3: box})


def _pose(t=(0.0, 0.0, 0.6)):
    P = np.eye(4)
    P[:3, 3] = t
    return P


def test_objects_from_meshes_and_files(objects, tmp_path):
    assert list(objects) == [3] and len(objects) == 1
    assert abs(objects[3].diameter - np.sqrt(0.08**2 + 0.06**2 + 0.04**2)) < 1e-6
    with pytest.raises(KeyError, match="unknown obj_id 4"):
        objects[4]
    path = tmp_path / "box.ply"
    trimesh.creation.box((80.0, 60.0, 40.0)).export(path)
    from_file = cir.Objects.from_files({7: path}, scale=0.001)
    assert abs(from_file[7].diameter - objects[3].diameter) < 1e-6
    with pytest.raises(TypeError, match="trimesh"):
        cir.Objects.from_meshes({1: "not a mesh"})


def test_pose_checks(objects):
    pts = objects[3].points.astype(np.float64)
    assert pose_problem(_pose(), K, SIZE, pts) is None
    assert "millimetres" in pose_problem(_pose((10.0, 20.0, 600.0)), K, SIZE, pts)
    assert "behind the camera" in pose_problem(_pose((0, 0, -0.6)), K, SIZE, pts)
    assert "outside the image" in pose_problem(_pose((3.0, 0, 0.6)), K, SIZE, pts)
    bad_R = _pose()
    bad_R[:3, :3] *= 2
    assert "orthonormal" in pose_problem(bad_R, K, SIZE, pts)
    nan = _pose()
    nan[0, 0] = np.nan
    assert "NaN" in pose_problem(nan, K, SIZE, pts)


def test_image_checks():
    assert check_rgb(np.zeros((4, 5, 3), np.uint8)).dtype == np.float32
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        check_rgb(np.zeros((3, 4, 5), np.uint8))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        check_rgb(np.full((4, 5, 3), 200.0))
    with pytest.raises(TypeError, match="dtype"):
        check_rgb(np.zeros((4, 5, 3), bool))
    with pytest.raises(ValueError, match="empty"):
        check_depth(np.zeros((4, 5)), (4, 5))
    with pytest.raises(ValueError, match="metres"):
        check_depth(np.full((4, 5), 600.0), (4, 5))
    with pytest.raises(ValueError, match=r"\(4, 5\)"):
        check_depth(np.ones((5, 4)), (4, 5))
    with pytest.raises(ValueError, match="focal"):
        check_K(np.diag([0.0, 1.0, 1.0]), (4, 5))
    with pytest.raises(ValueError, match=r"\(3, 3\)"):
        check_K(np.eye(4), (4, 5))
    with pytest.raises(ValueError, match="principal point"):
        check_K(np.array([[500.0, 0, 2000], [0, 500, 2], [0, 0, 1]]), (4, 5))


def test_refine_rejects_bad_inputs(objects):
    ref = cir.Refiner(model="dis", objects=objects, preset="fast")
    rgb = np.zeros((480, 640, 3), np.uint8)
    depth = np.full((480, 640), 0.6)
    with pytest.raises(ValueError, match=r"init_poses\[0\] \(obj_id 3\).*millimetres"):
        ref.refine(rgb, depth, K, [3], np.stack([_pose((0, 0, 600.0))]))
    with pytest.raises(ValueError, match="behind the camera"):
        ref.refine(rgb, depth, K, [3], np.stack([_pose((0, 0, -0.6))]))
    with pytest.raises(ValueError, match="outside the image"):
        ref.refine(rgb, depth, K, [3], np.stack([_pose((3.0, 0, 0.6))]))
    with pytest.raises(ValueError, match="empty"):
        ref.refine(rgb, np.zeros((480, 640)), K, [3], np.stack([_pose()]))
    with pytest.raises(ValueError, match="not among the objects"):
        ref.refine(rgb, depth, K, [9], np.stack([_pose()]))
    with pytest.raises(ValueError, match=r"expected \(2, 4, 4\)"):
        ref.refine(rgb, depth, K, [3, 3], np.stack([_pose()]))
    with pytest.raises(ValueError, match="no objects"):
        cir.Refiner(model="dis").refine(rgb, depth, K, [3], np.stack([_pose()]))
    with pytest.raises(ValueError, match="'raft' is neither 'dis', a shipped model"):
        cir.Refiner(model="raft")
    with pytest.raises(TypeError, match="model must be a name or a path"):
        cir.Refiner(model=3)


def test_old_flow_spelling_warns_and_still_works():
    with pytest.warns(DeprecationWarning, match=r"Refiner\(flow=...\) is deprecated"):
        ref = cir.Refiner(flow="dis")
    assert ref.name == "dis"
    with pytest.raises(ValueError, match="disagree"), pytest.warns(DeprecationWarning):
        cir.Refiner(model="small-synth", flow="dis")


def test_refine_runs_and_keeps_a_good_pose(objects):
    from cir.render import Renderer

    r = Renderer(dict(objects), 640, 480)
    gt = _pose((0.02, -0.01, 0.5))
    gt[:3, :3] = trimesh.transformations.rotation_matrix(0.6, [1, 1, 0])[:3, :3]
    view = r.render(3, gt, K)
    ref = cir.Refiner(model="dis", preset="fast")
    out = ref.refine(view.rgb[0], view.depth[0], K, [3], gt[None], objects=objects)
    assert out.poses.shape == (1, 4, 4) and out.scores.shape == (1,)
    assert np.linalg.norm(out.poses[0, :3, 3] - gt[:3, 3]) < 0.003
    assert len(out.history) == ref.config.outer_loops


def test_from_pretrained_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.pth.* neither 'dis', a shipped model .*checkpoint file"):
        cir.Refiner.from_pretrained(tmp_path / "missing.pth")
    with pytest.raises(ValueError, match="small-synth"):
        cir.Refiner.from_pretrained("small-synthh")
