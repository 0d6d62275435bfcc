"""The learned estimator plugs into the loop: Refiner.from_pretrained on a saved (untrained) small network."""
import numpy as np
import pytest
import torch
import trimesh

import cir
from cir.refine.presets import RefineConfig

model = pytest.importorskip("cir.model")


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_from_pretrained_runs_the_loop(tmp_path):
    torch.manual_seed(0)
    net = model.CIRNetwork(model.get_config("small"))
    path = tmp_path / "small.pth"
    model.save(net, path)
    objects = cir.Objects.from_meshes({1: trimesh.creation.box((0.08, 0.06, 0.04))})
    ref = cir.Refiner.from_pretrained(path, objects=objects,
                                      config=RefineConfig(outer_loops=1, inner_loops=1, num_views=1))
    assert ref.name == "checkpoint"
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
    pose = np.eye(4)
    pose[:3, 3] = [0.0, 0.0, 0.5]
    from cir.render import Renderer

    view = Renderer(dict(objects), 640, 480).render(1, pose, K)
    out = ref.refine(view.rgb[0], view.depth[0], K, [1], pose[None])
    assert out.poses.shape == (1, 4, 4) and np.all(np.isfinite(out.poses))
    assert 0 <= out.scores[0] <= 1


def test_objects_refine_side_by_side_in_threads_with_the_one_thread_poses():
    """object_batch=1 with 2 torch threads: the objects run in 2 threads of one torch thread each,
    and every pose equals the one-thread run's to the bit."""
    import threading

    from cir.render import Renderer

    objects = cir.Objects.from_meshes({i: trimesh.creation.box(s) for i, s in
                                       ((1, (0.08, 0.06, 0.04)), (2, (0.05, 0.05, 0.07)), (3, (0.06, 0.03, 0.05)))})
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
    gt = np.stack([np.eye(4)] * 3)
    gt[:, :3, 3] = [[-0.1, 0.0, 0.6], [0.0, 0.05, 0.7], [0.1, -0.03, 0.65]]
    view = Renderer(dict(objects), 640, 480).render_scene([1, 2, 3], gt, K, labels=False)
    init = gt.copy()
    init[:, 0, 3] += 0.01
    ref = cir.Refiner(objects=objects)
    ref.configure(outer_loops=1, inner_loops=2, object_batch=1)
    est = ref.setup(False).estimator
    est.winograd = False  # NNPACK (float32 on a CPU without bfloat16 instructions) keeps objects in one thread
    assert est.thread_safe
    seen = set()
    begin = est.begin

    def recording_begin(pairs):
        seen.add(threading.get_ident())
        return begin(pairs)

    est.begin = recording_begin
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = ref.refine(view.rgb, view.depth, K, [1, 2, 3], init)
        assert len(seen) == 1
        seen.clear()
        torch.set_num_threads(2)
        two = ref.refine(view.rgb, view.depth, K, [1, 2, 3], init)
        assert torch.get_num_threads() == 2  # restored after the side-by-side run
    finally:
        torch.set_num_threads(threads)
    assert len(seen) == 2  # two worker threads
    assert np.array_equal(one.poses, two.poses)
    seen.clear()
    ref.configure(parallel_batches=False)
    try:
        torch.set_num_threads(2)
        ref.refine(view.rgb, view.depth, K, [1, 2, 3], init)
    finally:
        torch.set_num_threads(threads)
    assert len(seen) == 1  # the caller's thread, each operation split across the two
    assert np.array_equal(one.scores, two.scores) and np.array_equal(one.iterations, two.iterations)
    assert np.all(np.isfinite(two.poses))
