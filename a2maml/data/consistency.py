"""The cross-agent consistency gate: a collaborator's message is dropped when the surfaces its LiDAR
reports are not seen by any other agent where they overlap (``eval.consistency_gate``; docs/method.md
"A message that disagrees with the fleet").

Why. The token rho and the health gate (a2maml/data/health.py) both judge a source by itself. A
stale, replayed or spoofed message carries a clean-looking sensor: its statistics are those of
clean data, its features are confident, so nothing that looks at one source alone can doubt it.
What gives it away is the fleet: the scan does not line up with what the ego and the other
collaborators see at the same place and time (the consensus idea of ROBOSAC, Li et al., ICCV 2023,
here on the raw returns instead of detections, so it needs no model and no training).

What it reads. Each agent's LiDAR returns above the ground, moved into the ego frame with the
broadcast pose and binned on a ``CELL`` m occupancy grid of half-width ``EXTENT`` m. For each
collaborator, the cells it occupies that lie within ``RADIUS`` m of another agent (where another
LiDAR could have seen them) are its checkable cells; its score is the share of them that another
agent also occupies, within one cell. An honest collaborator shares most of what it sees near the
others (the same vehicles, kerbs and walls); a scan of another moment or another place lands on
cells nobody else occupies. A collaborator with fewer than ``MIN_CELLS`` checkable cells has no
score and is kept (nothing to compare: the gate never drops what it cannot check).

How. The threshold is the ``quantile`` (default 0.05) of the scores of honest messages on the
clean validation split (no sensor or message fault), so about that share of honest messages is
dropped by construction, whatever the faults. A message below it is dropped whole (every modality
of that collaborator unavailable, never sent): its LiDAR says the message is not of this moment, so
its camera is not trusted either. The ego's own sensors are never gated.

What it misses. A fault that moves nothing the others see: a camera-only fault, a message whose
LiDAR is honest, a collaborator far from every other agent (no checkable cells), and a replay of a
moment that looked like this one (a queue at a red light). It also drops honest messages whose
surroundings nobody else sees (the quantile's share, and more where the fleet is spread out).
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase

from .. import contract as C
from ..modalities.lidar import to_ego_frame
from .storage import iterate_batches

CONSISTENCY_PREFIX = "consistency"  # metrics behind the gate: consistency_<metric>, message_<kind>_consistency_<metric>
DEFAULT_QUANTILE = 0.05
CELL, EXTENT, RADIUS = 1.0, 64.0, 30.0  # metres: grid cell, grid half-width around the ego, reach of another LiDAR
GROUND_Z = -1.2  # metres in the sensor frame: returns below are ground, which every scan shares
MIN_CELLS = 4  # checkable cells below which a message has no score


def occupancy(td: TensorDictBase) -> torch.Tensor:
    """[B, A, N, N] bool: the cells of the ego-frame grid each agent's LiDAR returns above the ground
    fall in (False where an agent has no LiDAR data)."""
    points, mask, pose = td.get(C.LIDAR_POINTS), td.get(C.LIDAR_MASK).bool(), td.get(C.POSE)
    b, a, p, _ = points.shape
    n = int(round(2 * EXTENT / CELL))
    ego = to_ego_frame(points.reshape(b * a, p, 3).float(), pose.reshape(b * a, 3).float()).reshape(b, a, p, 3)
    ix = torch.floor((ego[..., 0] + EXTENT) / CELL).long()
    iy = torch.floor((ego[..., 1] + EXTENT) / CELL).long()
    keep = mask & (points[..., 2] > GROUND_Z) & (ix >= 0) & (ix < n) & (iy >= 0) & (iy < n)
    flat = torch.where(keep, ix * n + iy, torch.full_like(ix, n * n))  # n * n: a dump cell
    occ = torch.zeros(b, a, n * n + 1, dtype=torch.bool, device=points.device)
    occ.scatter_(2, flat, keep)
    return occ[..., :-1].view(b, a, n, n)


def consistency_scores(td: TensorDictBase) -> torch.Tensor:
    """[B, A] float: each collaborator's share of checkable cells that another agent also occupies
    (within one cell); NaN for the ego, for empty slots and where fewer than ``MIN_CELLS`` cells are
    checkable."""
    occ = occupancy(td)
    b, a, n, _ = occ.shape
    has = td.get(C.VALID).bool() & td.get(C.available_key("lidar")).bool() & td.get(C.LIDAR_MASK).bool().any(-1)
    near_occ = F.max_pool2d(occ.float().view(b * a, 1, n, n), 3, 1, 1).view(b, a, n, n) * has[..., None, None]
    others_occ = (near_occ.sum(1, keepdim=True) - near_occ) > 0  # [B, A, N, N]: another agent occupies it
    centres = (torch.arange(n, device=occ.device, dtype=torch.float32) + 0.5) * CELL - EXTENT
    pos = td.get(C.POSE)[..., :2].float()
    dist2 = (centres.view(1, 1, n, 1) - pos[..., 0, None, None]) ** 2 + (centres.view(1, 1, 1, n) - pos[..., 1, None, None]) ** 2
    reach = ((dist2 < RADIUS ** 2) & has[..., None, None]).float()
    others_reach = (reach.sum(1, keepdim=True) - reach) > 0
    checkable = (occ & others_reach).flatten(2).sum(-1).float()
    shared = (occ & others_reach & others_occ).flatten(2).sum(-1).float()
    score = shared / checkable.clamp_min(1.0)
    scored = has & (checkable >= MIN_CELLS)
    scored[:, 0] = False
    return torch.where(scored, score, torch.full_like(score, math.nan))


class TooFewMessages(ValueError):
    """The split a gate is fitted on has too few collaborator messages with a score."""


class ConsistencyGate:
    """Called on a batch (after its sensor and message faults), drops every collaborator message whose
    consistency score is below ``threshold`` (all its modalities unavailable). While ``records`` is a
    list, each call appends (score [B, A], message faulted [B, A], kept [B, A]) for
    ``detection_metrics``."""

    prefix = CONSISTENCY_PREFIX

    def __init__(self, threshold: float, modalities):
        self.threshold = float(threshold)
        self.modalities = list(modalities)
        self.records: list | None = None

    @classmethod
    def fit(cls, clean: TensorDictBase, modalities, quantile: float = DEFAULT_QUANTILE) -> "ConsistencyGate":
        """The threshold: the ``quantile`` of the honest messages' scores on ``clean`` (a split with no
        sensor or message fault; the validation split)."""
        if not isinstance(quantile, (int, float)) or not 0.0 < float(quantile) < 1.0:
            raise ValueError(f"eval.consistency_gate_quantile must be a number in (0, 1), got {quantile!r}")
        if "lidar" not in modalities:
            raise ValueError("eval.consistency_gate compares the agents' LiDAR returns; the model has no LiDAR "
                             f"(modalities {list(modalities)})")
        scores = torch.cat([consistency_scores(batch).flatten() for batch in iterate_batches(clean, 512, shuffle=False)])
        scores = scores[~scores.isnan()]
        if scores.numel() < 8:
            raise TooFewMessages(f"the split it is fitted on holds {scores.numel()} collaborator messages with "
                                 f"{MIN_CELLS} or more cells another agent could have seen; it needs at least 8")
        return cls(float(torch.quantile(scores, float(quantile))), modalities)

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        score = consistency_scores(td)
        keep = ~(score < self.threshold)  # NaN (no score) compares False: kept
        keep[:, 0] = True
        if self.records is not None:
            faulted = (td.get(C.MESSAGE_FAULT) >= 0 if C.MESSAGE_FAULT in td.keys(True)
                       else torch.zeros_like(keep))
            present = td.get(C.VALID).bool() & td.get(C.IN_RANGE).bool()
            self.records.append((score, faulted.bool(), present, keep))
        for m in self.modalities:
            td.set(C.available_key(m), td.get(C.available_key(m)).bool() & keep)
        return td

    def detection_metrics(self) -> dict[str, float]:
        """From ``records``, over the collaborators' messages that have a score: ``consistency_detect_auroc``
        (a low score telling faulted from honest messages), ``consistency_drop_rate_{faulted,honest}``
        (over every collaborator message received, scored or not) and ``consistency_scored_share``."""
        from sklearn.metrics import roc_auc_score

        if not self.records:
            return {}
        score, faulted, present, keep = (torch.cat([r[i] for r in self.records])[:, 1:] for i in range(4))
        scored = ~score.isnan()
        s, bad = score[scored].numpy(), faulted[scored].numpy()
        both = bad.any() and (~bad).any()
        p = CONSISTENCY_PREFIX
        out = {f"{p}_detect_auroc": float(roc_auc_score(bad, -s)) if both else math.nan,
               f"{p}_scored_share": float(scored[present].float().mean()) if present.any() else math.nan}
        for name, which in (("faulted", faulted), ("honest", ~faulted)):
            sel = which & present
            out[f"{p}_drop_rate_{name}"] = float((~keep[sel]).float().mean()) if sel.any() else math.nan
        return out
