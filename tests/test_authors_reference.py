"""cir's inner loop against the authors' own ``RaftSe3.forward``, iteration by iteration.

The data under tests/data/authors/ were made outside this repository by running the
authors' code (princeton-vl/Coupled-Iterative-Refinement, see the README there) on
small synthetic problems with random weights. Those weights are not stored: every
parameter is regenerated here from ``numpy.random.RandomState(crc32(name))`` with the
recipe of :func:`authors_state_dict`, written into an authors'-format file (a bare
``module.``-prefixed state dict) and loaded strictly by ``cir.model.checkpoint``.
"""
from __future__ import annotations

import json
import os
import zlib

import numpy as np
import pytest
import torch

from cir.model import checkpoint
from cir.model.config import NetworkConfig
from cir.model.network import CIRNetwork
from conftest import requires_native

DATA = os.path.join(os.path.dirname(__file__), "data", "authors")
PROBLEMS = ("rgbd_views3", "rgbd_views5", "rgb_views3")  # float32, as the authors run
PROBLEMS_F64 = ("rgbd_views3_f64", "rgb_views3_f64")  # both sides in float64, longer runs
ROT_TOL_DEG = 1e-2
TRANS_TOL_MM = 1e-2
F64_TOL = 1e-9  # degrees and millimetres (measured: <= 1.5e-12)


def authors_state_dict(rgb_only: bool) -> dict[str, torch.Tensor]:
    """The harness's weights: N(0, 1) per name; 4-d weights / sqrt(fan_in), everything else * 0.05."""
    shapes = {k: v.shape for k, v in CIRNetwork(NetworkConfig.paper(rgb_only=rgb_only)).state_dict().items()}
    out = {}
    for name, shape in shapes.items():
        x = np.random.RandomState(zlib.crc32(name.encode())).standard_normal(tuple(shape))
        x = x / np.sqrt(np.prod(shape[1:])) if len(shape) == 4 else x * 0.05
        out["module." + name] = torch.from_numpy(x.astype(np.float32))
    return out


def load_problem(name: str) -> dict:
    with np.load(os.path.join(DATA, f"{name}.npz")) as f:
        d = {k: f[k] for k in f.files}
    d["meta"] = json.loads(str(d["meta"]))
    return d


@pytest.fixture(scope="module")
def networks(tmp_path_factory):
    """Authors'-format checkpoints (RGB-D and RGB) written to disk and loaded back by cir."""
    out = {}
    for rgb in (False, True):
        path = tmp_path_factory.mktemp("authors") / f"{'rgb' if rgb else 'rgbd'}.pth"
        torch.save(authors_state_dict(rgb), path)
        out[rgb] = checkpoint.load_network(path).eval()
        assert out[rgb].config.conventions == "authors"
    return out


def pose_gap(A: np.ndarray, B: np.ndarray) -> tuple[float, float]:
    """(rotation degrees, translation mm) between two 4x4 poses."""
    dR = A[:3, :3].astype(np.float64) @ B[:3, :3].T.astype(np.float64)
    # atan2 of the skew and symmetric parts: accurate for small angles (arccos of the trace is not)
    s = np.linalg.norm([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]]) / 2
    c = (np.trace(dR) - 1) / 2
    return float(np.degrees(np.arctan2(s, c))), float(np.linalg.norm(A[:3, 3] - B[:3, 3]) * 1e3)


class _ReplayRenderer:
    """Stands in for the renderer of the RGB image depth: replays the depths the authors' run rendered."""

    def __init__(self, depths: np.ndarray):
        self.depths, self.calls = depths, 0

    def render(self, obj_id, poses, K, rgb=False, width=None, height=None):
        from types import SimpleNamespace

        d = self.depths[self.calls]
        assert d.shape == (height, width)
        self.calls += 1
        return SimpleNamespace(depth=d[None], rgb=None)


