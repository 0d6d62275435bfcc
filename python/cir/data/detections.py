"""Detections: ``cir.Detection`` and the BOP default-detections JSON.

The JSON is a list of entries, as published for the BOP 2023/2024 unseen-object tasks
(CNOS) and written by most BOP detectors::

    {"scene_id": 1, "image_id": 0, "category_id": 5, "score": 0.93,
     "bbox": [x, y, w, h], "segmentation": {"counts": ..., "size": [h, w]}, "time": 0.21}

``bbox`` is in pixels (x, y of the top-left pixel, width and height), ``segmentation`` the
visible mask as COCO run-length encoding in either form: uncompressed (``counts`` a list of
ints, column-major; bop_toolkit's ``binary_mask_to_rle``) or compressed (``counts`` a string;
pycocotools' ``encode``). Masks are decoded by pycocotools, on demand. ``time`` (optional)
is the detector's seconds for the whole image.

Every problem found in a file is a ``ValueError`` that names the file and the entry.
"""
from __future__ import annotations

import json
import math
import os
import warnings
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np

ImageKey = tuple  # (scene_id, im_id)


@dataclass
class Detection:
    """One detected object instance in one image.

    Args:
        obj_id: the object's id (BOP ``obj_id`` = the detector's ``category_id``).
        box: (x, y, w, h) in pixels, BOP/COCO ``bbox``: x, y of the top-left pixel, width, height.
        mask: (H, W) bool visible mask, or None (box only).
        score: the detector's confidence.
        scene_id, im_id: the image, when read from a file.
        time: the detector's seconds for the whole image, when known.
        rle: a COCO RLE (``{"counts", "size"}``) decoded by :meth:`get_mask` when ``mask`` is None.
        where: where it came from (``FILE entry I``), for messages.
    """

    obj_id: int
    box: Any
    mask: Any = None
    score: float = 1.0
    scene_id: int | None = None
    im_id: int | None = None
    time: float | None = None
    rle: dict | None = field(default=None, repr=False)
    where: str | None = None

    def __post_init__(self):
        what = self.where or "Detection"
        if isinstance(self.obj_id, (bool, np.bool_)) or not isinstance(self.obj_id, (int, np.integer)):
            raise ValueError(f"{what}: obj_id must be an integer, got {self.obj_id!r}")
        self.obj_id = int(self.obj_id)
        try:
            box = np.asarray(self.box, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise ValueError(f"{what}: box must be 4 numbers (x, y, w, h), got {self.box!r}") from None
        if box.size != 4 or not np.all(np.isfinite(box)):
            raise ValueError(f"{what}: box must be 4 finite numbers (x, y, w, h), got {self.box!r}")
        if box[2] <= 0 or box[3] <= 0:
            raise ValueError(f"{what}: box {box.tolist()} has width or height <= 0 (expected x, y, w, h)")
        self.box = box
        try:
            score = float(self.score)
        except (TypeError, ValueError):
            raise ValueError(f"{what}: score must be a number, got {self.score!r}") from None
        if not math.isfinite(score):
            raise ValueError(f"{what}: score must be finite, got {self.score!r}")
        self.score = score
        if self.mask is not None:
            m = np.asarray(self.mask)
            if m.ndim != 2:
                raise ValueError(f"{what}: mask must be (H, W), got shape {m.shape}")
            m = m.astype(bool)
            if not m.any():
                raise ValueError(f"{what}: mask is empty")
            self.mask = m

    @property
    def box_xyxy(self) -> np.ndarray:
        """(x1, y1, x2, y2) box edges in the continuous pixel convention of :mod:`cir.data.crops`
        (pixel x spans [x - 0.5, x + 0.5]; a BOP box covers pixels x .. x + w)."""
        x, y, w, h = self.box
        return np.array([x - 0.5, y - 0.5, x + w + 0.5, y + h + 0.5])

    def get_mask(self, size: tuple[int, int] | None = None) -> np.ndarray | None:
        """(H, W) bool visible mask (decoding ``rle`` on first use), or None when there is none.

        ``size`` (H, W): the image's size; a mask of another size is a ValueError.
        """
        if self.mask is None and self.rle is not None:
            self.mask = decode_rle(self.rle, self.where or "Detection")
            self.rle = None
        if self.mask is not None and size is not None and tuple(self.mask.shape) != tuple(size):
            raise ValueError(f"{self.where or 'Detection'}: mask is {self.mask.shape[0]}x{self.mask.shape[1]} "
                             f"(HxW) but the image is {size[0]}x{size[1]}")
        return self.mask


def as_detections(detections: Any) -> list[Detection]:
    """A list of :class:`Detection` from a list of them or from arrays.

    Arrays: a mapping with ``obj_ids`` (M,), ``boxes`` (M, 4: x, y, w, h), optional ``masks``
    (M, H, W) and ``scores`` (M,).
    """
    if detections is None:
        return []
    if isinstance(detections, Detection):
        return [detections]
    if isinstance(detections, Mapping):
        if "obj_ids" not in detections or "boxes" not in detections:
            raise ValueError(f"detections: a mapping needs 'obj_ids' and 'boxes' (has {sorted(detections)})")
        ids = list(np.asarray(detections["obj_ids"]).reshape(-1))
        boxes = np.asarray(detections["boxes"], dtype=np.float64)
        if boxes.shape != (len(ids), 4):
            raise ValueError(f"detections: boxes must be ({len(ids)}, 4) for {len(ids)} obj_ids, got {boxes.shape}")
        masks = detections.get("masks")
        scores = detections.get("scores")
        if masks is not None and len(masks) != len(ids):
            raise ValueError(f"detections: {len(masks)} masks for {len(ids)} obj_ids")
        if scores is not None and len(scores) != len(ids):
            raise ValueError(f"detections: {len(scores)} scores for {len(ids)} obj_ids")
        return [Detection(int(o), boxes[i], None if masks is None else masks[i],
                          1.0 if scores is None else scores[i], where=f"detections[{i}]") for i, o in enumerate(ids)]
    out = list(detections)
    for i, d in enumerate(out):
        if not isinstance(d, Detection):
            raise ValueError(f"detections[{i}]: expected a cir.Detection, got {type(d).__name__}")
    return out


# -- RLE ----------------------------------------------------------------------
def _compressed_length(counts: bytes) -> int:
    """Sum of the run lengths of a compressed COCO RLE string (to refuse one that overruns its
    size before pycocotools decodes it: its decoder writes past the buffer). The format: each
    count in 5-bit groups with a continuation bit, sign-extended, counts after the second
    delta-coded against the count two before."""
    runs: list[int] = []
    i, n = 0, len(counts)
    while i < n:
        x, k, more = 0, 0, True
        while more:
            if i >= n:
                raise ValueError("truncated RLE string")
            c = counts[i] - 48
            if not 0 <= c < 64:
                raise ValueError(f"invalid character {chr(counts[i])!r} in RLE string")
            x |= (c & 0x1F) << (5 * k)
            more = bool(c & 0x20)
            i += 1
            k += 1
            if not more and (c & 0x10):
                x |= -1 << (5 * k)
        if len(runs) > 2:
            x += runs[-2]
        if x < 0:
            raise ValueError("negative run length in RLE string")
        runs.append(x)
    return sum(runs)


def _rle_parts(seg: Any, where: str) -> tuple[dict, int, int]:
    """A pycocotools-ready compressed RLE from either form, with its (h, w); checks everything."""
    if not isinstance(seg, Mapping) or "counts" not in seg or "size" not in seg:
        keys = sorted(seg) if isinstance(seg, Mapping) else type(seg).__name__
        raise ValueError(f"{where}: 'segmentation' must be a COCO RLE {{'counts', 'size'}}, got {keys}")
    size = seg["size"]
    if (not isinstance(size, (list, tuple)) or len(size) != 2
            or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in size)):
        raise ValueError(f"{where}: segmentation 'size' must be [height, width] positive integers, got {size!r}")
    h, w = int(size[0]), int(size[1])
    counts = seg["counts"]
    from pycocotools import mask as mask_utils

    if isinstance(counts, (list, tuple)):
        if not all(isinstance(c, int) and not isinstance(c, bool) and c >= 0 for c in counts):
            raise ValueError(f"{where}: uncompressed RLE 'counts' must be non-negative integers")
        if sum(counts) != h * w:
            raise ValueError(f"{where}: RLE counts sum to {sum(counts)} pixels but its size {h}x{w} has {h * w}")
        rle = mask_utils.frPyObjects({"counts": list(counts), "size": [h, w]}, h, w)
    elif isinstance(counts, (str, bytes)):
        raw = counts.encode("ascii", "replace") if isinstance(counts, str) else counts
        try:
            total = _compressed_length(raw)
        except ValueError as err:
            raise ValueError(f"{where}: compressed RLE 'counts' is not valid: {err}") from None
        if total != h * w:
            raise ValueError(f"{where}: RLE counts sum to {total} pixels but its size {h}x{w} has {h * w}")
        rle = {"counts": raw, "size": [h, w]}
    else:
        raise ValueError(f"{where}: RLE 'counts' must be a list of ints or a string, got {type(counts).__name__}")
    return rle, h, w


