"""Actors (oriented boxes on paths), vehicle types and trajectory helpers."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .geometry import Path, boxes_overlap, boxes_overlap_any
from .kernels import active, nominal_s_kernel

# roles (also the colour key of the top-down map)
EGO, COLLABORATOR, HAZARD, OCCLUDER, BACKGROUND, BUILDING = range(6)

# (length, width, height) ranges in metres, loosely after CARLA blueprints
VEHICLE_TYPES: dict[str, tuple[tuple[float, float], ...]] = {
    "sedan": ((4.3, 4.9), (1.75, 1.90), (1.40, 1.50)),
    "suv": ((4.6, 5.1), (1.90, 2.00), (1.70, 1.90)),
    "van": ((5.0, 5.8), (2.00, 2.10), (2.20, 2.60)),
    "truck": ((8.0, 12.0), (2.40, 2.60), (3.20, 4.00)),
}
# body colours per type: camera pixels are shaded from these
PALETTE: dict[str, np.ndarray] = {
    "sedan": np.array([[200, 40, 40], [40, 80, 190], [225, 225, 225], [30, 30, 30], [200, 170, 40]], np.float32),
    "suv": np.array([[20, 110, 60], [120, 120, 130], [150, 30, 30], [240, 240, 240]], np.float32),
    "van": np.array([[235, 235, 230], [230, 150, 30], [60, 100, 160]], np.float32),
    "truck": np.array([[250, 250, 250], [180, 50, 40], [40, 120, 170], [90, 90, 90]], np.float32),
}
BUILDING_COLOURS = np.array([[150, 120, 100], [170, 160, 140], [120, 110, 115]], np.float32)

# ego dynamics and expert safety margins
ACCEL = 2.5  # m/s^2 toward the target speed when not braking
BRAKE_DECEL = 6.0  # m/s^2 when braking
MARGIN_LON = 1.0  # expert: extra half-length of every box (m)
MARGIN_LAT = 0.3  # expert: extra half-width of every box (m)
# expert: required time gap to a moving vehicle; its box is stretched by speed * TIME_GAP
# along its heading, so the ego also waits for a vehicle that would just miss it
TIME_GAP = 1.0
CAMERA_HEIGHT = 1.6
LIDAR_ABOVE_ROOF = 0.2


@dataclass
class Actor:
    """An oriented box moving at constant speed along ``path`` (the ego's speed varies)."""

    kind: str
    role: int
    length: float
    width: float
    height: float
    colour: np.ndarray
    path: Path
    s0: float
    speed: float
    has_rgb: bool = False
    has_lidar: bool = False
    tags: dict = field(default_factory=dict)

    def traj(self, t: np.ndarray):
        """Poses at times ``t`` at constant speed."""
        return self.path.pose(self.s0 + self.speed * np.asarray(t))


def sample_vehicle(rng: np.random.Generator, kind: str, role: int, path: Path, s0: float, speed: float,
                   **kw) -> Actor:
    (l0, l1), (w0, w1), (h0, h1) = VEHICLE_TYPES[kind]
    pal = PALETTE[kind]
    return Actor(kind, role, float(rng.uniform(l0, l1)), float(rng.uniform(w0, w1)), float(rng.uniform(h0, h1)),
                 pal[rng.integers(len(pal))].copy(), path, float(s0), float(speed), **kw)


def building(rng: np.random.Generator, x0: float, x1: float, y0: float, y1: float, h: float) -> Actor:
    """A static axis-aligned box occupying [x0, x1] x [y0, y1]."""
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    col = BUILDING_COLOURS[rng.integers(len(BUILDING_COLOURS))].copy()
    return Actor("building", BUILDING, x1 - x0, y1 - y0, h, col, Path.line((cx, cy), (cx + 1.0, cy)), 0.0, 0.0)


def nominal_s(s0: float, v0: float, v_target: float, n: int, dt: float) -> np.ndarray:
    """Ego arc length at frames 0..n when it never brakes (same update as ``Simulator.step``)."""
    if active() == "numba" and n >= 0 and all(isinstance(v, (float, int)) for v in (s0, v0, v_target, dt)):
        return nominal_s_kernel(float(s0), float(v0), float(v_target), int(n), ACCEL * dt, float(dt))
    j = np.arange(1, n + 1)
    v = np.minimum(v_target, v0 + ACCEL * dt * j)
    return np.r_[s0, s0 + dt * np.cumsum(v)]


def overlap_any(pa, dims_a, pb, dims_b, lon=MARGIN_LON, lat=MARGIN_LAT, speed_b=0.0) -> np.ndarray:
    """Whether boxes a and b (pose tuples broadcastable over time) overlap, with margins.

    ``speed_b`` > 0 stretches box b by ``speed_b * TIME_GAP`` both ways along its
    heading (the region it sweeps within +-TIME_GAP seconds on a straight path).
    """
    xa, ya, ta = pa
    xb, yb, tb = pb
    return boxes_overlap(xa, ya, np.cos(ta), np.sin(ta), dims_a[0] / 2 + lon, dims_a[1] / 2 + lat,
                         xb, yb, np.cos(tb), np.sin(tb),
                         dims_b[0] / 2 + lon + np.asarray(speed_b) * TIME_GAP, dims_b[1] / 2 + lat)


def overlaps(pa, dims_a, pb, dims_b, lon=MARGIN_LON, lat=MARGIN_LAT, speed_b=0.0) -> bool:
    """``overlap_any(...).any()`` (compiled under the numba backend: geometry.boxes_overlap_any)."""
    xa, ya, ta = pa
    xb, yb, tb = pb
    return boxes_overlap_any(xa, ya, np.cos(ta), np.sin(ta), dims_a[0] / 2 + lon, dims_a[1] / 2 + lat,
                             xb, yb, np.cos(tb), np.sin(tb),
                             dims_b[0] / 2 + lon + np.asarray(speed_b) * TIME_GAP, dims_b[1] / 2 + lat)
