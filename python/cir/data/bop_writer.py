"""Writing datasets in the BOP layout (see :mod:`cir.data.bop` for the layout).

Poses and depth come in metres and are written in BOP's millimetres. Scene
JSON files are written when a scene is finished (or when the writer closes),
so a dataset on disk is complete scene by scene.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import cv2
import numpy as np

from .objects import MM, ObjectModel, model_path
from .ply import write_ply


def _dump_json(path: str, data: Any) -> None:
    os.makedirs(os.path.dirname(path), exist_ok=True)
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(data, f, indent=1, sort_keys=False)
    os.replace(tmp, path)


def _write_image(path: str, im: np.ndarray) -> None:
    os.makedirs(os.path.dirname(path), exist_ok=True)
    if not cv2.imwrite(path, im):
        raise OSError(f"could not write image {path}")


def pose_to_bop(pose: np.ndarray) -> dict:
    """``cam_R_m2c`` (row-major 9) and ``cam_t_m2c`` (mm) of a 4x4 pose in metres."""
    pose = np.asarray(pose, dtype=np.float64)
    return {"cam_R_m2c": pose[:3, :3].reshape(-1).tolist(), "cam_t_m2c": (pose[:3, 3] / MM).tolist()}


def depth_to_png(depth_m: np.ndarray, depth_scale: float) -> np.ndarray:
    """uint16 depth image with value x depth_scale = mm; 0 stays 0 (no data), too far becomes 0."""
    mm = np.asarray(depth_m, dtype=np.float64) / MM
    raw = np.round(mm / depth_scale)
    raw[~np.isfinite(raw) | (raw < 0) | (raw > 65535)] = 0
    return raw.astype(np.uint16)


def models_info_entry(obj: ObjectModel) -> dict:
    """models_info.json entry of an object (mm), keeping declared symmetries."""
    lo, size = obj.bbox_min / MM, obj.bbox_size / MM
    entry = {
        "diameter": float(obj.diameter / MM),
        "min_x": float(lo[0]), "min_y": float(lo[1]), "min_z": float(lo[2]),
        "size_x": float(size[0]), "size_y": float(size[1]), "size_z": float(size[2]),
    }
    for key in ("symmetries_discrete", "symmetries_continuous"):
        if obj.info.get(key):
            entry[key] = obj.info[key]
    return entry


def write_models(models_dir: str, objects: Mapping[int, ObjectModel]) -> None:
    """Write obj_XXXXXX.ply (mm, with texture or vertex colours) and models_info.json."""
    os.makedirs(models_dir, exist_ok=True)
    info = {}
    for obj_id, obj in sorted(objects.items()):
        path = model_path(models_dir, obj_id)
        mesh = obj.mesh.copy()
        mesh.apply_scale(1.0 / MM)
        texture = None
        if mesh.visual.kind == "texture":
            texture = f"obj_{int(obj_id):06d}.png"
            image = getattr(mesh.visual.material, "image", None)
            if image is None:
                raise ValueError(f"object {obj_id}: texture visuals without an image")
            rgb = np.asarray(image.convert("RGB"))
            _write_image(os.path.join(models_dir, texture), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        write_ply(path, mesh, texture)
        info[str(obj_id)] = models_info_entry(obj)
    _dump_json(os.path.join(models_dir, "models_info.json"), info)


def write_camera(root: str, K: np.ndarray, width: int, height: int, depth_scale: float) -> None:
    """Dataset-level camera.json."""
    K = np.asarray(K, dtype=np.float64)
    data = {"cx": float(K[0, 2]), "cy": float(K[1, 2]), "fx": float(K[0, 0]), "fy": float(K[1, 1]),
            "width": int(width), "height": int(height), "depth_scale": float(depth_scale)}
    _dump_json(os.path.join(root, "camera.json"), data)


@dataclass
class _SceneFiles:
    camera: dict
    gt: dict
    gt_info: dict


class BopWriter:
    """Writes images and annotations of one split, scene by scene.

    Example::

        with BopWriter(root, "train_pbr") as w:
            w.add_image(1, 0, rgb=rgb, depth=depth, K=K, obj_ids=[3], poses=[T],
                        masks=[m], masks_visib=[mv], gt_info=[info])
    """

    def __init__(self, root: str | os.PathLike, split: str = "train", *, rgb_ext: str = "png"):
        if rgb_ext not in ("png", "jpg"):
            raise ValueError(f"rgb_ext must be 'png' or 'jpg', got {rgb_ext!r}")
        self.root = os.fspath(root)
        self.split = split
        self.rgb_ext = rgb_ext
        self._scenes: dict[int, _SceneFiles] = {}

    def scene_dir(self, scene_id: int) -> str:
        return os.path.join(self.root, self.split, f"{int(scene_id):06d}")

    def add_image(
        self,
        scene_id: int,
        im_id: int,
        *,
        rgb: np.ndarray,
        K: np.ndarray,
        obj_ids: Sequence[int] = (),
        poses: Sequence[np.ndarray] = (),
        depth: np.ndarray | None = None,
        depth_scale: float = 1.0,
        masks: Sequence[np.ndarray] | None = None,
        masks_visib: Sequence[np.ndarray] | None = None,
        gt_info: Sequence[dict] | None = None,
    ) -> None:
        """Write one image (RGB uint8, depth in metres) and record its annotations."""
        if len(obj_ids) != len(poses):
            raise ValueError(f"scene {scene_id}, image {im_id}: {len(obj_ids)} obj_ids but {len(poses)} poses")
        for name, seq in (("masks", masks), ("masks_visib", masks_visib), ("gt_info", gt_info)):
            if seq is not None and len(seq) != len(obj_ids):
                raise ValueError(f"scene {scene_id}, image {im_id}: {len(seq)} {name} for {len(obj_ids)} instances")
        if not (isinstance(depth_scale, (int, float)) and depth_scale > 0):
            raise ValueError(f"depth_scale must be a positive number, got {depth_scale!r}")
        d = self.scene_dir(scene_id)
        name = f"{int(im_id):06d}"
        _write_image(os.path.join(d, "rgb", f"{name}.{self.rgb_ext}"), cv2.cvtColor(np.asarray(rgb, np.uint8), cv2.COLOR_RGB2BGR))
        if depth is not None:
            _write_image(os.path.join(d, "depth", f"{name}.png"), depth_to_png(depth, depth_scale))
        for folder, seq in (("mask", masks), ("mask_visib", masks_visib)):
            for gt_id, m in enumerate(seq or []):
                _write_image(os.path.join(d, folder, f"{name}_{gt_id:06d}.png"), np.asarray(m, bool).astype(np.uint8) * 255)

        files = self._scenes.setdefault(int(scene_id), _SceneFiles({}, {}, {}))
        cam = {"cam_K": np.asarray(K, dtype=np.float64).reshape(-1).tolist()}
        if depth is not None:
            cam["depth_scale"] = float(depth_scale)
        files.camera[str(int(im_id))] = cam
        files.gt[str(int(im_id))] = [{**pose_to_bop(T), "obj_id": int(o)} for o, T in zip(obj_ids, poses)]
        if gt_info is not None:
            files.gt_info[str(int(im_id))] = [dict(x) for x in gt_info]

    def finish_scene(self, scene_id: int) -> None:
        """Write the scene's JSON files (call once its images are all added)."""
        files = self._scenes.pop(int(scene_id), None)
        if files is None:
            return
        d = self.scene_dir(scene_id)
        _dump_json(os.path.join(d, "scene_camera.json"), files.camera)
        _dump_json(os.path.join(d, "scene_gt.json"), files.gt)
        if files.gt_info:
            _dump_json(os.path.join(d, "scene_gt_info.json"), files.gt_info)

    def close(self) -> None:
        for scene_id in list(self._scenes):
            self.finish_scene(scene_id)

    def __enter__(self) -> "BopWriter":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