def decode_rle(seg: Any, where: str = "segmentation") -> np.ndarray:
    """(H, W) bool mask of a COCO RLE, uncompressed (counts list) or compressed (counts string)."""
    from pycocotools import mask as mask_utils

    rle, _, _ = _rle_parts(seg, where)
    with warnings.catch_warnings():  # pycocotools' numpy-2 copy= deprecation notice
        warnings.simplefilter("ignore", DeprecationWarning)
        return np.asarray(mask_utils.decode(rle), dtype=bool)


def rle_area(seg: Any, where: str = "segmentation") -> int:
    """Foreground pixels of a COCO RLE, without decoding it."""
    from pycocotools import mask as mask_utils

    rle, _, _ = _rle_parts(seg, where)
    return int(mask_utils.area(rle))


def encode_rle(mask: np.ndarray, compressed: bool = True) -> dict:
    """COCO RLE of a (H, W) bool mask: compressed (pycocotools, ``counts`` a str) or uncompressed
    (``counts`` a list of ints, column-major, starting with a background run: bop_toolkit's form)."""
    m = np.asarray(mask, dtype=bool)
    if m.ndim != 2:
        raise ValueError(f"mask must be (H, W), got shape {m.shape}")
    h, w = m.shape
    if compressed:
        from pycocotools import mask as mask_utils

        rle = mask_utils.encode(np.asfortranarray(m.astype(np.uint8)))
        return {"counts": rle["counts"].decode("ascii"), "size": [h, w]}
    flat = m.reshape(-1, order="F")
    change = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    edges = np.concatenate([[0], change, [flat.size]])
    runs = np.diff(edges).tolist()
    if flat.size and flat[0]:
        runs = [0] + runs
    return {"counts": [int(r) for r in runs], "size": [h, w]}


