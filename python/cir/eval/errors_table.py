"""VSD, MSSD and MSPD of every scored (estimate, GT instance) pair of a dataset.

MSSD and MSPD run batched per object (:mod:`cir.eval.batched`); VSD runs image
by image, rendering each estimate and each GT instance once. Units follow
the BOP toolkit: mm and pixels, models from the dataset's model files in mm.
"""
from __future__ import annotations

import warnings
from typing import Any

import numpy as np

from cir.geometry.symmetry import symmetries

from .batched import mspd_batched, mssd_batched
from .settings import EvalSettings
from .validity import describe_estimate, invalid_pose_reason
from .vsd import sphere_projections_overlap, vsd_from_depths

__all__ = ["compute_errors"]


def compute_errors(dataset: Any, estimates: list, jobs: list, settings: EvalSettings, *,
                   progress: bool = False, device: Any = None, renderer: Any = None,
                   skipped: list | None = None) -> dict:
    """``{(scene_id, im_id, obj_id): {metric: (E, G, T) normalised errors}}`` for every target.

    ``jobs`` lists, per target image, ``(image, [(obj_id, valid, gt_ids, estimate indices)])``
    as built by :func:`cir.eval.score.score_estimates`. An image whose VSD fails (a bad depth PNG)
    gets VSD 1 (a miss) for its estimates and a message in ``skipped``; the other images go on.
    """
    from cir.data.results import metres_to_mm

    info = dataset.models_info
    out: dict = {}
    pairs: dict[int, list] = {}  # obj_id -> [(key, e_k, g_k, est index, image, gt_id)]
    for image, groups in jobs:
        for obj_id, valid, gt_ids, chosen in groups:
            key = (image.scene_id, image.im_id, obj_id)
            out[key] = {m: np.zeros((len(chosen), len(gt_ids), settings.settings_count(m))) for m in settings.metrics}
            for e_k, i in enumerate(chosen):
                for g_k, gt_id in enumerate(gt_ids):
                    pairs.setdefault(obj_id, []).append((key, e_k, g_k, i, image, gt_id))

    # Poses in the toolkit's units: R 3x3, t in mm exactly as written in the files.
    est_pose: dict[int, tuple | None] = {}
    for obj_pairs in pairs.values():
        for *_, i, _, _ in obj_pairs:
            if i not in est_pose:
                est_pose[i] = _estimate_pose(estimates[i], i, metres_to_mm)

    def gt_pose(image, gt_id):
        raw = dataset.scene(image.scene_id).gt[image.im_id][gt_id]
        return (np.asarray(raw["cam_R_m2c"], dtype=np.float64).reshape(3, 3),
                np.asarray(raw["cam_t_m2c"], dtype=np.float64).reshape(3, 1))

    width = _image_width(dataset, jobs)
    for obj_id, obj_pairs in pairs.items():
        diameter = float(info[obj_id]["diameter"])
        need_points = {"mssd", "mspd"} & set(settings.metrics)
        if need_points:
            pts = _model_points(dataset, obj_id)
            syms = symmetries(info[obj_id], settings.max_sym_disc_step)
        Re, te, Rg, tg, Ks, usable = [], [], [], [], [], []
        for key, e_k, g_k, i, image, gt_id in obj_pairs:
            R_g, t_g = gt_pose(image, gt_id)
            pose = est_pose[i]
            usable.append(pose is not None)
            R_e, t_e = pose if pose is not None else (np.eye(3), np.zeros((3, 1)))
            Re.append(R_e); te.append(t_e); Rg.append(R_g); tg.append(t_g); Ks.append(image.K)
        Re, te, Rg, tg, Ks = (np.stack(a) for a in (Re, te, Rg, tg, Ks))
        usable = np.asarray(usable)
        if "mssd" in settings.metrics:
            # Toolkit shortcut: centres a diameter or more apart -> infinite MSSD.
            near = usable & (np.linalg.norm((te - tg)[..., 0], axis=1) < diameter)
            vals = np.full(len(obj_pairs), np.inf)
            if near.any():
                vals[near] = mssd_batched(Re[near], te[near], Rg[near], tg[near], pts, syms, device=device).cpu().numpy()
            _fill(out, obj_pairs, "mssd", vals[:, None] / diameter)
        if "mspd" in settings.metrics:
            vals = np.full(len(obj_pairs), np.inf)
            if usable.any():
                vals[usable] = mspd_batched(Re[usable], te[usable], Rg[usable], tg[usable], Ks[usable], pts, syms,
                                            device=device).cpu().numpy()
            _fill(out, obj_pairs, "mspd", (settings.mspd_reference_width / width) * vals[:, None])

    if "vsd" in settings.metrics:
        _vsd_errors(dataset, jobs, out, est_pose, gt_pose, settings, progress, renderer,
                    skipped if skipped is not None else [])
    return out