def run_cir(network: CIRNetwork, prob: dict, backend: str = "torch", revisions: list | None = None) -> list[np.ndarray]:
    """Drive cir's shared inner step (cir.refine.step) on a stored problem; the image pose after each iteration.

    The crops and renders are the stored ones, so the pairs are built here as ``make_pairs``
    builds them from a crop. ``revisions``, when given, collects each iteration's (targets,
    weights), (2N, H4, W4, 3) each, in the authors' pair order (render->image, then image->render).
    """
    from cir.correspondence import PairBatch
    from cir.model.estimator import NetworkEstimator
    from cir.refine.step import RENDER_MASK_DEPTH, begin, conventions_for, inner_step, solver_settings
    from cir.geometry import inverse_depth
    from cir.refine.views import grid_intrinsics, to_grid

    meta = prob["meta"]
    rgb_only, N = meta["rgb"], meta["renders"]
    est = NetworkEstimator(network, backend=backend)
    conv = conventions_for(est)
    images = torch.from_numpy(prob["images"][0]).to(network.dtype) / 255  # as the harness: in the run's dtype
    depths = torch.from_numpy(prob["depths"][0]).double()
    masks = torch.from_numpy(prob["masks"][0])
    # the poses as their forward holds them (quaternions of the stored float32 matrices)
    poses = torch.from_numpy(prob["out_poses"][0]).double()
    K4 = grid_intrinsics(torch.from_numpy(prob["K"][0, -1]).double(), 4, offset=conv.grid_offset)[None]
    G, Gr = poses[-1][None], poses[:N][None]
    render_invd = inverse_depth(to_grid(depths[:N], 4))[None]
    render_mask = render_invd > 0
    object_mask = to_grid(masks[-1], 4)[None]
    if rgb_only:
        crop_invd = render_invd[:, 0].clone()
        crop_mask = object_mask if conv.fullres_masks else render_mask[:, 0].clone()
    else:
        crop_invd, crop_mask = inverse_depth(to_grid(depths[-1], 4))[None], object_mask
    full = dict(crop_mask_full=masks[-1][None], render_mask_full=(depths[:N] > RENDER_MASK_DEPTH)[None])
    pairs = PairBatch(crop_rgb=images[-1][None], crop_invd=crop_invd, crop_mask=crop_mask,
                      render_rgb=images[:N][None], render_invd=render_invd, render_mask=render_mask,
                      K=K4, Gr=Gr, rgb_only=rgb_only, **(full if conv.fullres_masks else {}))
    renderer = _ReplayRenderer(prob["out_rendered_depth"].astype(np.float64)) if rgb_only else None
    solver = {**solver_settings(est, rgb_only), "backend": backend}
    out = []
    with torch.no_grad():
        state = begin(est, pairs)
        for it in range(meta["inner"]):
            step = inner_step(est, state, G, solver_steps=meta["solver_steps"], solver=solver, renderer=renderer,
                              obj_ids=[0], refresh_depth=it + 1 < meta["inner"])
            G, rev = step.G, step.revision
            if revisions is not None:
                revisions.append((torch.cat([rev.tgt_r2i, rev.tgt_i2r], 1)[0].numpy(),
                                  torch.cat([rev.w_r2i, rev.w_i2r], 1)[0].numpy()))
            out.append(G[0].numpy().copy())
    return out


def test_weights_load_strictly_and_reproduce(networks):
    for rgb, net in networks.items():
        sd = net.state_dict()
        ref = authors_state_dict(rgb)
        assert set("module." + k for k in sd) == set(ref)
        name = "update.weight.2.weight"
        assert torch.equal(sd[name], ref["module." + name])


@pytest.mark.parametrize("backend", ["torch", pytest.param("native", marks=requires_native)])
@pytest.mark.parametrize("name", PROBLEMS)
def test_poses_follow_the_authors_iteration_by_iteration(networks, name, backend):
    prob = load_problem(name)
    meta = prob["meta"]
    ours = run_cir(networks[meta["rgb"]], prob, backend=backend)
    theirs = prob["out_poses"][1:, -1]  # image pose after each inner iteration
    assert len(ours) == len(theirs) == meta["inner"]
    gaps = [pose_gap(a, b) for a, b in zip(ours, theirs)]
    moved = [pose_gap(prob["out_poses"][i + 1, -1], prob["out_poses"][i, -1]) for i in range(meta["inner"])]
    # the reference must move the pose by far more than the tolerance, or the test shows nothing
    assert min(m[0] for m in moved) > 100 * ROT_TOL_DEG
    for i, (deg, mm) in enumerate(gaps):
        assert deg < ROT_TOL_DEG and mm < TRANS_TOL_MM, f"{name} iteration {i}: {deg:.3g} deg, {mm:.3g} mm; all {gaps}"


@pytest.mark.parametrize("name", PROBLEMS_F64)
def test_poses_follow_the_authors_in_float64(networks, name):
    prob = load_problem(name)
    meta = prob["meta"]
    assert meta["dtype"] == "float64"
    net = CIRNetwork(networks[meta["rgb"]].config).double().eval()
    net.load_state_dict(networks[meta["rgb"]].state_dict())
    ours = run_cir(net, prob)
    theirs = prob["out_poses"][1:, -1]
    assert len(ours) == len(theirs) == meta["inner"]
    for i, (a, b) in enumerate(zip(ours, theirs)):
        deg, mm = pose_gap(a, b)
        assert deg < F64_TOL and mm < F64_TOL, f"{name} iteration {i}: {deg:.3g} deg, {mm:.3g} mm"


