"""The stages of A2MAML as TensorDictModules over the data contract (docs/data.md).

Every stage reads and writes named nested keys and is batched over agents
(dimension 1 of the ``"agents"`` group) and, after encoding, over modalities
(a stacked dimension M): one forward pass serves any number of collaborators
and any subset of modalities. Equation numbers refer to the paper
(../docs/method.md has the derivations and the choices made where it is silent).

Pipeline of the full method::

    GaussianEncoder(rgb), GaussianEncoder(lidar)      Eq. 2   -> ("agents", m, "feature"|"log_var")
    UncertaintyToken                                   Sec 3.2 -> ("agents", m, "rho")
    SelectionPolicy  (or AcceptAll / EgoOnly)          Eq. 3-5 -> ("agents", m, "select")
    BayesianAggregation (or ConcatAggregation)         Eq. 6-7 -> ("fused", m, "feature"|"log_var"|"present")
    ModalityFusion                                     Sec 3.2 -> ("fused", "embedding")
    PredictionHead                                              -> "logit"
"""
from __future__ import annotations

from typing import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from .. import contract as C
from .. import modalities as M
from ..hashing import hashed_uniform
from ..modalities.lidar import to_ego_frame  # noqa: F401  (re-exported: the stages' geometry)
from . import equations as eq
from .encoders import GaussianHead, GaussianMapHead


def stack_keys(td: TensorDictBase, keys, dim: int = 2) -> torch.Tensor:
    """The modality axis in: one key per modality -> a tensor with M at ``dim``
    ([B, A, M, ...] for per-agent keys at the default dim 2, [B, M, ...] with dim=1)."""
    return torch.stack([td.get(k) for k in keys], dim=dim)


def unstack_keys(td: TensorDictBase, keys, x: torch.Tensor, dim: int = 2) -> TensorDictBase:
    """The modality axis out, the inverse of ``stack_keys``: slice ``dim`` of ``x`` into one key each."""
    for k, xi in zip(keys, x.unbind(dim)):  # M <= a few key writes, no compute
        td.set(k, xi)
    return td


class Stage(TensorDictModuleBase):
    """A TensorDictModule with explicit in_keys/out_keys and a typed forward on tensors."""

    in_keys: list
    out_keys: list


