"""Backbones of the stochastic local encoders (paper Sec. 3.2, "Stochastic Local Encoding").

Each backbone maps a batch of single-agent observations to a hidden vector;
``GaussianHead`` turns it into the feature f and the log-variance u of Eq. 2.
Two sizes per modality:

* CPU default (``encoder=small``): a small strided CNN for RGB, a PointNet
  (shared MLP + masked max-pool) for LiDAR.
* Paper preset (``encoder=paper``): torchvision's ResNet-18 for RGB (512-d),
  and a point-transformer point encoder after Coopernaut for LiDAR (farthest
  point sampling, kNN grouping, vector attention; 2048 -> 512 -> 128 points,
  widths 32, 64, 128).

* Spatial LiDAR (``encoder/lidar=bev``): returns rasterised on one
  ego-centred bird's-eye-view grid and a small CNN; f and u are then maps on that grid
  (``GaussianMapHead``), flattened to [N, C*h*w] in the batch (``map_shape`` says how).

Backbones register themselves in ``RGB_BACKBONES`` / ``LIDAR_BACKBONES``, the registries of the
camera and LiDAR units (a2maml/modalities); each has a yaml in conf/encoder/<modality>/.
"""
from __future__ import annotations

from typing import Callable, Sequence

import torch
from torch import nn
import torch.nn.functional as F

RGB_BACKBONES: dict[str, Callable[..., nn.Module]] = {}
NORMS = ("batch", "group")


def conv_norm(channels: int, norm: str) -> nn.Module:
    """``batch``: BatchNorm (statistics of the batch while training); ``group``: GroupNorm, which
    normalises each instance on its own, so a sensor's feature does not depend on what else is
    in the batch (the feature_nll objective compares a clean and a corrupted pass)."""
    if norm == "batch":
        return nn.BatchNorm2d(channels)
    if norm == "group":
        return nn.GroupNorm(min(4, channels), channels)
    raise ValueError(f"encoder.norm={norm!r}; choose from {NORMS}")
LIDAR_BACKBONES: dict[str, Callable[..., nn.Module]] = {}


def _register(table):
    def deco(cls):
        table[cls.name] = cls
        return cls

    return deco


# ----------------------------------------------------------------------------- RGB
@_register(RGB_BACKBONES)
class SmallCNN(nn.Module):
    """Strided 3x3 conv blocks then global average pooling; input uint8 or float [N, 3, H, W].

    ``u_stats=True`` appends, after the ``out_dim`` pooled feature, the spatial mean and standard
    deviation of every block's output channels (``stats_dim`` values): what the image's texture is
    at each scale, so the uncertainty head can see a degraded image (blur removes the fine scales'
    energy) that the pooled feature alone does not show. ``GaussianHead`` gives them to u only.
    """

    name = "small_cnn"

    def __init__(self, widths: Sequence[int] = (16, 32, 64), norm: str = "batch", u_stats: bool = False,
                 u_hidden: int = 0, **_):
        super().__init__()
        layers, c_in = [], 3
        for c_out in widths:
            layers += [nn.Conv2d(c_in, c_out, 3, stride=2, padding=1), conv_norm(c_out, norm), nn.ReLU(inplace=True)]
            c_in = c_out
        self.net = nn.Sequential(*layers, nn.AdaptiveAvgPool2d(1), nn.Flatten()).to(memory_format=torch.channels_last)
        self.out_dim = c_in
        self.u_stats = u_stats
        self.stats_dim = 2 * sum(widths) if u_stats else 0
        self.u_hidden = u_hidden  # read by GaussianHead

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        x = pixels.contiguous(memory_format=torch.channels_last)
        if not self.u_stats:
            return self.net(x)
        stats = []
        for layer in self.net:
            x = layer(x)
            if isinstance(layer, nn.ReLU):  # the end of a block
                # std as sqrt(E[x^2] - E[x]^2): two reductions over the channels-last map, about
                # 10x cheaper than Tensor.std's copy; the clamp keeps a dead (constant) channel's
                # gradient finite, where sqrt'(0) would be infinite
                mean = x.mean((-1, -2))
                std = ((x * x).mean((-1, -2)) - mean * mean).clamp_min(1e-12).sqrt()
                stats += [mean, std]
        return torch.cat([x, *stats], dim=1)


