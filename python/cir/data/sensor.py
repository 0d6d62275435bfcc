"""A simple model of a structured-light / time-of-flight depth sensor.

Turns a clean rendered depth map (metres, 0 = nothing) into one that looks
measured: axial noise growing with the square of depth (the Kinect model of
Nguyen et al. 2012), missing depth along depth discontinuities, a few random
holes and scattered dropouts, then 1 mm quantisation.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class DepthNoise:
    """Parameters of :func:`sensor_depth` (metres unless said otherwise)."""

    sigma_base: float = 0.0012  # axial noise std at 0.4 m ...
    sigma_quadratic: float = 0.0019  # ... growing as sigma_base + q * (z - 0.4)^2
    edge_jump: float = 0.02  # a neighbour this much farther/closer makes a depth edge
    edge_width: int = 2  # pixels dropped on each side of an edge (dilation radius) ...
    edge_dropout: float = 0.6  # ... each with this probability
    holes: tuple[int, int] = (0, 6)  # number of elliptic holes per image (min, max)
    hole_radius: tuple[float, float] = (3.0, 20.0)  # pixels
    dropout: float = 0.003  # scattered single-pixel dropouts
    quantum: float = 0.001  # output resolution (1 mm)


def depth_edges(depth: np.ndarray, jump: float) -> np.ndarray:
    """Pixels next to a depth discontinuity larger than ``jump`` (or next to missing depth)."""
    d = depth.astype(np.float32)
    big = np.float32(1e3)
    d = np.where(d > 0, d, big)  # missing depth counts as a jump
    edge = np.zeros(d.shape, bool)
    dx = np.abs(np.diff(d, axis=1)) > jump
    dy = np.abs(np.diff(d, axis=0)) > jump
    edge[:, 1:] |= dx
    edge[:, :-1] |= dx
    edge[1:, :] |= dy
    edge[:-1, :] |= dy
    return edge & (depth > 0)


def sensor_depth(depth: np.ndarray, rng: np.random.Generator, noise: DepthNoise | None = None) -> np.ndarray:
    """A noisy, holed, quantised copy of a clean depth map (H, W) in metres; 0 stays 0."""
    p = noise or DepthNoise()
    depth = np.asarray(depth, dtype=np.float32)
    valid = depth > 0
    z = depth.astype(np.float64)
    sigma = p.sigma_base + p.sigma_quadratic * (z - 0.4) ** 2
    out = z + rng.standard_normal(z.shape) * sigma
    keep = valid & (out > 0)

    edges = depth_edges(depth, p.edge_jump)
    if p.edge_width > 0 and edges.any():
        k = 2 * p.edge_width + 1
        edges = cv2.dilate(edges.astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool)
    keep &= ~(edges & (rng.random(z.shape) < p.edge_dropout))

    h, w = depth.shape
    holes = np.zeros((h, w), np.uint8)
    for _ in range(int(rng.integers(p.holes[0], p.holes[1] + 1))):
        centre = (int(rng.integers(w)), int(rng.integers(h)))
        axes = tuple(int(a) for a in rng.uniform(*p.hole_radius, size=2))
        cv2.ellipse(holes, centre, axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
    keep &= holes == 0
    keep &= rng.random(z.shape) >= p.dropout

    out = np.round(out / p.quantum) * p.quantum
    return np.where(keep, out, 0.0).astype(np.float32)
