"""Rebuild the reference data in this folder by running the authors' ``RaftSe3.forward``.

    python tests/data/authors/make_reference.py --authors PATH_TO_THEIR_CHECKOUT --out DIR [--only NAME ...]

``PATH_TO_THEIR_CHECKOUT`` is a checkout of princeton-vl/Coupled-Iterative-Refinement at commit
9c17ccd024d2cbe216bd323945dd5fcc8af4e461. Their modules are imported from there at run time
only (nothing of theirs is copied here or into ``cir``), and everything runs on the CPU. Their
code needs ``lietorch`` and ``torch_scatter`` (CUDA extensions): pure-torch stand-ins for the
parts it calls are installed into ``sys.modules`` first, with no-op stand-ins for the packages
that their modules import but the forward pass never uses (gin, fastcore, torchvision,
transforms3d); their ``utils`` and ``pose_models`` packages are entered without their
``__init__`` (which would import their PyTorch3D renderer, datasets and EfficientNet).

Each problem is one call of their forward in eval mode, as their test.py makes it, with

* the weights of ``authors_state_dict`` in tests/test_authors_reference.py (imported from
  there), loaded strictly into ``RaftSe3(hdim=128, cdim=128, fdim=128)`` with ``solver_method``
  "BD-PnP" (RGB-D) or "Modified BD-PnP" (RGB), CorrBlock with 4 levels of radius 3 (their
  configs/base.gin), ``num_inner_loops`` = ``inner`` and ``num_solver_steps`` = ``solver_steps``;
* the stored inputs: ``images`` (uint8, divided by 255 in the run's dtype), ``depths``,
  ``masks``, ``poses`` and ``K``;
* for RGB, a renderer standing in for their Pytorch3DRenderer: the depth of the ellipsoid
  ELLIPSOID at the pose and intrinsics asked for, K scaled by ``scale_res``, rays through
  integer pixel coordinates, computed in float64 and returned in the pose's dtype (0 off it);
* ``*_f64`` in float64 throughout: default dtype float64, the model and every input in float64,
  and ``Tensor.float`` giving float64 during the run (their code calls ``.float()`` on the
  feature maps); the others in float32, as the authors run.

Each inner iteration is recorded by wrapping their solvers as raftse3 calls them (``BA`` /
``MoBA``: the targets, the masked weights, the RGB damping ``eta``, the poses before and
after), a forward hook on their update module (the weight logits) and the renderer (the
re-rendered image depths). Each problem is written with ``np.savez_compressed``:

    meta                JSON: name, rgb, inner, solver_steps, renders, authors_commit (+ "dtype": "float64")
    images, depths, masks, poses, K      the inputs, (1, N+1, ...): N renders, then the image crop
    out_poses           (inner+1, N+1, 4, 4) float64: the poses their forward holds (SE3.matrix()),
                        as it starts, then after each inner iteration
    out_target          (inner, 2N, 24, 32, 3) float32: revised targets (render->image pairs, then image->render)
    out_weight          (inner, 2N, 24, 32, 3) float32: the weights the solver gets (sigmoid, masked)
    out_logits          (inner, 2N, 24, 32, 3) float32: the update module's weight logits
    out_eta             (inner, 1, 24, 32) float32, RGB: the learned damping of Modified BD-PnP
    out_rendered_depth  (inner, 24, 32), RGB, in the run's dtype: the image depth re-rendered after each iteration

The inputs are synthetic ellipsoid crops, 96 x 128, K = [[150, 0, 63.5], [0, 150, 47.5], [0, 0, 1]].
The renders are exact depths of the ellipsoid (semi-axes 75, 50, 40 mm along the object's x, y, z;
rays through integer pixel coordinates) with a smooth colour pattern on a black background, masks
where the depth is > 0, at the initial pose composed with the authors' perturbations
(``get_perturbations``: identity, then -22.5 and +22.5 degrees about the object's x, then y).
The image crop (last view) shows the ellipsoid at a pose other than the initial one in front of
a textured background plane, with noise; its mask is the silhouette less an occluded disc; its
depth (RGB-D problems; zeros for RGB) is noisy with holes and dropouts. The random draws behind
the crops were not kept, and they cannot be redrawn, so the inputs are read from existing files
(``--inputs-from``, this folder by default) and all the outputs are recomputed from them; the
script checks that the stored renders are the ellipsoid at the stored poses. From the committed
inputs it gives the committed float32 files bit for bit and the float64 ones to ~1e-14 (torch
2.13, CPU).
"""
from __future__ import annotations