# ------------------------------------------------------------------ Eq. 2: encoding
class GaussianEncoder(Stage):
    """Stochastic local encoding, Eq. 2: (f_{i,m}, u_{i,m}) = E_m(x_{i,m}) for every agent at once.

    The backbone runs only on the (frame, agent) instances that hold this
    modality; padded or missing instances get f = 0 and u = +bound (maximally
    uncertain). An instance whose input holds NaN or Inf is treated the same
    way: its input is zeroed and its u set to +bound, so a broken sensor can
    never turn the output into NaN and is weighted ~exp(-bound) in fusion.
    While training, ``sample=True`` draws the "stochastic estimate"
    f + exp(u / 2) * eps; evaluation always uses the mean.

    ``ego_frame=True`` (LiDAR only) moves every agent's returns into the ego
    frame with ("agents", "pose") before encoding, p_ego = R(yaw_i) p_i + t_i,
    as Coopernaut does before it aggregates shared points: a feature then
    describes the same place whichever agent saw it, which is what makes an
    elementwise average over agents (Eq. 6) meaningful (docs/method.md).

    A map backbone (``bev``) gives f and u as maps [C, h, w] on the ego-centred grid,
    stored flattened ([B, A, C*h*w], ``map_shape`` = (C, h, w)): then Eq. 6-7 fuse cell by
    cell and rho is u's global average pool, as the paper describes u ("variance map").

    ``dropout`` > 0 (``encoder.dropout``): dropout on the backbone's output before the head, active
    while training, and in evaluation only where a2maml/mc_dropout.py switches it on for its
    stochastic passes; 0 builds no layer, so such a model's numbers are those of one without the option.
    """

    def __init__(self, modality: str, backbone: nn.Module, feature_dim: int, bound: float,
                 sample: bool = False, settings=None, ego_frame: bool = False, map_channels: int = 8,
                 dropout: float = 0.0):
        super().__init__()
        if isinstance(dropout, bool) or not isinstance(dropout, (int, float)) or not 0.0 <= dropout < 1.0:
            raise ValueError(f"encoder.dropout must be a probability in [0, 1), got {dropout!r}")
        self.dropout = nn.Dropout(float(dropout)) if dropout > 0 else None
        self.unit = M.modality(modality)  # the modality's raw keys and input preparation
        self.modality = modality
        # the modality's encoder settings (encoder.<modality>); tests may leave them at the defaults
        self.settings = settings if settings is not None else self.unit.config_cls(
            backbone=getattr(backbone, "name", type(backbone).__name__))
        self.backbone = backbone
        if getattr(backbone, "is_map", False):
            if not ego_frame:
                raise ValueError(f"encoder.{modality}.backbone={backbone.name!r} builds maps on one ego-centred grid "
                                 f"and needs encoder.{modality}.ego_frame=true")
            self.head = GaussianMapHead(backbone.out_channels, map_channels, backbone.map_shape, bound)
            self.map_shape = self.head.shape  # (C, h, w): f and u are maps, flattened to C*h*w
            feature_dim = self.head.out_features
        else:
            self.head = GaussianHead(backbone.out_dim, feature_dim, bound, getattr(backbone, "stats_dim", 0),
                                     getattr(backbone, "u_hidden", 0))
            self.map_shape = None
        self.bound = bound
        self.sample = sample
        self.feature_dim = feature_dim
        if ego_frame and not self.unit.reprojectable:
            raise ValueError(f"ego_frame alignment applies to LiDAR points only ({modality} cannot be re-projected)")
        self.ego_frame = ego_frame
        raw = self.unit.raw_keys() + ([C.POSE] if ego_frame else [])
        self.in_keys = raw + [C.available_key(modality), C.VALID]
        self.out_keys = [C.feature_key(modality), C.log_var_key(modality)]

    def _prepare(self, td: TensorDictBase, rows: torch.Tensor | None = None):
        """Flattened inputs [B*A, ...] (or of ``rows`` only), a mask or None, and a per-instance
        'finite' flag."""
        return self.unit.prepare(td, self.settings, self.ego_frame, rows)

    def _sample(self, f: torch.Tensor, u: torch.Tensor):
        """The "stochastic estimate" f + exp(u / 2) * eps while training with ``sample``, else f."""
        if self.training and self.sample:
            f = f + torch.exp(0.5 * u) * torch.randn_like(f)
        return f, u

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        b, a = td.get(C.VALID).shape
        have = (td.get(C.available_key(self.modality)) & td.get(C.VALID)).flatten()
        every = bool(have.all())
        # only the instances that hold the sensor are prepared (a training batch pads a quarter of
        # its slots; feature_nll's clean pass encodes a third of the sources), in slot order
        rows = None if every else have.nonzero().squeeze(1)
        x, mask, finite = self._prepare(td, rows)
        if not bool(finite.all()):  # a NaN or Inf input: not encoded (f = 0, u = +bound below)
            rows = finite.nonzero().squeeze(1) if rows is None else rows[finite]
            x, mask = x[finite], None if mask is None else mask[finite]
        if rows is not None or not x.shape[0]:  # slots left out: f = 0, u = +bound there
            feature = x.new_zeros(b * a, self.feature_dim)
            log_var = x.new_full((b * a, self.feature_dim), self.bound)
        if x.shape[0]:
            h = self.backbone(x) if mask is None else self.backbone(x, mask)
            if self.dropout is not None:
                h = self.dropout(h)
            f, u = self._sample(*self.head(h))
            if rows is None:  # every slot holds the sensor (one ego decision, say): no scatter
                feature, log_var = f.to(x.dtype), u.to(x.dtype)
            else:
                feature = feature.index_put((rows,), f.to(feature.dtype))
                log_var = log_var.index_put((rows,), u.to(log_var.dtype))
        td.set(self.out_keys[0], feature.view(b, a, -1))
        td.set(self.out_keys[1], log_var.view(b, a, -1))
        return td


