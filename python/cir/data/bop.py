"""Reading BOP-format datasets.

Layout (https://github.com/thodan/bop_toolkit/blob/master/docs/bop_datasets_format.md)::

    ROOT/camera.json                      fx, fy, cx, cy, width, height, depth_scale
    ROOT/models[_eval]/models_info.json   per obj_id: diameter, bbox, symmetries (mm)
    ROOT/models[_eval]/obj_000001.ply     meshes (mm)
    ROOT/test_targets_bop19.json          optional: which instances to estimate
    ROOT/SPLIT/000001/scene_camera.json   per im_id: cam_K (row-major 9), depth_scale
    ROOT/SPLIT/000001/scene_gt.json       per im_id: [{obj_id, cam_R_m2c (row-major 9), cam_t_m2c (mm)}]
    ROOT/SPLIT/000001/scene_gt_info.json  per im_id: [{bbox_obj, bbox_visib, visib_fract, px_count_*}]
    ROOT/SPLIT/000001/rgb|gray/000000.png|jpg
    ROOT/SPLIT/000001/depth/000000.png    uint16, x depth_scale = mm
    ROOT/SPLIT/000001/mask[_visib]/000000_000000.png   im_id _ gt_id

Everything is read lazily: scene files when a scene is first touched, images
only when asked for. Poses come out as 4x4 object-to-camera matrices in metres.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, Iterator

import cv2
import numpy as np

from .objects import MM, ObjectModel, load_objects, read_models_info

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".tif", ".tiff")


def load_json(path: str) -> Any:
    """Parse a JSON file; errors name the file."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"BOP file not found: {path}")
    try:
        with open(path) as f:
            return json.load(f)
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from err


def require(entry: Any, key: str, where: str) -> Any:
    """``entry[key]``, or a KeyError that names the file/entry and the key."""
    if not isinstance(entry, dict) or key not in entry:
        have = sorted(entry) if isinstance(entry, dict) else type(entry).__name__
        raise KeyError(f"{where}: missing key {key!r} (has {have})")
    return entry[key]


def number(value: Any, key: str, where: str) -> float:
    """A finite real number, or a ValueError naming the file and key."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
        raise ValueError(f"{where}: {key!r} must be a finite number, got {value!r} ({type(value).__name__})")
    return float(value)


def numbers(value: Any, count: int, key: str, where: str) -> np.ndarray:
    """``count`` finite numbers as float64, or a ValueError naming the file and key."""
    try:
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: {key!r} must be {count} numbers, got {value!r}") from None
    if arr.size != count or not np.all(np.isfinite(arr)):
        raise ValueError(f"{where}: {key!r} must be {count} finite numbers, got {value!r}")
    return arr


def pose_from_bop(R: Any, t: Any, where: str = "pose") -> np.ndarray:
    """4x4 pose in metres from BOP ``cam_R_m2c`` (row-major 9) and ``cam_t_m2c`` (mm)."""
    T = np.eye(4)
    T[:3, :3] = numbers(R, 9, "cam_R_m2c", where).reshape(3, 3)
    T[:3, 3] = numbers(t, 3, "cam_t_m2c", where) * MM
    return T


def read_image(path: str, flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray:
    """Decode an image file with OpenCV; errors name the file."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"image not found: {path}")
    im = cv2.imread(path, flags)
    if im is None:
        raise ValueError(f"could not decode image {path}")
    return im


@dataclass
class Instance:
    """One annotated object instance of an image."""

    gt_id: int  # index in the image's scene_gt list
    obj_id: int
    pose: np.ndarray  # 4x4 object-to-camera, metres
    info: dict = field(default_factory=dict)  # scene_gt_info entry (bbox_obj, bbox_visib, visib_fract, ...)

    @property
    def visib_fract(self) -> float | None:
        return self.info.get("visib_fract")