import argparse
import contextlib
import functools
import inspect
import json
import os
import sys
import types
import warnings

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
TESTS = os.path.dirname(os.path.dirname(HERE))

AUTHORS_COMMIT = "9c17ccd024d2cbe216bd323945dd5fcc8af4e461"
ELLIPSOID = (0.075, 0.05, 0.04)  # semi-axes along the object's x, y, z (metres)
LABEL = "obj_000001"

# name -> (rgb, inner iterations, solver steps, renders, float64)
PROBLEMS = {
    "rgbd_views3": (False, 3, 3, 3, False),
    "rgbd_views5": (False, 2, 10, 5, False),
    "rgb_views3": (True, 2, 10, 3, False),
    "rgbd_views3_f64": (False, 3, 5, 3, True),
    "rgb_views3_f64": (True, 4, 10, 3, True),
}
INPUT_KEYS = ("images", "depths", "masks", "poses", "K")


# ----------------------------------------------------------------------------------------------
# lietorch stand-in: SE3 with lietorch's layout and maths (data [tx, ty, tz, qx, qy, qz, qw],
# tangent [tau, phi], retr(a) = Exp(a) * X, adjT(a) = Adj(X)^T a, matrix() = [[R, t], [0, 1]]).
# The arithmetic is pinned down further than lietorch's maths: these are the formulas, in this
# order, that give the committed float32 files bit for bit (float32 rounds differently for any
# other). Quaternions are used as stored (lietorch's C++ renormalises them on every read), the
# rotation matrix is Eigen's toRotationMatrix, points rotate by Eigen's formula
# p + w uv + v x uv with uv = 2 v x p, adjT rotates by the conjugate quaternion, and Exp takes
# its Taylor branch below 1e-3 rad (lietorch: 1e-6).

_EPS = 1e-3  # small-angle threshold of Exp


def _qmul(a, b):
    ax, ay, az, aw = a.unbind(-1)
    bx, by, bz, bw = b.unbind(-1)
    return torch.stack([aw * bx + ax * bw + ay * bz - az * by,
                        aw * by - ax * bz + ay * bw + az * bx,
                        aw * bz + ax * by - ay * bx + az * bw,
                        aw * bw - ax * bx - ay * by - az * bz], -1)


def _qconj(q):
    return torch.cat([-q[..., :3], q[..., 3:]], -1)


def _qrotate(q, p):
    """Rotate points p (..., 3) by quaternions q (..., 4), broadcasting."""
    v, w = q[..., :3], q[..., 3:]
    v, p = torch.broadcast_tensors(v, p)
    uv = 2 * torch.linalg.cross(v, p, dim=-1)
    return p + w * uv + torch.linalg.cross(v, uv, dim=-1)


def _qmatrix(q):
    """(..., 3, 3) rotation matrices of quaternions q (..., 4)."""
    x, y, z, w = q.unbind(-1)
    R = torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
                     2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
                     2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)
    return R.view(*q.shape[:-1], 3, 3)


def _hat(v):
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], -1).view(*v.shape[:-1], 3, 3)


