"""A detector stand-in: detections from a dataset's ground truth with realistic noise.

``cir synth OUT --detections DETS.json`` (or :func:`noisy_detections`) writes a BOP
default-detections JSON from the annotations of a BOP dataset:

* each annotated instance with ``visib_fract >= min_visib_fract`` is detected unless missed
  (probability ``miss``);
* its box is the amodal ``bbox_obj`` with each edge moved by a normal draw of ``box_jitter``
  x the box's size;
* its mask is ``mask_visib`` eroded or dilated by 0-``mask_px`` pixels (random);
* its score is uniform in [0.5, 1];
* each image gets Poisson(``false_positives``) false detections: a random object, a box of a
  plausible size at a random place, an elliptic mask in it, score uniform in [0.05, 0.6].

Everything is drawn from ``numpy.random.default_rng(seed)``: same arguments, same file.
"""
from __future__ import annotations

import os
from typing import Any

import cv2
import numpy as np

from .detections import Detection, write_detections


def _morph(mask: np.ndarray, px: int) -> np.ndarray:
    if px == 0:
        return mask
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * abs(px) + 1, 2 * abs(px) + 1))
    m = mask.astype(np.uint8)
    out = cv2.dilate(m, kernel) if px > 0 else cv2.erode(m, kernel)
    return out > 0 if out.any() else mask


def noisy_detections(dataset: Any, *, seed: int = 0, miss: float = 0.05, false_positives: float = 0.3,
                     box_jitter: float = 0.05, mask_px: int = 3, min_visib_fract: float = 0.1) -> list[Detection]:
    """Detections for every image of a :class:`cir.data.bop.BopDataset` (see the module docstring)."""
    for name, v, lo, hi in (("miss", miss, 0, 1), ("box_jitter", box_jitter, 0, 1)):
        if not lo <= v <= hi:
            raise ValueError(f"{name} must be in [{lo}, {hi}], got {v}")
    if false_positives < 0 or mask_px < 0:
        raise ValueError("false_positives and mask_px must be >= 0")
    rng = np.random.default_rng(seed)
    obj_ids = dataset.obj_ids
    out: list[Detection] = []
    for image in dataset.images():
        rgb_shape = None
        sizes = []
        for inst in image.instances:
            vf = inst.visib_fract
            if vf is not None and vf < min_visib_fract:
                continue
            box = np.asarray(inst.info.get("bbox_obj", [-1] * 4), np.float64)
            if rng.random() < miss or box[2] <= 0:
                continue
            mask = image.mask_visib(inst.gt_id)
            rgb_shape = mask.shape
            if not mask.any():
                continue
            x, y, w, h = box
            e = rng.normal(0.0, box_jitter, 4) * np.array([w, h, w, h])
            x1, y1, x2, y2 = x + e[0], y + e[1], x + w + e[2], y + h + e[3]
            H, W = mask.shape
            x1, y1 = np.clip(x1, 0, W - 2), np.clip(y1, 0, H - 2)
            x2, y2 = np.clip(x2, x1 + 1, W - 1), np.clip(y2, y1 + 1, H - 1)
            m = _morph(mask, int(rng.integers(-mask_px, mask_px + 1)))
            sizes.append((w, h))
            out.append(Detection(inst.obj_id, [round(x1, 1), round(y1, 1), round(x2 - x1, 1), round(y2 - y1, 1)], m,
                                 float(rng.uniform(0.5, 1.0)), image.scene_id, image.im_id))
        if rgb_shape is None:
            rgb_shape = image.rgb().shape[:2]
        H, W = rgb_shape
        for _ in range(int(rng.poisson(false_positives))):
            w, h = sizes[int(rng.integers(len(sizes)))] if sizes else (W / 6, H / 6)
            w, h = max(8.0, w * rng.uniform(0.7, 1.3)), max(8.0, h * rng.uniform(0.7, 1.3))
            x, y = rng.uniform(0, max(1.0, W - w)), rng.uniform(0, max(1.0, H - h))
            m = np.zeros((H, W), np.uint8)
            cv2.ellipse(m, (int(x + w / 2), int(y + h / 2)), (max(2, int(w / 2)), max(2, int(h / 2))), 0, 0, 360, 1, -1)
            out.append(Detection(int(rng.choice(obj_ids)), [round(x, 1), round(y, 1), round(w, 1), round(h, 1)], m > 0,
                                 float(rng.uniform(0.05, 0.6)), image.scene_id, image.im_id))
    return out


def write_noisy_detections(root: str | os.PathLike, path: str | os.PathLike, *, split: str = "test",
                           compressed: bool = True, **kwargs: Any) -> int:
    """Write :func:`noisy_detections` of the dataset at ``root`` to ``path``; returns how many."""
    from .bop import BopDataset

    dets = noisy_detections(BopDataset(root, split), **kwargs)
    write_detections(path, dets, compressed=compressed)
    return len(dets)
