"""Evaluation metrics (paper Sec. 4.2) plus calibration, communication and selection diagnostics.

* ADR  - accident detection rate: recall on frames where the expert brakes.
* EIR  - expert imitation rate: accuracy of the predicted brake over all frames.
* precision, F1, AUROC, ECE (15 bins): torchmetrics.
* package_size_kib - KiB the ego receives per in-range collaborator per frame
  (everything the receiver needs: tokens, handshakes, features, variances).
* bytes_per_frame / log2_bytes_per_frame - bytes the ego receives per frame, summed over its
  senders and modalities (the same count, per frame instead of per link; docs/method.md "What a
  message costs"), and its log2 (NaN where nothing is received): the x axis of the
  accuracy-per-byte curve (a2maml/byte_curve.py).
* accept_rate_clean / accept_rate_corrupted - how often an eligible collaborator
  modality was selected when clean / corrupted (ground-truth flags, diagnostics only);
  accept_rate_<m>_clean / accept_rate_<m>_corrupted the same per modality;
  accept_rate_<m>_<family> for a fault library family (docs/corruption.md) where it occurs.
* adr_ego_sees / adr_only_collaborators_see / adr_nobody_sees - ADR on the brake
  frames where the ego's sensors hit the hazard, where only a linked collaborator's
  do, and where nobody's do (ground-truth visibility, diagnostics only): the middle
  group is where collaboration can help, and ``share_*`` says how large each group is.
* rho_<m>_clean / rho_<m>_corrupted - mean uncertainty token of clean and corrupted
  sensors (methods that compute rho): whether u tells broken sensors apart.
* rho_auroc_<m> / rho_auroc_<m>_<type> - AUROC of rho for telling corrupted from clean
  collaborator instances (linked, holding m), over all corruptions and per corruption type
  1 = every broken sensor gets a higher token than every clean one.
* adr_onset, trail_detect, detect_lead - onset metrics, see ``onset_metrics``:
  frame-level ADR is dominated by frames deep inside a brake episode, where the ego's own
  slowing says "braking"; these look at the start of each episode.
"""
from __future__ import annotations

import json
import math

import torch
from tensordict import TensorDictBase

from . import contract as C
from .data.corruption import CORRUPTION_TYPES, PAPER_TYPES
from .data.stats import sees_hazard


ONSET_FRAMES = 3  # stored frames that count as an episode's onset and as "in time"


def onset_metrics(trail, frame, label, pred, k: int = ONSET_FRAMES) -> dict[str, float]:
    """Open-loop onset metrics over frames of whole trails (1-D arrays of equal length).

    Frames are ordered by (trail, frame); positions count stored frames (with
    ``record_every`` = 4, one position is 0.4 s). A brake episode is a maximal run of
    consecutive label-1 frames of a trail.

    * adr_onset: recall on the first ``k`` frames of every brake episode;
    * trail_detect: share of braking trails whose first predicted brake comes no later than
      ``k`` frames after the expert's first brake (earlier counts: read it with the false
      alarms, precision and EIR);
    * detect_lead: mean over braking trails with a predicted brake of (expert's first brake -
      model's first brake), in frames; positive = the model brakes first.
    NaN where no trail brakes.
    """
    import numpy as np

    trail, frame = np.asarray(trail), np.asarray(frame)
    label, pred = np.asarray(label).astype(bool), np.asarray(pred).astype(bool)
    order = np.lexsort((frame, trail))
    trail, label, pred = trail[order], label[order], pred[order]
    onset_hits, onset_n, detected, braking, leads = 0, 0, 0, 0, []
    for t in np.unique(trail):  # trails, not agents or modalities
        y, p = label[trail == t], pred[trail == t]
        if not y.any():
            continue
        braking += 1
        starts = np.flatnonzero(y & ~np.r_[False, y[:-1]])
        for s0 in starts:
            run = s0 + np.flatnonzero(~y[s0:])[0] if (~y[s0:]).any() else len(y)
            window = slice(s0, min(s0 + k, run))
            onset_hits += int(p[window].sum())
            onset_n += window.stop - window.start
        first_expert = int(starts[0])
        fired = np.flatnonzero(p)
        if len(fired):
            detected += int(fired[0] <= first_expert + k)
            leads.append(first_expert - int(fired[0]))
    nan = float("nan")
    return {"adr_onset": onset_hits / onset_n if onset_n else nan,
            "trail_detect": detected / braking if braking else nan,
            "detect_lead": float(np.mean(leads)) if leads else nan}