@pytest.mark.parametrize("name", PROBLEMS)
def test_revised_targets_and_weights_match(networks, name):
    # every revision's targets and masked weights agree to float32 precision (measured: <= 3.2e-4)
    prob = load_problem(name)
    revs: list = []
    run_cir(networks[prob["meta"]["rgb"]], prob, revisions=revs)
    assert len(revs) == prob["meta"]["inner"]
    for i, (tgt, w) in enumerate(revs):
        ref_t, ref_w = prob["out_target"][i], prob["out_weight"][i]
        if prob["meta"]["rgb"]:
            w, ref_w = w[..., :2], ref_w[..., :2]  # the RGB solver reads (u, v) only
        assert (ref_w > 0).mean() > 0.05
        assert np.abs(w - ref_w).max() < 1e-3, f"iteration {i}"
        on = (ref_w > 0).any(-1)
        assert np.abs(tgt[on] - ref_t[on]).max() < 1e-3, f"iteration {i}"


def solve_like_authors(prob: dict, it: int, damp_before_schur: bool = True, backend: str = "torch") -> np.ndarray:
    """cir's BD-PnP on the authors' own targets, weights (and RGB damping) of iteration ``it``."""
    from cir.model.conventions import PROFILES
    from cir.model.estimator import DEPTH_DAMPING_SCALE
    from cir.ops import bdpnp
    from cir.geometry import inverse_depth
    from cir.refine.views import grid_intrinsics, to_grid

    meta = prob["meta"]
    rgb, N = meta["rgb"], meta["renders"]
    conv = PROFILES["authors"]
    poses = torch.from_numpy(prob["out_poses"][it]).double()
    K4 = grid_intrinsics(torch.from_numpy(prob["K"][0, -1]).double(), 4, offset=conv.grid_offset)[None]
    depths = torch.from_numpy(prob["depths"][0]).double()
    invd_r = inverse_depth(to_grid(depths[:N], 4))[None]
    if rgb:  # the image depth: view 0's at first, then the re-render at the last pose
        invd_i = invd_r[:, 0] if it == 0 else inverse_depth(torch.from_numpy(prob["out_rendered_depth"][it - 1]).double())[None]
    else:
        invd_i = inverse_depth(to_grid(depths[-1], 4))[None]
    tgt = torch.from_numpy(prob["out_target"][it]).double()[None]
    w = torch.from_numpy(prob["out_weight"][it]).double()[None]
    kw = dict(lm=1e-5, ep=1e4, iters=meta["solver_steps"])
    if rgb:
        w = w * torch.tensor([1.0, 1.0, 0.0], dtype=w.dtype)
        eta = torch.from_numpy(prob["out_eta"][it]).double().reshape(1, *invd_i.shape[-2:])
        kw = dict(lm=1e-4, ep=100.0, depth_ep=1e-4, iters=conv.rgb_solver_steps, depth_as_variable=True,
                  depth_damping=DEPTH_DAMPING_SCALE * eta, damp_before_schur=damp_before_schur)
    G = bdpnp(poses[-1][None], poses[:N][None], K4, invd_r, tgt[:, :N], w[:, :N], invd_i, tgt[:, N:], w[:, N:],
              min_depth=conv.min_depth, backend=backend, **kw)
    return G[0].numpy()


@pytest.mark.parametrize("name", PROBLEMS)
def test_solver_reproduces_the_authors_step_on_their_own_revisions(name):
    # Without the network in the way the solver can be held much tighter. The RGB damping order
    # moves the pose by only ~1e-3 deg per step here, below the loop tolerance: this catches it.
    prob = load_problem(name)
    tol_deg, tol_mm = 2e-4, 2e-4
    for it in range(prob["meta"]["inner"]):
        d, m = pose_gap(solve_like_authors(prob, it), prob["out_poses"][it + 1, -1])
        assert d < tol_deg and m < tol_mm, f"iteration {it}: {d:.3g} deg {m:.3g} mm"
    if prob["meta"]["rgb"]:
        d, m = pose_gap(solve_like_authors(prob, 0, damp_before_schur=False), prob["out_poses"][1, -1])
        assert d > 3 * tol_deg or m > 3 * tol_mm, f"cir's damping order is as close: {d:.3g} deg {m:.3g} mm"
