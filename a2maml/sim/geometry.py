"""Paths parameterised by arc length, and oriented-box overlap tests."""
from __future__ import annotations

import numpy as np

from .kernels import active, overlap_any_kernel, pose_kernel


class Path:
    """A planar polyline parameterised by arc length ``s`` (metres).

    Beyond either end the pose is extrapolated along the end tangent, so an
    actor never "sticks" at the end of its path.
    """

    def __init__(self, points) -> None:
        pts = np.asarray(points, dtype=np.float64)
        seg = np.diff(pts, axis=0)
        keep = np.r_[True, np.hypot(seg[:, 0], seg[:, 1]) > 1e-9]  # drop duplicate nodes
        pts = pts[keep]
        if len(pts) < 2:
            raise ValueError("a path needs two distinct points")
        seg = np.diff(pts, axis=0)
        seg_len = np.hypot(seg[:, 0], seg[:, 1])
        self.points = pts
        self.s = np.r_[0.0, np.cumsum(seg_len)]
        self.length = float(self.s[-1])
        head = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))
        # node headings: ends take their segment, inner nodes the mean of both neighbours
        self.heading = np.r_[head[0], 0.5 * (head[:-1] + head[1:]), head[-1]]

    # --- constructors -----------------------------------------------------------------
    @staticmethod
    def line(p0, p1) -> "Path":
        return Path([p0, p1])

    @staticmethod
    def arc_points(center, radius, a0, a1, step=0.5):
        """Points of a circular arc from angle a0 to a1 (radians, CCW if a1 > a0)."""
        n = max(2, int(np.ceil(abs(a1 - a0) * radius / step)) + 1)
        a = np.linspace(a0, a1, n)
        return np.stack([center[0] + radius * np.cos(a), center[1] + radius * np.sin(a)], 1)

    @staticmethod
    def lane_change_points(x0, x1, y0, y1, step=0.5):
        """Smooth (cosine) lateral shift from y0 to y1 while x goes x0 -> x1."""
        n = max(2, int(np.ceil(abs(x1 - x0) / step)) + 1)
        u = np.linspace(0.0, 1.0, n)
        return np.stack([x0 + (x1 - x0) * u, y0 + (y1 - y0) * 0.5 * (1 - np.cos(np.pi * u))], 1)

    def pose(self, s):
        s = np.asarray(s, dtype=np.float64)
        table = self.__dict__.get("_table")
        if table is None:  # built once per path: a trail's placement poses each path many times
            table = self.__dict__["_table"] = PathTable([self])
        return table.pose(np.zeros(s.shape, np.int64), s)

    def project(self, xy) -> float:
        """Arc length of the path node nearest to ``xy`` (coarse, for layout only)."""
        d = np.hypot(self.points[:, 0] - xy[0], self.points[:, 1] - xy[1])
        return float(self.s[int(np.argmin(d))])


