"""Vectorised 2.5-D ray casting for the front camera and the roof LiDAR.

The world is a flat ground plane (z = 0) plus vertical-sided oriented boxes
standing on it. A level pinhole column and a LiDAR azimuth are both one
horizontal direction, so the expensive part (a 2-D slab test of every
direction against every box) is done once for all sensors of all agents; the
per-elevation part only checks, for the few boxes a direction crosses,
whether the ray passes the side face at the entry distance or drops onto the
top face, and compares with the ground hit.

Two backends give the same arrays (kernels.py says why and where they may differ):
the numpy reference below works on dense [agent, direction, box(, elevation)]
arrays with no per-ray loops; the default compiled caster (``kernels.cast_kernel``)
loops over only the boxes each ray crosses.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import CameraConfig, LidarConfig
from .ground import GroundMap
from .kernels import cast_kernel, resolve_backend

SKY_ID = -2  # hit id of a ray that hits nothing
GROUND_ID = -1  # hit id of a ground return

CAMERA_FAR = 120.0  # metres; beyond this the camera sees fog
SKY_TOP = np.array([110.0, 150.0, 215.0], np.float32)
SKY_HORIZON = np.array([190.0, 205.0, 225.0], np.float32)
FOG = np.array([185.0, 195.0, 210.0], np.float32)


@dataclass
class Boxes:
    """Box obstacles of one frame (all float32 [B] except colour [B, 3])."""

    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    length: np.ndarray
    width: np.ndarray
    height: np.ndarray
    colour: np.ndarray


class SensorRig:
    """Ray geometry of the camera and LiDAR, precomputed once per config."""

    def __init__(self, cam: CameraConfig, lidar: LidarConfig, backend: str | None = None) -> None:
        self.cam, self.lidar = cam, lidar
        self.backend = resolve_backend(backend)  # "numba" (compiled) or "numpy" (the reference)
        W, H = cam.width, cam.height
        f = (W / 2) / np.tan(np.deg2rad(cam.fov_deg) / 2)  # focal length in pixels
        u = np.arange(W) + 0.5 - W / 2  # +right
        v = H / 2 - (np.arange(H) + 0.5)  # +up
        self.cam_az = np.arctan2(-u, f).astype(np.float32)  # column azimuth, +left
        # elevation tangent per (column, row) relative to horizontal distance
        self.cam_tan = (v[None, :] / np.sqrt(f**2 + u[:, None] ** 2)).astype(np.float32)  # [W, H]
        n_az = lidar.azimuth_steps
        self.lidar_az = (2 * np.pi * np.arange(n_az) / n_az).astype(np.float32)
        self.lidar_az = ((self.lidar_az + np.pi) % (2 * np.pi) - np.pi).astype(np.float32)
        el = np.deg2rad(np.linspace(lidar.fov_down_deg, lidar.fov_up_deg, lidar.channels))
        self.lidar_tan = np.tan(el).astype(np.float32)  # [C]
        self.az = np.concatenate([self.cam_az, self.lidar_az])  # all horizontal directions
        self.n_cam = W
        self.far = np.float32(max(CAMERA_FAR, lidar.max_range))
        # camera far-plane helpers
        self.cam_sec = np.sqrt(1 + self.cam_tan**2)  # 3-D distance / horizontal distance
        self.lidar_sec = np.sqrt(1 + self.lidar_tan**2)
        t = np.clip(self.cam_tan / 0.6, 0, 1)[..., None]
        self.sky = (SKY_HORIZON * (1 - t) + SKY_TOP * t).astype(np.float32)  # [W, H, 3]
        # the compiled caster's constants: the same numpy calls the reference makes per cast
        self.lidar_cos, self.lidar_sin = np.cos(self.lidar_az), np.sin(self.lidar_az)
        # a sky pixel's colour (fog 0: col * (1 - 0) + FOG * 0 is col, exactly)
        self.sky_u8 = np.clip(self.sky, 0, 255).astype(np.uint8)

    # ------------------------------------------------------------------------------
    def cast(self, boxes: Boxes, ax, ay, ayaw, cam_h, lidar_h, own, has_rgb, has_lidar, ground: GroundMap):
        """Render all sensors of all agents.

        ax, ay, ayaw: agent poses [A]; cam_h / lidar_h: mount heights [A];
        own: index of each agent's own box (excluded) [A]; has_rgb / has_lidar:
        bool [A] (only those agents are rendered, others stay zero).

        Returns dict with ``rgb`` uint8 [A,3,H,W], ``cam_id`` int [A,H,W],
        ``points`` float32 [A,P,3], ``mask`` int8 [A,P], ``lidar_id`` int [A,P].
        """
        A = len(ax)
        cam, lid = self.cam, self.lidar
        P = lid.channels * lid.azimuth_steps
        out = {
            "rgb": np.zeros((A, 3, cam.height, cam.width), np.uint8),
            "cam_id": np.full((A, cam.height, cam.width), SKY_ID, np.int64),
            "points": np.zeros((A, P, 3), np.float32),
            "mask": np.zeros((A, P), np.int8),
            "lidar_id": np.full((A, P), SKY_ID, np.int64),
        }
        if A == 0 or not (np.any(has_rgb) or np.any(has_lidar)):
            return out
        ax = np.asarray(ax, np.float32)
        ay = np.asarray(ay, np.float32)
        ayaw = np.asarray(ayaw, np.float32)
        az_w = ayaw[:, None] + self.az[None, :]  # [A, D] world azimuths
        if self.backend == "numba" and _compilable(boxes, ground, self.lidar.max_range):
            self._cast_compiled(out, boxes, ax, ay, az_w, cam_h, lidar_h, own, has_rgb, has_lidar, ground)
            return out
        tin, tout, bid, shade, hgt = self._slab(boxes, ax, ay, az_w, own)
        cos_w, sin_w = np.cos(az_w), np.sin(az_w)
        nc = self.n_cam
        ia = np.flatnonzero(has_rgb)
        if len(ia):
            sl = (ia, slice(0, nc))
            d, hid, face, kshade = self._vertical(
                tin[sl], tout[sl], bid[sl], shade[sl], hgt[sl], self.cam_tan, cam_h[ia])
            col = self._shade(d, hid, face, kshade, boxes, ground, ax[ia], ay[ia],
                              cos_w[sl], sin_w[sl])
            out["rgb"][ia] = np.clip(col, 0, 255).astype(np.uint8).transpose(0, 3, 2, 1)
            out["cam_id"][ia] = hid.transpose(0, 2, 1)
        il = np.flatnonzero(has_lidar)
        if len(il):
            sl = (il, slice(nc, None))
            T = np.broadcast_to(self.lidar_tan, (lid.azimuth_steps, lid.channels))
            d, hid, _, _ = self._vertical(tin[sl], tout[sl], bid[sl], shade[sl], hgt[sl], T, lidar_h[il])
            rng3 = d * self.lidar_sec[None, None, :]
            ok = np.isfinite(d) & (rng3 <= lid.max_range)
            d = np.where(ok, d, 0).astype(np.float32)
            pts = np.stack([d * np.cos(self.lidar_az)[None, :, None],
                            d * np.sin(self.lidar_az)[None, :, None],
                            d * self.lidar_tan[None, None, :]], -1)  # [Al, Naz, C, 3]
            out["points"][il] = pts.transpose(0, 2, 1, 3).reshape(len(il), P, 3)
            out["mask"][il] = ok.transpose(0, 2, 1).reshape(len(il), P)
            out["lidar_id"][il] = np.where(ok, hid, SKY_ID).transpose(0, 2, 1).reshape(len(il), P)
        return out

    def _cast_compiled(self, out, b: Boxes, ax, ay, az_w, cam_h, lidar_h, own, has_rgb, has_lidar, ground):
        """The compiled caster: numpy evaluates every cos/sin on the same arrays as the
        reference (so both see the same values), the kernel does the rest in place."""
        A, D = az_w.shape
        f32 = np.float32
        if len(b.x):
            cb, sb = np.cos(b.yaw), np.sin(b.yaw)
            ang = az_w[:, :, None] - b.yaw[None, None, :]
            dx, dy = np.cos(ang), np.sin(ang)
        else:
            cb = sb = np.zeros(0, f32)
            dx = dy = np.zeros((A, D, 0), f32)
        cos_w, sin_w = np.cos(az_w), np.sin(az_w)
        g = ground
        c = np.ascontiguousarray
        cast_kernel(c(ax), c(ay), c(b.x), c(b.y), cb, sb, dx, dy, cos_w, sin_w, c(own, np.int64), c(has_rgb, bool),
                    c(has_lidar, bool), c(cam_h, f32), c(lidar_h, f32), c(b.length), c(b.width), c(b.height),
                    c(b.colour), self.cam_tan, self.cam_sec, self.sky, self.sky_u8, FOG, f32(CAMERA_FAR),
                    self.lidar_tan, self.lidar_sec, self.lidar_cos, self.lidar_sin, f32(self.lidar.max_range),
                    self.far, c(g.image), f32(g.x0), f32(g.y0), f32(g.res), c(g.offroad, f32),
                    out["rgb"], out["cam_id"], out["points"], out["mask"], out["lidar_id"])

    # ------------------------------------------------------------------------------
    def _slab(self, b: Boxes, ax, ay, az_w, own):
        """2-D slab test of every (agent, direction) against every box.

        Returns entry/exit horizontal distances of the K nearest crossed boxes
        [A, D, K] (inf where fewer), their ids, side-face shading and heights.
        """
        A, D = az_w.shape
        B = len(b.x)
        if B == 0:
            inf = np.full((A, D, 1), np.inf, np.float32)
            z = np.zeros((A, D, 1), np.float32)
            return inf, inf, np.zeros((A, D, 1), np.int64), z, z
        cb, sb = np.cos(b.yaw), np.sin(b.yaw)
        rx = ax[:, None] - b.x[None, :]
        ry = ay[:, None] - b.y[None, :]
        ox = (rx * cb + ry * sb)[:, None, :]  # ray origin in the box frame [A,1,B]
        oy = (-rx * sb + ry * cb)[:, None, :]
        ang = az_w[:, :, None] - b.yaw[None, None, :]
        dx, dy = np.cos(ang), np.sin(ang)  # ray direction in the box frame [A,D,B]
        eps = np.float32(1e-7)
        ix = 1.0 / np.where(np.abs(dx) < eps, eps, dx)
        iy = 1.0 / np.where(np.abs(dy) < eps, eps, dy)
        cx_, hx = -ox * ix, (b.length / 2)[None, None, :] * np.abs(ix)
        cy_, hy = -oy * iy, (b.width / 2)[None, None, :] * np.abs(iy)
        txmin, tymin = cx_ - hx, cy_ - hy
        tin = np.maximum(txmin, tymin)
        tout = np.minimum(cx_ + hx, cy_ + hy)
        hit = (tin <= tout) & (tout > 0) & (tin < self.far)
        own = np.asarray(own)
        mine = own >= 0
        hit[np.flatnonzero(mine), :, own[mine]] = False  # a sensor never sees its own body
        tin = np.where(hit, np.maximum(tin, 0), np.inf).astype(np.float32)
        # incidence cosine of the face the ray enters through, for shading
        xface = txmin > tymin
        shade = (0.3 + 0.6 * np.where(xface, np.abs(dx), np.abs(dy)) + 0.1 * xface).astype(np.float32)
        K = int(hit.sum(-1).max())
        if K == 0:
            K = 1
        if K < B:  # keep only the K nearest crossed boxes per direction, in index order: of two boxes
            # at exactly the same distance the lower index wins, as when every box is kept (and as
            # in the compiled caster), whatever order numpy's selection leaves them in
            idx = np.sort(np.argpartition(tin, K - 1, axis=-1)[..., :K], axis=-1)
        else:
            idx = np.broadcast_to(np.arange(B), (A, D, B))
        take = lambda a: np.take_along_axis(a, idx, -1)  # noqa: E731
        hgt = b.height[idx].astype(np.float32)
        return take(tin), take(tout).astype(np.float32), idx, take(shade), hgt

    @staticmethod
    def _vertical(tin, tout, bid, shade, hgt, T, h0):
        """Nearest hit per (agent, direction, elevation).

        tin/tout/bid/shade/hgt: [A, D, K]; T: elevation tangents [D, R];
        h0: sensor heights [A]. Returns horizontal hit distance [A, D, R]
        (inf = sky), hit id (box index, GROUND_ID or SKY_ID), face (0 side,
        1 top) and the side shading of the hit box.
        """
        h0 = np.asarray(h0, np.float32)[:, None, None, None]
        Tq = T[None, :, None, :]  # [1, D, 1, R]
        with np.errstate(divide="ignore", invalid="ignore"):  # inf * 0 where no box: nan, never a hit
            z_in = h0 + tin[..., None] * Tq  # ray height where it enters the footprint
            d_top = (hgt[..., None] - h0) / Tq
        hb = hgt[..., None]
        side = (z_in >= 0) & (z_in <= hb)
        top = (z_in > hb) & (Tq < 0) & (d_top <= tout[..., None])
        d = np.where(side, tin[..., None], np.where(top, d_top, np.inf))  # [A, D, K, R]
        k = np.argmin(d, axis=2)[:, :, None, :]
        dbox = np.take_along_axis(d, k, 2)[:, :, 0, :]
        k = k[:, :, 0, :]
        with np.errstate(divide="ignore"):
            dg = np.where(T[None] < 0, -h0[..., 0] / T[None], np.inf)  # ground hit [A, D, R]
        box_first = dbox < dg
        dist = np.where(box_first, dbox, dg)
        hid_box = np.take_along_axis(bid, k, 2)
        hid = np.where(box_first, hid_box, np.where(np.isfinite(dg), GROUND_ID, SKY_ID))
        face = np.take_along_axis(side, k[:, :, None, :], 2)[:, :, 0, :] == 0
        kshade = np.take_along_axis(shade, k, 2)
        return dist, hid, face, kshade

    def _shade(self, d, hid, top, kshade, b: Boxes, ground: GroundMap, ax, ay, cw, sw):
        """Colour [A, W, H, 3] float of camera rays."""
        A, W, H = d.shape
        far = np.float32(CAMERA_FAR)
        dist3 = d * self.cam_sec[None]
        col = np.broadcast_to(self.sky, (A, W, H, 3)).copy()
        is_box = hid >= 0
        if is_box.any():
            f = np.where(top[is_box], 1.0, kshade[is_box]).astype(np.float32)
            col[is_box] = b.colour[hid[is_box]] * f[:, None]
        is_g = (hid == GROUND_ID) & (dist3 < far)
        if is_g.any():
            a_idx = np.nonzero(is_g)
            dd = d[is_g]
            gx = ax[a_idx[0]] + dd * cw[a_idx[0], a_idx[1]]
            gy = ay[a_idx[0]] + dd * sw[a_idx[0], a_idx[1]]
            col[is_g] = ground.lookup(gx, gy)
        hit = (hid != SKY_ID) & np.isfinite(dist3)
        fog = np.where(hit, np.clip(dist3 / far, 0, 1) ** 2, 0)[..., None]
        return col * (1 - fog) + FOG * fog


def _compilable(b: Boxes, ground, max_range) -> bool:
    """The compiled caster repeats the reference's arithmetic for the documented types: float32
    boxes and colours, a ``GroundMap`` whose origin and resolution, like the LiDAR range, are
    Python numbers (numpy then computes in float32). Anything else takes the numpy reference."""
    f32 = np.dtype(np.float32)
    return (type(ground) is GroundMap and np.result_type(f32, ground.x0, ground.y0, ground.res, max_range) == f32
            and all(getattr(b, k).dtype == f32 and getattr(b, k).ndim == 1
                for k in ("x", "y", "yaw", "length", "width", "height"))
            and b.colour.dtype == f32 and b.colour.ndim == 2)
