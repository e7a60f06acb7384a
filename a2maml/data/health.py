"""The sensor health gate: a collaborator's source is dropped when its raw sensor looks unlike any
clean sensor of the training data (``eval.health_gate``; docs/method.md "A health check the faults
cannot learn around").

Why. The uncertainty token rho is learned from the feature error of the *trained* corruption
families, so under families it never saw it can read a broken LiDAR scan as more certain than a
clean one, and the inverse-variance fusion then gives the broken scan a high weight. Density
scores do not learn what a fault looks like: they measure how far a sample lies from the clean
data (out-of-distribution detection with a Mahalanobis distance, Lee et al., NeurIPS 2018), so
they flag a fault family nobody named.

What it reads. Per source (agent, modality), a small descriptor of the raw sensor as its sender
holds it (before any encoder, in the sender's own frame; so a sender can compute it and send it as
one scalar beside rho):

* camera: mean, std and top/bottom-half mean of each colour channel, the mean absolute horizontal
  and vertical gradient and Laplacian of the grey image (blur lowers them, noise raises them), the
  fractions of near-black and near-white pixels (17 values);
* LiDAR: the fraction of returns; the returns per range bin, per elevation bin and per azimuth
  sector as fractions of the rays; the mean and std of the returns' height (28 values).

How. Fitted on the *clean* training split (no corruption at all; so no fault family, trained or
held out, enters the fit): per modality the descriptors of every available source are
standardised and a Ledoit-Wolf covariance (scikit-learn) is fitted; the score is the squared
Mahalanobis distance. The threshold is the ``quantile`` (default 0.95) of the clean validation
split's scores, so about 5 % of clean sources are dropped by construction, whatever the faults.
Gating marks a collaborator's source unavailable (the ego's own sources are never gated), so it
works in front of any method, and a gated source is never sent (its bytes are saved).

What it misses. A fault that leaves these statistics where clean data has them: a stale or replayed
frame of another moment (clean content, wrong time), a spoofed but plausible scan, a small
occlusion; and it knows nothing of what the task needs, so it also drops a harmless but unusual
clean view (the 5 %).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from tensordict import TensorDictBase

from .. import contract as C
from .storage import iterate_batches

HEALTH_PREFIX = "gate"  # metrics of a model behind the gate: gate_<metric>, heldout_<split>_gate_<metric>
HEALTH_TOKEN_PREFIX = "htoken"  # metrics of a model whose u the health check raises: htoken_<metric>, ...
DEFAULT_QUANTILE = 0.95
FIT_FRAMES = 4096
SCALE_FLOOR, COVARIANCE_FLOOR = 1e-3, 1e-3  # clean training frames the fit reads at most (the first ones, in order)

# LiDAR bins: horizontal range (m), elevation (rad), azimuth sectors (8 of 45 degrees)
_RANGE_EDGES = (2.0, 5.0, 10.0, 20.0, 40.0, 80.0)
_ELEVATION_EDGES = tuple(float(x) for x in np.linspace(-0.45, 0.2, 9))
_AZIMUTH_EDGES = tuple(float(x) for x in np.linspace(-math.pi, math.pi, 9)[1:-1])


def _fractions(x: torch.Tensor, edges, weight: torch.Tensor, rays: int) -> torch.Tensor:
    """[..., P] values -> [..., len(edges) + 1] weighted counts per bin, divided by ``rays``."""
    idx = torch.bucketize(x, torch.tensor(edges, dtype=x.dtype))
    return (F.one_hot(idx, len(edges) + 1).to(x.dtype) * weight[..., None]).sum(-2) / rays


def lidar_descriptor(points: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """points float [B, A, P, 3] (sensor frame), mask bool [B, A, P] -> [B, A, 28]."""
    pts, m = points.float(), mask.float()
    rays = points.shape[-2]
    r = pts[..., :2].norm(dim=-1)
    elevation = torch.atan2(pts[..., 2], r.clamp_min(1e-3))
    azimuth = torch.atan2(pts[..., 1], pts[..., 0])
    n = m.sum(-1, keepdim=True).clamp_min(1.0)
    z_mean = (pts[..., 2] * m).sum(-1, keepdim=True) / n
    z_std = (((pts[..., 2] - z_mean) ** 2) * m).sum(-1, keepdim=True).div(n).sqrt()
    return torch.cat([m.mean(-1, keepdim=True), _fractions(r, _RANGE_EDGES, m, rays),
                      _fractions(elevation, _ELEVATION_EDGES, m, rays), _fractions(azimuth, _AZIMUTH_EDGES, m, rays),
                      z_mean, z_std], -1)


def rgb_descriptor(pixels: torch.Tensor) -> torch.Tensor:
    """pixels uint8 [B, A, 3, H, W] -> [B, A, 17]."""
    x = pixels.float() / 255.0
    grey = x.mean(-3)
    half = x.shape[-2] // 2
    dx = (grey[..., :, 1:] - grey[..., :, :-1]).abs().mean((-1, -2))
    dy = (grey[..., 1:, :] - grey[..., :-1, :]).abs().mean((-1, -2))
    laplacian = (4 * grey[..., 1:-1, 1:-1] - grey[..., :-2, 1:-1] - grey[..., 2:, 1:-1]
                 - grey[..., 1:-1, :-2] - grey[..., 1:-1, 2:]).abs().mean((-1, -2))
    dark, bright = (grey < 0.05).float().mean((-1, -2)), (grey > 0.95).float().mean((-1, -2))
    return torch.cat([x.mean((-1, -2)), x.std((-1, -2)), x[..., :half, :].mean((-1, -2)), x[..., half:, :].mean((-1, -2)),
                      torch.stack([dx, dy, laplacian, dark, bright], -1)], -1)


def descriptor(td: TensorDictBase, modality: str) -> torch.Tensor:
    """[B, A, D] float32: the raw-sensor descriptor of every agent slot for ``modality``."""
    if modality == "rgb":
        return rgb_descriptor(td.get(C.RGB_PIXELS))
    if modality == "lidar":
        return lidar_descriptor(td.get(C.LIDAR_POINTS), td.get(C.LIDAR_MASK))
    raise ValueError(f"the health gate has no descriptor for modality {modality!r}; it knows rgb and lidar")


def _sources(td: TensorDictBase, modality: str) -> torch.Tensor:
    """[B, A] bool: slots that exist and hold ``modality``."""
    return td.get(C.available_key(modality)).bool() & td.get(C.VALID).bool()


@dataclass
class _Density:
    """A Mahalanobis distance to one modality's clean descriptors (standardised, Ledoit-Wolf)."""

    mean: torch.Tensor  # [D]
    scale: torch.Tensor  # [D]
    precision: torch.Tensor  # [D, D]
    threshold: float = math.inf

    @classmethod
    def fit(cls, x: np.ndarray) -> "_Density":
        from sklearn.covariance import LedoitWolf

        # a floor under each spread and on the covariance's diagonal: a statistic that never varies on
        # clean data (no ground returns in a scene without ground, say) gives a large, finite score when
        # it moves, not a singular matrix
        mean, scale = x.mean(0), x.std(0) + SCALE_FLOOR
        cov = LedoitWolf().fit((x - mean) / scale).covariance_ + COVARIANCE_FLOOR * np.eye(x.shape[1])
        as_t = lambda a: torch.as_tensor(a, dtype=torch.float32)  # noqa: E731
        return cls(as_t(mean), as_t(scale), as_t(np.linalg.inv(cov)))

    def score(self, x: torch.Tensor) -> torch.Tensor:
        z = (x.float() - self.mean.to(x.device)) / self.scale.to(x.device)
        return torch.einsum("...i,ij,...j->...", z, self.precision.to(x.device), z)


