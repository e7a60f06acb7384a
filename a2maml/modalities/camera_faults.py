"""The camera's fault families (a2maml/modalities/faults.py): images float [n, 3, H, W] in 0..255.

Most follow ImageNet-C (Hendrycks and Dietterich, "Benchmarking Neural Network Robustness to
Common Corruptions and Perturbations", ICLR 2019; the reference code's severity tables), written
in torch without PIL, OpenCV or downloaded textures: where ImageNet-C blends a photograph (frost)
or draws a plasma fractal (fog) a procedural field from the noise bank stands in. Pixel sizes of
ImageNet-C's 224-pixel tables are given as fractions of the image width, so a severity means the
same at the quick 48-pixel camera and the paper's 224. Occlusion and lens dirt follow the
occlusion corruptions of RCP-Bench (CVPR 2025) and of the camera-fault taxonomy of Robo3D's
camera counterpart (partial blocking of the view; dirt on the lens).
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from .faults import by_severity, register_fault

_NOISE = "ImageNet-C"


def _unit(img: torch.Tensor) -> torch.Tensor:
    return img / 255.0


def _pixels(x: torch.Tensor) -> torch.Tensor:
    return x.clamp(0.0, 1.0) * 255.0


def _depthwise(x: torch.Tensor, kernel: torch.Tensor) -> torch.Tensor:
    """``kernel`` [kh, kw] applied to every channel, edges reflected (replicated where too small)."""
    kh, kw = kernel.shape
    pad = (kw // 2, kw // 2, kh // 2, kh // 2)
    mode = "reflect" if max(pad) < min(x.shape[-2:]) else "replicate"
    c = x.shape[1]
    return F.conv2d(F.pad(x, pad, mode=mode), kernel.to(x)[None, None].expand(c, 1, kh, kw), groups=c)


def gaussian_blur(x: torch.Tensor, sigma: float) -> torch.Tensor:
    """Separable Gaussian blur of std ``sigma`` pixels (radius 3 sigma)."""
    if sigma <= 0:
        return x
    r = max(1, math.ceil(3 * sigma))
    t = torch.arange(-r, r + 1, dtype=x.dtype, device=x.device)
    k = torch.exp(-0.5 * (t / sigma) ** 2)
    k = k / k.sum()
    return _depthwise(_depthwise(x, k[None]), k[:, None])


def fractal(z: torch.Tensor, decay: float) -> torch.Tensor:
    """A low-frequency field in [0, 1] per image from Gaussian fields z [n, c, H, W]: octaves of
    pooled noise, each finer one ``decay`` times weaker (the plasma fractal's wibble decay)."""
    h, w = z.shape[-2:]
    levels = max(1, int(math.log2(max(2, min(h, w)))))
    out = torch.zeros_like(z)
    for level in range(levels):  # coarse to fine
        size = (max(1, h >> (levels - level)), max(1, w >> (levels - level)))
        pooled = F.adaptive_avg_pool2d(z, size) * math.sqrt(h * w / (size[0] * size[1]))
        out = out + F.interpolate(pooled, size=(h, w), mode="bilinear", align_corners=False) / decay ** level
    lo = out.flatten(1).amin(1).view(-1, 1, 1, 1)
    hi = out.flatten(1).amax(1).view(-1, 1, 1, 1)
    return (out - lo) / (hi - lo).clamp_min(1e-6)


# ------------------------------------------------------------------------------------- noise
@register_fault("rgb", "noise", f"{_NOISE} shot noise: Poisson(x c) / c, c = 60, 25, 12, 5, 3 (Gaussian approximation)")
def shot_noise(img, severity, draws):
    c = by_severity((60.0, 25.0, 12.0, 5.0, 3.0), severity)
    x = _unit(img)
    return _pixels(x + torch.sqrt(x.clamp_min(0) / c) * draws.gaussian_field(0))


@register_fault("rgb", "noise", f"{_NOISE} impulse noise: salt and pepper of amount 0.03, 0.06, 0.09, 0.17, 0.27")
def impulse_noise(img, severity, draws):
    amount = by_severity((0.03, 0.06, 0.09, 0.17, 0.27), severity)
    u = draws.uniform_field(1)
    x = _unit(img)
    x = torch.where(u < amount / 2, torch.ones_like(x), x)
    return _pixels(torch.where(u > 1 - amount / 2, torch.zeros_like(x), x))


@register_fault("rgb", "noise", f"{_NOISE} speckle noise (a validation corruption there): x + x n c, c = 0.15 .. 0.6")
def speckle_noise(img, severity, draws):
    c = by_severity((0.15, 0.2, 0.35, 0.45, 0.6), severity)
    x = _unit(img)
    return _pixels(x + x * draws.gaussian_field(2) * c)


# -------------------------------------------------------------------------------------- blur
@register_fault("rgb", "blur", f"{_NOISE} defocus blur: an anti-aliased disk kernel, radius 0.02 .. 0.08 of the width")
def defocus_blur(img, severity, draws):
    radius = max(0.75, by_severity((0.02, 0.03, 0.045, 0.06, 0.08), severity) * img.shape[-1])
    r = math.ceil(radius)
    t = torch.arange(-r, r + 1, dtype=img.dtype, device=img.device)
    dist = torch.sqrt(t[:, None] ** 2 + t[None] ** 2)
    disk = (radius + 0.5 - dist).clamp(0, 1)
    return _depthwise(img, disk / disk.sum())


@register_fault("rgb", "blur", f"{_NOISE} glass blur: Gaussian blur, local pixel displacements, Gaussian blur")
def glass_blur(img, severity, draws):
    scale = img.shape[-1] / 64.0  # Tiny-ImageNet-C's tables are for 64 pixels
    sigma = by_severity((0.4, 0.5, 0.6, 0.7, 0.9), severity) * scale
    delta = max(1, round(by_severity((1, 1, 2, 2, 3), severity) * max(1.0, scale)))
    iterations = by_severity((1, 2, 1, 2, 2), severity)
    x = gaussian_blur(img, sigma)
    n, c, h, w = x.shape
    ys, xs = torch.meshgrid(torch.arange(h, device=x.device), torch.arange(w, device=x.device), indexing="ij")
    for i in range(iterations):  # each pixel takes a neighbour's value within delta
        u = draws.uniform_field(10 + i)
        dy = ((u[:, 0] * (2 * delta + 1)).long() - delta)
        dx = ((u[:, 1] * (2 * delta + 1)).long() - delta)
        src = (ys + dy).clamp(0, h - 1) * w + (xs + dx).clamp(0, w - 1)  # [n, H, W]
        x = x.flatten(2).gather(2, src.flatten(1)[:, None].expand(n, c, h * w)).view(n, c, h, w)
    return gaussian_blur(x, sigma)


@register_fault("rgb", "blur", f"{_NOISE} zoom blur: the mean of the image and its centre zooms to 1.11 .. 1.31")
def zoom_blur(img, severity, draws):
    top, step = by_severity(((1.11, 0.01), (1.16, 0.01), (1.21, 0.02), (1.26, 0.02), (1.31, 0.03)), severity)
    zooms = torch.arange(1.0 + step, top, step).tolist()
    out = img.clone()
    eye = torch.eye(2, 3, dtype=img.dtype, device=img.device)
    for z in zooms:  # a dozen zoom factors, each over all instances
        grid = F.affine_grid((eye / z).expand(img.shape[0], 2, 3), list(img.shape), align_corners=False)
        out = out + F.grid_sample(img, grid, mode="bilinear", padding_mode="border", align_corners=False)
    return out / (len(zooms) + 1)


# ----------------------------------------------------------------------------------- weather
@register_fault("rgb", "weather", f"{_NOISE} fog (haze here; the LiDAR's is fog_scatter): x + c0 fractal, renormalised; "
                "(c0, decay) = (1.5, 2) .. (3, 1.4)")
def haze(img, severity, draws):
    c0, decay = by_severity(((1.5, 2.0), (2.0, 2.0), (2.5, 1.7), (2.5, 1.5), (3.0, 1.4)), severity)
    x = _unit(img)
    peak = x.flatten(1).amax(1).view(-1, 1, 1, 1)
    veil = fractal(draws.gaussian_field(3)[:, :1], decay)
    return _pixels((x + c0 * veil) * peak / (peak + c0))


@register_fault("rgb", "weather", f"{_NOISE} snow: thresholded, zoomed, motion-blurred flakes over a whitened image (its table "
                "made monotone: more flakes, a whiter image at each severity)")
def snow(img, severity, draws):
    loc, scale, zoom, threshold, length_frac, mix = by_severity(
        ((0.1, 0.3, 3.0, 0.5, 0.04, 0.8), (0.2, 0.3, 2.5, 0.55, 0.05, 0.72), (0.3, 0.3, 2.5, 0.65, 0.05, 0.65),
         (0.4, 0.3, 2.5, 0.7, 0.06, 0.6), (0.55, 0.3, 2.5, 0.8, 0.06, 0.55)), severity)
    x = _unit(img)
    n, _, h, w = x.shape
    flakes = loc + scale * draws.gaussian_field(4)[:, :1]
    ch, cw = max(1, round(h / zoom)), max(1, round(w / zoom))  # the centre crop, zoomed back up: larger flakes
    flakes = F.interpolate(flakes[..., (h - ch) // 2:(h - ch) // 2 + ch, (w - cw) // 2:(w - cw) // 2 + cw],
                           size=(h, w), mode="bilinear", align_corners=False)
    flakes = torch.where(flakes < threshold, torch.zeros_like(flakes), flakes)
    length = max(2, round(length_frac * w))
    streak = flakes.clone()
    for k in range(1, length):  # a motion blur down a diagonal: the flakes fall
        streak = streak + torch.roll(flakes, shifts=(k, k // 2), dims=(-2, -1))
    streak = streak / length
    gray = (0.299 * x[:, :1] + 0.587 * x[:, 1:2] + 0.114 * x[:, 2:3])
    x = mix * x + (1 - mix) * torch.maximum(x, gray * 1.5 + 0.5)
    return _pixels(x + streak + streak.flip(-1, -2))


@register_fault("rgb", "weather", f"{_NOISE} frost: c0 x + c1 frost, (c0, c1) = (1, 0.4) .. (0.6, 0.75); a procedural "
                "ridged-fractal ice texture replaces the frost photographs")
def frost(img, severity, draws):
    c0, c1 = by_severity(((1.0, 0.4), (0.8, 0.6), (0.7, 0.7), (0.65, 0.7), (0.6, 0.75)), severity)
    x = _unit(img)
    ridges = 1.0 - (2.0 * fractal(draws.gaussian_field(5)[:, :1], 1.3) - 1.0).abs()  # bright crystal edges
    ice = ridges ** 3 * torch.tensor([0.85, 0.92, 1.0], dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
    return _pixels(c0 * x + c1 * ice)


# ----------------------------------------------------------------------------------- digital
@register_fault("rgb", "digital", f"{_NOISE} brightness: + c to the HSV value, c = 0.1 .. 0.5 (hue, saturation kept)")
def brightness(img, severity, draws):
    c = by_severity((0.1, 0.2, 0.3, 0.4, 0.5), severity)
    x = _unit(img)
    value = x.amax(1, keepdim=True)
    # scaling every channel by v'/v moves V to v' and keeps hue and saturation; black becomes grey
    brighter = torch.where(value > 1e-6, x * ((value + c).clamp_max(1.0) / value.clamp_min(1e-6)),
                           torch.full_like(x, c))
    return _pixels(brighter)


@register_fault("rgb", "digital", f"{_NOISE} contrast: (x - mean) c + mean, c = 0.4, 0.3, 0.2, 0.1, 0.05")
def contrast(img, severity, draws):
    c = by_severity((0.4, 0.3, 0.2, 0.1, 0.05), severity)
    x = _unit(img)
    mean = x.mean(dim=(1, 2, 3), keepdim=True)
    return _pixels((x - mean) * c + mean)


@register_fault("rgb", "digital", f"{_NOISE} pixelate: each block of b x b pixels replaced by its mean, b = 2, 3, 4, 5, 6 "
                "pixels per 112 of the width (ImageNet-C's box down- and up-sampling by 0.6 .. 0.25, in whole blocks)")
def pixelate(img, severity, draws):
    h, w = img.shape[-2:]
    block = by_severity((2, 3, 4, 5, 6), severity) * max(1, round(w / 112))
    ph, pw = (-h) % block, (-w) % block
    means = F.avg_pool2d(F.pad(img, (0, pw, 0, ph), mode="replicate"), block)
    return means.repeat_interleave(block, -2).repeat_interleave(block, -1)[..., :h, :w]


_JPEG_LUMA = torch.tensor([
    [16, 11, 10, 16, 24, 40, 51, 61], [12, 12, 14, 19, 26, 58, 60, 55], [14, 13, 16, 24, 40, 57, 69, 56],
    [14, 17, 22, 29, 51, 87, 80, 62], [18, 22, 37, 56, 68, 109, 103, 77], [24, 35, 55, 64, 81, 104, 113, 92],
    [49, 64, 78, 87, 103, 121, 120, 101], [72, 92, 95, 98, 112, 100, 103, 99]], dtype=torch.float32)
_JPEG_CHROMA = torch.full((8, 8), 99.0)
_JPEG_CHROMA[:4, :4] = torch.tensor([[17, 18, 24, 47], [18, 21, 26, 66], [24, 26, 56, 99], [47, 66, 99, 99]])


def _dct_matrix(n: int = 8) -> torch.Tensor:
    """The orthonormal DCT-II matrix (JPEG's 8x8 transform: B = D X D^T)."""
    k, i = torch.arange(n).view(-1, 1).double(), torch.arange(n).view(1, -1).double()
    d = torch.cos(math.pi * (2 * i + 1) * k / (2 * n)) * math.sqrt(2.0 / n)
    d[0] /= math.sqrt(2.0)
    return d.float()


@register_fault("rgb", "digital", f"{_NOISE} JPEG compression, quality 25, 18, 15, 10, 7: YCbCr, 8x8 DCT, the "
                "standard tables scaled by the IJG quality rule (no chroma subsampling)")
def jpeg(img, severity, draws):
    quality = by_severity((25, 18, 15, 10, 7), severity)
    s = 5000.0 / quality if quality < 50 else 200.0 - 2 * quality
    tables = [((t * s + 50) / 100).floor().clamp_min(1) for t in (_JPEG_LUMA, _JPEG_CHROMA, _JPEG_CHROMA)]
    table = torch.stack(tables).to(img)  # [3, 8, 8]
    n, _, h, w = img.shape
    to_ycc = torch.tensor([[0.299, 0.587, 0.114], [-0.168736, -0.331264, 0.5], [0.5, -0.418688, -0.081312]]).to(img)
    ycc = torch.einsum("ij,njhw->nihw", to_ycc, img) + torch.tensor([0.0, 128.0, 128.0]).to(img).view(1, 3, 1, 1)
    ph, pw = (-h) % 8, (-w) % 8
    blocks = F.pad(ycc - 128.0, (0, pw, 0, ph), mode="replicate")
    hb, wb = blocks.shape[-2] // 8, blocks.shape[-1] // 8
    blocks = blocks.view(n, 3, hb, 8, wb, 8).permute(0, 1, 2, 4, 3, 5)  # [n, 3, hb, wb, 8, 8]
    d = _dct_matrix().to(img)
    coeff = d @ blocks @ d.T
    q = table.view(1, 3, 1, 1, 8, 8)
    blocks = d.T @ (torch.round(coeff / q) * q) @ d
    ycc = blocks.permute(0, 1, 2, 4, 3, 5).reshape(n, 3, hb * 8, wb * 8)[..., :h, :w] + 128.0
    ycc = ycc - torch.tensor([0.0, 128.0, 128.0]).to(img).view(1, 3, 1, 1)
    return torch.einsum("ij,njhw->nihw", torch.linalg.inv(to_ycc), ycc)


@register_fault("rgb", "digital", f"{_NOISE} elastic transform: a smoothed random displacement field, amplitude "
                "0.015 .. 0.07 and smoothness 0.1 .. 0.06 of the width")
def elastic(img, severity, draws):
    amplitude, smooth = by_severity(((0.015, 0.1), (0.025, 0.09), (0.035, 0.08), (0.05, 0.07), (0.07, 0.06)), severity)
    n, _, h, w = img.shape
    field = gaussian_blur(draws.gaussian_field(6)[:, :2], smooth * w)
    field = field / field.flatten(1).std(1).clamp_min(1e-6).view(-1, 1, 1, 1)  # unit std, then the amplitude
    shift = field * (2.0 * amplitude)  # in grid units: 2 = the whole width
    ys, xs = torch.meshgrid(torch.linspace(-1, 1, h, device=img.device), torch.linspace(-1, 1, w, device=img.device),
                            indexing="ij")
    grid = torch.stack([xs + shift[:, 0], ys + shift[:, 1]], dim=-1).to(img)
    return F.grid_sample(img, grid, mode="bilinear", padding_mode="reflection", align_corners=True)


# --------------------------------------------------------------------------------- occlusion
def _box(draws, n, h, w, area, device, slot):
    """[n, 1, H, W] bool rectangles of ``area`` of the image at a hashed aspect and position."""
    aspect = 0.5 + 1.5 * draws.uniform(slot)  # height / width in [0.5, 2]
    bh = (torch.sqrt(area * aspect) * h).clamp(1, h)
    bw = (torch.sqrt(area / aspect) * w).clamp(1, w)
    top = draws.uniform(slot + 1) * (h - bh)
    left = draws.uniform(slot + 2) * (w - bw)
    ys = torch.arange(h, device=device).view(1, h, 1).float()
    xs = torch.arange(w, device=device).view(1, 1, w).float()
    inside = (ys >= top.view(-1, 1, 1)) & (ys < (top + bh).view(-1, 1, 1)) & \
             (xs >= left.view(-1, 1, 1)) & (xs < (left + bw).view(-1, 1, 1))
    return inside[:, None]


@register_fault("rgb", "occlusion", "RCP-Bench occlusion (CVPR 2025): a patch of 5 .. 35 % of the view blocked by a "
                "flat grey obstacle at a random place")
def occlusion(img, severity, draws):
    area = by_severity((0.05, 0.1, 0.15, 0.25, 0.35), severity)
    n, _, h, w = img.shape
    inside = _box(draws, n, h, w, torch.full((n,), area, device=img.device), img.device, 20)
    grey = (20.0 + 100.0 * draws.uniform(23)).view(-1, 1, 1, 1).to(img)
    return torch.where(inside, grey, img)


@register_fault("rgb", "occlusion", "lens dirt (the lens soiling of WoodScape, Uricar et al. 2019): "
                "soft opaque brown blobs over 5 .. 40 % of the lens, the rest slightly out of focus")
def lens_dirt(img, severity, draws):
    cover = by_severity((0.05, 0.1, 0.2, 0.3, 0.4), severity)
    x = _unit(img)
    blobs = fractal(draws.gaussian_field(7)[:, :1], 2.5)
    level = torch.quantile(blobs.flatten(1), 1.0 - cover, dim=1).view(-1, 1, 1, 1)
    opacity = torch.sigmoid((blobs - level) / 0.03) * 0.9
    dirt = torch.tensor([0.25, 0.2, 0.14], dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
    soft = gaussian_blur(x, 0.02 * x.shape[-1] + 0.3 * severity)
    return _pixels(soft * (1 - opacity) + dirt * opacity)