@_register(RGB_BACKBONES)
class ResNet18(nn.Module):
    """torchvision ResNet-18 without its classifier (512-d). Weights: random, or a local file."""

    name = "resnet18"

    def __init__(self, weights_path: str | None = None, u_stats: bool = False, u_hidden: int = 0, **_):
        super().__init__()
        from torchvision.models import resnet18

        if u_stats:
            raise ValueError("encoder.rgb.u_stats=true is built for encoder/rgb=small_cnn only, not resnet18")

        net = resnet18(weights=None)  # never download at run time
        if weights_path:
            state = torch.load(weights_path, map_location="cpu", weights_only=True)
            net.load_state_dict(state)
        net.fc = nn.Identity()
        self.net = net
        self.out_dim = 512
        self.stats_dim = 0
        self.u_hidden = u_hidden  # read by GaussianHead

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        return self.net(pixels)


# --------------------------------------------------------------------------- LiDAR
def prioritised_subsample(points: torch.Tensor, mask: torch.Tensor, max_points: int, ground_z: float | None):
    """Keep at most ``max_points`` returns per cloud, deterministically.

    Valid returns above ``ground_z`` (obstacles) come first, then other valid
    returns, then padding; ties are broken by a fixed pseudo-random order so the
    kept ground returns spread over the scan. Most LiDAR returns are ground, so a
    plain subsample would drop the few points on vehicles.
    """
    if points.shape[1] <= max_points:
        return points, mask
    g = torch.Generator().manual_seed(1234)
    jitter = torch.rand(points.shape[1], generator=g).to(points.device)
    priority = mask.float() + jitter * 0.5
    if ground_z is not None:
        priority = priority + (mask & (points[..., 2] > ground_z)).float()
    keep = priority.topk(max_points, dim=1).indices
    return points.gather(1, keep[..., None].expand(-1, -1, 3)), mask.gather(1, keep)