def _so3_exp(phi):
    theta2 = (phi * phi).sum(-1, keepdim=True)
    theta = theta2.sqrt()
    small = theta < _EPS
    safe = torch.where(small, torch.ones_like(theta), theta)
    imag = torch.where(small, 0.5 - theta2 / 48.0 + theta2 * theta2 / 3840.0, torch.sin(0.5 * safe) / safe)
    real = torch.where(small, 1 - theta2 / 8.0 + theta2 * theta2 / 384.0, torch.cos(0.5 * safe))
    return torch.cat([imag * phi, real], -1)


def _so3_left_jacobian(phi):
    theta2 = (phi * phi).sum(-1, keepdim=True)[..., None]
    theta = theta2.sqrt()
    small = theta < _EPS
    safe = torch.where(small, torch.ones_like(theta), theta)
    c1 = torch.where(small, 0.5 - theta2 / 24.0, (1 - torch.cos(safe)) / (safe * safe))
    c2 = torch.where(small, 1.0 / 6.0 - theta2 / 120.0, (safe - torch.sin(safe)) / (safe * safe * safe))
    Phi = _hat(phi)
    eye = torch.eye(3, dtype=phi.dtype, device=phi.device)
    return eye + c1 * Phi + c2 * (Phi @ Phi)


class _LieGroup:
    def __init__(self, data):
        self.data = data

    @property
    def shape(self):
        return self.data.shape[:-1]

    @property
    def device(self):
        return self.data.device

    @property
    def dtype(self):
        return self.data.dtype

    def __getitem__(self, index):
        return self.__class__(self.data[index])

    def __setitem__(self, index, item):
        self.data[index] = item.data

    def detach(self):
        return self.__class__(self.data.detach())

    def to(self, *args, **kwargs):
        return self.__class__(self.data.to(*args, **kwargs))

    def __repr__(self):
        return f"{self.__class__.__name__}: size={tuple(self.shape)}, dtype={self.dtype} (stand-in)"


class SE3(_LieGroup):
    group_name = "SE3"
    manifold_dim = 6
    embedded_dim = 7

    def __init__(self, data):
        if isinstance(data, SO3):
            data = torch.cat([torch.zeros_like(data.data[..., :3]), data.data], -1)
        super().__init__(data)

    def _tq(self):
        return self.data[..., :3], self.data[..., 3:]

    @classmethod
    def exp(cls, a):
        tau, phi = a[..., :3], a[..., 3:]
        t = (_so3_left_jacobian(phi) @ tau[..., None])[..., 0]
        return cls(torch.cat([t, _so3_exp(phi)], -1))

    def inv(self):
        t, q = self._tq()
        qi = _qconj(q)
        return SE3(torch.cat([-_qrotate(qi, t), qi], -1))

    def mul(self, other):
        t1, q1 = self._tq()
        t2, q2 = other._tq()
        return SE3(torch.cat([t1 + _qrotate(q1, t2), _qmul(*torch.broadcast_tensors(q1, q2))], -1))

    def act(self, p):
        t, q = self._tq()
        if p.shape[-1] == 3:
            return _qrotate(q, p) + t
        if p.shape[-1] == 4:
            x = _qrotate(q, p[..., :3]) + t * p[..., 3:]
            return torch.cat([x, p[..., 3:].expand(*x.shape[:-1], 1)], -1)
        raise ValueError(f"points of dimension {p.shape[-1]}")

    def __mul__(self, other):
        if isinstance(other, _LieGroup):
            return self.mul(other)
        if isinstance(other, torch.Tensor):
            return self.act(other)
        return NotImplemented

    def retr(self, a):
        return SE3.exp(a).mul(self)

    def adjT(self, a):
        """Adj(X)^T a = [R^T a1, R^T (a2 - t x a1)] for Adj(X) = [[R, [t]x R], [0, R]]."""
        t, q = self._tq()
        qi = _qconj(q)
        a1, a2 = a[..., :3], a[..., 3:]
        return torch.cat([_qrotate(qi, a1), _qrotate(qi, a2 - torch.linalg.cross(t.expand_as(a1), a1, dim=-1))], -1)

    def matrix(self):
        t, q = self._tq()
        top = torch.cat([_qmatrix(q), t[..., None]], -1)
        bottom = torch.zeros_like(top[..., :1, :])
        bottom[..., 0, 3] = 1
        return torch.cat([top, bottom], -2)


