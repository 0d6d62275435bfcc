"""Training samples: a random visible instance of a random image, its pose perturbed as in the paper.

Augmentation (random, each with its probability): background replacement by
a procedural texture (where no object is), then hue, sharpness, contrast,
brightness and Gaussian blur of the colour image; depth is never changed.
Depth holes are filled before use.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import cv2
import numpy as np
from scipy import ndimage

from ..data.procedural import random_texture
from ..data.perturb import EULER_STD_DEG, TRANSLATION_STD_M, perturb_poses

MIN_VISIB_FRACT = 0.1


@dataclass
class AugmentConfig:
    background_prob: float = 0.3  # replace the background by a random procedural texture
    hue_prob: float = 0.3
    hue: float = 0.05  # rotation of the hue circle, uniform in +-hue turns
    sharpness_prob: float = 0.3
    sharpness: tuple[float, float] = (0.0, 4.0)  # 0 blurs, 1 keeps, > 1 sharpens (unsharp mask gain)
    brightness_prob: float = 0.5
    brightness: float = 0.2  # additive offset, uniform in +-brightness
    contrast_prob: float = 0.5
    contrast: float = 0.3  # gain, uniform in 1 +- contrast, about the mean
    blur_prob: float = 0.3
    blur_sigma: tuple[float, float] = (0.5, 1.5)

    def validate(self) -> "AugmentConfig":
        for name in ("background_prob", "hue_prob", "sharpness_prob", "brightness_prob", "contrast_prob", "blur_prob"):
            v = getattr(self, name)
            if not 0 <= v <= 1:
                raise ValueError(f"AugmentConfig: {name} must be in [0, 1], got {v!r}")
        for name in ("brightness", "contrast"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"AugmentConfig: {name} must be >= 0, got {getattr(self, name)!r}")
        if not 0 <= self.hue <= 0.5:
            raise ValueError(f"AugmentConfig: hue must be in [0, 0.5] turns, got {self.hue!r}")
        lo, hi = self.sharpness
        if not 0 <= lo <= hi:
            raise ValueError(f"AugmentConfig: sharpness must be (lo, hi) with 0 <= lo <= hi, got {self.sharpness!r}")
        lo, hi = self.blur_sigma
        if not 0 < lo <= hi:
            raise ValueError(f"AugmentConfig: blur_sigma must be (lo, hi) with 0 < lo <= hi, got {self.blur_sigma!r}")
        return self


NO_AUGMENT = AugmentConfig(background_prob=0.0, hue_prob=0.0, sharpness_prob=0.0, brightness_prob=0.0,
                           contrast_prob=0.0, blur_prob=0.0)


def _random_background(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    tile = random_texture(rng, 256).astype(np.float32) / 255.0
    return cv2.resize(tile, (width, height), interpolation=cv2.INTER_LINEAR)


def _shift_hue(rgb: np.ndarray, turns: float) -> np.ndarray:
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)  # float input: hue in degrees [0, 360)
    hsv[..., 0] = np.mod(hsv[..., 0] + 360.0 * turns, 360.0)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)


def augment(rgb: np.ndarray, rng: np.random.Generator, config: AugmentConfig = AugmentConfig(),
            foreground: np.ndarray | Callable[[], np.ndarray | None] | None = None) -> np.ndarray:
    """Randomly augmented copy of an (H, W, 3) float image in [0, 1].

    ``foreground``: (H, W) bool, the pixels of objects, or a function that loads
    it (called only when the background is replaced); without it the
    background stays.
    """
    out = np.asarray(rgb, dtype=np.float32).copy()
    if foreground is not None and rng.random() < config.background_prob:
        fg = foreground() if callable(foreground) else foreground
        fg = None if fg is None else np.asarray(fg, dtype=bool)
    else:
        fg = None
    if fg is not None:
        if fg.shape != out.shape[:2]:
            raise ValueError(f"augment: foreground must be {out.shape[:2]}, got {fg.shape}")
        out = np.where(fg[..., None], out, _random_background(rng, *out.shape[:2]))
    if rng.random() < config.hue_prob:
        out = _shift_hue(np.clip(out, 0.0, 1.0), float(rng.uniform(-config.hue, config.hue)))
    if rng.random() < config.sharpness_prob:
        gain = np.float32(rng.uniform(*config.sharpness))
        smooth = cv2.GaussianBlur(out, (0, 0), 1.0)
        out = smooth + gain * (out - smooth)
    if rng.random() < config.brightness_prob:
        out = out + np.float32(rng.uniform(-config.brightness, config.brightness))
    if rng.random() < config.contrast_prob:
        gain = np.float32(rng.uniform(1 - config.contrast, 1 + config.contrast))
        mean = out.mean()
        out = (out - mean) * gain + mean
    if rng.random() < config.blur_prob:
        out = cv2.GaussianBlur(out, (0, 0), float(rng.uniform(*config.blur_sigma)))
    return np.clip(out, 0.0, 1.0)


def fill_depth_holes(depth: np.ndarray) -> np.ndarray:
    """Depth (H, W) with every missing (<= 0) pixel set to its nearest valid neighbour's depth."""
    depth = np.asarray(depth, dtype=np.float32)
    missing = ~(depth > 0)
    if not missing.any() or missing.all():
        return depth.copy()
    idx = ndimage.distance_transform_edt(missing, return_distances=False, return_indices=True)
    return depth[tuple(idx)]


