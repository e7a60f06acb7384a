"""The training objective as modules: each term reads named keys of the batch after a
method's pipeline and writes its ``loss_*`` entries (TorchRL's LossModule convention; the trainer
sums them). A method builds its terms once, with every weight fixed at construction, so the batch
flows one way: storage -> corruption -> pipeline -> objective and metrics.

    TaskLoss                      the brake BCE (paper Eq. 8, first term), class weight fixed here
    HazardProbeLoss               auxiliary perception loss (not in the paper; method.hazard_weight)
    HazardMapLoss                 its dense form: which LiDAR map cells hold the hazard's returns
                                  (not in the paper; method.hazard_map_weight)
    Eq8Uncertainty                Eq. 8's uncertainty term, made well-posed: u + exp(-u) - 1
    EvidenceUncertainty           a per-source information bottleneck (uncertainty_objective=evidence)
    FeatureNLLUncertainty         u predicts how far corruption moved f (the default)
    CommunicationLoss             the bandwidth price of what the policy accepts (not in the paper)
    SelectionSupervisionLoss      pi_theta learns the oracle's choice from the tokens (not in the paper)

docs/method.md derives each; the uncertainty terms are chosen by ``method.uncertainty_objective``
from ``UNCERTAINTY_OBJECTIVES``.
"""
from __future__ import annotations

import math
from contextlib import contextmanager, nullcontext
from typing import Sequence

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from . import contract as C
from .models import equations as eq
from .models.encoders import grid_cell_index
from .models import stages as S
from .modalities.lidar import to_ego_frame


class LossTerm(TensorDictModuleBase):
    """One term of the objective: ``forward(td)`` returns a TensorDict of its ``out_keys`` (scalars)."""

    in_keys: list
    out_keys: list


class TaskLoss(LossTerm):
    """BCE of the brake logit against the expert's label; ``brake_weight`` (None = 1) weighs brake
    frames (``trainer.class_balance``). A buffer that is never saved: the run's fingerprint covers
    it, and a rebuilt model for evaluation needs none."""

    def __init__(self, brake_weight: torch.Tensor | float | None = None):
        super().__init__()
        self.register_buffer("brake_weight", None if brake_weight is None else torch.as_tensor(
            brake_weight, dtype=torch.float32), persistent=False)
        self.in_keys = [C.LOGIT, C.LABEL]
        self.out_keys = ["loss_task"]

    def forward(self, td: TensorDictBase) -> TensorDict:
        logit = td.get(C.LOGIT).float()
        task = F.binary_cross_entropy_with_logits(logit, td.get(C.LABEL).float(), pos_weight=self.brake_weight)
        return TensorDict({"loss_task": task}, batch_size=[])


class HazardProbeLoss(LossTerm):
    """weight x mean BCE of a linear probe per modality over the sources that hold the modality and
    are not corrupted: does this source's feature f_{i,m} say that its own sensor hits the hazard?
    (target: the ``hazard_visible`` diagnostic; a corrupted sensor's flag describes the clean scan,
    so those sources are left out). Read only by the objective, never by the forward pass."""

    def __init__(self, feature_sizes: dict[str, int], weight: float):
        super().__init__()
        self.weight = weight
        self.probe = nn.ModuleDict({m: nn.Linear(d, 1) for m, d in feature_sizes.items()})
        mods = list(feature_sizes)
        self.in_keys = [k for m in mods for k in (C.feature_key(m), C.available_key(m), C.hazard_visible_key(m))]
        self.in_keys += [C.VALID]
        self.out_keys = ["loss_hazard"]

    def forward(self, td: TensorDictBase) -> TensorDict:
        total, count = 0.0, 0.0
        for m, probe in self.probe.items():  # M <= 2, and the feature sizes differ (a vector, a map)
            key = C.hazard_visible_key(m)
            if key not in td.keys(include_nested=True):
                raise KeyError(f"method.hazard_weight > 0 trains on {key!r}, which this batch lacks (the simulator "
                               "writes it; recorded data without it cannot use the auxiliary loss)")
            use = (td.get(C.available_key(m)) & td.get(C.VALID)).float()
            if C.corrupted_key(m) in td.keys(include_nested=True):
                use = use * (~td.get(C.corrupted_key(m))).float()
            logit = probe(td.get(C.feature_key(m)).float()).squeeze(-1)  # [B, A]
            bce = F.binary_cross_entropy_with_logits(logit, td.get(key).float(), reduction="none")
            total = total + (bce * use).sum()
            count = count + use.sum()
        return TensorDict({"loss_hazard": self.weight * (total / max(float(count), 1.0))}, batch_size=[])


