"""The LiDAR: returns [B, A, P, 3] in the sensor's frame with a mask [B, A, P]; corrupted by ray
drop or blackout (the paper's types), or by a family of the fault library
(a2maml/modalities/lidar_faults.py). Its returns can be moved into the ego frame with the pose
before encoding."""
from __future__ import annotations

from dataclasses import dataclass, field

import torch

from .. import contract as C
from ..models import encoders as E
from . import lidar_faults  # noqa: F401  (registers the LiDAR's fault families)
from .base import Modality, Raw, register_modality
from .faults import apply_families, families, library_draws

POINTS, MASK = C.LIDAR_POINTS[1:], C.LIDAR_MASK[1:]  # the keys inside the agents group


def to_ego_frame(points: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
    """points [N, P, 3] in each agent's frame, pose [N, 3] (x, y, yaw in the ego frame) -> ego frame.

    A planar rigid transform: z (height above the sensor) is kept.
    """
    c, s = torch.cos(pose[:, 2])[:, None], torch.sin(pose[:, 2])[:, None]
    x, y = points[..., 0], points[..., 1]
    return torch.stack([c * x - s * y + pose[:, :1], s * x + c * y + pose[:, 1:2], points[..., 2]], dim=-1)


@dataclass
class LidarEncoderConfig:
    """Schema of ``encoder/lidar/*.yaml`` (``encoder.lidar``); each backbone reads its own fields."""

    backbone: str
    widths: list[int] = field(default_factory=lambda: [32, 64, 128])  # point MLP widths; bev: CNN widths
    ego_frame: bool = True  # returns moved into the ego frame with the pose (docs/method.md)
    point_scale: float = 50.0  # metres -> network units
    max_points: int = 256  # returns kept per cloud (obstacles first, encoders.prioritised_subsample)
    ground_z: float | None = -1.3  # metres in the sensor frame: below = ground (null = no priority)
    points: list[int] = field(default_factory=lambda: [512, 128])  # point_transformer's sampling
    k: int = 16  # point_transformer's neighbours
    # bev: grid [x_min, x_max, y_min, y_max] in metres in the ego frame, cell size, strides, C of f and u
    extent: list[float] = field(default_factory=lambda: [-16.0, 112.0, -48.0, 48.0])
    cell: float = 2.0
    strides: list[int] = field(default_factory=lambda: [1, 2, 2])
    channels: int = 8


@register_modality
class Lidar(Modality):
    name = "lidar"
    raw = (Raw(POINTS[-1], None, 4), Raw(MASK[-1], torch.bool, 3))
    paper_types = ("ray_drop", "blackout")
    corruption_types = paper_types + families("lidar")  # the library's ids follow the paper's
    config_cls = LidarEncoderConfig
    backbones = E.LIDAR_BACKBONES
    reprojectable = True

    def check(self, td):
        pts, mask = td.get(C.LIDAR_POINTS), td.get(C.LIDAR_MASK)
        if pts.shape[-1] != 3 or pts.shape[:3] != mask.shape:
            raise ValueError(f"{C.LIDAR_POINTS} {tuple(pts.shape)} and {C.LIDAR_MASK} {tuple(mask.shape)} must be "
                             "[B, A, P, 3] and [B, A, P]")

    def ego_frame(self, cfg) -> bool:
        return bool(cfg.ego_frame)

    def backbone_kwargs(self, cfg, norm):
        if len(cfg.extent) != 4:
            raise ValueError(f"encoder.lidar.extent must be [x_min, x_max, y_min, y_max], got {list(cfg.extent)}")
        return dict(widths=cfg.widths, points=cfg.points, k=cfg.k, max_points=cfg.max_points,
                    ground_z=None if cfg.ground_z is None else cfg.ground_z / cfg.point_scale,
                    bev_extent=cfg.extent, bev_cell=cfg.cell, bev_widths=cfg.widths, bev_strides=cfg.strides,
                    scale=cfg.point_scale, norm=norm)

    def prepare(self, td, cfg, ego_frame, rows=None):
        def flat(key):
            v = td.get(key).flatten(0, 1)
            return v if rows is None else v[rows]

        pts, mask = flat(C.LIDAR_POINTS), flat(C.LIDAR_MASK)
        finite = torch.isfinite(pts).flatten(1).all(1)
        pts = torch.nan_to_num(pts, 0.0, 0.0, 0.0)
        if ego_frame:
            pts = to_ego_frame(pts, flat(C.POSE))
        return pts / cfg.point_scale, mask, finite

    def blackout(self, agents, which):
        gone = which[..., None]
        agents[MASK] = agents[MASK] & ~gone
        agents[POINTS] = agents[POINTS].masked_fill(gone[..., None], 0.0)
        return agents

    def corrupt(self, corruption, agents, kind, u_strength, u_aux, index, stream):
        if not (kind >= 0).any():
            return
        library = kind >= len(self.paper_types)
        if bool(library.any()):  # the library's families first, on their own instances (none by default)
            self.corrupt_families(corruption, agents, torch.where(library, kind, -1), u_strength, index, stream)
        mask = agents[MASK]
        points = agents[POINTS]
        cfg = corruption.config
        drop_sel = kind == self.corruption_types.index("ray_drop")
        lo, hi = cfg.drop_fraction
        frac = lo + (hi - lo) * u_strength  # [B, A]
        n_agents, n_points = mask.shape[-2], mask.shape[-1]
        u_point = corruption.element_draws(index, stream, C.MODALITIES.index(self.name), n_agents,
                                           n_points).to(mask.device)
        dropped = drop_sel[..., None] & (u_point < frac[..., None])
        agents[MASK] = mask & ~dropped
        agents[POINTS] = points.masked_fill(dropped[..., None], 0.0)
        self.blackout(agents, kind == self.corruption_types.index("blackout"))

    def corrupt_families(self, corruption, agents, kind, u_strength, index, stream):
        """The fault library's families (``kind`` >= len(paper_types)) at each instance's severity.

        A family may move or add returns (scatter, noise, crosstalk): ``hazard_hit`` then stays
        True only for returns still within 0.5 m of where they were."""
        shape = agents[MASK].shape
        points, mask = agents[POINTS].flatten(0, 1).clone(), agents[MASK].flatten(0, 1).clone()
        before_points, before_mask = points.clone(), mask.clone()
        kinds, severity, draws = library_draws(corruption, self.name, C.MODALITIES.index(self.name), kind,
                                               u_strength, index, stream)

        def scatter(rows, scan):
            points[rows], mask[rows] = torch.nan_to_num(scan[0], 0.0, 0.0, 0.0).to(points), scan[1]

        apply_families(kinds, severity, draws, self.corruption_types, len(self.paper_types),
                       lambda rows: (points[rows], mask[rows]), scatter)
        agents[POINTS], agents[MASK] = points.view(*shape, 3), mask.view(shape)
        hit_key = C.LIDAR_HAZARD_HIT[1:]
        if hit_key in agents.keys(include_nested=True):
            kept = before_mask & mask & ((points - before_points).norm(dim=-1) < 0.5)
            agents[hit_key] = agents[hit_key] & kept.view(shape)

    def random(self, g, avail, height, width, points):
        b, a = avail.shape
        pts = torch.randn(b, a, points, 3, generator=g) * 20
        mask = (torch.rand(b, a, points, generator=g) > 0.3) & avail[..., None]
        # the hazard map loss's diagnostic target: returns within 10 m of the sensor (about 12 %),
        # a function of the points so the generator's stream stays that of the data alone
        hit = mask & (pts[..., :2].norm(dim=-1) < 10.0)
        return {POINTS[-1]: pts * mask[..., None], MASK[-1]: mask, C.available_key(self.name)[-1]: avail,
                C.LIDAR_HAZARD_HIT[-1]: hit}