# ------------------------------------------------------- uncertainty token (Sec 3.2)
class UncertaintyToken(Stage):
    """rho_{i,m} = global average of u_{i,m}: the scalar meta-packet of each agent and modality."""

    def __init__(self, modalities: Sequence[str]):
        super().__init__()
        self.modalities = list(modalities)
        self.in_keys = [C.log_var_key(m) for m in self.modalities]
        self.out_keys = [C.rho_key(m) for m in self.modalities]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        for k_in, k_out in zip(self.in_keys, self.out_keys):  # M <= 2 key renames, no compute loop
            td.set(k_out, eq.uncertainty_token(td.get(k_in)))
        return td


class PoseEmbedding(Stage):
    """Optional (not in the paper): f_{i,m} += W_m [x_i / s, y_i / s, sin yaw_i, cos yaw_i].

    Eq. 6 averages features over agents, which forgets where each view was
    taken from; V2VNet and V2X-ViT give their fusion the senders' poses. This
    adds a learned linear embedding of agent i's pose in the ego frame to each
    of its features before the average (a positional encoding, as in a
    transformer), batched over agents and modalities. Off by default.
    """

    def __init__(self, modalities: Sequence[str], feature_dim: int, scale: float = 50.0):
        super().__init__()
        self.modalities = list(modalities)
        self.scale = scale
        self.weight = nn.Parameter(torch.zeros(len(self.modalities), 4, feature_dim))
        self.in_keys = [C.feature_key(m) for m in self.modalities] + [C.POSE]
        self.out_keys = [C.feature_key(m) for m in self.modalities]

    def forward(self, td):
        pose = td.get(C.POSE).float()
        code = torch.cat([pose[..., :2] / self.scale, torch.sin(pose[..., 2:]), torch.cos(pose[..., 2:])], -1)
        shift = torch.einsum("bak,mkd->bamd", code, self.weight)  # [B, A, M, D]
        f = stack_keys(td, self.out_keys)
        return unstack_keys(td, self.out_keys, f + shift.to(f.dtype))


# ---------------------------------------------------------------- Eq. 3-5: selection
def eligible_sources(td: TensorDictBase, modalities: Sequence[str]) -> torch.Tensor:
    """[B, A, M]: agent slots that exist and hold modality m (the ego included, range ignored)."""
    return stack_keys(td, [C.available_key(m) for m in modalities]) & td.get(C.VALID)[..., None]


def eligible(td: TensorDictBase, modalities: Sequence[str]) -> torch.Tensor:
    """[B, A, M]: a collaborator can be selected only if present, in range and holding m."""
    return eligible_sources(td, modalities) & td.get(C.IN_RANGE)[..., None]


def collaborator_links(td: TensorDictBase) -> torch.Tensor:
    """[B, A] bool: the collaborators the ego can talk to (valid, in range, not the ego)."""
    link = td.get(C.VALID) & td.get(C.IN_RANGE)
    return torch.cat([torch.zeros_like(link[:, :1]), link[:, 1:]], dim=1)


def corrupted_sources(td: TensorDictBase, modalities: Sequence[str]) -> torch.Tensor:
    """[B, A, M] bool: the corruption stage's ground-truth flags (diagnostic keys, for the oracle and
    the losses only); a batch without a modality's flags (no corruption applied) counts as clean.
    A collaborator whose message is faulted (``C.MESSAGE_FAULT``, a2maml/data/messages.py: a wrong
    pose places every one of its sources wrongly) counts as corrupted in every modality."""
    keys = td.keys(include_nested=True)
    valid = td.get(C.VALID)
    flags = torch.stack([td.get(C.corrupted_key(m)).bool() if C.corrupted_key(m) in keys
                         else torch.zeros_like(valid, dtype=torch.bool) for m in modalities], dim=2)
    if C.MESSAGE_FAULT in keys:
        flags = flags | (td.get(C.MESSAGE_FAULT) >= 0)[..., None]
    return flags