# the test metrics again at the validation-matched brake rate (``matched_<metric>``,
# a2maml/evaluation.py matched_metrics): those that move with the threshold, by prefix
MATCHED_PREFIX = "matched"
THRESHOLD_METRICS = ("adr", "eir", "precision", "f1", "trail_detect", "detect_lead")


def rate_matched_threshold(probs: torch.Tensor, labels: torch.Tensor, split: str = "the validation split",
                           factor: float = 1.0) -> float:
    """The brake probability above which a model brakes on these frames exactly as often as the
    expert does: the (1 - brake rate) quantile of its probabilities (the ``matched_*`` metrics and
    ``eval.drive_threshold=val_rate``). ``factor``: brake ``factor`` times as often as the expert
    (the candidates of ``eval.drive_threshold=val_drive``; a rate above 1 brakes on every frame).
    A ValueError where the frames hold one class only."""
    rate = float(labels.float().mean())
    if not 0.0 < rate < 1.0:
        raise ValueError(f"{split}'s brake rate is {rate:.3f}: the matched threshold needs brake and "
                         "no-brake frames there (more data.val_trails)")
    if not factor > 0.0:
        raise ValueError(f"a brake-rate factor must be > 0, got {factor!r}")
    return float(torch.quantile(probs.double(), max(0.0, 1.0 - factor * rate)))


VISIBILITY_GROUPS = ("ego_sees", "only_collaborators_see", "nobody_sees")

# the byte count per frame (C.PACKAGE_BYTES summed over senders, averaged over frames) and its log2
BYTES_PER_FRAME, LOG2_BYTES_PER_FRAME = "bytes_per_frame", "log2_bytes_per_frame"


