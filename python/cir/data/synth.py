"""Synthetic BOP-format datasets: ``cir synth OUT --objects DIR|procedural ...``.

Each image shows 3-8 annotated objects clustered in front of the camera, so
that they occlude each other, in front of a randomly textured and tilted
background plane with a few unannotated distractor shapes, under random
lighting. Depth goes through :func:`cir.data.sensor.sensor_depth`.

Annotations are exact: ``mask`` is the object's silhouette rendered alone,
``mask_visib`` the part of it that wins the depth test in the full scene, and
``visib_fract`` = visible pixels / all silhouette pixels (the part outside the
image included, from a render on a 3x larger canvas, as the BOP toolkit does).

Everything is drawn from ``numpy.random.default_rng([seed, scene_id])``, so
the same arguments give the same files.

``variety="rich"`` (training data) also draws the objects and distractors from
the rich procedural set (:mod:`cir.data.procedural`), renders each object's
surface material, puts 2-7 distractors in the scene with up to two of them
between the camera and the cluster (heavy occlusion), and varies the light
more widely; ``"basic"`` (the default, and every held-out set) is unchanged.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from dataclasses import dataclass

import numpy as np

from .bop_writer import BopWriter, write_camera, write_models
from .objects import ObjectModel, load_objects
from .procedural import VARIETIES, procedural_object, procedural_objects, random_texture
from .sensor import sensor_depth

BACKGROUND = "background"


@dataclass
class SynthSummary:
    root: str
    scenes: int
    images: int
    instances: int
    seconds: float


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """Uniformly distributed 3x3 rotation (from a random unit quaternion)."""
    q = rng.standard_normal(4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def intrinsics(width: int, height: int) -> np.ndarray:
    """A typical RGB-D camera: about 58 degrees of horizontal field of view."""
    f = 0.9 * width
    return np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])


def background_plane(rng: np.random.Generator, distance: float, half_size: float):
    """A textured square facing the camera, tilted up to 35 degrees, as a trimesh."""
    import trimesh
    from PIL import Image

    s = half_size
    vertices = np.array([[-s, -s, 0], [s, -s, 0], [s, s, 0], [-s, s, 0]], dtype=np.float64)
    faces = np.array([[0, 2, 1], [0, 3, 2]])  # front side faces the camera (-z)
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=np.float64) * rng.uniform(1, 4)
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    mesh.visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(random_texture(rng, 512)))
    tilt = np.deg2rad(rng.uniform(-35, 35, size=2))
    cx, sx, cy, sy = np.cos(tilt[0]), np.sin(tilt[0]), np.cos(tilt[1]), np.sin(tilt[1])
    R = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]]) @ np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = [0.0, 0.0, distance]
    return mesh, T


def random_lighting(rng: np.random.Generator, variety: str = "basic"):
    from ..render import Lighting

    if variety == "rich":  # dim to harsh, from the side as well as from the front
        d = np.array([*rng.uniform(-1.5, 1.5, size=2), 1.0])
        tint = 1.0 - rng.uniform(0, 0.3, size=3)
        return Lighting(ambient=float(rng.uniform(0.05, 0.7)), intensity=float(rng.uniform(0.8, 8.0)), direction=d,
                        color=tint)
    d = np.array([*rng.uniform(-0.7, 0.7, size=2), 1.0])
    tint = 1.0 - rng.uniform(0, 0.15, size=3)
    return Lighting(ambient=float(rng.uniform(0.15, 0.6)), intensity=float(rng.uniform(1.5, 5.0)), direction=d, color=tint)


def place_objects(rng: np.random.Generator, diameters: list[float], K: np.ndarray, size: tuple[int, int]) -> list[np.ndarray]:
    """Object-to-camera poses of a cluster: close enough to occlude each other, never interpenetrating."""
    width, height = size
    distance = rng.uniform(0.45, 1.1)
    # Lateral radius of the cluster (metres): more objects, wider cluster, similar crowding.
    spread = rng.uniform(0.6, 1.0) * distance * 0.2 * np.sqrt(len(diameters) / 4)
    centres: list[np.ndarray] = []
    radii: list[float] = []
    poses = []
    for diameter in diameters:
        radius = 0.5 * diameter
        for _ in range(100):
            c = np.array([*rng.uniform(-spread, spread, size=2), distance + rng.uniform(-0.12, 0.12)])
            u, v = K[0, 0] * c[0] / c[2] + K[0, 2], K[1, 1] * c[1] / c[2] + K[1, 2]
            inside = 0 <= u < width and 0 <= v < height
            if inside and all(np.linalg.norm(c - o) > radius + r for o, r in zip(centres, radii)):
                break
        else:
            spread *= 1.2  # crowded: let the cluster grow and accept the last draw
        centres.append(c)
        radii.append(radius)
        T = np.eye(4)
        T[:3, :3] = random_rotation(rng)
        T[:3, 3] = c
        poses.append(T)
    return poses


def bbox_xywh(mask: np.ndarray, offset: tuple[int, int] = (0, 0)) -> list[int]:
    """BOP bounding box [x, y, w, h] of a mask (w = x_max - x_min), [-1]*4 when empty."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return [-1, -1, -1, -1]
    x0, y0 = int(xs.min()) - offset[0], int(ys.min()) - offset[1]
    return [x0, y0, int(xs.max()) - offset[0] - x0, int(ys.max()) - offset[1] - y0]