def _fill(out, obj_pairs, metric, values):
    for (key, e_k, g_k, *_), v in zip(obj_pairs, values):
        out[key][metric][e_k, g_k, :] = v


def _estimate_pose(e, i, metres_to_mm):
    pose = np.asarray(e.pose, dtype=np.float64)
    reason = invalid_pose_reason(pose[:3, :3], pose[:3, 3])
    if reason is not None:
        warnings.warn(f"{describe_estimate(e, i)}: {reason}; counted as a miss", RuntimeWarning, stacklevel=4)
        return None
    return pose[:3, :3].copy(), np.array([[metres_to_mm(x)] for x in pose[:3, 3]], dtype=np.float64)


def _model_points(dataset, obj_id) -> np.ndarray:
    """All vertices of the model file in mm, as the toolkit's ``load_ply(...)["pts"]``."""
    from cir.data.objects import load_mesh, model_path

    return np.asarray(load_mesh(model_path(dataset.models_dir, obj_id), scale=1.0).vertices, dtype=np.float64)


def _image_width(dataset, jobs) -> float:
    size = dataset.image_size
    if size is not None:
        return float(size[0])
    for image, _ in jobs:  # no camera.json: the first test image tells
        im = image.depth_mm() if image.has_depth() else image.rgb()
        return float(im.shape[1])
    return 640.0


def _vsd_errors(dataset, jobs, out, est_pose, gt_pose, settings, progress, renderer, skipped):
    from tqdm import tqdm

    info = dataset.models_info
    todo = [(image, groups) for image, groups in jobs if any(len(c) and len(g) for _, _, g, c in groups)]
    if renderer is None and todo:
        from .render_adapter import DepthRenderer

        obj_ids = sorted({obj_id for _, groups in todo for obj_id, *_ in groups})
        renderer = DepthRenderer.from_objects(dataset.load_objects(obj_ids), 640, 480)
    for image, groups in tqdm(todo, desc="VSD", unit="image", disable=not progress):
        if not image.has_depth():
            raise FileNotFoundError(f"VSD needs depth images: scene {image.scene_id}, image {image.im_id} has none "
                                    "(score without VSD with --metrics mssd,mspd)")
        try:  # one bad depth image never costs the others
            _vsd_image(image, groups, out, est_pose, gt_pose, settings, renderer, info)
        except Exception as err:
            from cir.io import describe_error

            for obj_id, *_ in groups:
                out[(image.scene_id, image.im_id, obj_id)]["vsd"][:] = 1.0
            skipped.append(f"scene {image.scene_id} image {image.im_id}: {describe_error(err)}; "
                           "its estimates count as VSD misses")


def _vsd_image(image, groups, out, est_pose, gt_pose, settings, renderer, info):
    """VSD of one image's scored estimates, into ``out``."""
    depth = image.depth_mm()
    if hasattr(renderer, "resize"):
        renderer.resize(depth.shape[1], depth.shape[0])
    K = np.asarray(image.K, dtype=np.float64)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    gt_depth: dict[int, np.ndarray] = {}
    for obj_id, _, gt_ids, chosen in groups:
        key = (image.scene_id, image.im_id, obj_id)
        diameter = float(info[obj_id]["diameter"])
        for e_k, i in enumerate(chosen):
            pose = est_pose[i]
            est_depth = None
            for g_k, gt_id in enumerate(gt_ids):
                R_g, t_g = gt_pose(image, gt_id)
                # Toolkit shortcut: bounding spheres' projections apart -> VSD = 1.
                if pose is None or not sphere_projections_overlap(0.5 * diameter, pose[1], t_g):
                    out[key]["vsd"][e_k, g_k, :] = 1.0
                    continue
                if est_depth is None:
                    est_depth = renderer.render_object(obj_id, pose[0], pose[1], fx, fy, cx, cy)["depth"]
                if gt_id not in gt_depth:
                    gt_depth[gt_id] = renderer.render_object(obj_id, R_g, t_g, fx, fy, cx, cy)["depth"]
                out[key]["vsd"][e_k, g_k, :] = vsd_from_depths(
                    est_depth, gt_depth[gt_id], depth, K, settings.vsd_delta, settings.vsd_taus,
                    settings.vsd_normalized_by_diameter, diameter, "step")
