"""Synthetic video sequences for tracking: ``cir synth OUT --video``.

A scene is a sequence; its images, in image-id order, are its frames. The first frame is an
image of :class:`cir.data.synth.SceneGenerator` (a cluster of objects before a textured plane,
with distractors), placed again until every object is at least half visible, since tracks start
there; its camera frame is the world frame. Then, frame by frame:

* the camera orbits the cluster's centre (up to about 25 degrees about the vertical and 10 about
  the horizontal over the sequence), moving nearer or farther by up to 15%, with a little shake;
* one object is carried through the scene: it drifts and turns steadily;
* a distractor stands near the line of sight, so that the orbit carries it in front of some
  objects for part of the sequence;
* one other object leaves the view and comes back: in the middle third of the sequence it is
  moved sideways, out of the image, and back to where it was;
* the light stays, the sensor noise is drawn anew.

Every frame annotates every object, those out of view included (``visib_fract`` 0), so a tracker
is scored on when it should report an object and when it should not. Everything is drawn from
the scene's random generator, as for still images.
"""
from __future__ import annotations

from typing import Iterator

import numpy as np

from .synth import BACKGROUND, SceneGenerator, random_lighting, random_rotation

START_VISIB = 0.5  # every object at least this visible in a sequence's first frame (tracks start there)


def _rot(axes: str, *angles: float) -> np.ndarray:
    """Rotation of intrinsic Euler ``angles`` (radians) about ``axes`` such as ``"yx"``."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_euler(axes.upper(), angles).as_matrix()


def _rigid(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def camera_path(rng: np.random.Generator, centre: np.ndarray, frames: int) -> list[np.ndarray]:
    """Camera-to-world poses (4, 4) of each frame: an orbit about ``centre``; frame 0 is the identity."""
    yaw = np.radians(rng.uniform(-25, 25))
    pitch = np.radians(rng.uniform(-10, 10))
    scale = rng.uniform(-0.15, 0.15)
    shake = rng.normal(0, np.radians(0.3), size=(frames, 3))
    shake[0] = 0.0
    out = []
    for f in range(frames):
        s = f / max(frames - 1, 1)
        ease = 0.5 - 0.5 * np.cos(np.pi * s)  # starts and ends slowly
        R = _rot("yx", yaw * ease, pitch * ease) @ _rot("xyz", *shake[f])
        # rotate the camera about the centre, then move it along its axis towards or away from it
        t = centre - R @ centre + R @ np.array([0.0, 0.0, -scale * ease * centre[2]])
        out.append(_rigid(R, t))
    return out


class SequenceGenerator(SceneGenerator):
    """Renders sequences of a set of objects (see the module docstring)."""

    def sequence(self, rng: np.random.Generator, n_objects: int, frames: int) -> Iterator[dict]:
        """The frames of one sequence, one at a time, each a dict as :meth:`SceneGenerator.image` returns
        (plus ``carried`` and ``leaver``: the indices of the moving objects)."""
        from scipy.spatial.transform import Rotation

        from .synth import place_objects

        if frames < 1:
            raise ValueError(f"frames must be at least 1, got {frames}")
        ids = sorted(self.objects)
        obj_ids = [int(i) for i in rng.choice(ids, size=n_objects, replace=n_objects > len(ids))]
        lighting = random_lighting(rng, self.variety)
        for attempt in range(6):  # the first frame shows every object at least START_VISIB (or the last try)
            world = place_objects(rng, [self.objects[i].diameter for i in obj_ids], self.K, (self.width, self.height))
            extras = [(BACKGROUND, self.plane_pose)]
            z_mean = float(np.mean([p[2, 3] for p in world]))
            for k, key in enumerate(self._extras[1:]):
                T = _rigid(random_rotation(rng), np.zeros(3))
                if k < max(self._occluders, 1):  # one distractor at least near the line of sight
                    target = world[int(rng.integers(len(world)))][:3, 3]
                    T[:3, 3] = target * rng.uniform(0.55, 0.85) + rng.normal(0, 0.03, size=3)
                    T[:3, 3] += [rng.choice([-1, 1]) * rng.uniform(0.12, 0.25) * T[2, 3], 0, 0]  # the camera's
                    # orbit carries it in front of the objects for part of the sequence
                else:
                    z = max(0.35, z_mean + rng.uniform(-0.25, 0.3))
                    T[:3, 3] = [*rng.uniform(-0.4, 0.4, size=2) * z, z]
                extras.append((key, T))
            first = self._render(rng, obj_ids, world, [k for k, _ in extras], [T for _, T in extras],
                                 lighting=lighting)
            if min(i["visib_fract"] for i in first["gt_info"]) >= START_VISIB:
                break
        centre = np.mean([p[:3, 3] for p in world], axis=0)
        cameras = camera_path(rng, centre, frames)
        carried = int(rng.integers(n_objects))
        leaver = (carried + 1 + int(rng.integers(max(n_objects - 1, 1)))) % n_objects if n_objects > 1 else None
        drift = rng.normal(0, 1, 3)
        drift *= rng.uniform(0.004, 0.012) / np.linalg.norm(drift)  # metres per frame
        spin_axis = rng.normal(0, 1, 3)
        spin_axis /= np.linalg.norm(spin_axis)
        spin = np.radians(rng.uniform(1.0, 4.0))  # per frame
        side = rng.choice([-1.0, 1.0])
        first["carried"], first["leaver"] = carried, leaver
        yield first
        for f, C in enumerate(cameras):
            if f == 0:
                continue
            world_f = [p.copy() for p in world]
            if n_objects:
                R_spin = Rotation.from_rotvec(spin_axis * spin * f).as_matrix()
                p = world[carried]
                world_f[carried] = _rigid(R_spin @ p[:3, :3], p[:3, 3] + drift * f)
            if leaver is not None:
                s = f / max(frames - 1, 1)
                away = np.sin(np.pi * (s - 1 / 3) * 3) if 1 / 3 < s < 2 / 3 else 0.0  # out and back
                p = world_f[leaver]
                world_f[leaver] = _rigid(p[:3, :3], p[:3, 3] + [side * away * 1.2 * p[2, 3], 0.0, 0.0])
            to_camera = np.linalg.inv(C)
            poses = [to_camera @ p for p in world_f]
            extra_poses = [to_camera @ T for _, T in extras]
            frame = self._render(rng, obj_ids, poses, [k for k, _ in extras], extra_poses, lighting=lighting)
            frame["carried"], frame["leaver"] = carried, leaver
            yield frame