class HealthGate:
    """Fitted per modality on clean data (``fit``); called on a corrupted batch, it marks every
    collaborator source scoring above its modality's threshold unavailable. While ``records`` is a
    list, each call appends (score [B, A, M], corrupted flags, sources, kept) for the detection
    metrics (``detection_metrics``)."""

    prefix = HEALTH_PREFIX  # of the metrics behind the gate

    def __init__(self, densities: dict[str, _Density]):
        self.densities = densities
        self.modalities = list(densities)
        self.records: list | None = None

    @classmethod
    def fit(cls, train: TensorDictBase, val: TensorDictBase | None, modalities, quantile: float = DEFAULT_QUANTILE,
            max_frames: int = FIT_FRAMES) -> "HealthGate":
        if not 0.0 < float(quantile) < 1.0:
            raise ValueError(f"eval.health_gate_quantile must be in (0, 1), got {quantile}")
        densities = {}
        for m in modalities:
            x = _clean_descriptors(train, m, max_frames)
            if len(x) < 8:
                raise ValueError(f"the health gate needs clean {m} sources to fit; the train split holds {len(x)}")
            densities[m] = _Density.fit(x)
            # the threshold from clean frames the fit has not seen: validation, or the train split itself
            held = _clean_descriptors(val, m, max_frames) if val is not None and val.batch_size[0] else x
            scores = densities[m].score(torch.as_tensor(held if len(held) else x)).numpy()
            densities[m].threshold = float(np.quantile(scores, float(quantile)))
        return cls(densities)

    def scores(self, td: TensorDictBase) -> torch.Tensor:
        """[B, A, M] squared Mahalanobis distance of each slot's descriptor (any value where no source)."""
        return torch.stack([self.densities[m].score(descriptor(td, m)) for m in self.modalities], -1)

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        score = self.scores(td)
        threshold = torch.tensor([self.densities[m].threshold for m in self.modalities])
        keep = score <= threshold
        keep[:, 0] = True  # the ego always keeps its own sensors
        if self.records is not None:
            flags = torch.stack([td.get(C.corrupted_key(m)).bool() if C.corrupted_key(m) in td.keys(True)
                                 else torch.zeros_like(td.get(C.VALID), dtype=torch.bool) for m in self.modalities], -1)
            sources = torch.stack([_sources(td, m) for m in self.modalities], -1)
            self.records.append((score, flags, sources, keep))
        for j, m in enumerate(self.modalities):
            td.set(C.available_key(m), td.get(C.available_key(m)) & keep[..., j])
        return td

    def detection_metrics(self) -> dict[str, float]:
        """From ``records``, per modality over the collaborators' sources: ``gate_detect_auroc_<m>``
        (the score telling corrupted from clean) and ``gate_drop_rate_<m>_{corrupted,clean}``."""
        from sklearn.metrics import roc_auc_score

        out = {}
        if not self.records:
            return out
        score, flags, sources, keep = (torch.cat([r[i] for r in self.records]) for i in range(4))
        for j, m in enumerate(self.modalities):
            src = sources[:, 1:, j]
            s, bad, kept = score[:, 1:, j][src].numpy(), flags[:, 1:, j][src].numpy(), keep[:, 1:, j][src].numpy()
            both = bad.any() and (~bad).any()
            out[f"{HEALTH_PREFIX}_detect_auroc_{m}"] = float(roc_auc_score(bad, s)) if both else float("nan")
            out[f"{HEALTH_PREFIX}_drop_rate_{m}_corrupted"] = float((~kept[bad]).mean()) if bad.any() else float("nan")
            out[f"{HEALTH_PREFIX}_drop_rate_{m}_clean"] = float((~kept[~bad]).mean()) if (~bad).any() else float("nan")
        return out