def hazard_cells(points: torch.Tensor, hit: torch.Tensor, extent: Sequence[float], map_shape: Sequence[int]) -> torch.Tensor:
    """[N, h, w] float 0/1: the cells of a map of ``map_shape`` cells over the ego-centred grid
    ``extent`` (x_min, x_max, y_min, y_max, metres) that hold at least one return flagged in ``hit``
    [N, P] (points [N, P, 3] in the ego frame, metres). Rows run along x, columns along y, as in
    ``a2maml.models.encoders.rasterise_bev``; returns outside the grid are dropped."""
    x0, x1, y0, y1 = (float(v) for v in extent)
    h, w = int(map_shape[0]), int(map_shape[1])
    n = points.shape[0]
    flat, inside = grid_cell_index(points, hit, (x0, y0), ((x1 - x0) / h, (y1 - y0) / w), (h, w))
    cells = torch.zeros(n * h * w + 1, device=points.device)
    cells[torch.where(inside, flat, n * h * w).flatten()] = 1.0  # a return outside or not a hit: the last bin
    return cells[:-1].view(n, h, w)


class HazardMapLoss(LossTerm):
    """weight x balanced BCE of a 1x1-convolution probe on each source's LiDAR f map: which cells of
    the ego-centred grid hold returns of that source's own scan that hit the hazard (the
    ``C.LIDAR_HAZARD_HIT`` flags of the returns the model got, so after corruption: a dropped return
    is no target, and a blacked-out scan has none). Not in the paper: the dense form of
    ``HazardProbeLoss``, which docs/method.md names as the next remedy at the intersections, where
    *where* the hazard is decides the label, not *whether* a sensor sees it. Positive and negative
    cells weigh half each (a car fills one or two of the map's cells; a batch without a hit has the
    negative half only). Read only by the objective, never by the forward pass; the same term for
    every method on the map encoder."""

    def __init__(self, map_shape: Sequence[int], extent: Sequence[float], weight: float):
        super().__init__()
        self.weight = weight
        self.map_shape = tuple(int(v) for v in map_shape)  # (C, h, w)
        self.extent = tuple(float(v) for v in extent)
        self.probe = nn.Conv2d(self.map_shape[0], 1, 1)
        self.in_keys = [C.feature_key("lidar"), C.LIDAR_POINTS, C.LIDAR_MASK, C.POSE, C.available_key("lidar"),
                        C.VALID, C.LIDAR_HAZARD_HIT]
        self.out_keys = ["loss_hazard_map"]

    def forward(self, td: TensorDictBase) -> TensorDict:
        if C.LIDAR_HAZARD_HIT not in td.keys(include_nested=True):
            raise KeyError(f"method.hazard_map_weight > 0 trains on {C.LIDAR_HAZARD_HIT!r}, which this batch lacks "
                           "(the built-in simulator writes it; a dataset generated before it, or recorded data, "
                           "cannot use the hazard map loss: train with method.hazard_map_weight=0)")
        feature = td.get(C.feature_key("lidar"))
        rows = (td.get(C.available_key("lidar")) & td.get(C.VALID)).flatten().nonzero().squeeze(1)
        if not len(rows):  # no scan in the batch: nothing to supervise (a zero that keeps the graph)
            return TensorDict({"loss_hazard_map": feature.sum() * 0.0}, batch_size=[])
        flat = lambda key: td.get(key).flatten(0, 1)[rows]
        points = to_ego_frame(torch.nan_to_num(flat(C.LIDAR_POINTS).float()), flat(C.POSE).float())
        target = hazard_cells(points, flat(C.LIDAR_HAZARD_HIT) & flat(C.LIDAR_MASK), self.extent, self.map_shape[1:])
        logit = self.probe(feature.flatten(0, 1)[rows].float().view(-1, *self.map_shape)).squeeze(1)
        bce = F.binary_cross_entropy_with_logits(logit, target, reduction="none")
        hit = target > 0.5
        halves = [bce[part].mean() for part in (hit, ~hit) if bool(part.any())]
        return TensorDict({"loss_hazard_map": self.weight * sum(halves) / len(halves)}, batch_size=[])


