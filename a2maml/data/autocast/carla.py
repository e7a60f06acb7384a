"""CARLA's left-handed conventions and the LiDAR preprocessing (module docstring of
``a2maml.data.autocast``: "Frames of reference", "LiDAR")."""
from __future__ import annotations

import math
from typing import Any

import numpy as np

from .config import AutocastError, LidarPrepConfig


def carla_matrix(tf: dict[str, Any]) -> np.ndarray:
    """CARLA's 4x4 world matrix of a transform {x, y, z, roll, pitch, yaw} (degrees, left-handed)."""
    cy, sy = math.cos(math.radians(tf["yaw"])), math.sin(math.radians(tf["yaw"]))
    cr, sr = math.cos(math.radians(tf.get("roll", 0.0))), math.sin(math.radians(tf.get("roll", 0.0)))
    cp, sp = math.cos(math.radians(tf.get("pitch", 0.0))), math.sin(math.radians(tf.get("pitch", 0.0)))
    return np.array([
        [cp * cy, cy * sp * sr - sy * cr, -cy * sp * cr - sy * sr, tf["x"]],
        [cp * sy, sy * sp * sr + cy * cr, -sy * sp * cr + cy * sr, tf["y"]],
        [sp, -cp * sr, cp * cr, tf.get("z", 0.0)],
        [0.0, 0.0, 0.0, 1.0],
    ], dtype=np.float64)


def relative_matrix(ego_tf: dict[str, Any], other_tf: dict[str, Any]) -> np.ndarray:
    """inverse(ego pose with z = 0) @ other pose: the other's transform in the ego's CARLA frame."""
    ego = carla_matrix({**ego_tf, "z": 0.0})
    return np.linalg.inv(ego) @ carla_matrix(other_tf)


def contract_pose(rel: np.ndarray) -> tuple[float, float, float]:
    """(x, y, yaw) in the contract's right-handed ego frame from a relative CARLA matrix."""
    x, y_right = rel[0, 3], rel[1, 3]
    yaw_carla = math.atan2(rel[1, 0], rel[0, 0])  # heading of the other's x axis, clockwise positive
    yaw = -yaw_carla
    yaw = (yaw + math.pi) % (2 * math.pi) - math.pi
    return float(x), float(-y_right), float(yaw)


MIRROR_Y = np.diag([1.0, -1.0, 1.0])  # CARLA (left-handed) <-> contract (right-handed)


def _apply(m: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """pts @ m.T for (N, 3) points, column by column (BLAS matmul with K = 3 is slow on many threads)."""
    return np.stack([pts[:, 0] * m[i, 0] + pts[:, 1] * m[i, 1] + pts[:, 2] * m[i, 2] for i in range(3)], 1)


def preprocess_lidar(raw: np.ndarray, extent_z: float, lp: LidarPrepConfig,
                     rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, int]:
    """A logged cloud (N, 3) -> (points [P, 3] float32 in the contract frame, mask [P] bool, dropped).

    Steps: negate z, add the roof height, rotate by ``alignment``, crop to
    [range_min, range_max] and voxelise (voxel centres) in the aligned frame,
    unique, subsample / pad to ``npoints``; finally back from the aligned frame
    to the vehicle frame (inverse alignment) mirrored in y (contract frame).
    ``dropped`` counts non-finite points removed under ``nonfinite: drop``.
    """
    pts = raw[:, :3].astype(np.float64)
    finite = np.isfinite(pts).all(1)
    dropped = int((~finite).sum())
    if dropped:
        if lp.nonfinite == "error":
            raise AutocastError(f"{dropped} of {len(pts)} points are NaN or infinite", "nonfinite_lidar")
        pts = pts[finite]
    if lp.negate_z:
        pts[:, 2] = -pts[:, 2]
    if lp.roof_offset:
        pts[:, 2] += 2.0 * extent_z + lp.roof_margin
    align = np.asarray(lp.alignment, dtype=np.float64)
    pts = _apply(align, pts)
    lo, hi = np.asarray(lp.range_min, np.float64), np.asarray(lp.range_max, np.float64)
    keep = np.ones(len(pts), dtype=bool)
    for i in range(3):
        keep &= (pts[:, i] >= lo[i]) & (pts[:, i] <= hi[i])
    pts = pts[keep]
    if lp.voxel_size > 0:
        idx = np.floor((pts - lo) / lp.voxel_size).astype(np.int64)
        dims = np.floor((hi - lo) / lp.voxel_size).astype(np.int64) + 1
        flat = np.unique((idx[:, 0] * dims[1] + idx[:, 1]) * dims[2] + idx[:, 2])  # sorted, as unique rows
        idx = np.stack([flat // (dims[1] * dims[2]), (flat // dims[2]) % dims[1], flat % dims[2]], 1)
        pts = lo + (idx + 0.5) * lp.voxel_size
    else:
        pts = np.unique(pts, axis=0)
    n, p = len(pts), lp.npoints
    mask = np.zeros(p, dtype=bool)
    if n > p:
        pts = pts[np.sort(rng.choice(n, size=p, replace=False))]
        mask[:] = True
    elif n == p or (n > 0 and lp.pad == "repeat"):
        if n < p:
            pts = np.concatenate([pts, pts[rng.choice(n, size=p - n, replace=True)]])
        mask[:] = True
    else:  # pad with zeros, masked out (also the empty cloud)
        pts = np.concatenate([pts, np.zeros((p - n, 3))])
        mask[:n] = True
    to_contract = MIRROR_Y @ np.linalg.inv(align)
    pts = _apply(to_contract, pts)
    pts[~mask] = 0.0
    return pts.astype(np.float32), mask, dropped
