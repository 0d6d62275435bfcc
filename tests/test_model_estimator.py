"""NetworkEstimator: shapes, the wiring of inputs and outputs, backends, gradients, bad input."""
import dataclasses

import pytest
import torch

from _model_scene import TINY, scene
from cir.correspondence import Revision
from cir.model import CIRNetwork, NetworkConfig, NetworkEstimator
from cir.model.estimator import DZ_LIMIT, MISSING_INVD
from cir.ops import bdpnp
from conftest import requires_native


def _estimator(config=TINY, dtype=torch.float64, backend="torch", **kw):
    return NetworkEstimator(CIRNetwork(config).to(dtype), backend=backend, **kw)


def _capture(module):
    """Record the inputs of every call of ``module``."""
    seen = []
    module.register_forward_pre_hook(lambda m, args: seen.append(args[0].detach().clone()))
    return seen


@pytest.mark.parametrize("preset", ["paper", "small", "tiny"])
@pytest.mark.parametrize("rgb_only", [False, True])
def test_output_shapes_presets(preset, rgb_only):
    # the presets' widths at a tiny 16 x 16 grid (4 pyramid levels need >= 16 pixels a side)
    cfg = getattr(NetworkConfig, preset)(rgb_only=rgb_only)
    est = NetworkEstimator(CIRNetwork(cfg).eval(), backend="torch")
    pairs, G, r2i, i2r = scene(B=1, N=2, H4=16, W4=16, dtype=torch.float32, rgb_only=rgb_only)
    with torch.no_grad():
        state = est.begin(pairs)
        assert state.net.shape == (4, cfg.hidden_dim, 16, 16) and state.inp.shape == (4, cfg.context_dim, 16, 16)
        assert state.net.abs().max() <= 1 and state.inp.min() >= 0  # tanh / relu
        rev = est.revise(state, G, r2i, i2r)
    assert isinstance(rev, Revision)
    for t in (rev.tgt_r2i, rev.w_r2i, rev.tgt_i2r, rev.w_i2r):
        assert t.shape == (1, 2, 16, 16, 3) and t.dtype == torch.float32 and torch.isfinite(t).all()
    assert rev.w_r2i.min() >= 0 and rev.w_r2i.max() <= 1
    assert rev.extras["confidence_r2i"].shape == (1, 2, 16, 16)
    if rgb_only:
        assert rev.extras["depth_damping"].shape == (1, 16, 16) and rev.extras["depth_damping"].min() >= 0
        assert rev.w_i2r[..., 2].abs().max() == 0  # the RGB solver fits (u, v) only
    else:
        assert "depth_damping" not in rev.extras


def test_network_shapes():
    net = _estimator().network
    x = torch.rand(2, 3, 3, 32, 48, dtype=torch.float64)
    assert net.features(x).shape == (2, 3, TINY.feature_dim, 8, 12)
    h, c = net.context(x, x.flip(1))
    assert h.shape == (2, 3, TINY.hidden_dim, 8, 12) and c.shape == (2, 3, TINY.context_dim, 8, 12)


def test_targets_are_induced_plus_revisions_and_weights_masked():
    est = _estimator()
    with torch.no_grad():
        est.network.update.delta[2].weight.zero_()
        est.network.update.delta[2].bias.copy_(torch.tensor([0.5, -0.25, 0.0]))
        est.network.update.weight[2].weight.zero_()
        est.network.update.weight[2].bias.fill_(30.0)  # sigmoid -> 1: the weights are the masks
    pairs, G, r2i, i2r = scene()
    rev = est.revise(est.begin(pairs), G, r2i, i2r)
    shift = torch.tensor([0.5, -0.25, 0.0], dtype=torch.float64)
    assert torch.allclose(rev.tgt_r2i, r2i + shift) and torch.allclose(rev.tgt_i2r, i2r + shift)
    # source without object or depth -> 0 (crop hole at (3, 4) of object 0; mask borders)
    assert rev.w_i2r[0, :, 3, 4].abs().max() == 0 and rev.w_i2r[1, :, 3, 4].min() > 0.99
    assert rev.w_r2i[:, :, 0].abs().max() == 0 and rev.w_i2r[:, :, :, :2].abs().max() == 0
    # a target far outside the image -> 0
    far = r2i.clone()
    far[0, 0, 4, 5, 0] = 1e3
    rev2 = est.revise(est.begin(pairs), G, far, i2r)
    assert rev2.w_r2i[0, 0, 4, 5].abs().max() == 0 and rev2.w_r2i[0, 0, 4, 6].min() > 0.99
    # deep inside the masks the weight is 1
    assert rev.w_r2i[:, :, 4, 5].min() > 0.99


