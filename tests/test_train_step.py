"""cir.train.step: a few optimiser steps on one fixed tiny batch lower its loss (both BD-PnP backends);
the whole step's loss is the same for an object rotated by its symmetry."""
import math

import numpy as np
import pytest
import torch
import trimesh

from _train_data import TINY_SMALL, make_dataset
from cir.model import CIRNetwork, NetworkEstimator
from cir.ops import backends
from cir.train.data import NO_AUGMENT, InstanceSampler
from cir.train.step import Batch, TrainConfig, train_step

pytestmark = pytest.mark.usefixtures("one_torch_thread")

BACKENDS = ["torch"] + (["native"] if backends()["native"] else [])


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    from cir.data.bop import BopDataset
    from cir.render import Renderer

    root = make_dataset(tmp_path_factory.mktemp("ds"))
    ds = BopDataset(root, "train")
    sampler = InstanceSampler(ds, augment=NO_AUGMENT)
    objects = ds.load_objects(sampler.obj_ids)
    batch = Batch.collate(sampler.batch(np.random.default_rng(0), 2))
    points = torch.stack([torch.from_numpy(objects[i].points.astype(np.float64)) for i in batch.obj_ids])
    syms = [objects[i].symmetries for i in batch.obj_ids]
    renderer = Renderer(dict(objects), TINY_SMALL.crop_width, TINY_SMALL.crop_height)
    return dict(batch=batch, points=points, syms=syms, renderer=renderer)


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_few_steps_lower_the_loss_on_a_fixed_batch(setup, backend):
    torch.manual_seed(0)
    net = CIRNetwork(TINY_SMALL).train()
    est = NetworkEstimator(net, backend=backend)
    cfg = TrainConfig(inner_loops=3, backend=backend)
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3, weight_decay=1e-5)
    args = (est, setup["batch"], setup["renderer"], setup["points"], setup["syms"], cfg)
    losses = []
    for _ in range(6):
        opt.zero_grad()
        loss, metrics = train_step(*args)
        assert math.isfinite(metrics["loss"]) and loss.requires_grad
        loss.backward()
        assert all(p.grad is None or torch.isfinite(p.grad).all() for p in net.parameters())
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in net.parameters())
        opt.step()
        losses.append(metrics["loss"])
    with torch.no_grad():
        final, _ = train_step(*args)
    assert float(final) < 0.9 * losses[0], losses + [float(final)]


def test_config_errors_name_the_argument():
    with pytest.raises(ValueError, match="inner_loops"):
        TrainConfig(inner_loops=0).validate()
    with pytest.raises(ValueError, match="backend"):
        TrainConfig(backend="cuda").validate()


def test_step_loss_symmetry_invariant():
    """A box (2-fold about z) seen at its ground truth and at the ground truth rotated by that symmetry:
    the same images, the same estimate, the same loss; without the symmetries the loss differs."""
    from cir.render import Renderer

    box = trimesh.creation.box((0.08, 0.05, 0.03))
    box.visual.vertex_colors = (np.abs(box.vertices) * 3000 % 255).astype(np.uint8)
    S = np.eye(4)
    S[:2, :2] = [[-1, 0], [0, -1]]
    syms = [np.stack([np.eye(4), S])]
    K = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])
    gt = np.eye(4)
    gt[:3, :3] = trimesh.transformations.rotation_matrix(0.4, [1, 0.3, 0])[:3, :3]
    gt[:3, 3] = [0.0, 0.0, 0.5]
    full = Renderer({1: box}, 160, 120)
    view = full.render(1, gt, K)
    init = gt.copy()
    init[:3, 3] += [0.01, -0.005, 0.02]
    init[:3, :3] = trimesh.transformations.rotation_matrix(0.1, [0, 1, 0])[:3, :3] @ init[:3, :3]
    rgb = torch.from_numpy(view.rgb[0]).permute(2, 0, 1).float()[None] / 255
    depth = torch.from_numpy(view.depth[0]).double()[None]
    points = torch.from_numpy(box.vertices).double()[None]
    renderer = Renderer({1: box}, TINY_SMALL.crop_width, TINY_SMALL.crop_height)

    def loss(gt_pose, symmetries):
        torch.manual_seed(0)
        est = NetworkEstimator(CIRNetwork(TINY_SMALL).train(), backend="torch")
        batch = Batch(rgb=rgb, depth=depth, K=torch.from_numpy(K)[None], obj_ids=[1],
                      gt=torch.from_numpy(gt_pose)[None], init=torch.from_numpy(init)[None])
        with torch.no_grad():
            return float(train_step(est, batch, renderer, points, symmetries, TrainConfig(inner_loops=2,
                                                                                            backend="torch"))[0])

    a, b = loss(gt, syms), loss(gt @ S, syms)
    assert a == pytest.approx(b, rel=1e-6, abs=1e-9)
    assert loss(gt @ S, None) > a + 0.5


@pytest.mark.parametrize("backend", BACKENDS)
def test_rgb_step_trains_the_depth_damping_head(setup, backend):
    # In RGB mode BD-PnP damps the crop-depth unknowns with the aggregation head's output,
    # so the loss must reach that head's parameters.
    import dataclasses

    torch.manual_seed(0)
    net = CIRNetwork(dataclasses.replace(TINY_SMALL, rgb_only=True)).train()
    est = NetworkEstimator(net, backend=backend)
    batch = dataclasses.replace(setup["batch"], depth=None)
    loss, _ = train_step(est, batch, setup["renderer"], setup["points"], setup["syms"],
                         TrainConfig(inner_loops=2, backend=backend))
    loss.backward()
    head = [p.grad for n, p in net.named_parameters() if n.startswith("agg.")]
    assert head and all(g is not None and torch.isfinite(g).all() for g in head)
    assert sum(float(g.abs().sum()) for g in head) > 0
