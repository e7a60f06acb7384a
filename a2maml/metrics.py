"""Evaluation metrics (paper Sec. 4.2) plus calibration, communication and selection diagnostics.

* ADR  - accident detection rate: recall on frames where the expert brakes.
* EIR  - expert imitation rate: accuracy of the predicted brake over all frames.
* precision, F1, AUROC, ECE (15 bins): torchmetrics.
* package_size_kib - KiB the ego receives per in-range collaborator per frame
  (everything the receiver needs: tokens, handshakes, features, variances).
* accept_rate_clean / accept_rate_corrupted - how often an eligible collaborator
  modality was selected when clean / corrupted (ground-truth flags, diagnostics only);
  accept_rate_<m>_clean / accept_rate_<m>_corrupted the same per modality.
* adr_ego_sees / adr_only_collaborators_see / adr_nobody_sees - ADR on the brake
  frames where the ego's sensors hit the hazard, where only a linked collaborator's
  do, and where nobody's do (ground-truth visibility, diagnostics only): the middle
  group is where collaboration can help, and ``share_*`` says how large each group is.
* rho_<m>_clean / rho_<m>_corrupted - mean uncertainty token of clean and corrupted
  sensors (methods that compute rho): whether u tells broken sensors apart.
* rho_auroc_<m> / rho_auroc_<m>_<type> - AUROC of rho for telling corrupted from clean
  collaborator instances (linked, holding m), over all corruptions and per corruption type
  (issue 15): 1 = every broken sensor gets a higher token than every clean one.
* adr_onset, trail_detect, detect_lead - onset metrics (issue 16), see ``onset_metrics``:
  frame-level ADR is dominated by frames deep inside a brake episode, where the ego's own
  slowing says "braking"; these look at the start of each episode.
"""
from __future__ import annotations

import json
import math

import torch
from tensordict import TensorDictBase

from . import contract as C
from .data.corruption import CORRUPTION_TYPES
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


VISIBILITY_GROUPS = ("ego_sees", "only_collaborators_see", "nobody_sees")