class SceneGenerator:
    """Renders synthetic images of a set of objects (see the module docstring)."""

    def __init__(self, objects: dict[int, ObjectModel], width: int = 640, height: int = 480, *, min_visib_fract: float = 0.1,
                 variety: str = "basic"):
        from ..render import Renderer

        if variety not in VARIETIES:
            raise ValueError(f"variety must be one of {VARIETIES}, got {variety!r}")
        self.objects = objects
        self.width, self.height = int(width), int(height)
        self.K = intrinsics(self.width, self.height)
        self.min_visib_fract = min_visib_fract
        self.variety = variety
        self.renderer = Renderer(objects, self.width, self.height, zfar=10.0)
        for key, obj in objects.items():
            self._set_material(key, obj)
        self._extras: list = []
        self._occluders = 0

    def _set_material(self, key, obj: ObjectModel) -> None:
        material = obj.info.get("material") if self.variety == "rich" else None
        if material:
            self.renderer.set_material(key, metallic=material["metallic"], roughness=material["roughness"])

    def new_scene(self, rng: np.random.Generator) -> None:
        """Draw this scene's background plane and distractors."""
        for key in self._extras:
            self.renderer.remove_object(key)
        distance = rng.uniform(1.3, 2.0)
        half = distance * max(self.width, self.height) / self.K[0, 0] * 1.5
        plane, self.plane_pose = background_plane(rng, distance, half)
        self.renderer.add_object(BACKGROUND, plane)
        self._extras = [BACKGROUND]
        rich = self.variety == "rich"
        for i in range(int(rng.integers(2, 8) if rich else rng.integers(1, 4))):
            key = f"distractor{i}"
            distractor = procedural_object(0, rng, variety=self.variety)
            self.renderer.add_object(key, distractor.mesh)
            self._set_material(key, distractor)
            self._extras.append(key)
        # rich: how many distractors stand between the camera and the cluster, in every image
        self._occluders = int(rng.integers(0, 3)) if rich else 0

    def image(self, rng: np.random.Generator, n_objects: int) -> dict:
        """One image: rgb, depth (sensor-like, m), obj_ids, poses, masks, masks_visib, gt_info."""
        ids = sorted(self.objects)
        replace = n_objects > len(ids)
        obj_ids = [int(i) for i in rng.choice(ids, size=n_objects, replace=replace)]
        for attempt in range(4):
            poses = place_objects(rng, [self.objects[i].diameter for i in obj_ids], self.K, (self.width, self.height))
            # Distractors sit around the cluster, sometimes in front of it.
            extra_keys, extra_poses = [BACKGROUND], [self.plane_pose]
            for k, key in enumerate(self._extras[1:]):
                T = np.eye(4)
                T[:3, :3] = random_rotation(rng)
                if k < self._occluders:  # in front of a random object of the cluster
                    target = poses[int(rng.integers(len(poses)))][:3, 3]
                    T[:3, 3] = target * rng.uniform(0.55, 0.85) + rng.normal(0, 0.02, size=3)
                else:
                    z = max(0.35, float(np.mean([p[2, 3] for p in poses])) + rng.uniform(-0.25, 0.3))
                    T[:3, 3] = [*rng.uniform(-0.4, 0.4, size=2) * z, z]
                extra_keys.append(key)
                extra_poses.append(T)
            result = self._render(rng, obj_ids, poses, extra_keys, extra_poses)
            fractions = [info["visib_fract"] for info in result["gt_info"]]
            if min(fractions) >= self.min_visib_fract:
                break
        return result

    def _render(self, rng, obj_ids, poses, extra_keys, extra_poses, lighting=None) -> dict:
        """One frame's images and annotations; ``lighting`` None: a random one (drawn from ``rng``)."""
        r, K, w, h = self.renderer, self.K, self.width, self.height
        scene = r.render_scene(obj_ids + extra_keys, np.stack(poses + extra_poses), K, labels=False,
                               lighting=lighting or random_lighting(rng, self.variety))
        masks, masks_visib, infos = [], [], []
        for obj_id, pose in zip(obj_ids, poses):
            depth_i = r.render(obj_id, pose, K, rgb=False).depth[0]
            mask = depth_i > 0
            # The object is visible where its own depth is the scene's front-most depth.
            visib = mask & (np.abs(depth_i - scene.depth) <= 1e-4)
            if mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any():
                # Truncated: count the silhouette outside the image on a 3x canvas.
                K_big = K.copy()
                K_big[0, 2] += w
                K_big[1, 2] += h
                full = r.render(obj_id, pose, K_big, rgb=False, width=3 * w, height=3 * h).mask[0]
                offset = (w, h)
            else:
                full, offset = mask, (0, 0)
            masks.append(mask)
            masks_visib.append(visib)
            infos.append({"full": full, "offset": offset})
        depth = sensor_depth(scene.depth, rng)
        rgb = np.clip(scene.rgb.astype(np.float32) + rng.normal(0, 2.0, scene.rgb.shape), 0, 255).astype(np.uint8)
        gt_info = []
        for mask, visib, extra in zip(masks, masks_visib, infos):
            px_all = int(extra["full"].sum())
            px_visib = int(visib.sum())
            gt_info.append({
                "bbox_obj": bbox_xywh(extra["full"], extra["offset"]) if px_visib > 0 else [-1, -1, -1, -1],
                "bbox_visib": bbox_xywh(visib),
                "px_count_all": px_all,
                "px_count_valid": int((mask & (depth > 0)).sum()),
                "px_count_visib": px_visib,
                "visib_fract": px_visib / px_all if px_all > 0 else 0.0,
            })
        return {"rgb": rgb, "depth": depth, "K": K, "obj_ids": obj_ids, "poses": poses,
                "masks": masks, "masks_visib": masks_visib, "gt_info": gt_info}