@dataclass
class Sample:
    rgb: np.ndarray  # (3, H, W) float32 in [0, 1]
    depth: np.ndarray | None  # (H, W) float32 metres, holes filled; None for RGB
    K: np.ndarray  # (3, 3)
    obj_id: int
    gt: np.ndarray  # (4, 4)
    init: np.ndarray  # (4, 4)
    key: tuple  # (scene_id, im_id, gt_id)


def _log(message: str) -> None:
    print(f"cir train: {message}", file=sys.stderr, flush=True)


class InstanceSampler:
    """Draws training samples from a BOP dataset; checks the inputs before any training.

    Args:
        dataset: a ``cir.data.bop.BopDataset``.
        obj_ids: objects to train on (None: all of the dataset's models that appear).
        rgb_only: RGB training; otherwise every image must have depth.
        min_visib_fract: instances less visible than this are never drawn.
    """

    def __init__(self, dataset: Any, *, obj_ids: Sequence[int] | None = None, rgb_only: bool = False,
                 min_visib_fract: float = MIN_VISIB_FRACT, augment: AugmentConfig = AugmentConfig(),
                 euler_std_deg: float = EULER_STD_DEG, translation_std_m=TRANSLATION_STD_M):
        self.dataset = dataset
        self.rgb_only = rgb_only
        self.augment = augment.validate()
        self.euler_std_deg = euler_std_deg
        self.translation_std_m = translation_std_m
        known = set(dataset.obj_ids)
        if obj_ids is not None:
            unknown = sorted(set(obj_ids) - known)
            if unknown:
                raise ValueError(f"obj_ids: unknown object(s) {unknown}; the dataset's models are {sorted(known)}")
        self.items: list[tuple[int, int, int]] = []
        for image, inst in dataset.instances(min_visib_fract=min_visib_fract, obj_ids=obj_ids):
            if inst.obj_id not in known:
                raise ValueError(f"dataset: instance of unknown object {inst.obj_id} in scene {image.scene_id} "
                                 f"image {image.im_id}; the models are {sorted(known)}")
            if not rgb_only and not image.has_depth():
                raise ValueError(f"dataset: image {image.im_id} of scene {image.scene_id} in split "
                                 f"{dataset.split!r} has no depth; RGB-D training needs depth (or train RGB)")
            self.items.append((image.scene_id, image.im_id, inst.gt_id))
        if not self.items:
            raise ValueError(f"dataset: split {getattr(dataset, 'split', '?')!r} at {getattr(dataset, 'root', '?')} has no "
                             f"instance with visib_fract >= {min_visib_fract}"
                             + ("" if obj_ids is None else f" of objects {sorted(obj_ids)}"))
        self.obj_ids = sorted({self._inst(k).obj_id for k in self.items}) if obj_ids is None else sorted(obj_ids)
        self.bad_images: dict[tuple[int, int], str] = {}  # (scene_id, im_id) that failed to load -> why
        self.log: Callable[[str], None] = _log

    def _inst(self, key):
        image = self.dataset.image(key[0], key[1])
        return next(i for i in image.instances if i.gt_id == key[2])

    def __len__(self) -> int:
        return len(self.items)

    def sample(self, rng: np.random.Generator, noise_scale: float = 1.0) -> Sample:
        """A random sample; an image that fails to load is logged, never drawn again, and another is drawn.

        ``noise_scale`` >= 1: the perturbation's stds are multiplied by a factor drawn uniformly in
        [1, noise_scale] (1: the paper's noise, and no draw).
        """
        while True:
            key = self.items[int(rng.integers(len(self.items)))]
            if key[:2] in self.bad_images:
                continue
            try:
                return self._sample(key, rng, noise_scale)
            except (OSError, ValueError, KeyError) as err:  # a corrupt or missing file of one image
                from ..io import describe_error

                self.bad_images[key[:2]] = describe_error(err)
                self.log(f"scene {key[0]} image {key[1]}: {describe_error(err)}; skipped "
                         f"({len(self.bad_images)} bad image(s) so far)")
                if len(self.bad_images) >= len({k[:2] for k in self.items}):
                    raise ValueError("dataset: no training image can be loaded (see the messages above)") from None

    def _sample(self, key: tuple[int, int, int], rng: np.random.Generator, noise_scale: float = 1.0) -> Sample:
        scene_id, im_id, gt_id = key
        image = self.dataset.image(scene_id, im_id)
        inst = next(i for i in image.instances if i.gt_id == gt_id)
        raw = image.rgb()  # both images read before any random draw: a bad one costs the same draws every run
        depth = None if self.rgb_only else fill_depth_holes(image.depth())
        rgb = augment(raw.astype(np.float32) / 255.0, rng, self.augment, lambda: self._foreground(image))
        scale = float(rng.uniform(1.0, noise_scale)) if noise_scale > 1.0 else 1.0
        init = perturb_poses(inst.pose[None], rng, euler_std_deg=self.euler_std_deg * scale,
                             translation_std_m=np.asarray(self.translation_std_m) * scale)[0]
        return Sample(rgb=np.ascontiguousarray(rgb.transpose(2, 0, 1)), depth=depth, K=np.asarray(image.K),
                      obj_id=inst.obj_id, gt=inst.pose, init=init, key=(scene_id, im_id, gt_id))

    @staticmethod
    def _foreground(image: Any) -> np.ndarray | None:
        """Union of the instances' full masks (None when the dataset has no masks)."""
        try:
            masks = [image.mask(i.gt_id) for i in image.instances]
        except FileNotFoundError:
            return None
        return np.logical_or.reduce([m > 0 for m in masks]) if masks else None

    def batch(self, rng: np.random.Generator, size: int, noise_scale: float = 1.0) -> list[Sample]:
        return [self.sample(rng, noise_scale) for _ in range(size)]