class _Uncertainty(LossTerm):
    """An uncertainty term: lambda x the mean over available (agent, modality) sources of a
    per-source value of f and u (``per_source`` -> [B, A, M])."""

    def __init__(self, modalities: Sequence[str], weight: float):
        super().__init__()
        self.modalities = list(modalities)
        self.weight = weight
        self.in_keys = [k for m in self.modalities for k in (C.feature_key(m), C.log_var_key(m), C.available_key(m))]
        self.in_keys += [C.VALID]
        self.out_keys = ["loss_uncertainty"]

    def features(self, td):
        return ([td.get(C.feature_key(m)).float() for m in self.modalities],  # [B, A, D_m] each
                [td.get(C.log_var_key(m)).float() for m in self.modalities])

    def per_source(self, td, fs, us, avail) -> torch.Tensor:
        raise NotImplementedError

    def forward(self, td: TensorDictBase) -> TensorDict:
        fs, us = self.features(td)
        avail = S.eligible_sources(td, self.modalities).float()  # [B, A, M]
        count = avail.sum().clamp_min(1.0)
        out = TensorDict({}, batch_size=[])
        per_source = self.per_source(td, fs, us, avail, out)
        out["loss_uncertainty"] = self.weight * (per_source * avail).sum() / count
        return out


class Eq8Uncertainty(_Uncertainty):
    """``eq8``: lambda x mean(u + exp(-u) - 1). The paper's sum of u alone is unbounded below;
    adding the precision exp(-u) gives a regulariser with its minimum at u = 0 that still grows
    like u for large u (docs/method.md)."""

    def per_source(self, td, fs, us, avail, out):
        return torch.stack([(u + torch.exp(-u) - 1).mean(-1) for u in us], -1)


class EvidenceUncertainty(_Uncertainty):
    """``evidence``: loss_evidence + lambda x KL. Each available source (agent, modality) predicts
    the ego's brake on its own from a sample f + exp(u/2) eps through a linear read-out, and pays
    KL(N(f, e^u) || N(0, 1)) = 0.5 (f^2 + e^u - u - 1): a variational information bottleneck per
    source. A source whose input carries nothing about the decision (a blacked-out camera) costs
    least at the prior, u = 0; an informative one buys a lower u (docs/method.md)."""

    def __init__(self, modalities: Sequence[str], weight: float, feature_sizes: dict[str, int]):
        super().__init__(modalities, weight)
        # one linear read-out per modality: what a single source's feature says about the ego's brake
        self.readout = nn.ParameterList([nn.Parameter(torch.zeros(feature_sizes[m])) for m in self.modalities])
        self.bias = nn.Parameter(torch.zeros(len(self.modalities)))
        self.in_keys = self.in_keys + [C.LABEL]
        self.out_keys = ["loss_evidence", "loss_uncertainty"]

    def per_source(self, td, fs, us, avail, out):
        samples = [f + torch.exp(0.5 * u) * torch.randn_like(f) if self.training else f for f, u in zip(fs, us)]
        logit = torch.stack([x @ w for x, w in zip(samples, self.readout)], -1) + self.bias
        target = td.get(C.LABEL).float()[:, None, None].expand_as(logit)
        bce = F.binary_cross_entropy_with_logits(logit, target, reduction="none")
        out["loss_evidence"] = (bce * avail).sum() / avail.sum().clamp_min(1.0)
        return torch.stack([0.5 * (f.square() + torch.exp(u) - u - 1).mean(-1) for f, u in zip(fs, us)], -1)