# -- the JSON file --------------------------------------------------------------
def _int_field(entry: dict, key: str, where: str, aliases: Sequence[str] = ()) -> int:
    for k in (key, *aliases):
        if k in entry:
            v = entry[k]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not float(v).is_integer():
                raise ValueError(f"{where}: {k!r} must be an integer, got {v!r}")
            return int(v)
    raise ValueError(f"{where}: missing key {key!r} (has {sorted(entry)})")


def read_detections(path: str | os.PathLike, *, obj_ids: Iterable[int] | None = None,
                    image_size: tuple[int, int] | Callable[[int, int], tuple[int, int] | None] | None = None,
                    ) -> list[Detection]:
    """Read a BOP default-detections JSON file (see the module docstring).

    Args:
        obj_ids: the known objects; a detection of another is an error.
        image_size: (H, W) of every image, or ``f(scene_id, im_id) -> (H, W) or None``; masks of
            another size and boxes wholly outside the image are errors. None: not checked.

    Masks stay run-length encoded until :meth:`Detection.get_mask`; empty ones are refused here.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"detections file not found: {path}")
    try:
        with open(path) as f:
            raw = json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from None
    if isinstance(raw, dict) and isinstance(raw.get("detections"), list):
        raw = raw["detections"]
    if not isinstance(raw, list):
        raise ValueError(f"{path}: expected a list of detections, got {type(raw).__name__}")
    known = None if obj_ids is None else {int(o) for o in obj_ids}
    out = []
    for i, entry in enumerate(raw):
        where = f"{path} entry {i}"
        if not isinstance(entry, dict):
            raise ValueError(f"{where}: expected an object, got {type(entry).__name__}")
        scene_id = _int_field(entry, "scene_id", where)
        im_id = _int_field(entry, "image_id", where, aliases=("im_id",))
        obj_id = _int_field(entry, "category_id", where, aliases=("obj_id",))
        where = f"{where} (scene {scene_id}, image {im_id}, obj_id {obj_id})"
        if known is not None and obj_id not in known:
            raise ValueError(f"{where}: unknown obj_id {obj_id}; the objects are {sorted(known)}")
        if "bbox" not in entry:
            raise ValueError(f"{where}: missing key 'bbox' (has {sorted(entry)})")
        score = entry.get("score", 1.0)
        if isinstance(score, bool) or not isinstance(score, (int, float)):
            raise ValueError(f"{where}: 'score' must be a number, got {score!r}")
        t = entry.get("time")
        if t is not None and (isinstance(t, bool) or not isinstance(t, (int, float)) or not math.isfinite(t)):
            raise ValueError(f"{where}: 'time' must be a finite number, got {t!r}")
        det = Detection(obj_id, entry["bbox"], None, score, scene_id, im_id, None if t is None else float(t), where=where)
        size = image_size(scene_id, im_id) if callable(image_size) else image_size
        seg = entry.get("segmentation")
        if seg is not None:
            rle, h, w = _rle_parts(seg, where)
            if size is not None and (h, w) != tuple(size):
                raise ValueError(f"{where}: the RLE's size is {h}x{w} (HxW) but the image is {size[0]}x{size[1]}")
            from pycocotools import mask as mask_utils

            if int(mask_utils.area(rle)) == 0:
                raise ValueError(f"{where}: the mask is empty")
            det.rle = rle
        if size is not None:
            x, y, bw, bh = det.box
            H, W = size
            if x + bw < 0 or y + bh < 0 or x > W - 1 or y > H - 1:
                raise ValueError(f"{where}: box {det.box.tolist()} (x, y, w, h) lies outside the {W}x{H} image")
        out.append(det)
    return out


def filter_detections(detections: Iterable[Detection], *, targets: Iterable[Mapping] | None = None,
                      min_score: float = 0.0) -> list[Detection]:
    """The detections to estimate, in their original order.

    With ``targets`` (``test_targets_bop19.json`` entries: scene_id, im_id, obj_id, inst_count)
    keep per image and object the ``inst_count`` best by score (and none of images or objects
    the targets do not list); without, keep every detection. Either way only scores
    ``>= min_score`` are kept.
    """
    dets = [d for d in detections if d.score >= min_score]
    if targets is None:
        return dets
    wanted: dict[tuple[int, int, int], int] = {}
    for i, t in enumerate(targets):
        try:
            key = (int(t["scene_id"]), int(t["im_id"]), int(t["obj_id"]))
            wanted[key] = wanted.get(key, 0) + int(t.get("inst_count", 1))
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"targets entry {i}: needs integer scene_id, im_id, obj_id (and inst_count): {err}") from None
    groups: dict[tuple[int, int, int], list[int]] = {}
    for i, d in enumerate(dets):
        key = (d.scene_id, d.im_id, d.obj_id)
        if key in wanted:
            groups.setdefault(key, []).append(i)
    keep = set()
    for key, idx in groups.items():
        idx.sort(key=lambda i: -dets[i].score)  # stable: ties keep file order
        keep.update(idx[: wanted[key]])
    return [d for i, d in enumerate(dets) if i in keep]


def by_image(detections: Iterable[Detection]) -> dict[tuple[int, int], list[Detection]]:
    """Detections grouped by (scene_id, im_id), in their order."""
    out: dict[tuple[int, int], list[Detection]] = {}
    for d in detections:
        out.setdefault((d.scene_id, d.im_id), []).append(d)
    return out


def write_detections(path: str | os.PathLike, detections: Iterable[Detection], *, compressed: bool = True) -> None:
    """Write detections as a BOP default-detections JSON (masks as COCO RLE)."""
    entries = []
    for d in detections:
        e = {"scene_id": int(d.scene_id if d.scene_id is not None else 0),
             "image_id": int(d.im_id if d.im_id is not None else 0),
             "category_id": int(d.obj_id), "score": float(d.score),
             "bbox": [float(v) for v in d.box]}
        m = d.get_mask()
        if m is not None:
            e["segmentation"] = encode_rle(m, compressed=compressed)
        if d.time is not None:
            e["time"] = float(d.time)
        entries.append(e)
    path = os.fspath(path)
    parent = os.path.dirname(path)
    if parent:
        os.makedirs(parent, exist_ok=True)
    with open(path, "w") as f:
        json.dump(entries, f)


MATCH_MIN_IOU = 0.1  # a pose's projected box and a detection's box overlap at least this much to pair them


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(A, B) intersection over union of (A, 4) and (B, 4) boxes given as (x1, y1, x2, y2) edges."""
    a, b = np.asarray(a, np.float64).reshape(-1, 4), np.asarray(b, np.float64).reshape(-1, 4)
    lo, hi = np.maximum(a[:, None, :2], b[None, :, :2]), np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(hi - lo, 0, None), axis=-1)
    area = lambda x: np.prod(np.clip(x[:, 2:] - x[:, :2], 0, None), axis=-1)  # noqa: E731
    union = area(a)[:, None] + area(b)[None] - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1), 0.0)