def generate(
    out: str | os.PathLike,
    *,
    objects: str = "procedural",
    scenes: int = 1,
    images: int = 10,
    seed: int = 0,
    width: int = 640,
    height: int = 480,
    split: str = "test",
    num_procedural: int = 10,
    objects_per_image: tuple[int, int] = (3, 8),
    variety: str = "basic",
    video: bool = False,
    first_obj_id: int = 1,
    progress: bool = True,
) -> SynthSummary:
    """Write a complete BOP-format dataset to ``out``.

    Args:
        objects: ``"procedural"``, or a BOP models folder (models_info.json +
            obj_XXXXXX.ply in mm) whose files are copied into ``out/models``.
        scenes, images: number of scenes and of images per scene.
        split: name of the split folder (``out/<split>/000001/...``).
        num_procedural: how many procedural objects to make.
        objects_per_image: inclusive range of annotated objects per image.
        variety: ``"basic"`` or ``"rich"`` objects and scenes (see the module docstring).
        video: each scene a sequence of ``images`` frames with a moving camera and moving objects
            (:mod:`cir.data.sequences`); ``objects_per_image`` then counts the objects of a sequence.
        first_obj_id: the procedural objects' first id; datasets with disjoint ids can be trained on
            together (``cir train A B``).
    """
    from tqdm import tqdm

    for name, value in (("scenes", scenes), ("images", images), ("width", width), ("height", height)):
        if int(value) < 1:
            raise ValueError(f"{name} must be at least 1, got {value}")
    lo, hi = objects_per_image
    if not 1 <= lo <= hi:
        raise ValueError(f"objects_per_image must be 1 <= min <= max, got {objects_per_image}")
    if first_obj_id != 1 and objects != "procedural":
        raise ValueError(f"first_obj_id applies to procedural objects; the models folder {objects!r} names its own ids")
    out = os.fspath(out)
    start = time.perf_counter()
    os.makedirs(out, exist_ok=True)
    models_dir = os.path.join(out, "models")
    if objects == "procedural":
        models = procedural_objects(num_procedural, seed=seed, variety=variety, first_id=first_obj_id)
        write_models(models_dir, models)
    else:
        models = load_objects(objects)
        if os.path.abspath(objects) != os.path.abspath(models_dir):
            shutil.copytree(objects, models_dir, dirs_exist_ok=True)
    if video:
        from .sequences import SequenceGenerator

        generator = SequenceGenerator(models, width, height, variety=variety)
    else:
        generator = SceneGenerator(models, width, height, variety=variety)
    depth_scale = 1.0  # depth PNGs in whole millimetres: the sensor's 1 mm quantum
    write_camera(out, generator.K, width, height, depth_scale)

    targets, n_instances = [], 0
    bar = tqdm(total=scenes * images, desc="cir synth", unit="img", disable=not progress)
    with BopWriter(out, split) as writer:
        for scene_id in range(1, scenes + 1):
            rng = np.random.default_rng([seed, scene_id])
            generator.new_scene(rng)
            if video:
                frames = generator.sequence(rng, int(rng.integers(lo, hi + 1)), images)
            else:
                frames = (generator.image(rng, int(rng.integers(lo, hi + 1))) for _ in range(images))
            for im_id, im in enumerate(frames):
                writer.add_image(scene_id, im_id, rgb=im["rgb"], depth=im["depth"], depth_scale=depth_scale, K=im["K"],
                                 obj_ids=im["obj_ids"], poses=im["poses"], masks=im["masks"],
                                 masks_visib=im["masks_visib"], gt_info=im["gt_info"])
                counts: dict[int, int] = {}
                for obj_id, info in zip(im["obj_ids"], im["gt_info"]):
                    if info["visib_fract"] >= 0.1:
                        counts[obj_id] = counts.get(obj_id, 0) + 1
                targets += [{"im_id": im_id, "inst_count": c, "obj_id": o, "scene_id": scene_id} for o, c in sorted(counts.items())]
                n_instances += len(im["obj_ids"])
                bar.update(1)
            writer.finish_scene(scene_id)
    bar.close()
    with open(os.path.join(out, "test_targets_bop19.json"), "w") as f:
        json.dump(targets, f, indent=1)
    return SynthSummary(out, scenes, scenes * images, n_instances, time.perf_counter() - start)