@dataclass
class BopImage:
    """One image of a scene with its annotations; pixels are read on demand."""

    scene: "BopScene"
    im_id: int
    K: np.ndarray  # 3x3
    depth_scale: float | None  # depth PNG value x depth_scale = mm
    instances: list[Instance]

    @property
    def scene_id(self) -> int:
        return self.scene.scene_id

    def _path(self, folder: str) -> str | None:
        return self.scene.files(folder).get((self.im_id,))

    def rgb(self) -> np.ndarray:
        """(H, W, 3) uint8 RGB (grey images are repeated over 3 channels)."""
        path = self._path("rgb") or self._path("gray")
        if path is None:
            raise FileNotFoundError(f"no rgb/ or gray/ image for im_id {self.im_id} in {self.scene.path}")
        im = read_image(path, cv2.IMREAD_UNCHANGED)
        if im.dtype != np.uint8:  # e.g. 16-bit ITODD grey
            im = cv2.convertScaleAbs(im, alpha=255.0 / max(1, int(im.max())))
        if im.ndim == 2:
            return np.repeat(im[..., None], 3, axis=2)
        return cv2.cvtColor(im[..., :3], cv2.COLOR_BGR2RGB)

    def has_depth(self) -> bool:
        return self._path("depth") is not None

    def depth(self) -> np.ndarray:
        """(H, W) float32 depth in metres, 0 where the sensor gave none."""
        return self.depth_mm() * np.float32(MM)

    def depth_mm(self) -> np.ndarray:
        """(H, W) float32 depth in mm exactly as the BOP toolkit computes it (raw x depth_scale)."""
        path = self._path("depth")
        if path is None:
            raise FileNotFoundError(f"no depth image for im_id {self.im_id} in {os.path.join(self.scene.path, 'depth')}")
        if self.depth_scale is None:
            raise KeyError(f"{self.scene.camera_path}: im_id {self.im_id} has no 'depth_scale' but the scene has depth images")
        raw = read_image(path, cv2.IMREAD_ANYDEPTH)
        if raw.ndim != 2:
            raise ValueError(f"depth image {path} has {raw.shape[2]} channels, expected 1")
        return raw.astype(np.float32) * np.float32(self.depth_scale)

    def _mask(self, folder: str, gt_id: int) -> np.ndarray:
        if not 0 <= gt_id < len(self.instances):
            raise IndexError(f"gt_id {gt_id} out of range: image {self.im_id} of {self.scene.path} has {len(self.instances)} instances")
        path = self.scene.files(folder).get((self.im_id, gt_id))
        if path is None:
            raise FileNotFoundError(f"no {folder}/ file for im_id {self.im_id}, gt_id {gt_id} in {self.scene.path}")
        return read_image(path, cv2.IMREAD_GRAYSCALE) > 0

    def mask(self, gt_id: int) -> np.ndarray:
        """(H, W) bool silhouette of instance ``gt_id`` (occlusions ignored)."""
        return self._mask("mask", gt_id)

    def mask_visib(self, gt_id: int) -> np.ndarray:
        """(H, W) bool visible part of instance ``gt_id``."""
        return self._mask("mask_visib", gt_id)