class FeatureNLLUncertainty(_Uncertainty):
    """``feature_nll`` (the default): lambda x mean of eq.feature_nll, the Gaussian NLL
    under u of the feature the same encoders give the uncorrupted input (``C.CLEAN``, the trainer's
    copy taken before the corruption), relative to the clean features' spread (``clean_spread``).
    The encoders are the method's own (held by reference, not registered twice); their clean pass
    runs without gradient. Outside training, without a clean copy, the error is 0 (the term reduces
    to mean(u)); a training batch without the copy is refused."""

    # own: the clean pass's own BatchNorm statistics; shared: the training pass's (SharedBatchStats);
    # exact: own, but a source the corruption stage left untouched is its own target (error 0), so
    # u never learns the BatchNorm coupling between the two passes, only what corruption does
    CLEAN_PASS_NORMS = ("own", "shared", "exact")

    # all: the clean pass encodes every source; needed: only the sources whose target it gives, i.e.
    # with exact the ones the corruption stage touched (a third of the training step at p = 0.3),
    # with own or shared every source (the same as all)
    CLEAN_PASS_SOURCES = ("all", "needed")

    def __init__(self, modalities: Sequence[str], weight: float, encoders: Sequence[nn.Module],
                 clean_pass_norm: str = "own", clean_pass_sources: str = "all", beta: float = 0.0):
        super().__init__(modalities, weight)
        if not (isinstance(beta, (int, float)) and 0.0 <= float(beta) <= 1.0):
            raise ValueError(f"method.uncertainty_beta={beta!r}: beta-NLL's exponent must be a number in [0, 1]")
        self.beta = float(beta)
        if clean_pass_norm not in self.CLEAN_PASS_NORMS:
            raise ValueError(f"method.clean_pass_norm={clean_pass_norm!r}; choose from {list(self.CLEAN_PASS_NORMS)}")
        if clean_pass_sources not in self.CLEAN_PASS_SOURCES:
            raise ValueError(f"method.clean_pass_sources={clean_pass_sources!r}; choose from {list(self.CLEAN_PASS_SOURCES)}")
        self.corrupted_only = clean_pass_sources == "needed" and clean_pass_norm == "exact"
        # per source, how far the corruption moved f: the target of method.selection_target=feature_error
        self.writes = [C.feature_error_key(m) for m in self.modalities]
        self._encoders = tuple(encoders)  # a tuple: not submodules (they live in the pipeline)
        self.in_keys = self.in_keys + [C.CLEAN] + [k for e in self._encoders for k in e.in_keys]
        self.needs_clean_inputs = True
        self._stats = SharedBatchStats(self._encoders) if clean_pass_norm == "shared" else None
        self.exact_untouched = clean_pass_norm == "exact"
        if self.exact_untouched:
            self.in_keys = self.in_keys + [C.corrupted_key(m) for m in self.modalities]

    def clean_features(self, td: TensorDictBase, only: torch.Tensor | None = None) -> list[torch.Tensor]:
        """f of every agent per modality on the uncorrupted input, without gradient. ``only``
        [B, A, M] bool: encode just those sources (the others get the encoder's f = 0 of a
        missing input), so the BatchNorm statistics are those of the encoded sources."""
        if C.CLEAN not in td.keys():
            if self.training:
                raise KeyError(f"method.uncertainty_objective=feature_nll trains on the batch's clean sensor copy "
                               f"{C.CLEAN!r} (trainers.trainer.clean_sensor_copy), which this batch lacks")
            return [td.get(C.feature_key(m)).detach() for m in self.modalities]
        agents = td.get(C.AGENTS).copy()  # shallow: only the sensor subtrees are replaced
        agents.update(td.get(C.CLEAN))
        if only is not None:
            for i, m in enumerate(self.modalities):
                sub = agents.get(m).copy()  # a new subtree: the batch's own entries stay as they are
                key = C.available_key(m)[2:]
                sub.set(key, sub.get(key) & only[..., i])
                agents.set(m, sub)
        clean = td.exclude(C.CLEAN, C.AGENTS)
        clean.set(C.AGENTS, agents)
        with torch.no_grad(), (self._stats.replay() if self._stats is not None and self.training else nullcontext()):
            for encoder in self._encoders:
                clean = encoder(clean)
        return [clean.get(C.feature_key(m)) for m in self.modalities]

    def per_source(self, td, fs, us, avail, out):
        have = [avail[..., i] > 0 for i in range(len(fs))]
        exact = self.exact_untouched and C.CLEAN in td.keys()
        hit = S.corrupted_sources(td, self.modalities) if exact else None  # the corruption stage's flags [B, A, M]
        clean = self.clean_features(td, only=hit if self.corrupted_only else None)
        targets = clean
        if exact:
            targets = [torch.where(hit[..., i, None], t.to(f.dtype), f.detach()) for i, (t, f) in enumerate(zip(clean, fs))]
        # the spread: of the clean pass, or, where it encoded only the corrupted sources, of the targets
        spreads = [clean_spread(c, h) for c, h in zip(targets if self.corrupted_only else clean, have)]
        for m, f, target, spread in zip(self.modalities, fs, targets, spreads):
            td.set(C.feature_error_key(m), ((f.detach() - target.to(f.dtype)).square() / spread).mean(-1))
        return torch.stack([eq.feature_nll(u, f, target, spread, self.beta)
                            for f, u, target, spread in zip(fs, us, targets, spreads)], -1)