@_register(LIDAR_BACKBONES)
class PointNet(nn.Module):
    """Shared per-point MLP and a masked max-pool; points [N, P, 3], mask [N, P].

    ``max_points`` bounds the cost on CPU (see ``prioritised_subsample``);
    ``ground_z`` is in the network's units (metres / encoder.lidar.point_scale).
    """

    name = "pointnet"

    def __init__(self, widths: Sequence[int] = (32, 64, 128), max_points: int = 256,
                 ground_z: float | None = -0.028, **_):
        super().__init__()
        layers, c_in = [], 3
        for c_out in widths:
            layers += [nn.Linear(c_in, c_out), nn.LayerNorm(c_out), nn.ReLU(inplace=True)]
            c_in = c_out
        self.mlp = nn.Sequential(*layers)
        self.out_dim = c_in
        self.max_points = max_points
        self.ground_z = ground_z

    def forward(self, points: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        points, mask = prioritised_subsample(points, mask, self.max_points, self.ground_z)
        h = self.mlp(points)
        h = h.masked_fill(~mask[..., None], float("-inf")).amax(dim=-2)
        return torch.where(torch.isfinite(h), h, torch.zeros_like(h))  # no returns -> zeros


def farthest_point_sample(xyz: torch.Tensor, valid: torch.Tensor, m: int) -> torch.Tensor:
    """Indices [N, m] of m farthest points; invalid points are picked only when nothing else is left.

    Loops over the m samples (inherent to FPS), batched over the N clouds.
    """
    n, p, _ = xyz.shape
    dist = torch.where(valid, torch.full((n, p), 1e10, device=xyz.device), torch.zeros(n, p, device=xyz.device))
    idx = torch.zeros(n, m, dtype=torch.long, device=xyz.device)
    farthest = valid.float().argmax(dim=1)  # first valid point
    rows = torch.arange(n, device=xyz.device)
    for k in range(m):
        idx[:, k] = farthest
        d = ((xyz - xyz[rows, farthest][:, None]) ** 2).sum(-1)
        dist = torch.minimum(dist, d)
        farthest = dist.argmax(dim=1)
    return idx


def knn(query: torch.Tensor, ref: torch.Tensor, ref_valid: torch.Tensor, k: int) -> torch.Tensor:
    d = torch.cdist(query, ref).masked_fill(~ref_valid[:, None, :], float("inf"))
    return d.topk(k, dim=-1, largest=False).indices  # [N, Q, k]


def _gather(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """x [N, P, C], idx [N, ...] -> [N, ..., C]."""
    n = x.shape[0]
    flat = idx.reshape(n, -1)
    out = x.gather(1, flat[..., None].expand(-1, -1, x.shape[-1]))
    return out.view(*idx.shape, x.shape[-1])


class VectorAttention(nn.Module):
    """Point-transformer layer: y_i = sum_j softmax(gamma(q_i - k_j + d_ij)) * (v_j + d_ij)."""

    def __init__(self, dim: int, k: int):
        super().__init__()
        self.k = k
        self.qkv = nn.Linear(dim, 3 * dim)
        self.pos = nn.Sequential(nn.Linear(3, dim), nn.ReLU(inplace=True), nn.Linear(dim, dim))
        self.gamma = nn.Sequential(nn.Linear(dim, dim), nn.ReLU(inplace=True), nn.Linear(dim, dim))
        self.norm = nn.LayerNorm(dim)

    def forward(self, xyz, feat, valid):
        nbr = knn(xyz, xyz, valid, min(self.k, xyz.shape[1]))
        q, k, v = self.qkv(feat).chunk(3, dim=-1)
        delta = self.pos(xyz[:, :, None] - _gather(xyz, nbr))
        attn = self.gamma(q[:, :, None] - _gather(k, nbr) + delta).softmax(dim=2)
        out = (attn * (_gather(v, nbr) + delta)).sum(dim=2)
        return self.norm(feat + out)


class TransitionDown(nn.Module):
    """FPS to m points, kNN grouping, shared MLP and max-pool over each group."""

    def __init__(self, c_in: int, c_out: int, m: int, k: int):
        super().__init__()
        self.m, self.k = m, k
        self.mlp = nn.Sequential(nn.Linear(c_in + 3, c_out), nn.LayerNorm(c_out), nn.ReLU(inplace=True))

    def forward(self, xyz, feat, valid):
        m = min(self.m, xyz.shape[1])
        centre_idx = farthest_point_sample(xyz, valid, m)
        centres = _gather(xyz, centre_idx)
        centre_valid = valid.gather(1, centre_idx)
        nbr = knn(centres, xyz, valid, min(self.k, xyz.shape[1]))
        grouped = torch.cat([_gather(xyz, nbr) - centres[:, :, None], _gather(feat, nbr)], dim=-1)
        return centres, self.mlp(grouped).amax(dim=2), centre_valid


@_register(LIDAR_BACKBONES)
class PointTransformer(nn.Module):
    """Coopernaut-style point encoder: 2048 -> 512 -> 128 points, widths 32, 64, 128."""

    name = "point_transformer"

    def __init__(self, widths: Sequence[int] = (32, 64, 128), points: Sequence[int] = (512, 128), k: int = 16,
                 max_points: int = 2048, ground_z: float | None = None, **_):
        super().__init__()
        self.max_points, self.ground_z = max_points, ground_z
        self.embed = nn.Sequential(nn.Linear(3, widths[0]), nn.ReLU(inplace=True))
        self.attn0 = VectorAttention(widths[0], k)
        self.downs = nn.ModuleList()
        self.attns = nn.ModuleList()
        for c_in, c_out, m in zip(widths[:-1], widths[1:], points):
            self.downs.append(TransitionDown(c_in, c_out, m, k))
            self.attns.append(VectorAttention(c_out, k))
        self.out_dim = widths[-1]

    def forward(self, points: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        xyz, valid = prioritised_subsample(points, mask, self.max_points, self.ground_z)
        feat = self.attn0(xyz, self.embed(xyz), valid)
        for down, attn in zip(self.downs, self.attns):
            xyz, feat, valid = down(xyz, feat, valid)
            feat = attn(xyz, feat, valid)
        pooled = feat.masked_fill(~valid[..., None], float("-inf")).amax(dim=1)
        return torch.where(torch.isfinite(pooled), pooled, torch.zeros_like(pooled))


def grid_cell_index(points: torch.Tensor, mask: torch.Tensor, origin: Sequence[float], cell: Sequence[float],
                    shape: Sequence[int]) -> tuple[torch.Tensor, torch.Tensor]:
    """The cell of each return on a grid of ``shape`` (h, w) cells of ``cell`` (x, y) metres from
    ``origin`` (x_min, y_min): (flat index into the N grids, [N, P] long, n * h * w + row * w + column;
    rows along x, columns along y), and whether the return counts ([N, P] bool: in ``mask`` and on the
    grid; the index of one that does not is clamped onto the grid, to be masked by the caller). The one
    definition of "which cell" for ``rasterise_bev`` and the map losses that supervise its cells."""
    h, w = int(shape[0]), int(shape[1])
    ix = torch.floor((points[..., 0] - origin[0]) / cell[0]).long()
    iy = torch.floor((points[..., 1] - origin[1]) / cell[1]).long()
    inside = mask & (ix >= 0) & (ix < h) & (iy >= 0) & (iy < w)
    flat = torch.arange(points.shape[0], device=points.device)[:, None] * (h * w) + ix.clamp(0, h - 1) * w + iy.clamp(0, w - 1)
    return flat, inside


def rasterise_bev(points: torch.Tensor, mask: torch.Tensor, extent: Sequence[float], cell: float,
                  ground_z: float) -> torch.Tensor:
    """LiDAR returns in the ego frame (metres) -> a bird's-eye-view raster [N, 3, H, W].

    Rows run along the ego's x (forward) from ``extent[0]`` to ``extent[1]``, columns along
    y from ``extent[2]`` to ``extent[3]``, ``cell`` metres each. Channels: log(1 + ground
    returns) (what the sensor observed as free road), log(1 + obstacle returns) (z above
    ``ground_z``), and the highest obstacle return above the ground (metres / 2). Returns
    outside the grid are dropped. One scatter over all clouds at once, no loop. The result is
    channels-last in memory (``BEVNet`` convolves it in that layout without a copy).
    """
    x0, x1, y0, y1 = extent
    h, w = int(round((x1 - x0) / cell)), int(round((y1 - y0) / cell))
    n, p = points.shape[:2]
    flat, inside = grid_cell_index(points, mask, (x0, y0), (cell, cell), (h, w))
    height = points[..., 2] - ground_z
    obstacle = inside & (height > 0)
    # one slot per cell and channel, channels last (cell * 3 + channel): a return counts in its
    # cell's ground (0) or obstacle (1) slot, one outside the grid or masked in an extra last bin
    # that is dropped (cheaper than selecting the inside returns first); a count is an integer in
    # [0, p], so log(1 + count) is a lookup in a table of p + 1 values (torch.log1p over the whole
    # raster costs more than the rest of this function on CPU, and the table gives the same bits;
    # index_select, not advanced indexing, which is about 6x slower here)
    cells = n * h * w
    slot = torch.where(inside, flat * 3 + obstacle.long(), cells * 3)
    counts = torch.bincount(slot.flatten(), minlength=cells * 3 + 1)[:-1]
    log_count = torch.log1p(torch.arange(p + 1, dtype=points.dtype, device=points.device))
    raster = log_count.index_select(0, counts)  # slot 2 of every cell: count 0, log(1) = 0
    # the highest obstacle return into slot 2, in place: max(0, h_i / 2) = max(0, h_i) / 2 exactly
    raster.scatter_reduce_(0, (flat * 3 + 2).flatten(),
                           torch.where(obstacle, height / 2.0, torch.zeros_like(height)).flatten(), reduce="amax")
    raster = raster.view(n, h, w, 3)
    return raster.permute(0, 3, 1, 2)  # [N, 3, H, W], stored channels last as the CNN reads it


@_register(LIDAR_BACKBONES)
class BEVNet(nn.Module):
    """Spatial LiDAR encoder on one ego-centred bird's-eye-view grid.

    Every agent's returns, already in the ego frame, are rasterised on the same grid
    (``rasterise_bev``), and a small strided CNN turns the raster into a map of
    ``out_channels`` x ``map_shape``. ``GaussianEncoder`` then gives f and u *maps* on that
    grid, so Eq. 6-7 fuse the same place of the world from every agent, cell by cell.
    Inputs: points [N, P, 3] in network units (metres / ``scale``), mask [N, P].
    ``bev_strides``: the stride of each CNN layer; their product sets how many raster cells one
    map cell covers (default 1, 2, 2: 4 x 4 cells of 2 m, a 16 x 12 map).
    """

    name = "bev"
    is_map = True

    def __init__(self, bev_extent: Sequence[float] = (-16.0, 112.0, -48.0, 48.0), bev_cell: float = 2.0,
                 bev_widths: Sequence[int] = (16, 32, 32), bev_strides: Sequence[int] = (1, 2, 2),
                 ground_z: float | None = -0.026, scale: float = 50.0, norm: str = "batch", **_):
        super().__init__()
        x0, x1, y0, y1 = (float(v) for v in bev_extent)
        if not (x1 > x0 and y1 > y0 and bev_cell > 0):
            raise ValueError(f"encoder.lidar.extent={list(bev_extent)} with encoder.lidar.cell={bev_cell}: "
                             "need x_min < x_max, y_min < y_max and a positive cell size")
        if not (x0 <= 0.0 < x1 and y0 <= 0.0 < y1):
            raise ValueError(f"encoder.lidar.extent={list(bev_extent)} does not cover the ego at (0, 0): the "
                             "grid is ego-centred and must hold the ego's own position")
        if (x1 - x0) / bev_cell < 4 or (y1 - y0) / bev_cell < 4:
            raise ValueError("encoder.lidar.extent / encoder.lidar.cell give fewer than 4 cells a side")
        self.extent, self.cell, self.scale = (x0, x1, y0, y1), float(bev_cell), float(scale)
        self.ground_z = -1.3 if ground_z is None else float(ground_z) * self.scale  # metres, sensor height 0
        if len(bev_strides) != len(bev_widths) or any(int(s) not in (1, 2) for s in bev_strides):
            raise ValueError(f"encoder.lidar.strides={list(bev_strides)}: need one stride, 1 or 2, per layer of "
                             f"encoder.lidar.widths={list(bev_widths)}")
        layers, c_in = [], 3
        for c_out, stride in zip(bev_widths, bev_strides):
            layers += [nn.Conv2d(c_in, c_out, 3, stride=int(stride), padding=1), conv_norm(c_out, norm),
                       nn.ReLU(inplace=True)]
            c_in = c_out
        # channels-last: oneDNN's convolutions and BatchNorm run about 1.5x faster on CPU in this
        # layout (docs/benchmarks.md); values equal the default layout's up to float rounding
        self.net = nn.Sequential(*layers).to(memory_format=torch.channels_last)
        self.out_channels = c_in
        h, w = int(round((x1 - x0) / bev_cell)), int(round((y1 - y0) / bev_cell))
        with torch.no_grad():
            self.map_shape = tuple(self.net.eval()(torch.zeros(1, 3, h, w)).shape[-2:])
        self.net.train()
        self.grid_shape = (h, w)

    def forward(self, points: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        raster = rasterise_bev(points.float() * self.scale, mask, self.extent, self.cell, self.ground_z)
        return self.net(raster.contiguous(memory_format=torch.channels_last))


class GaussianHead(nn.Module):
    """Hidden vector -> (f, u): feature and bounded log-variance (Eq. 2).

    u is kept in [-bound, bound] by ``bound * tanh(raw / bound)`` (identity near 0),
    so exp(-u) never overflows; see docs/method.md for why u needs a bound.
    A backbone with ``stats_dim`` > 0 appends image statistics after its ``in_dim`` feature:
    f reads the feature only, u the feature and the statistics. ``hidden`` > 0 puts one ReLU layer
    of that width in u's head: a linear u must rank every corruption along one direction of the
    statistics, while noise raises the fine scales' energy, blackout removes it and blur lowers it
    a little, so "far from a clean image" need not be linear in them. Measured for motion blur at p = 0.7,
    it does not help: the linear head is not the limit, the data term's weight is (docs/method.md);
    an option, off by default.
    """

    def __init__(self, in_dim: int, feature_dim: int, bound: float, stats_dim: int = 0, hidden: int = 0):
        super().__init__()
        if not isinstance(hidden, int) or isinstance(hidden, bool) or hidden < 0:
            raise ValueError(f"encoder.rgb.u_hidden must be an integer >= 0 (0 = a linear u head), got {hidden!r}")
        self.mean = nn.Linear(in_dim, feature_dim)
        self.log_var = nn.Linear(in_dim + stats_dim, feature_dim) if hidden == 0 else nn.Sequential(
            nn.Linear(in_dim + stats_dim, hidden), nn.ReLU(), nn.Linear(hidden, feature_dim))
        self.in_dim = in_dim
        self.bound = bound

    def forward(self, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.mean(h[:, :self.in_dim]), self.bound * torch.tanh(self.log_var(h) / self.bound)


class GaussianMapHead(nn.Module):
    """Hidden map [N, K, h, w] -> (f, u) maps [N, C, h, w], flattened to [N, C*h*w]: Eq. 2 per
    cell (1x1 convolutions), u bounded as in ``GaussianHead``. The paper's "predicted variance
    map" u, whose global average pooling is the token rho."""

    def __init__(self, in_channels: int, channels: int, map_shape: Sequence[int], bound: float):
        super().__init__()
        self.mean = nn.Conv2d(in_channels, channels, 1)
        self.log_var = nn.Conv2d(in_channels, channels, 1)
        # u also reads the whole map (mean and max over cells): a cell with no returns looks the
        # same in a clean scan (nothing there) and a blacked-out one, so only the scan as a whole
        # can tell that the sensor, not the world, is empty
        self.log_var_global = nn.Linear(2 * in_channels, channels)
        self.bound = bound
        self.shape = (channels, *map_shape)
        self.out_features = channels * map_shape[0] * map_shape[1]

    def forward(self, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        pooled = torch.cat([h.mean((-1, -2)), h.amax((-1, -2))], dim=1)
        # f's and u's 1x1 convolutions as one over both weights (about half the time of two calls,
        # forward and backward); the two modules keep their own parameters
        both = F.conv2d(h, torch.cat([self.mean.weight, self.log_var.weight]),
                        torch.cat([self.mean.bias, self.log_var.bias]))
        mean, raw = both.split(self.shape[0], dim=1)
        raw = raw + self.log_var_global(pooled)[..., None, None]
        u = self.bound * torch.tanh(raw / self.bound)
        return mean.flatten(1), u.flatten(1)