def match_detections(detections: Sequence[Detection], obj_ids: Sequence[int], boxes: np.ndarray,
                     min_iou: float = MATCH_MIN_IOU) -> list[Detection | None]:
    """Pair each pose (its object and its projected box, (x1, y1, x2, y2)) with one detection of that object.

    Greedy by IoU, each detection used once; a pose whose best free detection overlaps its box
    less than ``min_iou`` gets None. Used to give ``cir refine`` a detector's mask for each
    initial pose, as the authors' test does.
    """
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    if len(boxes) != len(obj_ids):
        raise ValueError(f"match_detections: {len(obj_ids)} obj_ids but {len(boxes)} boxes")
    out: list[Detection | None] = [None] * len(obj_ids)
    if not detections or not len(boxes):
        return out
    iou = box_iou(boxes, np.stack([d.box_xyxy for d in detections]))
    same = np.asarray(obj_ids)[:, None] == np.asarray([d.obj_id for d in detections])[None]
    iou = np.where(same, iou, -1.0)
    used: set[int] = set()
    for flat in np.argsort(-iou, axis=None, kind="stable"):
        i, j = divmod(int(flat), iou.shape[1])
        if iou[i, j] < min_iou:
            break
        if out[i] is None and j not in used:
            out[i] = detections[j]
            used.add(j)
    return out