class SharedBatchStats:
    """``method.clean_pass_norm=shared``: the clean pass of feature_nll normalises with the batch
    statistics of the training forward pass it is compared with. With its own statistics
    (``own``) a BatchNorm layer normalises the clean batch differently from the corrupted one
    (a blacked-out image in the batch shifts every image's features), so even an untouched
    source shows a feature error, and u learns that coupling as well as the corruption. Each
    BatchNorm of the encoders records the mean and (biased) variance of its last training
    input; ``replay()`` runs the clean pass in evaluation mode on exactly those statistics and
    puts the running statistics back after, so the clean pass does not move them either."""

    def __init__(self, encoders: Sequence[nn.Module]):
        self.layers = [m for e in encoders for m in e.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
        self.seen: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}
        self._replaying = False
        for layer in self.layers:
            layer.register_forward_pre_hook(self._record)

    def _record(self, layer, inputs):
        if layer.training and not self._replaying:
            x = inputs[0].detach()
            dims = [d for d in range(x.dim()) if d != 1]
            self.seen[id(layer)] = (x.mean(dims), x.var(dims, unbiased=False))

    @contextmanager
    def replay(self):
        # the buffers are swapped, never written: the training pass's graph holds the running
        # statistics for its backward, and an in-place write would invalidate it
        saved = [(layer.training, layer.running_mean, layer.running_var) for layer in self.layers]
        self._replaying = True
        try:
            for layer in self.layers:
                if id(layer) not in self.seen:
                    raise RuntimeError("method.clean_pass_norm=shared: the clean pass ran before the training pass")
                layer.running_mean, layer.running_var = self.seen[id(layer)]
                layer.eval()
            yield
        finally:
            for layer, (training, mean, var) in zip(self.layers, saved):
                layer.running_mean, layer.running_var = mean, var
                layer.train(training)
            self._replaying = False


def clean_spread(f_clean: torch.Tensor, have: torch.Tensor) -> torch.Tensor:
    """The feature_nll scale: the variance of the clean features over the batch's sources holding
    the modality (mean over channels), detached; 1 when fewer than two sources hold it."""
    x = f_clean[have]
    if x.shape[0] < 2:
        return torch.ones((), device=f_clean.device)
    return x.var(0).mean().detach().clamp_min(1e-8)


UNCERTAINTY_OBJECTIVES = {"eq8": Eq8Uncertainty, "evidence": EvidenceUncertainty,
                          "feature_nll": FeatureNLLUncertainty}


class CommunicationLoss(LossTerm):
    """weight x E[KiB received per link] under the policy's accept probabilities (differentiable in
    theta). The paper's Eq. 8 has no bandwidth term, and without one nothing asks the policy to
    reject: trained policies accepted every modality (docs/method.md). Each accepted modality is
    priced at its bytes (``bytes_per_modality`` [M]). ``active`` is False while the policy warms up
    (it then accepts everything and pays nothing; A2MAML.set_epoch)."""

    def __init__(self, modalities: Sequence[str], weight: float, bytes_per_modality: torch.Tensor):
        super().__init__()
        self.modalities = list(modalities)
        self.weight = weight
        self.register_buffer("bytes_per_modality", bytes_per_modality.float(), persistent=False)
        self.active = True
        self.in_keys = [C.accept_prob_key(m) for m in self.modalities] + [C.available_key(m) for m in self.modalities]
        self.in_keys += [C.VALID, C.IN_RANGE]
        self.out_keys = ["loss_communication"]

    def expected_kib_per_link(self, td: TensorDictBase) -> torch.Tensor:
        link = S.collaborator_links(td)
        eligible = S.eligible(td, self.modalities) & link[..., None]  # [B, A, M]
        prob = S.stack_keys(td, [C.accept_prob_key(m) for m in self.modalities])
        kib = (prob * eligible * self.bytes_per_modality.to(prob.device)).sum(-1) / 1024
        return kib.sum() / link.sum().clamp_min(1)

    def forward(self, td: TensorDictBase) -> TensorDict:
        if not self.active:
            return TensorDict({}, batch_size=[])
        return TensorDict({"loss_communication": self.weight * self.expected_kib_per_link(td)}, batch_size=[])