def _with_ego(select: torch.Tensor, td: TensorDictBase, modalities: Sequence[str]) -> torch.Tensor:
    """The ego always keeps its own available modalities (agent index 0)."""
    ego_avail = stack_keys(td, [C.available_key(m) for m in modalities])[:, :1].to(select.dtype)
    return torch.cat([ego_avail, select[:, 1:]], dim=1)


# How a bandwidth budget ranks the collaborator modalities a selection accepted (evaluation only,
# ``eval.budgets``): the policy's accept probability, the lowest uncertainty token, a
# random order (a fixed hash of frame, agent and modality: the control), or clean first by the
# ground-truth corruption flags (the oracle: a diagnostic that reads them, never a result)
BUDGET_RANKS = ("policy", "rho", "random", "oracle")


class _SelectionBase(Stage):
    def __init__(self, modalities: Sequence[str]):
        super().__init__()
        self.modalities = list(modalities)
        self.in_keys = [C.rho_key(m) for m in self.modalities] + [C.available_key(m) for m in self.modalities] + [
            C.VALID, C.IN_RANGE]
        self.out_keys = [C.select_key(m) for m in self.modalities] + [C.accept_prob_key(m) for m in self.modalities]
        self.budget: int | None = None  # set by methods.base.selection_budget for one evaluation
        self.budget_rank = "policy"

    def _write(self, td, select, prob):
        if self.budget is not None and not self.training:
            select = eq.budget_top_k(select, self._budget_score(td, prob), self.budget)
        unstack_keys(td, [C.select_key(m) for m in self.modalities], select)
        return unstack_keys(td, [C.accept_prob_key(m) for m in self.modalities], prob)

    def _budget_score(self, td, prob):
        if self.budget_rank == "policy":
            return prob
        if self.budget_rank == "rho":
            return -stack_keys(td, [C.rho_key(m) for m in self.modalities])
        b, a, m = prob.shape
        if self.budget_rank == "random":
            index = td.get(C.INDEX) if C.INDEX in td.keys() else torch.arange(b)
            return hashed_uniform(index[:, None, None], torch.arange(a)[None, :, None],
                                  torch.arange(m)[None, None, :], 0xB0D9).to(prob.device)
        if self.budget_rank == "oracle":  # clean before corrupted, then the policy's order
            return prob - 2.0 * corrupted_sources(td, self.modalities).to(prob.dtype)
        raise ValueError(f"unknown budget rank {self.budget_rank!r}; choose from {list(BUDGET_RANKS)}")