class BopScene:
    """One scene folder; its JSON files are parsed on first access."""

    def __init__(self, path: str, scene_id: int):
        self.path = path
        self.scene_id = scene_id
        self.camera_path = os.path.join(path, "scene_camera.json")
        self.gt_path = os.path.join(path, "scene_gt.json")
        self.gt_info_path = os.path.join(path, "scene_gt_info.json")
        self._files: dict[str, dict] = {}

    @cached_property
    def camera(self) -> dict[int, dict]:
        return _by_im_id(load_json(self.camera_path), self.camera_path)

    @cached_property
    def gt(self) -> dict[int, list]:
        # Test splits without annotations have no scene_gt.json: no instances.
        return _by_im_id(load_json(self.gt_path), self.gt_path) if os.path.isfile(self.gt_path) else {}

    @cached_property
    def gt_info(self) -> dict[int, list]:
        return _by_im_id(load_json(self.gt_info_path), self.gt_info_path) if os.path.isfile(self.gt_info_path) else {}

    @property
    def im_ids(self) -> list[int]:
        return sorted(self.camera)

    def files(self, folder: str) -> dict[tuple, str]:
        """Image files of a sub-folder keyed by (im_id,) or (im_id, gt_id), any zero padding."""
        if folder not in self._files:
            found: dict[tuple, str] = {}
            directory = os.path.join(self.path, folder)
            if os.path.isdir(directory):
                for name in os.listdir(directory):
                    stem, ext = os.path.splitext(name)
                    if ext.lower() not in IMAGE_EXTS:
                        continue
                    try:
                        key = tuple(int(part) for part in stem.split("_"))
                    except ValueError:
                        continue
                    found[key] = os.path.join(directory, name)
            self._files[folder] = found
        return self._files[folder]

    def camera_of(self, im_id: int) -> tuple[np.ndarray, float | None]:
        """(K, depth_scale or None) of an image, from scene_camera.json alone (no ground truth read)."""
        if im_id not in self.camera:
            raise KeyError(f"{self.camera_path}: no entry for im_id {im_id}")
        where = f"{self.camera_path}, im_id {im_id}"
        cam = self.camera[im_id]
        K = numbers(require(cam, "cam_K", where), 9, "cam_K", where).reshape(3, 3)
        depth_scale = number(cam["depth_scale"], "depth_scale", where) if "depth_scale" in cam else None
        return K, depth_scale

    def image(self, im_id: int) -> BopImage:
        K, depth_scale = self.camera_of(im_id)
        gts = self.gt.get(im_id, [])
        infos = self.gt_info.get(im_id, [])
        if infos and len(infos) != len(gts):
            raise ValueError(f"{self.gt_info_path}: im_id {im_id} has {len(infos)} entries but scene_gt.json has {len(gts)}")
        instances = []
        for gt_id, gt in enumerate(gts):
            w = f"{self.gt_path}, im_id {im_id}, instance {gt_id}"
            obj_id = require(gt, "obj_id", w)
            if isinstance(obj_id, bool) or not isinstance(obj_id, int):
                raise ValueError(f"{w}: 'obj_id' must be an integer, got {obj_id!r}")
            pose = pose_from_bop(require(gt, "cam_R_m2c", w), require(gt, "cam_t_m2c", w), w)
            instances.append(Instance(gt_id, obj_id, pose, dict(infos[gt_id]) if infos else {}))
        return BopImage(self, im_id, K, depth_scale, instances)


def _by_im_id(raw: Any, path: str) -> dict:
    if not isinstance(raw, dict):
        raise ValueError(f"{path}: expected an object keyed by im_id, got {type(raw).__name__}")
    out = {}
    for key, value in raw.items():
        try:
            out[int(key)] = value
        except ValueError:
            raise ValueError(f"{path}: key {key!r} is not an integer im_id") from None
    return out