class SelectionSupervisionLoss(LossTerm):
    """weight x eq.selection_supervision over the eligible collaborator links: pi_theta is taught to
    accept a source exactly when the corruption stage left it clean (``C.corrupted_key``, which
    the trainer's on-the-fly corruption writes for every training batch; a batch without the
    flags counts as clean, as for OracleSelection). Not in the paper. Its reason: the
    straight-through gradient barely reaches the policy, because inverse-variance fusion already
    gives a broken source (high u) almost no weight, so accepting or rejecting it changes the task
    loss by nearly nothing, and trained policies accepted corrupted and clean sources alike
    (docs/method.md). The flags are read by this loss only, never by the forward pass, and only
    the policy learns from them: it is applied to the detached tokens, so u keeps learning from
    its own objective alone (rho_auroc still measures that, not the flags)."""

    # what "reject" means: "corrupted", the corruption stage's flags (the oracle's choice), or
    # "feature_error", the corruption moved the feature further than ``error_threshold`` times the
    # clean features' spread (feature_nll's error, C.feature_error_key): a source that is broken but
    # still informative (a scan with some rays dropped) is then taught to be accepted
    TARGETS = ("corrupted", "feature_error")

    def __init__(self, modalities: Sequence[str], weight: float, policy: nn.Module, balanced: bool = False,
                 target: str = "corrupted", error_threshold: float = 1.0):
        super().__init__()
        if target not in self.TARGETS:
            raise ValueError(f"method.selection_target={target!r}; choose from {list(self.TARGETS)}")
        if not (math.isfinite(float(error_threshold)) and float(error_threshold) > 0):
            raise ValueError(f"method.selection_error_threshold must be a finite number > 0, got {error_threshold!r}")
        self.modalities = list(modalities)
        self.weight = weight
        self.balanced = balanced  # clean and corrupted sources weigh half each (eq.selection_supervision)
        self.target, self.error_threshold = target, float(error_threshold)
        self._policy = (policy,)  # a tuple: not a submodule (it lives in the pipeline)
        self.in_keys = [k for m in self.modalities for k in (C.rho_key(m), C.available_key(m))]
        self.in_keys += [C.VALID, C.IN_RANGE]
        if target == "feature_error":
            self.in_keys += [C.feature_error_key(m) for m in self.modalities]
        self.out_keys = ["loss_selection"]

    def rejected(self, td: TensorDictBase) -> torch.Tensor:
        """[B, A, M] bool: the sources the policy is taught to reject."""
        if self.target == "corrupted":
            return S.corrupted_sources(td, self.modalities)
        return S.stack_keys(td, [C.feature_error_key(m) for m in self.modalities]) > self.error_threshold

    def forward(self, td: TensorDictBase) -> TensorDict:
        links = S.eligible(td, self.modalities) & S.collaborator_links(td)[..., None]  # [B, A, M]
        rho = S.stack_keys(td, [C.rho_key(m) for m in self.modalities]).detach()
        prob = self._policy[0].logits(rho).softmax(-1)[..., 1]  # Eq. 3 on the tokens, as the forward pass
        loss = eq.selection_supervision(prob, self.rejected(td), links.to(prob.dtype), balanced=self.balanced)
        return TensorDict({"loss_selection": self.weight * loss}, batch_size=[])


class Objective(nn.Module):
    """A method's loss terms by name; ``forward(td)`` -> TensorDict of every term's ``loss_*``."""

    def __init__(self, terms: dict[str, LossTerm]):
        super().__init__()
        self.terms = nn.ModuleDict(terms)

    def add(self, name: str, term: LossTerm) -> None:
        if name in self.terms:
            raise ValueError(f"loss term {name!r} added twice")
        self.terms[name] = term

    @property
    def in_keys(self) -> list:
        """What the terms read from the model's output: not what an earlier term writes (``writes``),
        as for a TensorDictSequential."""
        keys, written = [], set()
        for term in self.terms.values():
            keys += [k for k in term.in_keys if k not in written]
            written.update(getattr(term, "writes", ()))
        return list(dict.fromkeys(keys))

    @property
    def needs_clean_inputs(self) -> bool:
        return any(getattr(t, "needs_clean_inputs", False) for t in self.terms.values())

    def forward(self, td: TensorDictBase) -> TensorDict:
        out = TensorDict({}, batch_size=[])
        for term in self.terms.values():  # a handful of terms, each batched
            out.update(term(td))
        return out


def check_weight(name: str, value) -> float:
    """A loss weight: a finite number >= 0, or a clear error naming the config key."""
    value = float(value)
    if not (value >= 0.0 and math.isfinite(value)):
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
    return value