class SO3(_LieGroup):  # imported by name; the forward pass does not use it
    group_name = "SO3"
    manifold_dim = 3
    embedded_dim = 4

    def __init__(self, data):
        if isinstance(data, SE3):
            data = data.data[..., 3:7]
        super().__init__(data)


class Sim3(_LieGroup):  # imported by name and used in isinstance checks only
    group_name = "Sim3"
    manifold_dim = 7
    embedded_dim = 8


# ----------------------------------------------------------------------------------------------
# torch_scatter stand-in (scatter along ``dim`` with a 1-d index broadcast over the other dims)

def _broadcast_index(index, src, dim):
    dim = dim % src.dim()
    if index.dim() == 1:
        index = index.view([1] * dim + [-1] + [1] * (src.dim() - dim - 1))
    return index.expand_as(src), dim


def scatter_sum(src, index, dim=-1, out=None, dim_size=None):
    idx, dim = _broadcast_index(index, src, dim)
    if out is None:
        size = list(src.shape)
        size[dim] = dim_size if dim_size is not None else (int(index.max()) + 1 if index.numel() else 0)
        out = torch.zeros(size, dtype=src.dtype, device=src.device)
    return out.scatter_add_(dim, idx, src)


def scatter_mean(src, index, dim=-1, out=None, dim_size=None):
    out = scatter_sum(src, index, dim, out, dim_size)
    dim = dim % src.dim()
    count = scatter_sum(torch.ones(index.shape, dtype=src.dtype, device=src.device), index, 0, None, out.shape[dim])
    count = count.clamp(min=1).view([1] * dim + [-1] + [1] * (out.dim() - dim - 1))
    return out / count


# ----------------------------------------------------------------------------------------------
# the rest of their imports

_GIN_BINDINGS = {  # configs/base.gin, the values their forward pass reads
    "CorrBlock.num_levels": 4,
    "CorrBlock.radius": 3,
}


def _configurable(*args, **kwargs):
    """gin.configurable: fills missing arguments from _GIN_BINDINGS, else leaves the callable alone."""

    def wrap(obj):
        target = obj.__init__ if inspect.isclass(obj) else obj
        params = list(inspect.signature(target).parameters)
        bound = {p: _GIN_BINDINGS[f"{obj.__name__}.{p}"] for p in params if f"{obj.__name__}.{p}" in _GIN_BINDINGS}
        if not bound:
            return obj

        @functools.wraps(target)
        def call(*a, **kw):
            given = inspect.signature(target).bind_partial(*a, **kw).arguments
            return target(*a, **{**{k: v for k, v in bound.items() if k not in given}, **kw})

        if inspect.isclass(obj):
            obj.__init__ = call
            return obj
        return call

    if len(args) == 1 and callable(args[0]) and not kwargs:
        return wrap(args[0])
    return wrap


def _store_attr(names=None, self=None, **kwargs):
    """fastcore.store_attr(): every argument of the calling __init__ becomes an attribute."""
    frame = sys._getframe(1)
    code = frame.f_code
    args = code.co_varnames[:code.co_argcount + code.co_kwonlyargcount]
    self = frame.f_locals[args[0]] if self is None else self
    for name in args[1:]:
        setattr(self, name, frame.f_locals[name])


class _Unavailable:
    def __init__(self, *a, **k):
        raise RuntimeError("stand-in: not available in this harness")


def _module(name, **attrs):
    m = types.ModuleType(name)
    m.__dict__.update(attrs)
    m.__stand_in__ = True
    return m


