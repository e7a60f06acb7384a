"""A scenario's ground: a top-down texture (road, markings, off-road) painted once per
scenario by ``Painter`` and sampled by the ray caster's ground hits (``GroundMap``)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

GRASS = np.array([85, 115, 65], np.uint8)
ROAD = np.array([62, 62, 68], np.uint8)
WHITE = np.array([235, 235, 235], np.uint8)
YELLOW = np.array([230, 190, 50], np.uint8)
SIDEWALK = np.array([150, 148, 142], np.uint8)
GRAVEL = np.array([118, 108, 92], np.uint8)


@dataclass
class GroundMap:
    """Top-down ground texture (road, off-road, markings) sampled by hit points."""

    image: np.ndarray  # uint8 [Ny, Nx, 3]; row 0 is y = y0
    x0: float
    y0: float
    res: float  # metres per texel
    offroad: np.ndarray  # colour outside the map

    def lookup(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        ny, nx = self.image.shape[:2]
        ix = np.floor((x - self.x0) / self.res).astype(np.int64)
        iy = np.floor((y - self.y0) / self.res).astype(np.int64)
        inside = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
        out = self.image[np.clip(iy, 0, ny - 1), np.clip(ix, 0, nx - 1)].astype(np.float32)
        out[~inside] = self.offroad
        return out


class Painter:
    """Paints axis-aligned road features into a ground texture in world metres."""

    def __init__(self, bounds, res, base):
        self.x0, self.x1, self.y0, self.y1 = bounds
        self.res = res
        nx = int(round((self.x1 - self.x0) / res))
        ny = int(round((self.y1 - self.y0) / res))
        self.img = np.empty((ny, nx, 3), np.uint8)
        self.img[:] = base
        self.base = base

    def rect(self, x0, x1, y0, y1, colour):
        i0 = int(np.clip(np.floor((x0 - self.x0) / self.res), 0, self.img.shape[1]))
        i1 = int(np.clip(np.ceil((x1 - self.x0) / self.res), 0, self.img.shape[1]))
        j0 = int(np.clip(np.floor((y0 - self.y0) / self.res), 0, self.img.shape[0]))
        j1 = int(np.clip(np.ceil((y1 - self.y0) / self.res), 0, self.img.shape[0]))
        self.img[j0:j1, i0:i1] = colour

    def hline(self, y, x0, x1, colour, w=0.2, dash=None):
        self._line(x0, x1, lambda a, b: self.rect(a, b, y - w / 2, y + w / 2, colour), dash)

    def vline(self, x, y0, y1, colour, w=0.2, dash=None):
        self._line(y0, y1, lambda a, b: self.rect(x - w / 2, x + w / 2, a, b, colour), dash)

    @staticmethod
    def _line(a0, a1, draw, dash):
        if dash is None:
            draw(a0, a1)
            return
        on, off = dash
        a = a0
        while a < a1:
            draw(a, min(a + on, a1))
            a += on + off

    def ground(self) -> GroundMap:
        return GroundMap(self.img, self.x0, self.y0, self.res, self.base.astype(np.float32))