class PathTable:
    """All paths of a trail concatenated, so one ``np.interp`` poses every actor."""

    GAP = 1.0  # arc-length gap between consecutive paths in the flat table

    def __init__(self, paths: list[Path]) -> None:
        offs, s_all, x_all, y_all, h_all = [], [], [], [], []
        off = 0.0
        for p in paths:
            offs.append(off)
            s_all.append(p.s + off)
            x_all.append(p.points[:, 0])
            y_all.append(p.points[:, 1])
            h_all.append(p.heading)
            off += p.length + self.GAP
        self.s = np.concatenate(s_all)
        self.x = np.concatenate(x_all)
        self.y = np.concatenate(y_all)
        self.h = np.concatenate(h_all)
        self.offset = np.asarray(offs)
        self.length = np.asarray([p.length for p in paths])
        self.h0 = np.asarray([p.heading[0] for p in paths])
        self.h1 = np.asarray([p.heading[-1] for p in paths])

    def pose(self, path_idx, s):
        """Poses (x, y, yaw) for arrays of path indices and arc lengths (same shape)."""
        if active() == "numba":
            idx, s = np.asarray(path_idx), np.asarray(s)
            if idx.shape == s.shape and s.ndim and idx.dtype == np.int64 and s.dtype == np.float64:
                return self._pose_compiled(idx, s)
        L = self.length[path_idx]
        sc = np.clip(s, 0.0, L)
        q = self.offset[path_idx] + sc
        x = np.interp(q, self.s, self.x)
        y = np.interp(q, self.s, self.y)
        yaw = np.interp(q, self.s, self.h)
        extra = s - sc  # negative before the start, positive after the end
        if np.any(extra):
            he = np.where(extra < 0, self.h0[path_idx], self.h1[path_idx])
            x = x + extra * np.cos(he)
            y = y + extra * np.sin(he)
            yaw = np.where(extra != 0, he, yaw)
        return x, y, yaw

    def _pose_compiled(self, path_idx, s):
        """``pose`` with the clip and the interpolation compiled (kernels.pose_kernel); the
        extrapolation past a path's end, which needs cos/sin, stays numpy's and the reference's."""
        shape = s.shape
        x, y, yaw, extra, beyond = pose_kernel(np.ascontiguousarray(path_idx).reshape(-1),
                                               np.ascontiguousarray(s).reshape(-1), self.length, self.offset,
                                               self.s, self.x, self.y, self.h)
        x, y, yaw, extra = x.reshape(shape), y.reshape(shape), yaw.reshape(shape), extra.reshape(shape)
        if beyond:
            he = np.where(extra < 0, self.h0[path_idx], self.h1[path_idx])
            x = x + extra * np.cos(he)
            y = y + extra * np.sin(he)
            yaw = np.where(extra != 0, he, yaw)
        return x, y, yaw


def boxes_overlap(xa, ya, ca, sa, hla, hwa, xb, yb, cb, sb, hlb, hwb):
    """Separating-axis test for oriented rectangles; all args broadcast.

    ``c*``/``s*`` are cos/sin of the yaw, ``hl``/``hw`` half length/width.
    Returns a bool array: True where the rectangles overlap.
    """
    dx = xb - xa
    dy = yb - ya
    sep = np.zeros(np.broadcast(dx, cb, hla, hlb).shape, bool)
    for ux, uy in ((ca, sa), (-sa, ca), (cb, sb), (-sb, cb)):
        proj_d = np.abs(dx * ux + dy * uy)
        ra = hla * np.abs(ca * ux + sa * uy) + hwa * np.abs(-sa * ux + ca * uy)
        rb = hlb * np.abs(cb * ux + sb * uy) + hwb * np.abs(-sb * ux + cb * uy)
        sep |= proj_d > ra + rb
    return ~sep


def boxes_overlap_any(*args) -> bool:
    """``boxes_overlap(*args).any()``. Under the numba backend a compiled loop over the pairs that
    stops at the first overlap, for float64 arguments of at most 2 dimensions (every caller's
    case; anything else takes numpy): the same test, so the same answer."""
    if active() == "numba":
        arr = []
        for v in args:
            v = np.asarray(v)
            if v.dtype != np.float64 or v.ndim > 2:
                break
            if v.ndim < 2:
                v = v.reshape(1, -1) if v.ndim else v.reshape(1, 1)  # numpy aligns trailing axes
            arr.append(v if v.flags.c_contiguous else np.ascontiguousarray(v))
        else:
            hit = overlap_any_kernel(*arr)
            if hit >= 0:
                return bool(hit)
    return bool(boxes_overlap(*args).any())


def box_corners(x, y, yaw, length, width):
    """Corners [..., 4, 2] of oriented rectangles (CCW from front-left)."""
    c, s = np.cos(yaw), np.sin(yaw)
    hl, hw = np.asarray(length) / 2, np.asarray(width) / 2
    lx = np.array([1, -1, -1, 1])
    ly = np.array([1, 1, -1, -1])
    px = np.asarray(x)[..., None] + c[..., None] * hl[..., None] * lx - s[..., None] * hw[..., None] * ly
    py = np.asarray(y)[..., None] + s[..., None] * hl[..., None] * lx + c[..., None] * hw[..., None] * ly
    return np.stack([px, py], -1)