class _TorchForTheirCpu(types.ModuleType):
    """``torch`` for their projective_ops_rgb: its ``torch.as_tensor(..., device="cuda")`` (an
    assignment to an empty selection of pose data) lands on the CPU instead."""

    def __getattr__(self, name):
        return getattr(torch, name)

    @staticmethod
    def as_tensor(data, dtype=None, device=None):
        return torch.as_tensor(data, dtype=dtype, device="cpu" if str(device).startswith("cuda") else device)


def install_stand_ins():
    lietorch = _module("lietorch", SE3=SE3, SO3=SO3, Sim3=Sim3)
    scatter = _module("torch_scatter", scatter_sum=scatter_sum, scatter_mean=scatter_mean)
    gin = _module("gin", configurable=_configurable)
    fastcore_all = _module("fastcore.all", store_attr=_store_attr)
    fastcore = _module("fastcore", all=fastcore_all)
    resnet = _module("torchvision.models.resnet", BasicBlock=_Unavailable, Bottleneck=_Unavailable, ResNet=_Unavailable)
    tv_models = _module("torchvision.models", resnet=resnet, resnet18=_Unavailable, resnet34=_Unavailable,
                        resnet50=_Unavailable)
    torchvision = _module("torchvision", models=tv_models)
    transforms3d = _module("transforms3d", euler=_module("transforms3d.euler"))
    for m in (lietorch, scatter, gin, fastcore, fastcore_all, torchvision, tv_models, resnet, transforms3d):
        sys.modules.setdefault(m.__name__, m)
    for name in ("lietorch", "torch_scatter"):
        if not getattr(sys.modules[name], "__stand_in__", False):
            raise RuntimeError(f"a real {name} is already imported; this harness runs with its own stand-in")


def _bare_package(name, path):
    """Their package without its __init__ (which imports the renderer, datasets, ...)."""
    pkg = types.ModuleType(name)
    pkg.__path__ = [path]
    pkg.__file__ = os.path.join(path, "__init__.py")
    sys.modules[name] = pkg
    return pkg


def import_authors(root):
    """Their pose_models.raftse3, imported from the checkout at ``root`` with the stand-ins in place."""
    import importlib

    root = os.path.abspath(root)
    if not os.path.isfile(os.path.join(root, "pose_models", "raftse3.py")):
        raise SystemExit(f"{root}: not a checkout of princeton-vl/Coupled-Iterative-Refinement")
    install_stand_ins()
    sys.path.insert(0, root)
    os.environ.setdefault("MPLBACKEND", "Agg")  # their utils/transforms.py imports pyplot
    utils = _bare_package("utils", os.path.join(root, "utils"))
    for sub in ("transforms", "raft_utils"):  # what utils/__init__ star-imports, less the renderer and augmentation
        mod = importlib.import_module(f"utils.{sub}")
        utils.__dict__.update({k: v for k, v in vars(mod).items() if not k.startswith("_")})
    _bare_package("pose_models", os.path.join(root, "pose_models"))
    raftse3 = importlib.import_module("pose_models.raftse3")
    pops_rgb = importlib.import_module("utils.geom.projective_ops_rgb")
    pops_rgb.torch = _TorchForTheirCpu("torch")
    return raftse3


# ----------------------------------------------------------------------------------------------
# the renderer and the weights

def ellipsoid_depth(poses, K, height, width, axes=ELLIPSOID):
    """(B, height, width) float64 depth of the ellipsoid at object-to-camera ``poses`` (B, 4, 4)."""
    poses, K = poses.double(), K.double()
    a = torch.tensor(axes, dtype=torch.float64)
    i, j = torch.meshgrid(torch.arange(height, dtype=torch.float64), torch.arange(width, dtype=torch.float64),
                          indexing="ij")
    fx, fy, cx, cy = K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2]
    d = torch.stack([(j - cx[:, None, None]) / fx[:, None, None], (i - cy[:, None, None]) / fy[:, None, None],
                     torch.ones(len(K), height, width, dtype=torch.float64)], -1)  # camera rays with z = 1
    R, t = poses[:, :3, :3], poses[:, :3, 3]
    o = -(R.transpose(1, 2) @ t[..., None])[..., 0] / a  # camera centre in the object frame, axes scaled out
    e = (d @ R[:, None]) / a  # R^T d per pixel, axes scaled out
    A = (e * e).sum(-1)
    B = 2 * (e * o[:, None, None]).sum(-1)
    C = (o * o).sum(-1)[:, None, None] - 1
    disc = B * B - 4 * A * C
    z = (-B - disc.clamp(min=0).sqrt()) / (2 * A)
    return torch.where((disc >= 0) & (z > 0), z, torch.zeros_like(z))