# -- command line -------------------------------------------------------------
def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("out", help="output folder (a BOP dataset is written there)")
    parser.add_argument("--objects", default="procedural", help="a BOP models folder (mm), or 'procedural' (default)")
    parser.add_argument("--scenes", type=int, default=1, help="number of scenes (default 1)")
    parser.add_argument("--images", type=int, default=10, help="images per scene (default 10)")
    parser.add_argument("--seed", type=int, default=0, help="random seed; same seed, same dataset (default 0)")
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--split", default="test", help="split folder name (default 'test')")
    parser.add_argument("--num-objects", type=int, default=10, help="number of procedural objects (default 10)")
    parser.add_argument("--first-obj-id", type=int, default=1, metavar="ID",
                        help="id of the first procedural object (default 1); datasets with disjoint ids can be "
                             "trained on together")
    parser.add_argument("--min-per-image", type=int, default=3)
    parser.add_argument("--max-per-image", type=int, default=8)
    parser.add_argument("--variety", choices=VARIETIES, default="basic",
                        help="basic (default): the held-out sets' objects and scenes; rich: training data with "
                             "plates, rings, cups, tools, dark and metallic surfaces, more clutter and occlusion")
    parser.add_argument("--video", action="store_true",
                        help="each scene a sequence of --images frames for tracking: a moving camera, one object "
                             "carried through the scene, one that leaves the view and comes back (cir.data.sequences)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    det = parser.add_argument_group("detections", "a detector stand-in: noisy detections from the ground truth "
                                                  "(see cir.data.noisy_detections)")
    det.add_argument("--detections", metavar="JSON", default=None,
                     help="also write a BOP default-detections JSON here (jittered boxes, eroded/dilated masks, "
                          "misses, false positives)")
    det.add_argument("--det-seed", type=int, default=0, help="seed of the detection noise (default 0)")
    det.add_argument("--det-miss", type=float, default=0.05, help="probability an instance is missed (default 0.05)")
    det.add_argument("--det-false-positives", type=float, default=0.3,
                     help="mean false detections per image (default 0.3)")
    det.add_argument("--det-rle", choices=("compressed", "uncompressed"), default="compressed",
                     help="COCO RLE form of the masks (default compressed)")


def run(args: argparse.Namespace) -> int:
    try:
        summary = generate(
            args.out, objects=args.objects, scenes=args.scenes, images=args.images, seed=args.seed,
            width=args.width, height=args.height, split=args.split, num_procedural=args.num_objects,
            objects_per_image=(args.min_per_image, args.max_per_image), variety=args.variety, video=args.video,
            first_obj_id=args.first_obj_id, progress=not args.quiet,
        )
    except (ValueError, KeyError, OSError, RuntimeError) as err:
        print(f"cir synth: error: {err}", file=sys.stderr)
        return 2  # the exit code of every command's usage / input errors (cir.io.EXIT_FAILED)
    print(f"wrote {summary.images} images ({summary.instances} object instances) in {summary.scenes} scene(s) "
          f"to {summary.root} in {summary.seconds:.1f} s")
    if getattr(args, "detections", None):
        from .noisy_detections import write_noisy_detections

        try:
            n = write_noisy_detections(args.out, args.detections, split=args.split, seed=args.det_seed,
                                       miss=args.det_miss, false_positives=args.det_false_positives,
                                       compressed=args.det_rle == "compressed")
        except (ValueError, KeyError, OSError) as err:
            print(f"cir synth: error writing detections: {err}", file=sys.stderr)
            return 2
        print(f"wrote {n} noisy detections to {args.detections}")
    return 0