def test_depth_and_solver_residuals_fed_to_gru():
    est = _estimator()
    dz_in, resid_in = _capture(est.network.update.dz_encoder), _capture(est.network.update.flow_encoder)
    pairs, G, r2i, i2r = scene()
    B, N, H, W = 2, 2, 8, 12
    # integer image->render coords so the sampled depth is a pixel value
    i2r = i2r.clone()
    i2r[..., :2] = i2r[..., :2].round()
    state = est.begin(pairs)
    rev1 = est.revise(state, G, r2i, i2r)
    assert resid_in[0].abs().max() == 0  # no previous solver step
    tgt = pairs.render_invd.clone()
    tgt[tgt == 0] = MISSING_INVD
    x, y = i2r[..., 0].long().clamp(0, W - 1), i2r[..., 1].long().clamp(0, H - 1)
    ok = (i2r[..., 0] >= 0) & (i2r[..., 0] <= W - 1) & (i2r[..., 1] >= 0) & (i2r[..., 1] <= H - 1)
    sampled = torch.gather(tgt.flatten(2), 2, (y * W + x).flatten(2)).view(B, N, H, W) * ok
    expected = (sampled - i2r[..., 2]).clamp(-DZ_LIMIT, DZ_LIMIT)
    got = dz_in[0].view(B, 2 * N, H, W)[:, N:]
    assert torch.allclose(got, expected)
    # second step at a moved pose: residual = previous targets - new induced
    r2i_b, i2r_b = r2i + 0.3, i2r - 0.2
    est.revise(state, G, r2i_b, i2r_b)
    prev = torch.cat([rev1.tgt_r2i, rev1.tgt_i2r], 1) - torch.cat([r2i_b, i2r_b], 1)
    assert torch.allclose(resid_in[1], prev.reshape(B * 2 * N, H, W, 3).permute(0, 3, 1, 2))
    # a new outer iteration starts from zero residuals again
    est.revise(est.begin(pairs), G, r2i, i2r)
    assert resid_in[2].abs().max() == 0