class SelectionPolicy(_SelectionBase):
    """pi_theta on [rho_{0,m}, rho_{i,m}] (Eq. 3), Gumbel straight-through while training (Eq. 4-5).

    Pairwise, so invariant to the order and number of collaborators. With
    ``per_modality=True`` each modality has its own MLP weights (batched with
    einsum, no loop), because u's scale differs between an image and a point
    encoder; ``False`` shares one MLP as Eq. 3 literally reads.
    Training: Z = stopgrad(Z_hard - p) + p with Z_hard = argmax(l + g);
    evaluation: Z = argmax(l), no noise (deterministic).
    """

    def __init__(self, modalities: Sequence[str], hidden: int = 16, tau: float = 1.0, per_modality: bool = True,
                 train_budget: bool = False, train_budget_share: float = 1.0):
        super().__init__(modalities)
        # training under a budget (method.train_budget): a share of the frames each draws K uniformly
        # from 0 .. A-1 (A-1: every collaborator, no budget) and keeps the K sources of a Gumbel top-k
        # sample; the other frames have no budget
        self.train_budget = train_budget
        if not 0.0 < float(train_budget_share) <= 1.0:
            raise ValueError(f"method.train_budget_share is the share of training frames under a budget, in (0, 1], "
                             f"got {train_budget_share!r}")
        self.train_budget_share = float(train_budget_share)
        groups = len(self.modalities) if per_modality else 1
        self.per_modality = per_modality
        self.tau = tau
        self.w1 = nn.Parameter(torch.randn(groups, 2, hidden) * (1 / 2 ** 0.5))
        self.b1 = nn.Parameter(torch.zeros(groups, hidden))
        self.w2 = nn.Parameter(torch.randn(groups, hidden, 2) * (1 / hidden ** 0.5))
        # start by accepting: the accept logit gets a +1 bias so collaboration is explored
        self.b2 = nn.Parameter(torch.tensor([[0.0, 1.0]]).repeat(groups, 1))
        self.accept_all_while_training = False  # set by A2MAML.set_epoch during the warm-up epochs
        # evaluation only (a2maml/byte_curve.py accept_threshold): accept where pi_theta's accept
        # probability exceeds this instead of the argmax of Eq. 5 (None: the argmax, i.e. 0.5)
        self.accept_threshold: float | None = None

    def logits(self, rho: torch.Tensor) -> torch.Tensor:
        """rho [B, A, M] -> logits [B, A, M, 2] (k=0 reject, k=1 accept)."""
        g = slice(None) if self.per_modality else [0] * rho.shape[-1]
        return eq.pairwise_logits(rho, self.w1[g], self.b1[g], self.w2[g], self.b2[g])

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        rho = stack_keys(td, [C.rho_key(m) for m in self.modalities])
        logits = self.logits(rho)
        prob = logits.softmax(-1)[..., 1]
        if self.training and self.accept_all_while_training:  # warm-up (A2MAML.set_epoch)
            z = eligible(td, self.modalities).to(prob.dtype)
        elif self.accept_threshold is not None and not self.training:  # a point of the byte curve
            z = (prob > self.accept_threshold).to(prob.dtype) * eligible(td, self.modalities)
        elif self.training and self.train_budget:
            b, a = rho.shape[:2]
            k = torch.randint(0, a, (b,), device=rho.device)
            if self.train_budget_share < 1.0:  # the other frames: K = A-1, no budget
                k = torch.where(torch.rand(b, device=rho.device) < self.train_budget_share, k, a - 1)
            z = eq.gumbel_top_k_select(logits, self.tau, k, eligible(td, self.modalities))
        else:
            z = eq.select(logits, self.tau, self.training) * eligible(td, self.modalities)
        return self._write(td, _with_ego(z, td, self.modalities), prob)


class AcceptAll(_SelectionBase):
    """No selection (ablation 'w/o active selection'): every eligible modality is transmitted."""

    def forward(self, td):
        z = eligible(td, self.modalities).float()
        return self._write(td, _with_ego(z, td, self.modalities), z)


class EgoOnly(_SelectionBase):
    """Every collaborator masked out: the single-agent reference of the same model."""

    def forward(self, td):
        z = torch.zeros_like(eligible(td, self.modalities), dtype=torch.float32)
        return self._write(td, _with_ego(z, td, self.modalities), z)


class OracleSelection(_SelectionBase):
    """Diagnostic only, never a competitor: accept exactly the eligible collaborator modalities
    whose ground-truth corruption flag is False. The upper bound of what selection can give
    (``method=a2maml_oracle``); it reads a diagnostic key by design. Frames without
    flags (no corruption applied) count as clean."""

    def __init__(self, modalities: Sequence[str]):
        super().__init__(modalities)
        self.in_keys = self.in_keys + [C.corrupted_key(m) for m in self.modalities]
        # also reads C.MESSAGE_FAULT where the batch holds it (written only where messages are faulted)

    def forward(self, td):
        z = (eligible(td, self.modalities) & ~corrupted_sources(td, self.modalities)).float()
        return self._write(td, _with_ego(z, td, self.modalities), z)