class MixedSampler:
    """Draws from several ``InstanceSampler`` s, one per dataset: each sample's dataset at random.

    The datasets' object ids must be disjoint (``cir synth --first-obj-id`` makes them so), since
    one renderer and one set of model points serve the whole run. ``weights``: each dataset's
    share of the samples (default: in proportion to its instances).
    """

    def __init__(self, samplers: Sequence[InstanceSampler], weights: Sequence[float] | None = None):
        if len(samplers) < 2:
            raise ValueError(f"MixedSampler mixes at least two samplers, got {len(samplers)}")
        seen: dict[int, str] = {}
        for s in samplers:
            root = _root(s)
            for obj_id in s.obj_ids:
                if obj_id in seen:
                    raise ValueError(f"datasets: object id {obj_id} is in both {seen[obj_id]} and {root}; one run "
                                     "needs disjoint object ids (make them with cir synth --first-obj-id)")
                seen[obj_id] = root
        if weights is None:
            weights = [len(s) for s in samplers]
        if len(weights) != len(samplers) or not all(np.isfinite(w) and w > 0 for w in weights):
            raise ValueError(f"dataset weights must be {len(samplers)} positive numbers, one per dataset, got "
                             f"{list(weights)}")
        self.samplers = list(samplers)
        self.weights = np.asarray(weights, dtype=np.float64) / float(np.sum(weights))
        self.obj_ids = sorted(seen)
        for s in self.samplers:
            s.log = self._prefixed(_root(s))
        self.log: Callable[[str], None] = _log

    def _prefixed(self, root: str) -> Callable[[str], None]:
        return lambda message: self.log(f"{root}: {message}")

    def __len__(self) -> int:
        return sum(len(s) for s in self.samplers)

    @property
    def bad_images(self) -> dict[tuple[str, int, int], str]:
        """(dataset root, scene_id, im_id) of every image that failed to load -> why."""
        return {(_root(s), *key): why for s in self.samplers for key, why in s.bad_images.items()}

    def sample(self, rng: np.random.Generator, noise_scale: float = 1.0) -> Sample:
        which = int(rng.choice(len(self.samplers), p=self.weights))
        return self.samplers[which].sample(rng, noise_scale)

    def batch(self, rng: np.random.Generator, size: int, noise_scale: float = 1.0) -> list[Sample]:
        return [self.sample(rng, noise_scale) for _ in range(size)]


def _root(sampler: InstanceSampler) -> str:
    return str(getattr(sampler.dataset, "root", "?"))


def describe_bad_image(key: tuple, why: str) -> str:
    """One line for a skipped image: its (scene_id, im_id) key, or (dataset, scene_id, im_id) of a mix."""
    where = f"scene {key[-2]} image {key[-1]}"
    return f"{key[0]}: {where}: {why}" if len(key) == 3 else f"{where}: {why}"
