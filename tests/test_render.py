"""Renderer against geometry: depth vs ray casting, masks, projections, batching, workers."""
from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
import trimesh
from PIL import Image

from cir.render import Renderer

K = np.array([[500.0, 0.0, 159.5], [0.0, 480.0, 121.0], [0.0, 0.0, 1.0]])
W, H = 320, 240


def rotation(rx: float, ry: float, rz: float) -> np.ndarray:
    return trimesh.transformations.euler_matrix(rx, ry, rz)[:3, :3]


def pose(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


@pytest.fixture(scope="module")
def mesh() -> trimesh.Trimesh:
    # An asymmetric, non-convex solid: a box with a cylinder and a sphere attached.
    parts = [trimesh.creation.box((0.10, 0.06, 0.05))]
    cyl = trimesh.creation.cylinder(0.02, 0.08, sections=48)
    cyl.apply_translation([0.04, 0.0, 0.04])
    sph = trimesh.creation.icosphere(3, 0.03)
    sph.apply_translation([-0.05, 0.03, 0.0])
    m = trimesh.util.concatenate(parts + [cyl, sph])
    m.visual.vertex_colors = [180, 120, 60, 255]
    return m


@pytest.fixture(scope="module")
def renderer(mesh) -> Renderer:
    return Renderer({7: mesh, "box": trimesh.creation.box((0.05, 0.05, 0.05))}, W, H)


def ray_cast_depth(mesh: trimesh.Trimesh, T: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """Depth (z in camera) of the first hit of the ray through each pixel centre; 0 = miss."""
    dirs_cam = np.stack([(pixels[:, 0] - K[0, 2]) / K[0, 0], (pixels[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(pixels))], 1)
    R, t = T[:3, :3], T[:3, 3]
    origins = np.repeat((-R.T @ t)[None], len(pixels), 0)
    dirs = dirs_cam @ R  # R^T d, row-wise
    locs, ray_idx, _ = mesh.ray.intersects_location(origins, dirs, multiple_hits=True)
    depth = np.zeros(len(pixels))
    if len(locs):
        z = (locs @ R.T + t)[:, 2]
        for i in np.unique(ray_idx):
            depth[i] = z[ray_idx == i].min()
    return depth


@pytest.mark.parametrize("seed", [0, 1])
def test_depth_matches_ray_casting(mesh, renderer, seed):
    rng = np.random.default_rng(seed)
    T = pose(rotation(*rng.uniform(-np.pi, np.pi, 3)), [rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02), rng.uniform(0.35, 0.5)])
    view = renderer.render(7, T, K)
    depth = view.depth[0]
    assert depth.shape == (H, W) and depth.dtype == np.float32
    ys, xs = np.mgrid[0:H:3, 0:W:3]
    pixels = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
    truth = ray_cast_depth(mesh, T, pixels)
    rendered = depth[pixels[:, 1].astype(int), pixels[:, 0].astype(int)]
    hit, drawn = truth > 0, rendered > 0
    assert hit.sum() > 300, "object should cover a good part of the image"
    # Silhouettes agree except for pixels whose centre grazes an edge.
    assert (hit != drawn).mean() < 0.01
    both = hit & drawn
    err = np.abs(rendered[both] - truth[both])
    # Depth at pixel centres equals the ray-mesh distance along z to < 1 mm (edge grazes excepted).
    assert np.quantile(err, 0.99) < 1e-3
    assert np.median(err) < 1e-4


def test_mask_is_nonzero_depth_and_vertices_land_on_it(mesh, renderer):
    T = pose(rotation(0.3, -0.5, 0.8), [0.01, -0.01, 0.4])
    view = renderer.render(7, T, K)
    np.testing.assert_array_equal(view.mask[0], view.depth[0] > 0)
    X = mesh.vertices @ T[:3, :3].T + T[:3, 3]
    u = np.rint(K[0, 0] * X[:, 0] / X[:, 2] + K[0, 2]).astype(int)
    v = np.rint(K[1, 1] * X[:, 1] / X[:, 2] + K[1, 2]).astype(int)
    assert (u >= 0).all() and (u < W).all() and (v >= 0).all() and (v < H).all()
    on_mask = view.mask[0][v, u]
    assert on_mask.mean() > 0.9  # many vertices lie on the silhouette and may round one pixel out
    # Every vertex lands within one pixel of the mask.
    import cv2

    grown = cv2.dilate(view.mask[0].astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    assert grown[v, u].all()
    # Nothing is drawn outside the projected vertices' bounding box.
    ys, xs = np.nonzero(view.mask[0])
    assert xs.min() >= u.min() - 1 and xs.max() <= u.max() + 1 and ys.min() >= v.min() - 1 and ys.max() <= v.max() + 1


def test_many_views_equal_single_renders(renderer):
    rng = np.random.default_rng(3)
    poses = np.stack([pose(rotation(*rng.uniform(-3, 3, 3)), [0, 0, rng.uniform(0.3, 0.6)]) for _ in range(7)])
    Ks = np.repeat(K[None], 7, 0)
    Ks[:, 0, 2] += np.arange(7)  # per-view intrinsics
    views = renderer.render(7, poses, Ks)
    assert views.rgb.shape == (7, H, W, 3) and views.depth.shape == (7, H, W) and views.mask.shape == (7, H, W)
    for i in (0, 3, 6):
        single = renderer.render(7, poses[i], Ks[i])
        np.testing.assert_array_equal(single.depth[0], views.depth[i])
        np.testing.assert_array_equal(single.rgb[0], views.rgb[i])
    depth_only = renderer.render(7, poses, Ks, rgb=False)
    assert depth_only.rgb is None
    np.testing.assert_array_equal(depth_only.depth, views.depth)
    # Shifting the principal point by one pixel shifts the image by one pixel.
    shifted = renderer.render(7, poses[0], Ks[1]).mask[0]  # Ks[1] has cx one pixel larger
    np.testing.assert_array_equal(shifted[:, 1:], views.mask[0][:, :-1])


def test_scene_occlusion_and_labels(renderer):
    near = pose(np.eye(3), [0.0, 0.0, 0.3])
    far = pose(rotation(0.2, 0.4, 0.1), [0.01, 0.0, 0.45])
    scene = renderer.render_scene(["box", 7, "box"], [near, far, pose(np.eye(3), [0.12, 0.0, 0.5])], K)
    alone = [renderer.render(k, T, K).depth[0] for k, T in (("box", near), (7, far))]
    assert scene.labels.shape == (H, W) and set(np.unique(scene.labels)) == {-1, 0, 1, 2}
    # The near box hides the far object where they overlap.
    overlap = (alone[0] > 0) & (alone[1] > 0)
    assert overlap.sum() > 100
    assert (scene.labels[overlap] == 0).all()
    np.testing.assert_allclose(scene.depth[overlap], alone[0][overlap], atol=1e-6)
    # Labels agree with depth: background where nothing is drawn.
    np.testing.assert_array_equal(scene.labels == -1, scene.depth == 0)
    visible_far = scene.labels == 1
    np.testing.assert_allclose(scene.depth[visible_far], alone[1][visible_far], atol=1e-6)
    # The extra instance node of "box" is gone after the call.
    again = renderer.render_scene(["box"], [near], K)
    np.testing.assert_array_equal(again.depth, alone[0])


def test_texture_colours_are_rendered():
    # A square whose texture is red on the left half and blue on the right.
    tex = np.zeros((8, 8, 3), np.uint8)
    tex[:, :4] = (255, 0, 0)
    tex[:, 4:] = (0, 0, 255)
    v = np.array([[-0.1, -0.1, 0], [0.1, -0.1, 0], [0.1, 0.1, 0], [-0.1, 0.1, 0]])
    m = trimesh.Trimesh(v, [[0, 2, 1], [0, 3, 2]], process=False)
    m.visual = trimesh.visual.TextureVisuals(uv=[[0, 0], [1, 0], [1, 1], [0, 1]], image=Image.fromarray(tex))
    r = Renderer({1: m}, W, H)
    rgb = r.render(1, pose(np.eye(3), [0, 0, 0.5]), K).rgb[0].astype(int)
    left, right = rgb[120, 100], rgb[120, 220]
    assert left[0] > 2 * left[2] and right[2] > 2 * right[0]
    # Unlit shading shows the texture colours themselves.
    unlit = Renderer({1: m}, W, H, unlit=True).render(1, pose(np.eye(3), [0, 0, 0.5]), K).rgb[0].astype(int)
    assert np.abs(unlit[120, 100] - [255, 0, 0]).max() <= 2 and np.abs(unlit[120, 220] - [0, 0, 255]).max() <= 2


def test_materials_change_shading_not_geometry():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.05)
    sphere.visual = trimesh.visual.ColorVisuals(sphere, vertex_colors=np.tile([200, 60, 60, 255], (len(sphere.vertices), 1)))
    T = pose(np.eye(3), [0, 0, 0.4])
    matte = Renderer({1: sphere}, W, H).render(1, T, K)
    r = Renderer({1: sphere}, W, H)
    r.set_material(1, metallic=1.0, roughness=0.2)
    metal = r.render(1, T, K)
    np.testing.assert_array_equal(metal.depth, matte.depth)
    inside = matte.mask[0]
    assert np.abs(metal.rgb[0][inside].astype(int) - matte.rgb[0][inside]).mean() > 10
    import pickle

    clone = pickle.loads(pickle.dumps(r))  # the material travels with the renderer
    np.testing.assert_array_equal(clone.render(1, T, K).rgb, metal.rgb)
    r.set_material(1)  # back to the default matte plastic, on a renderer already drawn
    np.testing.assert_array_equal(r.render(1, T, K).rgb, matte.rgb)
    with pytest.raises(ValueError, match="metallic must be in"):
        r.set_material(1, metallic=1.5)
    with pytest.raises(KeyError, match="unknown object 2"):
        r.set_material(2, metallic=0.5)


def test_bad_input(renderer):
    with pytest.raises(KeyError, match="unknown object 99"):
        renderer.render(99, np.eye(4), K)
    with pytest.raises(ValueError, match="4x4"):
        renderer.render(7, np.eye(3), K)
    with pytest.raises(ValueError, match="NaN"):
        renderer.render(7, np.full((4, 4), np.nan), K)
    with pytest.raises(ValueError, match="K"):
        renderer.render(7, np.eye(4), np.eye(2))
    with pytest.raises(ValueError, match="no faces"):
        Renderer({1: trimesh.Trimesh(vertices=np.zeros((3, 3)), faces=np.zeros((0, 3), int))})
    with pytest.raises(ValueError, match="obj_ids"):
        renderer.render_scene([7], np.stack([np.eye(4)] * 2), K)
    with pytest.raises(TypeError, match="mapping"):
        Renderer([trimesh.creation.box()])


class _RenderDataset:
    def __init__(self, renderer):
        self.renderer = renderer

    def __len__(self):
        return 4

    def __getitem__(self, i):
        T = pose(rotation(0.1 * i, 0.2, 0.0), [0, 0, 0.4])
        return os.getpid(), self.renderer.render(7, T, K, rgb=False).depth[0]


def test_works_in_dataloader_workers(renderer):
    torch = pytest.importorskip("torch")
    ds = _RenderDataset(renderer)
    expected = [ds[i][1] for i in range(len(ds))]  # the parent has a context already
    loader = torch.utils.data.DataLoader(ds, batch_size=None, num_workers=2)
    pids = set()
    for i, (pid, depth) in enumerate(loader):
        pids.add(int(pid))
        np.testing.assert_array_equal(np.asarray(depth), expected[i])
    assert os.getpid() not in pids and len(pids) >= 1


def _platform_in_fresh_process(env: dict) -> str:
    import cir

    code = "import os, cir.render; print(os.environ['PYOPENGL_PLATFORM'])"
    # The child must import this very cir, wherever it comes from.
    env = dict(env, PYTHONPATH=os.pathsep.join([os.path.dirname(os.path.dirname(cir.__file__)), env.get("PYTHONPATH", "")]))
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


def test_platform_selection_in_fresh_process():
    env = {k: v for k, v in os.environ.items() if k != "PYOPENGL_PLATFORM"}
    assert _platform_in_fresh_process(env) in ("egl", "osmesa")



def test_user_platform_is_kept_or_clear_error():
    import ctypes.util

    env = dict(os.environ, PYOPENGL_PLATFORM="osmesa")
    if ctypes.util.find_library("OSMesa"):
        assert _platform_in_fresh_process(env) == "osmesa"
    else:
        # Without libOSMesa the import fails with an error naming both ways out.
        with pytest.raises(AssertionError) as info:
            _platform_in_fresh_process(env)
        message = str(info.value)
        assert "RuntimeError" in message and "PYOPENGL_PLATFORM=egl" in message and "PYOPENGL_PLATFORM=osmesa" in message


def test_pickles_without_gl_state(renderer):
    import pickle

    T = pose(np.eye(3), [0, 0, 0.4])
    before = renderer.render(7, T, K, rgb=False).depth
    clone = pickle.loads(pickle.dumps(renderer))  # what a spawn-started worker receives
    assert clone.keys == renderer.keys
    np.testing.assert_array_equal(clone.render(7, T, K, rgb=False).depth, before)


def test_threads_render_in_turn_and_the_main_thread_keeps_its_context(renderer):
    """Renders from worker threads (the refiner's side-by-side objects) equal the main thread's, and
    the main thread renders again afterwards (it took its context back)."""
    from concurrent.futures import ThreadPoolExecutor

    from cir.render.context import lent_context

    poses = [pose(rotation(0.1 * i, 0.2, 0.0), [0, 0, 0.4]) for i in range(6)]
    expected = [renderer.render(7, T, K, rgb=False).depth[0] for T in poses]
    with lent_context(), ThreadPoolExecutor(max_workers=3) as pool:
        got = list(pool.map(lambda T: renderer.render(7, T, K, rgb=False).depth[0], poses))
    for a, b in zip(expected, got):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(renderer.render(7, poses[0], K, rgb=False).depth[0], expected[0])