class EvalMetrics:
    """Accumulates over batches; ``compute()`` returns plain floats."""

    def __init__(self, modalities, threshold: float = 0.5):
        # imported here: torchmetrics takes about 0.8 s to import (all its domains), which the
        # closed loop and the report, readers of this module's JSON helpers only, need not pay
        from torchmetrics.classification import (BinaryAccuracy, BinaryAUROC, BinaryCalibrationError,
                                                 BinaryF1Score, BinaryPrecision, BinaryRecall)

        self.modalities = list(modalities)
        self.threshold = threshold
        kw = dict(threshold=threshold)
        self.scores = {
            "adr": BinaryRecall(**kw),
            "eir": BinaryAccuracy(**kw),
            "precision": BinaryPrecision(**kw),
            "f1": BinaryF1Score(**kw),
            "auroc": BinaryAUROC(),
            "ece": BinaryCalibrationError(n_bins=15),
        }
        self.bytes_sum = 0.0
        self.links = 0.0
        self.accept = {"clean": [0.0, 0.0], "corrupted": [0.0, 0.0]}  # [accepted, eligible]
        self.frames = 0
        self.rho = {}  # (modality, clean|corrupted) -> [sum, count]
        self.rho_instances = {}  # modality -> lists of (rho, corruption type; -1 clean) of collaborator instances
        self.by_visibility = {g: [0.0, 0.0] for g in VISIBILITY_GROUPS}  # [detected, brake frames]
        self.sequence = {"trail": [], "frame": [], "label": [], "pred": []}  # for the onset metrics
        self.counts = {"brake": 0, "no_brake": 0, "predicted_brake": 0}  # which scores are defined

    @torch.no_grad()
    def update(self, td: TensorDictBase, package_bytes: torch.Tensor | None = None,
               links: torch.Tensor | None = None) -> None:
        """One forward pass's output; the package and link accounting come from its keys
        (C.PACKAGE_BYTES, C.LINK, written by every method) unless given."""
        package_bytes = td.get(C.PACKAGE_BYTES) if package_bytes is None else package_bytes
        links = td.get(C.LINK) if links is None else links
        logit = td.get(C.LOGIT).float()
        if not bool(torch.isfinite(logit).all()):
            # a NaN or Inf prediction is a broken model or input, never a score (issue 12, M12):
            # torchmetrics would rank NaN logits as AUROC 1.0
            bad = int((~torch.isfinite(logit)).sum())
            raise ValueError(f"the model predicted {bad} non-finite logit(s) of {logit.numel()}; refusing to score "
                             "them (check the inputs for NaN/Inf poses, speeds or sensor values)")
        prob = torch.sigmoid(logit).cpu()
        target = td.get(C.LABEL).long().cpu()
        for metric in self.scores.values():
            metric.update(prob, target)
        brake = int(target.sum())
        self.counts["brake"] += brake
        self.counts["no_brake"] += target.numel() - brake
        self.counts["predicted_brake"] += int((prob > self.threshold).sum())
        if C.TRAIL_ID in td.keys() and C.FRAME_ID in td.keys():
            for name, x in (("trail", td.get(C.TRAIL_ID)), ("frame", td.get(C.FRAME_ID)), ("label", target),
                            ("pred", prob > self.threshold)):
                self.sequence[name].append(x.cpu())
        self.bytes_sum += float(package_bytes.sum())
        self.links += float(links.sum())
        self.frames += prob.shape[0]
        self._update_visibility(td, prob > self.threshold, target.bool(), links)  # torchmetrics' rule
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

    def _update_visibility(self, td, detected, brake, links) -> None:
        """The grouping of ``a2maml.data.stats.occlusion_stats``, restricted to the ego's links."""
        if not any(C.hazard_visible_key(m) in td.keys(include_nested=True) for m in C.MODALITIES):
            return  # real data without visibility flags
        seen = sees_hazard(td).cpu()
        ego = seen[:, 0]
        collab = (seen & links.bool().cpu())[:, 1:].any(1)
        groups = {"ego_sees": ego, "only_collaborators_see": ~ego & collab, "nobody_sees": ~ego & ~collab}
        for name, group in groups.items():
            self.by_visibility[name][0] += float((detected & brake & group).sum())
            self.by_visibility[name][1] += float((brake & group).sum())

    def undefined_scores(self) -> set[str]:
        """The scores this split cannot define, reported as NaN (written as null) instead of the 0
        torchmetrics returns with a warning: recall (ADR) and F1 without a brake frame, AUROC
        without both classes, precision without a predicted brake."""
        n = self.counts
        out = set()
        if not n["brake"]:
            out |= {"adr", "f1", "auroc"}
        if not n["no_brake"]:
            out.add("auroc")
        if not n["predicted_brake"]:
            out.add("precision")
        return out

    def compute(self) -> dict[str, float]:
        if not self.frames:
            raise ValueError("no frames were scored: the evaluation split is empty")
        undefined = self.undefined_scores()
        out = {name: float("nan") if name in undefined else float(metric.compute())
               for name, metric in self.scores.items()}
        out["package_size_kib"] = self.bytes_sum / max(self.links, 1.0) / 1024.0
        out["frames"] = self.frames
        for name, (acc, total) in self.accept.items():
            out[f"accept_rate_{name}"] = acc / total if total else float("nan")
        brakes = sum(n for _, n in self.by_visibility.values())
        for name, (hit, n) in self.by_visibility.items():
            if brakes:
                out[f"adr_{name}"] = hit / n if n else float("nan")
                out[f"share_{name}"] = n / brakes
        for (m, name), (total, count) in self.rho.items():
            out[f"rho_{m}_{name}"] = total / count if count else float("nan")
        out.update(self._rho_auroc())
        if self.sequence["trail"]:
            out.update(onset_metrics(*(torch.cat(self.sequence[k]).numpy() for k in ("trail", "frame", "label", "pred"))))
        return out

    def _rho_auroc(self) -> dict[str, float]:
        """rho_auroc_<m> (every corruption vs clean) and rho_auroc_<m>_<type> (that type vs clean);
        NaN where a group is empty. Ties count one half (torchmetrics' rule)."""
        from torchmetrics.functional.classification import binary_auroc

        out = {}
        for m, (rhos, kinds) in self.rho_instances.items():
            rho, kind = torch.cat(rhos), torch.cat(kinds)
            clean = kind < 0
            groups = {"": ~clean, **{f"_{t}": kind == i for i, t in enumerate(CORRUPTION_TYPES[m])}}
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