class EvalMetrics:
    """Accumulates over batches; ``compute()`` returns plain floats."""

    def __init__(self, modalities, threshold: float = 0.5):
        self.modalities = list(modalities)
        self.threshold = threshold
        # every scored frame's brake probability, label and visibility group (-1 unknown), kept so
        # that the threshold-dependent scores can be computed again at any other threshold
        # (``at_threshold``: the validation-matched brake rate without another forward pass)
        self.probs, self.targets, self.visibility = [], [], []
        self.bytes_sum = 0.0
        self.links = 0.0
        self.accept = {"clean": [0.0, 0.0], "corrupted": [0.0, 0.0]}  # [accepted, eligible]
        self.frames = 0
        self.rho = {}  # (modality, clean|corrupted) -> [sum, count]
        self.rho_instances = {}  # modality -> lists of (rho, corruption type; -1 clean) of collaborator instances
        self.sequence = {"trail": [], "frame": []}  # for the onset metrics

    @torch.no_grad()
    def update(self, td: TensorDictBase, package_bytes: torch.Tensor | None = None,
               links: torch.Tensor | None = None) -> None:
        """One forward pass's output; the package and link accounting come from its keys
        (C.PACKAGE_BYTES, C.LINK, written by every method) unless given."""
        package_bytes = td.get(C.PACKAGE_BYTES) if package_bytes is None else package_bytes
        links = td.get(C.LINK) if links is None else links
        logit = td.get(C.LOGIT).float()
        if not bool(torch.isfinite(logit).all()):
            # a NaN or Inf prediction is a broken model or input, never a score:
            # torchmetrics would rank NaN logits as AUROC 1.0
            bad = int((~torch.isfinite(logit)).sum())
            raise ValueError(f"the model predicted {bad} non-finite logit(s) of {logit.numel()}; refusing to score "
                             "them (check the inputs for NaN/Inf poses, speeds or sensor values)")
        prob = torch.sigmoid(logit).cpu()
        target = td.get(C.LABEL).long().cpu()
        self.probs.append(prob)
        self.targets.append(target)
        if C.TRAIL_ID in td.keys() and C.FRAME_ID in td.keys():
            for name, x in (("trail", td.get(C.TRAIL_ID)), ("frame", td.get(C.FRAME_ID))):
                self.sequence[name].append(x.cpu())
        self.bytes_sum += float(package_bytes.sum())
        self.links += float(links.sum())
        self.frames += prob.shape[0]
        self.visibility.append(self._visibility_group(td, links, prob.shape[0]))
        for m in self.modalities:
            sel_key = C.select_key(m)
            if sel_key not in td.keys(include_nested=True):
                continue
            eligible = links & td.get(C.available_key(m))
            corrupted = td.get(C.corrupted_key(m)) if C.corrupted_key(m) in td.keys(include_nested=True) \
                else torch.zeros_like(eligible)
            selected = td.get(sel_key).detach() > 0.5
            rho = td.get(C.rho_key(m)) if C.rho_key(m) in td.keys(include_nested=True) else None
            groups = [("clean", eligible & ~corrupted), ("corrupted", eligible & corrupted)]
            if C.MESSAGE_FAULT in td.keys(include_nested=True):  # a faulted message is not a clean source
                faulted = td.get(C.MESSAGE_FAULT) >= 0
                groups = [("clean", eligible & ~corrupted & ~faulted), groups[1], ("message_fault", eligible & faulted)]
            for name, group in groups:
                acc = self.accept.setdefault(name, [0.0, 0.0])
                acc[0] += float((selected & group).sum())
                acc[1] += float(group.sum())
                acc = self.accept.setdefault(f"{m}_{name}", [0.0, 0.0])
                acc[0] += float((selected & group).sum())
                acc[1] += float(group.sum())
            kind_key = C.corruption_type_key(m)
            if kind_key in td.keys(include_nested=True):  # a fault library family's own accept rate, where it occurs
                self._accept_families(m, td.get(kind_key).long(), eligible, selected)
            if rho is not None:  # does the uncertainty token tell corrupted sensors apart? (all agents)
                have = td.get(C.available_key(m)) & td.get(C.VALID)
                for name, group in (("clean", have & ~corrupted), ("corrupted", have & corrupted)):
                    acc = self.rho.setdefault((m, name), [0.0, 0.0])
                    acc[0] += float(rho[group].sum())
                    acc[1] += float(group.sum())
                kind_key = C.corruption_type_key(m)
                kind = td.get(kind_key).long() if kind_key in td.keys(include_nested=True) else \
                    torch.where(corrupted, 0, -1)
                rhos, kinds = self.rho_instances.setdefault(m, ([], []))
                rhos.append(rho[eligible].detach().float().cpu())
                kinds.append(kind[eligible].cpu())

    def _accept_families(self, m: str, kind: torch.Tensor, eligible: torch.Tensor, selected: torch.Tensor) -> None:
        """``accept_rate_<m>_<family>`` for the fault library's families (ids after the paper's types)."""
        library = eligible & (kind >= len(PAPER_TYPES[m]))
        if not bool(library.any()):
            return
        for i in kind[library].unique().tolist():
            group = eligible & (kind == i)
            acc = self.accept.setdefault(f"{m}_{CORRUPTION_TYPES[m][i]}", [0.0, 0.0])
            acc[0] += float((selected & group).sum())
            acc[1] += float(group.sum())

    @staticmethod
    def _visibility_group(td, links, frames: int) -> torch.Tensor:
        """Each frame's index in VISIBILITY_GROUPS (the grouping of
        ``a2maml.data.stats.occlusion_stats``, restricted to the ego's links); -1 for real data
        without visibility flags."""
        if not any(C.hazard_visible_key(m) in td.keys(include_nested=True) for m in C.MODALITIES):
            return torch.full((frames,), -1, dtype=torch.int8)
        seen = sees_hazard(td).cpu()
        ego = seen[:, 0]
        collab = (seen & links.bool().cpu())[:, 1:].any(1)
        return torch.where(ego, 0, torch.where(collab, 1, 2)).to(torch.int8)

    def _scored(self) -> tuple[torch.Tensor, torch.Tensor]:
        if not self.frames:
            raise ValueError("no frames were scored: the evaluation split is empty")
        return torch.cat(self.probs), torch.cat(self.targets)

    def at_threshold(self, threshold: float | None = None) -> dict[str, float]:
        """The scores that depend on where the model brakes (prob > ``threshold``; default the
        one it was built with): ADR, EIR, precision, F1, ADR per visibility group and the onset
        metrics. A score the split cannot define is NaN, not the 0 torchmetrics returns with a
        warning: recall (ADR) and F1 without a brake frame, precision without a predicted brake."""
        threshold = self.threshold if threshold is None else float(threshold)
        prob, target = self._scored()
        pred, brake = prob > threshold, target.bool()
        tp, fp, fn = int((pred & brake).sum()), int((pred & ~brake).sum()), int((~pred & brake).sum())
        nan = float("nan")
        out = {"adr": tp / (tp + fn) if tp + fn else nan,
               "eir": float((pred == brake).float().mean()),
               "precision": tp / (tp + fp) if tp + fp else nan,
               "f1": 2 * tp / (2 * tp + fp + fn) if tp + fn else nan}
        group = torch.cat(self.visibility)
        brakes = int((brake & (group >= 0)).sum())
        if brakes:
            for i, name in enumerate(VISIBILITY_GROUPS):
                n = int((brake & (group == i)).sum())
                out[f"adr_{name}"] = int((pred & brake & (group == i)).sum()) / n if n else nan
                out[f"share_{name}"] = n / brakes
        if self.sequence["trail"]:
            out.update(onset_metrics(torch.cat(self.sequence["trail"]).numpy(),
                                     torch.cat(self.sequence["frame"]).numpy(), target.numpy(), pred.numpy()))
        return out

    def rate_matched_threshold(self, split: str = "the validation split") -> float:
        """``rate_matched_threshold`` of the scored frames (``split`` names them in the error)."""
        return rate_matched_threshold(*self._scored(), split)

    def compute(self) -> dict[str, float]:
        # imported here: torchmetrics takes about 0.8 s to import (all its domains), which the
        # closed loop and the report, readers of this module's JSON helpers only, need not pay
        from torchmetrics.functional.classification import binary_auroc, binary_calibration_error

        prob, target = self._scored()
        both_classes = bool(target.any()) and not bool(target.all())
        out = self.at_threshold()
        out["auroc"] = float(binary_auroc(prob, target)) if both_classes else float("nan")
        out["ece"] = float(binary_calibration_error(prob, target, n_bins=15))
        out["package_size_kib"] = self.bytes_sum / max(self.links, 1.0) / 1024.0
        out[BYTES_PER_FRAME] = self.bytes_sum / self.frames
        out[LOG2_BYTES_PER_FRAME] = math.log2(out[BYTES_PER_FRAME]) if out[BYTES_PER_FRAME] > 0 else float("nan")
        out["frames"] = self.frames
        for name, (acc, total) in self.accept.items():
            out[f"accept_rate_{name}"] = acc / total if total else float("nan")
        for (m, name), (total, count) in self.rho.items():
            out[f"rho_{m}_{name}"] = total / count if count else float("nan")
        out.update(self._rho_auroc())
        return out

    def _rho_auroc(self) -> dict[str, float]:
        """rho_auroc_<m> (every corruption vs clean) and rho_auroc_<m>_<type> (that type vs clean);
        NaN where a group is empty. Ties count one half (torchmetrics' rule)."""
        from torchmetrics.functional.classification import binary_auroc

        out = {}
        for m, (rhos, kinds) in self.rho_instances.items():
            rho, kind = torch.cat(rhos), torch.cat(kinds)
            clean = kind < 0
            # the paper's types always (NaN where absent); a fault library family only where it occurs
            groups = {"": ~clean, **{f"_{t}": kind == i for i, t in enumerate(CORRUPTION_TYPES[m])
                                     if i < len(PAPER_TYPES[m]) or bool((kind == i).any())}}
            for suffix, bad in groups.items():
                use = clean | bad
                ok = bool(clean.any()) and bool(bad.any()) and bool(torch.isfinite(rho[use]).all())
                out[f"rho_auroc_{m}{suffix}"] = float(binary_auroc(rho[use], bad[use].long())) if ok else float("nan")
        return out


def json_metrics(result: dict) -> str:
    """A result dict as strict JSON: a metric that is undefined on this split (NaN: no clean
    collaborator to accept, one class only for an AUROC, no braking trail) is written as null, so
    no NaN is ever written as a result and any JSON reader can read the file (docs/reliability.md).
    ``trainers.report`` reads null back as "undefined"."""
    def clean(v):
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, list):
            return [clean(x) for x in v]
        return v

    return json.dumps(clean(result), indent=2, sort_keys=True, allow_nan=False)


# the text fields of a result file; any other null is an undefined metric
TEXT_FIELDS = ("note", "commit", "dataset", "fingerprint", "method", "scenario", "corruption_mode")


def read_metrics(text: str) -> dict:
    """A result file written by ``json_metrics`` (or an older one with NaN) as the dict a run
    returns: an undefined metric (null) reads as NaN, which every table and check skips."""
    d = json.loads(text)
    if not isinstance(d, dict):
        return d
    return {k: float("nan") if v is None and k not in TEXT_FIELDS else v for k, v in d.items()}