# ------------------------------------------------------------ Eq. 6-7: aggregation
class BayesianAggregation(Stage):
    """Inverse-variance fusion per modality, Eq. 6-7, elementwise over the feature dimension.

        f_m = sum_i Z_{i,m} w_{i,m} f_{i,m} / sum_i Z_{i,m} w_{i,m},   w = exp(-u)

    computed as a masked softmax over agents of -u (the max is subtracted
    first, so exp never overflows). Also writes the posterior log-variance
    -log sum_i Z w (the precision of independent Gaussians adds up).
    When nobody provides modality m (Z = 0 for all agents, e.g. a frame whose
    only LiDAR is missing) the fused feature is 0, its log-variance +bound and
    ``present`` False; no NaN can arise. When only the ego provides it, the
    result is exactly the ego's feature.
    """

    def __init__(self, modalities: Sequence[str], bound: float):
        super().__init__()
        self.modalities = list(modalities)
        self.bound = bound
        self.in_keys = [k for m in self.modalities for k in (C.feature_key(m), C.log_var_key(m), C.select_key(m))]
        self.out_keys = [C.fused_key(m, leaf) for m in self.modalities for leaf in (C.FUSED_FEATURE, C.FUSED_LOG_VAR, C.FUSED_PRESENT)]

    def forward(self, td):
        # modalities side by side along D (their sizes may differ: a vector and a map), so one
        # elementwise call fuses every channel of every cell of every modality at once
        fs = [td.get(C.feature_key(m)) for m in self.modalities]  # [B, A, D_m] each
        sizes = [f.shape[-1] for f in fs]
        f = torch.cat(fs, -1)[:, :, None]  # [B, A, 1, sum D_m]
        u = torch.cat([td.get(C.log_var_key(m)) for m in self.modalities], -1)[:, :, None]
        select = stack_keys(td, [C.select_key(m) for m in self.modalities])  # [B, A, M]
        # each modality's decision over its D_m elements: views expanded then one copy (repeat_interleave
        # builds an index and gathers, several times slower at one decision)
        z = torch.cat([s[..., None].expand(*s.shape, d) for s, d in zip(select.unbind(-1), sizes)], -1)[:, :, None]
        fused, fused_u, _ = eq.inverse_variance_fusion(f, u, z, self.bound)
        present = (select.detach() > 0).any(dim=1)  # [B, M]
        for m, fm, um, pm in zip(self.modalities, fused[:, 0].split(sizes, -1), fused_u[:, 0].split(sizes, -1),
                                 present.unbind(1)):  # M <= a few key writes, no compute
            td.set(C.fused_key(m, C.FUSED_FEATURE), fm)
            td.set(C.fused_key(m, C.FUSED_LOG_VAR), um)
            td.set(C.fused_key(m, C.FUSED_PRESENT), pm)
        return td


class ConcatAggregation(Stage):
    """Ablation 'w/o Bayesian fusion': per modality, Z-masked features of the A agent slots are
    concatenated in slot order (ego first) and projected back. A vector feature [D] is one
    cell of D channels (projection A*D -> D); a map [C, h, w] is concatenated per cell, A*C ->
    C (a 1x1 convolution over the agents' channels). Needs a fixed A."""

    def __init__(self, modalities: Sequence[str], num_agents: int, feature_dim: int,
                 layout: dict[str, tuple] | None = None):
        super().__init__()
        self.modalities = list(modalities)
        self.num_agents = num_agents
        layout = layout or {m: (feature_dim,) for m in self.modalities}
        self.channels = [layout[m][0] for m in self.modalities]  # C per cell (D for a vector)
        self.weight = nn.ParameterList(
            [nn.Parameter(torch.randn(num_agents * c, c) / (num_agents * c) ** 0.5) for c in self.channels])
        self.bias = nn.ParameterList([nn.Parameter(torch.zeros(c)) for c in self.channels])
        self.in_keys = [k for m_ in self.modalities for k in (C.feature_key(m_), C.select_key(m_))]
        self.out_keys = [C.fused_key(m_, leaf) for m_ in self.modalities for leaf in (C.FUSED_FEATURE, C.FUSED_PRESENT)]

    def forward(self, td):
        z = stack_keys(td, [C.select_key(m) for m in self.modalities])  # [B, A, M]
        b, a = z.shape[:2]
        if a != self.num_agents:
            raise ValueError(
                f"ConcatAggregation was built for {self.num_agents} agent slots and got {a}: "
                "concatenation fixes the number of collaborators (use Bayesian fusion for any number)")
        for i, m in enumerate(self.modalities):  # per modality: the projections differ in size
            c = self.channels[i]
            f = (z[:, :, i, None] * td.get(C.feature_key(m))).view(b, a, c, -1)  # [B, A, C, cells]
            x = f.permute(0, 3, 1, 2).reshape(b, -1, a * c)  # [B, cells, A*C], slot order
            fused = (x @ self.weight[i] + self.bias[i]).transpose(1, 2).reshape(b, -1)  # [B, C*cells]
            td.set(C.fused_key(m, C.FUSED_FEATURE), fused)
            td.set(C.fused_key(m, C.FUSED_PRESENT), (z[:, :, i] > 0).any(dim=1))
        return td


