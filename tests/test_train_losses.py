"""cir.train.losses: zero at the ground truth, symmetric-invariant, growing with the error."""
import math

import pytest
import torch

from _model_scene import scene
from cir.geometry import se3_exp
from cir.train.losses import (flow_loss, ground_truth_flow, iteration_weights, pose_loss, pose_metrics,
                              sequence_loss, stack_symmetries)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _poses(B=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    G = se3_exp(0.3 * torch.randn(B, 6, generator=g, dtype=torch.float64))
    G[:, 2, 3] += 1.0
    return G


def _rz(angle):
    S = torch.eye(4, dtype=torch.float64)
    c, s = math.cos(angle), math.sin(angle)
    S[:2, :2] = torch.tensor([[c, -s], [s, c]], dtype=torch.float64)
    return S


SYM = torch.stack([torch.eye(4, dtype=torch.float64), _rz(math.pi)])  # a 2-fold symmetry about z


def _delta(B, scale, seed=1):
    g = torch.Generator().manual_seed(seed)
    return se3_exp(scale * torch.randn(B, 6, generator=g, dtype=torch.float64))


def test_pose_loss_zero_at_ground_truth():
    G = _poses()
    assert torch.allclose(pose_loss(G, G), torch.zeros(3, dtype=torch.float64), atol=1e-5)
    t, r = pose_metrics(G, G)
    assert float(t.max()) < 1e-9 and float(r.max()) < 1e-5


def test_pose_loss_grows_with_error():
    G = _poses()
    d = _delta(3, 1.0)
    losses = [pose_loss(se3_exp(s * torch.tensor([[0.01, 0, 0, 0, 0.05, 0]], dtype=torch.float64)).expand(3, 4, 4) @ G, G)
              for s in (0.5, 1.0, 2.0, 4.0)]
    for a, b in zip(losses, losses[1:]):
        assert torch.all(b > a)
    assert torch.all(pose_loss(d @ G, G) > 0.01)


def test_pose_loss_symmetry_invariant():
    G_gt = _poses()
    est = _delta(3, 0.05) @ G_gt
    syms = SYM.expand(3, 2, 4, 4)
    rotated = G_gt @ _rz(math.pi)  # the same object, rotated by its symmetry
    a, b = pose_loss(est, G_gt, syms), pose_loss(est, rotated, syms)
    assert torch.allclose(a, b, atol=1e-9)
    # without the symmetries the rotated ground truth is far away: the check can fail
    assert torch.all(pose_loss(est, rotated) > a + 1.0)
    assert torch.allclose(pose_loss(rotated, G_gt, syms), torch.zeros(3, dtype=torch.float64), atol=1e-5)


def test_stack_symmetries_pads_with_identity():
    S = stack_symmetries([None, SYM.numpy()])
    assert S.shape == (2, 2, 4, 4)
    assert torch.equal(S[0, 1], torch.eye(4, dtype=torch.float64))
    with pytest.raises(ValueError, match="symmetries"):
        pose_loss(_poses(2), _poses(2), SYM[None].expand(3, 2, 4, 4))


def _flow_setup(seed=0):
    pairs, G, r2i, i2r = scene(B=2, N=1, seed=seed)
    return pairs, G


def test_flow_loss_zero_at_ground_truth_and_grows():
    pairs, G = _flow_setup()
    gt_r2i, gt_i2r = ground_truth_flow(G, None, pairs.Gr, pairs.K, pairs.render_invd, pairs.crop_invd)
    m_r2i = pairs.render_mask
    m_i2r = pairs.crop_mask[:, None]
    zero = flow_loss(gt_r2i[:, 0], gt_i2r[:, 0], gt_r2i, gt_i2r, m_r2i, m_i2r)
    assert torch.allclose(zero, torch.zeros(2, dtype=torch.float64))
    prev = zero
    for s in (0.5, 1.0, 2.0):
        off = torch.tensor([s, -s, 0.0], dtype=torch.float64)
        cur = flow_loss(gt_r2i[:, 0] + off, gt_i2r[:, 0] + off, gt_r2i, gt_i2r, m_r2i, m_i2r)
        assert torch.allclose(cur, torch.full((2,), 2 * s, dtype=torch.float64))  # L1 of (s, -s)
        assert torch.all(cur > prev)
        prev = cur


def test_flow_loss_at_the_nearest_symmetry_has_the_minimums_value_and_gradient():
    pairs, G = _flow_setup()
    syms = torch.stack([_rz(a) for a in torch.linspace(0, 2 * math.pi, 9, dtype=torch.float64)[:-1]])
    gt_r2i, gt_i2r = ground_truth_flow(G, syms.expand(2, 8, 4, 4), pairs.Gr, pairs.K, pairs.render_invd,
                                       pairs.crop_invd)
    g = torch.Generator().manual_seed(5)
    m = (pairs.render_mask, pairs.crop_mask[:, None])

    def reference(t_r2i, t_i2r):  # the minimum over every symmetry, with its graph
        def one(tgt, gt, mask):
            w = mask.to(tgt.dtype)[:, None]
            err = (tgt[:, None, ..., :2] - gt[..., :2]).abs().sum(-1)
            return (err * w).sum((2, 3, 4)), w.sum((2, 3, 4))
        e1, n1 = one(t_r2i, gt_r2i, m[0])
        e2, n2 = one(t_i2r, gt_i2r, m[1])
        return ((e1 + e2) / (n1 + n2).clamp(min=1)).min(dim=1).values

    base_r2i = gt_r2i[:, 3] + 0.4 * torch.randn(gt_r2i[:, 3].shape, generator=g, dtype=torch.float64)
    base_i2r = gt_i2r[:, 3] + 0.4 * torch.randn(gt_i2r[:, 3].shape, generator=g, dtype=torch.float64)
    grads = []
    for loss in (flow_loss, reference):
        t_r2i, t_i2r = base_r2i.clone().requires_grad_(), base_i2r.clone().requires_grad_()
        value = loss(t_r2i, t_i2r, gt_r2i, gt_i2r, *m) if loss is flow_loss else loss(t_r2i, t_i2r)
        value.sum().backward()
        grads.append((value.detach(), t_r2i.grad, t_i2r.grad))
    for a, b in zip(*grads):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


def test_flow_loss_symmetry_invariant():
    pairs, G = _flow_setup()
    syms = SYM.expand(2, 2, 4, 4)
    args = (pairs.Gr, pairs.K, pairs.render_invd, pairs.crop_invd)
    a_r2i, a_i2r = ground_truth_flow(G, syms, *args)
    b_r2i, b_i2r = ground_truth_flow(G @ _rz(math.pi), syms, *args)
    g = torch.Generator().manual_seed(3)
    t_r2i = a_r2i[:, 0] + 0.3 * torch.randn(a_r2i[:, 0].shape, generator=g, dtype=torch.float64)
    t_i2r = a_i2r[:, 0] + 0.3 * torch.randn(a_i2r[:, 0].shape, generator=g, dtype=torch.float64)
    m = (pairs.render_mask, pairs.crop_mask[:, None])
    la = flow_loss(t_r2i, t_i2r, a_r2i, a_i2r, *m)
    lb = flow_loss(t_r2i, t_i2r, b_r2i, b_i2r, *m)
    assert torch.allclose(la, lb, atol=1e-9)
    # without the symmetry, the rotated ground truth's flow is another one entirely
    c_r2i, c_i2r = ground_truth_flow(G @ _rz(math.pi), None, *args)
    assert torch.all(flow_loss(t_r2i, t_i2r, c_r2i, c_i2r, *m) > la + 1.0)


def test_sequence_loss_weights_later_iterations_more():
    assert iteration_weights(3, 0.8) == pytest.approx([0.64, 0.8, 1.0])
    with pytest.raises(ValueError, match="gamma"):
        iteration_weights(3, 0.0)
    pairs, G = _flow_setup()
    gt_r2i, gt_i2r = ground_truth_flow(G, None, pairs.Gr, pairs.K, pairs.render_invd, pairs.crop_invd)
    m = (pairs.render_mask, pairs.crop_mask[:, None])
    bad = _delta(2, 0.05) @ G
    revs = [(gt_r2i[:, 0], gt_i2r[:, 0])] * 2
    early_bad, _ = sequence_loss([bad, G], revs, G, None, gt_r2i, gt_i2r, *m)
    late_bad, _ = sequence_loss([G, bad], revs, G, None, gt_r2i, gt_i2r, *m)
    assert float(late_bad) > float(early_bad) > 0