class BopDataset:
    """A BOP dataset split, e.g. ``BopDataset("/data/ycbv", "test")``.

    Args:
        root: dataset folder (holds ``camera.json``, ``models/``, the split folders).
        split: split folder name: ``test``, ``train_pbr``, ``val``, ...
        models: models folder name (``models`` or ``models_eval``).

    Iterate with :meth:`images` (every image with all its instances) or
    :meth:`instances` (one annotated instance at a time, for training).
    ``len(ds)`` and ``ds[i]`` index images, so it can back a torch Dataset.
    """

    def __init__(self, root: str | os.PathLike, split: str = "test", *, models: str = "models"):
        self.root = os.fspath(root)
        self.split = split
        self.split_path = os.path.join(self.root, split)
        if not os.path.isdir(self.split_path):
            raise FileNotFoundError(f"BOP split folder not found: {self.split_path}")
        self.models_dir = os.path.join(self.root, models)
        self._scenes: dict[int, BopScene] = {}
        self.scene_ids = sorted(
            int(name) for name in os.listdir(self.split_path) if name.isdigit() and os.path.isdir(os.path.join(self.split_path, name))
        )
        self._scene_names = {int(n): n for n in os.listdir(self.split_path) if n.isdigit()}

    # -- dataset-level files ------------------------------------------------
    @cached_property
    def camera(self) -> dict | None:
        """``camera.json`` (fx, fy, cx, cy, width, height, depth_scale), None if absent."""
        path = os.path.join(self.root, "camera.json")
        return load_json(path) if os.path.isfile(path) else None

    @property
    def image_size(self) -> tuple[int, int] | None:
        """(width, height) from camera.json."""
        cam = self.camera
        if cam is None:
            return None
        where = os.path.join(self.root, "camera.json")
        return int(number(require(cam, "width", where), "width", where)), int(number(require(cam, "height", where), "height", where))

    @cached_property
    def models_info(self) -> dict[int, dict]:
        return read_models_info(self.models_dir)

    @property
    def obj_ids(self) -> list[int]:
        return sorted(self.models_info)

    def load_objects(self, obj_ids: list[int] | None = None, **kwargs: Any) -> dict[int, ObjectModel]:
        """Models in metres (see :func:`cir.data.objects.load_objects`)."""
        return load_objects(self.models_dir, obj_ids=obj_ids, **kwargs)

    @cached_property
    def targets(self) -> list[dict] | None:
        """``test_targets_bop19.json`` entries (scene_id, im_id, obj_id, inst_count), None if absent."""
        path = os.path.join(self.root, "test_targets_bop19.json")
        if not os.path.isfile(path):
            return None
        raw = load_json(path)
        if not isinstance(raw, list):
            raise ValueError(f"{path}: expected a list of targets")
        for i, t in enumerate(raw):
            for key in ("scene_id", "im_id", "obj_id", "inst_count"):
                require(t, key, f"{path}, entry {i}")
        return raw

    # -- scenes and images --------------------------------------------------
    def scene(self, scene_id: int) -> BopScene:
        if scene_id not in self._scenes:
            if scene_id not in self.scene_ids:
                raise KeyError(f"scene {scene_id} not in {self.split_path} (has {self.scene_ids})")
            self._scenes[scene_id] = BopScene(os.path.join(self.split_path, self._scene_names[scene_id]), scene_id)
        return self._scenes[scene_id]

    @cached_property
    def image_keys(self) -> list[tuple[int, int]]:
        """Every (scene_id, im_id) of the split, in order."""
        return [(s, i) for s in self.scene_ids for i in self.scene(s).im_ids]

    def image(self, scene_id: int, im_id: int) -> BopImage:
        return self.scene(scene_id).image(im_id)

    def __len__(self) -> int:
        return len(self.image_keys)

    def __getitem__(self, index: int) -> BopImage:
        return self.image(*self.image_keys[index])

    def images(self, *, targets_only: bool = False) -> Iterator[BopImage]:
        """Images one at a time; with ``targets_only`` just those in test_targets_bop19.json."""
        keys = self.image_keys
        if targets_only:
            if self.targets is None:
                raise FileNotFoundError(f"targets_only needs {os.path.join(self.root, 'test_targets_bop19.json')}")
            wanted = {(t["scene_id"], t["im_id"]) for t in self.targets}
            keys = [k for k in keys if k in wanted]
        for key in keys:
            yield self.image(*key)

    def instances(self, *, min_visib_fract: float = 0.0, obj_ids: list[int] | None = None) -> Iterator[tuple[BopImage, Instance]]:
        """(image, instance) pairs one at a time, e.g. for training.

        Instances whose ``visib_fract`` (from scene_gt_info.json, when present)
        is below ``min_visib_fract`` are skipped.
        """
        wanted = None if obj_ids is None else set(obj_ids)
        for image in self.images():
            for inst in image.instances:
                if wanted is not None and inst.obj_id not in wanted:
                    continue
                vf = inst.visib_fract
                if min_visib_fract > 0 and vf is not None and vf < min_visib_fract:
                    continue
                yield image, inst


# Writing and results files live in their own modules; offered here too.
from .bop_writer import BopWriter, write_camera, write_models  # noqa: E402
from .results import PoseEstimate, metres_to_mm, read_results, write_results  # noqa: E402

__all__ = [
    "BopDataset", "BopScene", "BopImage", "Instance", "BopWriter", "write_camera", "write_models",
    "PoseEstimate", "read_results", "write_results", "metres_to_mm", "pose_from_bop", "load_json", "read_image",
]
