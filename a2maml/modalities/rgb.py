"""The camera: uint8 images [B, A, 3, H, W]; corrupted by Gaussian noise, motion blur or blackout (the
paper's types), or by a family of the fault library (a2maml/modalities/camera_faults.py)."""
from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F

from .. import contract as C
from ..models import encoders as E
from . import camera_faults  # noqa: F401  (registers the camera's fault families)
from .base import Modality, Raw, register_modality
from .faults import apply_families, families, library_draws

PIXELS = C.RGB_PIXELS[1:]  # the key inside the agents group
NOISE_BANK_SIZE = 61  # Gaussian noise images; an instance picks one and rolls it


@dataclass
class CameraEncoderConfig:
    """Schema of ``encoder/rgb/*.yaml`` (``encoder.rgb``)."""

    backbone: str
    widths: list[int] = field(default_factory=lambda: [16, 32, 64])  # small_cnn's conv widths
    weights_path: str | None = None  # resnet18: a local torchvision state_dict file (ImageNet weights)
    u_stats: bool = False  # small_cnn: u also reads each block's spatial mean and std (docs/method.md)
    u_hidden: int = 0  # width of a hidden ReLU layer in u's head; 0 = linear (docs/method.md)


@register_modality
class Camera(Modality):
    name = "rgb"
    raw = (Raw(PIXELS[-1], torch.uint8, 5),)
    paper_types = ("gaussian_noise", "motion_blur", "blackout")
    corruption_types = paper_types + families("rgb")  # the library's ids follow the paper's
    config_cls = CameraEncoderConfig
    backbones = E.RGB_BACKBONES

    def check(self, td):
        pixels = td.get(C.RGB_PIXELS)
        if pixels.shape[2] != 3:
            raise ValueError(f"{C.RGB_PIXELS}: expected 3 colour channels [B, A, 3, H, W], got {tuple(pixels.shape)}")

    def backbone_kwargs(self, cfg, norm):
        return dict(widths=cfg.widths, weights_path=cfg.weights_path, norm=norm, u_stats=cfg.u_stats,
                    u_hidden=cfg.u_hidden)

    def prepare(self, td, cfg, ego_frame, rows=None):
        x = td.get(C.RGB_PIXELS).flatten(0, 1)
        x = x if rows is None else x[rows]
        finite = torch.isfinite(x.float()).flatten(1).all(1) if x.is_floating_point() else torch.ones(
            x.shape[0], dtype=torch.bool, device=x.device)
        x = torch.nan_to_num(x.float(), 0.0, 0.0, 0.0)
        return (x / 255.0 - 0.5) / 0.25, None, finite

    def blackout(self, agents, which):
        pixels = agents[PIXELS]
        agents[PIXELS] = pixels.masked_fill(which.view(*which.shape, 1, 1, 1), 0)
        return agents

    def corrupt(self, corruption, agents, kind, u_strength, u_aux, index, stream):
        """Only the selected instances are touched (gathered, corrupted, written back)."""
        pixels = agents[PIXELS]
        if not (kind >= 0).any():
            return
        library = kind >= len(self.paper_types)
        if bool(library.any()):  # the library's families first, on their own instances (none by default)
            self.corrupt_families(corruption, agents, torch.where(library, kind, -1), u_strength, index, stream)
            pixels = agents[PIXELS]
        cfg = corruption.config
        types = self.corruption_types
        shape = pixels.shape
        flat_kind = kind.flatten()
        # only the images that noise or blur changes are converted to float and back (a blackout
        # is a fill below): a batch's other images are left as stored
        touched = ((flat_kind == types.index("gaussian_noise")) | (flat_kind == types.index("motion_blur"))).nonzero().squeeze(1)
        img = pixels.flatten(0, 1)[touched].float()  # [T, 3, H, W]
        kind, u_strength, u_aux = flat_kind[touched], u_strength.flatten()[touched], u_aux.flatten()[touched]
        # Gaussian noise: a bank image picked per instance, scaled per instance.
        sel = (kind == types.index("gaussian_noise")).nonzero().squeeze(1)
        if sel.numel():
            bank = corruption.noise_bank(img.shape[-3:], img.device, NOISE_BANK_SIZE)
            pick = (u_aux[sel] * NOISE_BANK_SIZE).long().clamp_max(NOISE_BANK_SIZE - 1)
            std = (cfg.noise_std[0] + (cfg.noise_std[1] - cfg.noise_std[0]) * u_strength[sel]) * 255.0
            img[sel] = img[sel] + bank[pick] * std[:, None, None, None]
        # Motion blur: horizontal box filter of per-instance length, via a cumulative sum.
        sel = (kind == types.index("motion_blur")).nonzero().squeeze(1)
        if sel.numel():
            lo, hi = cfg.blur_length
            half = ((lo + (hi - lo) * u_strength[sel]) / 2).long().clamp_min(1)[:, None]  # [n, 1]
            w = img.shape[-1]
            pad = int(half.max()) + 1  # edges replicated as far as the longest window reaches
            padded = F.pad(img[sel], (pad, pad, 0, 0), mode="replicate")
            cs = F.pad(padded.cumsum(-1), (1, 0))
            x = torch.arange(w, device=img.device)[None] + pad
            right, left = x + half + 1, x - half  # within [1, w + 2 pad]: no clamping
            gather = lambda idx: cs.gather(-1, idx[:, None, None, :].expand(*cs.shape[:-1], w))
            img[sel] = (gather(right) - gather(left)) / (2 * half + 1)[:, None, None, :].float()
        if touched.numel():
            flat = pixels.flatten(0, 1).clone()
            flat[touched] = img.round_().clamp_(0, 255).to(torch.uint8)
            agents[PIXELS] = flat.view(shape)
        self.blackout(agents, flat_kind.view(shape[:2]) == types.index("blackout"))

    def corrupt_families(self, corruption, agents, kind, u_strength, index, stream):
        """The fault library's families (``kind`` >= len(paper_types)) at each instance's severity."""
        pixels = agents[PIXELS]
        shape = pixels.shape
        flat = pixels.flatten(0, 1).clone()
        kinds, severity, draws = library_draws(
            corruption, self.name, C.MODALITIES.index(self.name), kind, u_strength, index, stream,
            lambda: corruption.noise_bank(shape[-3:], pixels.device, NOISE_BANK_SIZE))

        def scatter(rows, img):
            flat[rows] = torch.nan_to_num(img, 0.0, 255.0, 0.0).round_().clamp_(0, 255).to(torch.uint8)

        apply_families(kinds, severity, draws, self.corruption_types, len(self.paper_types),
                       lambda rows: flat[rows].float(), scatter)
        agents[PIXELS] = flat.view(shape)

    def random(self, g, avail, height, width, points):
        b, a = avail.shape
        pix = torch.randint(0, 256, (b, a, 3, height, width), generator=g, dtype=torch.uint8)
        return {PIXELS[-1]: pix * avail[..., None, None, None], C.available_key(self.name)[-1]: avail}
