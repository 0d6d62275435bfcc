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