class HealthToken:
    """The health check as an uncertainty (``eval.health_token``): a source the gate would drop is kept,
    but its log-variance u is raised, uniformly, until its token rho reaches ``reference[m]`` (the
    median rho of the sources the *trained* corruption broke on the validation split: what a broken
    source looks like to the policy). The policy then judges it as it judges a broken source it was
    trained on, and the inverse-variance fusion weighs it down (methods.base.raised_uncertainty). A
    source the check passes, or whose rho is already above the reference, is left as it is.

    ``grade`` > 0 (``eval.health_token_grade``) raises a flagged source by the share 1 - (t / s)**grade of
    that gap instead of all of it (s its health score, t the threshold): a source just past the
    threshold moves little, a gross outlier nearly the whole way; 0 (the default) raises every flagged
    source fully.

    Called as ``shift(td, rho, modalities)`` -> [B, A, M] >= 0 inside the model, after the encoders."""

    prefix = HEALTH_TOKEN_PREFIX

    def __init__(self, gate: HealthGate, reference: dict[str, float], grade: float = 0.0):
        missing = [m for m in gate.modalities if m not in reference]
        if missing:
            raise ValueError(f"the health token needs a reference rho for every modality; missing {missing}")
        self.gate, self.reference = gate, {m: float(reference[m]) for m in gate.modalities}
        self.grade = check_grade(grade)

    def _scores(self, td: TensorDictBase, modalities) -> tuple[torch.Tensor, torch.Tensor]:
        """[B, A, M] health scores and [M] thresholds."""
        score = torch.stack([self.gate.densities[m].score(descriptor(td, m)) for m in modalities], -1)
        return score, torch.tensor([self.gate.densities[m].threshold for m in modalities], device=score.device)

    def flagged(self, td: TensorDictBase, modalities) -> torch.Tensor:
        """[B, A, M] bool: sources that exist and score above their modality's threshold."""
        return self._flagged(td, modalities, *self._scores(td, modalities))

    @staticmethod
    def _flagged(td: TensorDictBase, modalities, score: torch.Tensor, threshold: torch.Tensor) -> torch.Tensor:
        return (score > threshold) & torch.stack([_sources(td, m) for m in modalities], -1).to(score.device)

    def __call__(self, td: TensorDictBase, rho: torch.Tensor, modalities) -> torch.Tensor:
        reference = torch.tensor([self.reference[m] for m in modalities], device=rho.device, dtype=rho.dtype)
        score, threshold = self._scores(td, modalities)
        gap = (reference - rho).clamp_min(0.0)
        if self.grade > 0:  # the share of the gap: 0 at the threshold, towards 1 far beyond it
            share = 1.0 - (threshold.clamp_min(1e-12) / score.clamp_min(1e-12)).clamp(max=1.0) ** self.grade
            gap = gap * share.to(gap)
        return torch.where(self._flagged(td, modalities, score, threshold), gap, torch.zeros_like(rho))


def check_grade(grade) -> float:
    """``eval.health_token_grade`` as a float >= 0 (a one-line ValueError naming the key otherwise)."""
    if isinstance(grade, bool) or not isinstance(grade, (int, float)) or not math.isfinite(grade) or grade < 0:
        raise ValueError(f"eval.health_token_grade must be a finite number >= 0 (0: every flagged source raised "
                         f"fully), got {grade!r}")
    return float(grade)


def _clean_descriptors(td: TensorDictBase, modality: str, max_frames: int) -> np.ndarray:
    rows, seen = [], 0
    for batch in iterate_batches(td, 512, shuffle=False):
        src = _sources(batch, modality)
        rows.append(descriptor(batch, modality)[src].numpy())
        seen += batch.batch_size[0]
        if seen >= max_frames:
            break
    return np.concatenate(rows) if rows else np.zeros((0, 1), np.float32)