class EllipsoidRenderer:
    """Their ``Pytorch3DRenderer()(labels, poses, K, resolution, scale_res=...)``, depth only."""

    def __init__(self):
        self.depths = []

    def __call__(self, labels, poses, K, resolution, scale_res=1.0, **kwargs):
        h, w = (int(v) for v in (resolution[0].double() * scale_res).long())
        Ks = K.clone()
        Ks[:, :2] = Ks[:, :2] * scale_res
        depth = ellipsoid_depth(poses, Ks, h, w).to(poses.dtype)
        self.depths.append(depth)
        return None, depth, None


def authors_weights(rgb_only):
    """``authors_state_dict`` of tests/test_authors_reference.py, without the ``module.`` prefix."""
    if TESTS not in sys.path:
        sys.path.insert(0, TESTS)
    from test_authors_reference import authors_state_dict

    return {k[len("module."):]: v for k, v in authors_state_dict(rgb_only).items()}


# ----------------------------------------------------------------------------------------------

@contextlib.contextmanager
def run_dtype(f64):
    """float64 throughout for the *_f64 problems: default dtype, and ``.float()`` kept in float64."""
    before = torch.get_default_dtype()
    if f64:
        assert "float" not in vars(torch.Tensor)
        torch.set_default_dtype(torch.float64)
        torch.Tensor.float = lambda self, memory_format=torch.preserve_format: self.to(torch.float64)
    try:
        yield
    finally:
        torch.set_default_dtype(before)
        if f64:
            del torch.Tensor.float


def check_renders(name, inputs, renders):
    """The stored renders must be the ellipsoid at the stored poses (else ELLIPSOID is wrong)."""
    poses, K, depths = (torch.from_numpy(inputs[k][0, :renders]) for k in ("poses", "K", "depths"))
    z = ellipsoid_depth(poses, K, *depths.shape[-2:])
    gap = (z - depths.double()).abs().max().item()
    if gap > 1e-5 or ((z > 0) != (depths > 0)).any():
        raise SystemExit(f"{name}: the stored renders are not the ellipsoid {ELLIPSOID} (gap {gap:.3g} m)")