@requires_native
@pytest.mark.parametrize("rgb_only", [False, True])
@pytest.mark.parametrize("corr_mode", ["all_pairs", "on_the_fly"])
def test_native_and_torch_backends_agree(rgb_only, corr_mode):
    cfg = dataclasses.replace(TINY, rgb_only=rgb_only)
    net = CIRNetwork(cfg).double()
    pairs, G, r2i, i2r = scene(rgb_only=rgb_only)
    outs = {}
    for backend in ("native", "torch"):
        est = NetworkEstimator(net, backend=backend, corr_mode=corr_mode)
        state = est.begin(pairs)
        revs = [est.revise(state, G, r2i, i2r), est.revise(state, G, r2i + 0.4, i2r - 0.3)]
        outs[backend] = revs
    for a, b in zip(outs["native"], outs["torch"]):
        for name in ("tgt_r2i", "w_r2i", "tgt_i2r", "w_i2r"):
            torch.testing.assert_close(getattr(a, name), getattr(b, name), rtol=1e-10, atol=1e-10)
        if rgb_only:
            torch.testing.assert_close(a.extras["depth_damping"], b.extras["depth_damping"], rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("backend", ["torch", pytest.param("native", marks=requires_native)])
def test_gradients_reach_every_module_through_bdpnp(backend):
    est = _estimator(backend=backend)
    pairs, G, r2i, i2r = scene()
    state = est.begin(pairs)
    loss = 0.0
    for _ in range(2):  # two inner steps: gradients also flow through the hidden state
        rev = est.revise(state, G, r2i, i2r)
        G_new = bdpnp(G, pairs.Gr, pairs.K, pairs.render_invd, rev.tgt_r2i, rev.w_r2i, pairs.crop_invd,
                      rev.tgt_i2r, rev.w_i2r, iters=3, backend=backend)
        loss = loss + 1e-3 * (G_new[:, :3, 3] - torch.tensor([0.01, 0.0, 1.0], dtype=torch.float64)).square().sum()
    loss.backward()
    for name in ("fnet.conv1.weight", "cnet.conv1.weight", "update.gru.convq.weight", "update.delta.2.weight",
                 "update.weight.2.weight", "update.corr_encoder.0.weight", "update.dz_encoder.0.weight"):
        grad = dict(est.network.named_parameters())[name].grad
        assert grad is not None and torch.isfinite(grad).all() and grad.abs().max() > 0, name


def test_gradient_clip_drops_large_entries():
    from cir.model.clipping import GradientClip

    x = torch.zeros(4, requires_grad=True)
    (GradientClip(0.01)(x) * torch.tensor([0.005, -0.02, 0.009, float("nan")])).sum().backward()
    assert torch.equal(x.grad, torch.tensor([0.005, 0.0, 0.009, 0.0]))
    y = torch.zeros(2, requires_grad=True)
    (GradientClip(0.01, mode="clamp")(y) * torch.tensor([0.5, -0.004])).sum().backward()
    assert torch.allclose(y.grad, torch.tensor([0.01, -0.004]))
    with pytest.raises(ValueError, match="limit"):
        GradientClip(0.0)


def test_bad_input_is_named():
    est = _estimator()
    pairs, G, r2i, i2r = scene()
    with pytest.raises(ValueError, match="pairs.crop_invd must be"):
        est.begin(dataclasses.replace(pairs, crop_invd=pairs.crop_invd[:, :-1]))
    with pytest.raises(ValueError, match="pairs.render_rgb must be"):
        est.begin(dataclasses.replace(pairs, render_rgb=pairs.render_rgb[:1]))
    with pytest.raises(ValueError, match="rgb_only"):
        est.begin(dataclasses.replace(pairs, rgb_only=True))
    with pytest.raises(ValueError, match=">= 0"):
        est.begin(dataclasses.replace(pairs, render_invd=-pairs.render_invd))
    bad = pairs.crop_rgb.clone()
    bad[0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="pairs.crop_rgb has NaN"):
        est.begin(dataclasses.replace(pairs, crop_rgb=bad))
    with pytest.raises(ValueError, match="multiple of 4"):
        est.begin(dataclasses.replace(pairs, crop_rgb=pairs.crop_rgb[..., :-1], render_rgb=pairs.render_rgb[..., :-1]))
    with pytest.raises(TypeError, match="pairs must be a PairBatch"):
        est.begin({"crop_rgb": pairs.crop_rgb})
    state = est.begin(pairs)
    with pytest.raises(ValueError, match="induced_i2r must be"):
        est.revise(state, G, r2i, i2r[:, :1])
    with pytest.raises(ValueError, match="G must be"):
        est.revise(state, G[0], r2i, i2r)
    with pytest.raises(TypeError, match="state must come from begin"):
        est.revise(None, G, r2i, i2r)
    with pytest.raises(ValueError, match="backend"):
        NetworkEstimator(est.network, backend="cuda")
    with pytest.raises(ValueError, match="corr_mode"):
        NetworkEstimator(est.network, corr_mode="dense")
    with pytest.raises(TypeError, match="network must be a CIRNetwork"):
        NetworkEstimator(torch.nn.Linear(2, 2))
    with pytest.raises(ValueError, match="hidden_dim must be a positive int"):
        NetworkConfig(hidden_dim=0)
    with pytest.raises(ValueError, match="multiples of 4"):
        NetworkConfig(crop_height=241)


def test_non_finite_induced_gets_zero_weight():
    est = _estimator()
    pairs, G, r2i, i2r = scene()
    r2i = r2i.clone()
    r2i[1, 0, 4, 5] = float("nan")
    rev = est.revise(est.begin(pairs), G, r2i, i2r)
    assert rev.w_r2i[1, 0, 4, 5].abs().max() == 0 and torch.isfinite(rev.w_r2i).all()


def test_auto_corr_mode_follows_volume_size(monkeypatch):
    import cir.model.estimator as mod

    pairs, G, r2i, i2r = scene()
    est = _estimator()
    assert est.begin(pairs).extras["corr_mode"] == "all_pairs"
    monkeypatch.setattr(mod, "AUTO_VOLUME_BYTES", 1000)  # smaller than this tiny volume
    state = est.begin(pairs)
    assert state.extras["corr_mode"] == "on_the_fly" and not state.corr.volume_levels
    assert torch.isfinite(est.revise(state, G, r2i, i2r).tgt_r2i).all()


def test_eval_mode_records_no_graph():
    est = _estimator()
    pairs, G, r2i, i2r = scene()
    assert est.revise(est.begin(pairs), G, r2i, i2r).tgt_r2i.requires_grad  # training mode
    est.network.eval()
    rev = est.revise(est.begin(pairs), G, r2i, i2r)
    assert not rev.tgt_r2i.requires_grad and not rev.w_i2r.requires_grad


def test_pair_order_matches_the_released_models():
    # context pairs: first N (render k, crop) for render->image, then N (crop, render k) for image->render
    est = _estimator()
    seen = _capture(est.network.cnet)
    pairs, G, r2i, i2r = scene(B=1, N=2)
    est.begin(pairs)
    x = seen[0][0]  # (2N, 6, Hc, Wc)
    crop, renders = pairs.crop_rgb[0], pairs.render_rgb[0]
    for k in range(2):
        assert torch.equal(x[k, :3], renders[k]) and torch.equal(x[k, 3:], crop)
        assert torch.equal(x[2 + k, :3], crop) and torch.equal(x[2 + k, 3:], renders[k])


def test_solver_settings_match_the_authors_damping():
    # their weights x1e-3 and ep=10, lm=1e-5 equal cir's unscaled form with lm=1e-5, ep=1e4
    est = NetworkEstimator(CIRNetwork(NetworkConfig.small()))
    assert est.solver_settings(rgb_only=False) == {"lm": 1e-5, "ep": 1e4}
    assert est.solver_settings(rgb_only=True) == {"lm": 1e-4, "ep": 100.0, "depth_ep": 1e-4}


def _gru_as_one_convolution(gru, h, x):
    # the GRU written as the authors do: each gate one 3x3 convolution over [h, all inputs]
    hx = torch.cat([h, x], dim=1)
    z = torch.sigmoid(gru.convz(hx))
    r = torch.sigmoid(gru.convr(hx))
    q = torch.tanh(gru.convq(torch.cat([r * h, x], dim=1)))
    return (1 - z) * h + z * q


def test_gru_with_the_context_share_precomputed_equals_one_convolution_per_gate():
    from cir.model.update import UpdateBlock

    torch.manual_seed(0)
    block = UpdateBlock(hidden_dim=8, context_dim=6, corr_planes=10, corr_hidden=5, motion_hidden=4,
                        motion_dim=3, head_dim=7).double()
    for p in block.parameters():  # larger than the init, so that every channel slice matters
        p.data.normal_(0, 0.3)
    P, H, W = 3, 5, 6
    net, inp, corr = torch.randn(P, 8, H, W), torch.randn(P, 6, H, W), torch.randn(P, 10, H, W)
    resid, dz = torch.randn(P, 3, H, W), torch.randn(P, 1, H, W)
    net, inp, corr, resid, dz = (t.double().requires_grad_() for t in (net, inp, corr, resid, dz))
    x = torch.cat([inp, block.corr_encoder(corr), block.flow_encoder(resid), block.dz_encoder(dz)], dim=1)
    ref = _gru_as_one_convolution(block.gru, net, x)
    new, delta, logits = block.step(net, block.context_gates(inp), corr, resid, dz)
    assert torch.allclose(new, ref, rtol=0, atol=1e-12)
    assert torch.allclose(block(net, inp, corr, resid, dz)[0], ref, rtol=0, atol=1e-12)
    assert torch.allclose(delta, block.delta(ref), atol=1e-12) and torch.allclose(logits, block.weight(ref), atol=1e-12)
    # the same gradients, to the inputs and to every parameter
    params = [net, inp, corr, resid, dz, *block.parameters()]
    g_ref = torch.autograd.grad(ref.square().sum(), params, allow_unused=True)
    new = block.step(net, block.context_gates(inp), corr, resid, dz)[0]
    g_new = torch.autograd.grad(new.square().sum(), params, allow_unused=True)
    for a, b in zip(g_ref, g_new):  # the heads get none in both
        assert (a is None) == (b is None)
        assert a is None or torch.allclose(a, b, rtol=0, atol=1e-10)
    with pytest.raises(ValueError, match="gates must be"):
        block.step(net, torch.zeros(P, 5, H, W, dtype=torch.float64), corr, resid, dz)