class MapReadout(nn.Module):
    """A feature of shape ``shape`` -> a vector of ``out_dim``: the identity for a vector of that
    size; for a map [C, h, w] a strided 3x3 convolution then a linear layer over the flattened
    cells, which keeps *where* something is (the grid is in the ego frame). Used after the
    fusion (ModalityFusion) and per agent by the agent-level baselines (AgentEmbedding)."""

    def __init__(self, shape: tuple, out_dim: int, width: int = 16):
        super().__init__()
        self.shape = tuple(shape)
        if len(self.shape) == 1:
            if self.shape[0] != out_dim:
                raise ValueError(f"a vector feature of {self.shape[0]} cannot be read out as {out_dim}")
            self.net = nn.Identity()
            return
        c, h, w = self.shape
        conv = nn.Conv2d(c, width, 3, stride=2, padding=1)
        cells = ((h + 1) // 2) * ((w + 1) // 2)
        self.net = nn.Sequential(conv, nn.ReLU(inplace=True), nn.Flatten(), nn.Linear(width * cells, out_dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if len(self.shape) == 1:
            return x
        lead = x.shape[:-1]
        return self.net(x.reshape(-1, *self.shape)).view(*lead, -1)


def read_out(readouts: nn.ModuleList, xs: Sequence[torch.Tensor], dim: int) -> torch.Tensor:
    """Each modality's feature through its readout, stacked on ``dim`` (the modality axis)."""
    return torch.stack([r(x) for r, x in zip(readouts, xs)], dim=dim)


# --------------------------------------------------------- modality fusion and head
class ModalityFusion(Stage):
    """F = concat_m [proj_m(f_m), present_m]: projection and concatenation of the fused modalities.

    ``ego_skip=True`` (not in the paper) also projects the ego's own feature
    f_{0,m} next to the fused one, so the head can tell its own view from the
    average over agents; the fused-only form is the paper's.
    """

    def __init__(self, modalities: Sequence[str], feature_dim: int, proj_dim: int, ego_skip: bool = False,
                 layout: dict[str, tuple] | None = None):
        super().__init__()
        self.modalities = list(modalities)
        self.ego_skip = ego_skip
        m = len(self.modalities)
        # a fused map is read out to a vector after the fusion, never pooled before it
        layout = layout or {m_: (feature_dim,) for m_ in self.modalities}
        self.readouts = nn.ModuleList([MapReadout(layout[m_], feature_dim) for m_ in self.modalities])
        width = feature_dim * (2 if ego_skip else 1)
        self.weight = nn.Parameter(torch.randn(m, width, proj_dim) / width ** 0.5)
        self.bias = nn.Parameter(torch.zeros(m, proj_dim))
        self.out_dim = m * (proj_dim + 1)
        self.in_keys = [C.fused_key(m_, leaf) for m_ in self.modalities for leaf in (C.FUSED_FEATURE, C.FUSED_PRESENT)]
        if ego_skip:
            self.in_keys += [C.feature_key(m_) for m_ in self.modalities]
        self.out_keys = [C.FUSED_EMBEDDING]

    def forward(self, td):
        f = [td.get(C.fused_key(m, C.FUSED_FEATURE)) for m in self.modalities]
        if self.ego_skip:  # the fused and the ego's own feature through the readouts in one batch of 2B
            ego = [td.get(C.feature_key(m))[:, 0] for m in self.modalities]
            fused, own = read_out(self.readouts, [torch.cat(pair) for pair in zip(f, ego)], dim=1).chunk(2)
            f = torch.cat([fused, own], dim=-1)  # [B, M, 2D]
        else:
            f = read_out(self.readouts, f, dim=1)  # [B, M, D]
        present = stack_keys(td, [C.fused_key(m, C.FUSED_PRESENT) for m in self.modalities], dim=1)
        proj = torch.relu(torch.einsum("bmd,mdp->bmp", f, self.weight) + self.bias)
        proj = proj * present[..., None]
        td.set(C.FUSED_EMBEDDING, torch.cat([proj.flatten(1), present.float()], dim=1))
        return td


class PredictionHead(Stage):
    """Three-layer MLP on the ego's fused embedding and the ego's speed -> brake logit [B].

    The ego's own speed is an input of every method's head, as in Coopernaut's
    control head: the expert's decision depends on the ego's motion, which no
    single camera frame or LiDAR sweep shows (docs/method.md).
    """

    SPEED_SCALE = 10.0  # m/s -> network units

    def __init__(self, in_dim: int, hidden: int = 128, dropout: float = 0.0, in_key=C.FUSED_EMBEDDING,
                 ego_speed: bool = True):
        super().__init__()
        self.ego_speed = ego_speed
        self.net = nn.Sequential(
            nn.Linear(in_dim + int(ego_speed), hidden), nn.ReLU(inplace=True), nn.Dropout(dropout),
            nn.Linear(hidden, hidden), nn.ReLU(inplace=True), nn.Dropout(dropout),
            nn.Linear(hidden, 1),
        )
        self.in_keys = [in_key, C.SPEED] if ego_speed else [in_key]
        self.out_keys = [C.LOGIT]

    def forward(self, td):
        x = td.get(self.in_keys[0])
        if self.ego_speed:
            speed = td.get(C.SPEED)[:, :1].float() / self.SPEED_SCALE
            x = torch.cat([x, torch.nan_to_num(speed)], dim=-1)
        td.set(C.LOGIT, self.net(x).squeeze(-1))
        return td


# ------------------------------------------- agent-level features for the baselines
class AgentEmbedding(Stage):
    """Intermediate fusion per agent for agent-level baselines: e_i = MLP(concat_m [f_{i,m}, avail_{i,m}]).

    A missing modality contributes zeros plus its availability flag = 0 (the
    encoders already zero f there), as the paper adapts the baselines.
    """

    def __init__(self, modalities: Sequence[str], feature_dim: int, embed_dim: int,
                 layout: dict[str, tuple] | None = None):
        super().__init__()
        self.modalities = list(modalities)
        m = len(self.modalities)
        layout = layout or {m_: (feature_dim,) for m_ in self.modalities}
        self.readouts = nn.ModuleList([MapReadout(layout[m_], feature_dim) for m_ in self.modalities])
        self.proj = nn.Sequential(nn.Linear(m * (feature_dim + 1), embed_dim), nn.ReLU(inplace=True),
                                  nn.Linear(embed_dim, embed_dim))
        self.embed_dim = embed_dim
        self.in_keys = [C.feature_key(m_) for m_ in self.modalities] + [C.available_key(m_) for m_ in self.modalities]
        self.out_keys = [C.AGENT_EMBEDDING]

    def forward(self, td):
        f = read_out(self.readouts, [td.get(C.feature_key(m)) for m in self.modalities], dim=2)  # [B, A, M, D]
        avail = stack_keys(td, [C.available_key(m) for m in self.modalities]).float()
        x = torch.cat([f * avail[..., None], avail[..., None]], dim=-1).flatten(2)
        td.set(C.AGENT_EMBEDDING, self.proj(x))
        return td