def make_problem(raftse3, name, inputs, authors_commit=AUTHORS_COMMIT):
    rgb, inner, solver_steps, renders, f64 = PROBLEMS[name]
    assert inputs["poses"].shape[1] == renders + 1, (name, inputs["poses"].shape)
    check_renders(name, inputs, renders)
    dtype = torch.float64 if f64 else torch.float32
    meta = {"name": name, "rgb": rgb, "inner": inner, "solver_steps": solver_steps, "renders": renders,
            "authors_commit": authors_commit}
    if f64:
        meta["dtype"] = "float64"

    rec = {"poses": [], "target": [], "weight": [], "eta": [], "logits": []}

    def record(solver):
        def wrapped(target, weight, *args):
            # BA(target, weight, eta, Gs, ...), MoBA(target, weight, Gs, ...)
            Gs = args[1] if solver.__name__ == "BA" else args[0]
            if not rec["poses"]:
                rec["poses"].append(Gs.matrix()[0])
            if solver.__name__ == "BA":
                rec["eta"].append(args[0][0])
            rec["target"].append(target[0])
            rec["weight"].append(weight[0])
            out = solver(target, weight, *args)
            rec["poses"].append(out[0].matrix()[0])
            return out

        wrapped.__name__ = solver.__name__
        return wrapped

    saved = raftse3.BA, raftse3.MoBA
    with run_dtype(f64), torch.no_grad():
        model = raftse3.RaftSe3(hdim=128, cdim=128, fdim=128, solver_method="Modified BD-PnP" if rgb else "BD-PnP")
        model.load_state_dict(authors_weights(rgb), strict=True)
        model = model.to(dtype).eval()
        hook = model.update.register_forward_hook(lambda mod, args, out: rec["logits"].append(out[2][0]))
        raftse3.BA, raftse3.MoBA = record(raftse3.BA), record(raftse3.MoBA)
        renderer = EllipsoidRenderer()
        t = lambda k: torch.from_numpy(inputs[k])
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # their pure-torch correlation sampler, meshgrid, cholesky
                out = model(Gs=t("poses").to(dtype), images=t("images").to(dtype) / 255,
                            depths_fullres=t("depths").to(dtype), masks_fullres=t("masks"),
                            intrinsics_mat=t("K").to(dtype), labels=[LABEL], num_solver_steps=solver_steps,
                            num_inner_loops=inner, renderer=renderer)
        finally:
            raftse3.BA, raftse3.MoBA = saved
            hook.remove()
    assert len(rec["target"]) == len(rec["logits"]) == inner and len(rec["poses"]) == inner + 1
    assert torch.equal(SE3(out["Gs"][-1]).matrix()[0], rec["poses"][-1])  # what their forward returns

    f32 = lambda xs: torch.stack(xs).float().numpy()
    res = {"meta": np.array(json.dumps(meta))}
    res.update({k: inputs[k] for k in INPUT_KEYS})
    res["out_poses"] = torch.stack(rec["poses"]).double().numpy()
    res["out_target"] = f32(rec["target"])
    res["out_weight"] = f32(rec["weight"])
    res["out_logits"] = f32(rec["logits"])
    if rgb:
        assert len(renderer.depths) == inner
        res["out_eta"] = f32(rec["eta"])
        res["out_rendered_depth"] = torch.stack([d[0] for d in renderer.depths]).numpy()
    return res


def checkout_commit(root):
    """HEAD of ``root`` when it is a git checkout (None for an exported tree)."""
    import subprocess

    if not os.path.exists(os.path.join(root, ".git")):
        return None
    try:
        return subprocess.run(["git", "-C", root, "rev-parse", "HEAD"], capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


def load_inputs(directory, name):
    with np.load(os.path.join(directory, f"{name}.npz")) as f:
        return {k: f[k] for k in INPUT_KEYS}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--authors", required=True, help="checkout of princeton-vl/Coupled-Iterative-Refinement")
    ap.add_argument("--out", required=True, help="folder to write the .npz files into")
    ap.add_argument("--only", nargs="+", choices=sorted(PROBLEMS), metavar="NAME", help="some problems only")
    ap.add_argument("--inputs-from", default=HERE, help="folder whose .npz files give the inputs (default: this one)")
    ap.add_argument("--authors-commit", default=AUTHORS_COMMIT, help="commit of the checkout, for meta")
    args = ap.parse_args(argv)
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    head = checkout_commit(args.authors)
    if head is not None and head != args.authors_commit:
        print(f"warning: {args.authors} is at {head}, not {args.authors_commit} (written into meta)", file=sys.stderr)
    raftse3 = import_authors(args.authors)
    os.makedirs(args.out, exist_ok=True)
    for name in args.only or PROBLEMS:
        res = make_problem(raftse3, name, load_inputs(args.inputs_from, name), args.authors_commit)
        path = os.path.join(args.out, f"{name}.npz")
        np.savez_compressed(path, **res)
        print(f"{path}: {', '.join(f'{k} {v.shape}' for k, v in res.items() if k != 'meta')}")


if __name__ == "__main__":
    main()
