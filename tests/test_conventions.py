"""The conventions profile: which networks get which, and the pieces it switches."""
from __future__ import annotations

import dataclasses

import torch

from cir.model.config import NetworkConfig
from cir.model.conventions import PROFILES, conventions_of
from cir.model.estimator import NetworkEstimator
from cir.model.network import CIRNetwork
from cir.refine.induced import induced_i2r, induced_r2i

f64 = torch.float64


def test_shipped_model_keeps_cir_conventions():
    from cir.model.pretrained import load_estimators

    rgbd, rgb = load_estimators("small-synth")
    for est in (rgbd, rgb):
        if est is not None:
            assert est.config.conventions == "cir" and est.conventions is PROFILES["cir"]


def test_profile_lookup():
    assert conventions_of("authors") is PROFILES["authors"]
    net = CIRNetwork(NetworkConfig.small())
    assert conventions_of(net) is PROFILES["cir"] and conventions_of(object()) is PROFILES["cir"]
    assert conventions_of(NetworkConfig.paper(conventions="authors")).name == "authors"


def _K():
    return torch.tensor([[[40.0, 0, 15.5], [0, 40.0, 11.5], [0, 0, 1]]], dtype=f64)


def test_clamped_induced_projects_pixels_without_depth():
    K = _K()
    G = torch.eye(4, dtype=f64)[None]
    G[0, :3, 3] = torch.tensor([0.01, 0.0, 0.5])
    Gr = G[:, None].clone()
    Gr[0, 0, 0, 3] += 0.05
    invd = torch.full((1, 1, 6, 8), 2.0, dtype=f64)
    invd[0, 0, 2, 3] = 0  # no depth
    cir = induced_r2i(G, Gr, K, invd)
    auth = induced_r2i(G, Gr, K, invd, clamp_depth=1e-3, min_z=0.01)
    assert torch.equal(cir[0, 0, 2, 3], torch.tensor([3.0, 2.0, 0.0], dtype=f64))  # its own pixel, invd 0
    # authors: lifted at 1 mm, moved by the relative pose (5 cm in x), Z clamped at 1 cm
    X = torch.tensor([(3 - 15.5) / 40 * 1e-3, (2 - 11.5) / 40 * 1e-3, 1e-3], dtype=f64)
    Y = X - torch.tensor([0.05, 0.0, 0.0], dtype=f64)  # G Gr^-1 = translation by -5 cm
    Z = max(Y[2].item(), 0.01)
    expect = torch.tensor([40 * Y[0] / Z + 15.5, 40 * Y[1] / Z + 11.5, 1 / Z], dtype=f64)
    assert torch.allclose(auth[0, 0, 2, 3], expect)
    valid = invd > 0
    assert torch.allclose(auth[valid], cir[valid])  # pixels with depth: the same either way
    assert torch.allclose(induced_i2r(G, Gr, K, invd[:, 0], clamp_depth=1e-3, min_z=0.01)[0, 0, 0, 0],
                          induced_i2r(G, Gr, K, invd[:, 0])[0, 0, 0, 0])


def _pairs(rgb_only=False, near=False):
    from cir.correspondence import PairBatch

    g = torch.Generator().manual_seed(0)
    B, N, H, W = 1, 2, 8, 8
    invd = torch.full((B, H, W), 2.0, dtype=f64)
    if near:
        invd[:, :4] = 1 / 0.15  # 15 cm: nearer than the authors' 0.2 m
    G = torch.eye(4, dtype=f64)[None]
    G[0, 2, 3] = 0.5
    from cir.refine.views import render_poses

    Gr = render_poses(G, N)
    return PairBatch(crop_rgb=torch.rand(B, 3, 4 * H, 4 * W, generator=g), crop_invd=invd,
                     crop_mask=torch.ones(B, H, W, dtype=torch.bool),
                     render_rgb=torch.rand(B, N, 3, 4 * H, 4 * W, generator=g),
                     render_invd=invd[:, None].expand(B, N, H, W).clone(),
                     render_mask=torch.ones(B, N, H, W, dtype=torch.bool),
                     K=torch.tensor([[[10.0, 0, 3.5], [0, 10.0, 3.5], [0, 0, 1]]], dtype=f64), Gr=Gr,
                     rgb_only=rgb_only), G


def _estimator(conventions, rgb_only=False):
    torch.manual_seed(0)
    cfg = dataclasses.replace(NetworkConfig.small(rgb_only=rgb_only), conventions=conventions, corr_levels=2)
    return NetworkEstimator(CIRNetwork(cfg).eval(), backend="torch")


def test_authors_min_depth_zeroes_near_sources():
    pairs, G = _pairs(near=True)
    for conv, zero in (("authors", True), ("cir", False)):
        est = _estimator(conv)
        with torch.no_grad():
            state = est.begin(pairs)
            r2i = induced_r2i(G, pairs.Gr, pairs.K, pairs.render_invd, 1e-3, 0.01)
            i2r = induced_i2r(G, pairs.Gr, pairs.K, pairs.crop_invd, 1e-3, 0.01)
            rev = est.revise(state, G, r2i, i2r)
        near_w = rev.w_i2r[:, :, :4].abs().sum()
        assert (near_w == 0) == zero, conv
        assert rev.w_i2r[:, :, 5:].abs().sum() > 0
    assert _estimator("authors").solver_settings(False)["min_depth"] == 0.2
    assert "min_depth" not in _estimator("cir").solver_settings(False)


def test_authors_rgb_depth_state_refreshes_planes_and_target_depth():
    pairs, G = _pairs(rgb_only=True)
    for conv, refreshed in (("authors", True), ("cir", False)):
        est = _estimator(conv, rgb_only=True)
        with torch.no_grad():
            state = est.begin(pairs)
            planes, tgt = state.depth_planes.clone(), state.tgt_invd.clone()
            est.set_crop_depth(state, torch.full((1, 8, 8), 4.0, dtype=f64))
        assert (not torch.equal(planes, state.depth_planes)) == refreshed, conv
        assert (not torch.equal(tgt, state.tgt_invd)) == refreshed, conv
        if refreshed:
            N = 2
            # render->image pairs: the crop is the target (plane 1, target depth); image->render: the source
            assert torch.allclose(state.depth_planes.view(1, 2 * N, 2, 8, 8)[0, :N, 1], torch.tensor(0.25))
            assert torch.allclose(state.depth_planes.view(1, 2 * N, 2, 8, 8)[0, N:, 0], torch.tensor(0.25))
            assert torch.allclose(state.tgt_invd.view(1, 2 * N, 8, 8)[0, :N], torch.tensor(4.0))


def test_authors_checkpoint_gets_the_authors_preset(tmp_path):
    import cir
    from cir.refine.presets import preset
    import pytest

    sd = {"module." + k: v for k, v in CIRNetwork(NetworkConfig.paper()).state_dict().items()}
    path = tmp_path / "released.pth"
    torch.save(sd, path)
    ref = cir.Refiner.from_pretrained(path)
    assert ref.estimator.config.conventions == "authors"
    cfg = ref.config
    assert (cfg.outer_loops, cfg.inner_loops, cfg.solver_steps, cfg.crop_size) == (4, 40, 10, (320, 240))
    assert cfg.views_for(False) == 7 and cfg.views_for(True) == 13
    assert cfg == preset("authors", learned=True)
    assert cir.Refiner.from_pretrained(path, preset="fast").config.inner_loops == 10  # asked for: kept
    with pytest.raises(ValueError, match="authors"):
        preset("authors")  # DIS
