"""The paper's equations as pure tensor functions: no keys, no modules, no state.

The stages in ``stages.py`` only route TensorDict keys to these and back, so each equation can
be read as a few lines of tensors and tested against a hand computation (tests/test_equations.py).
Shapes: B frames, A agent slots (the ego at index 0), M modalities, D feature channels.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F


def uncertainty_token(u: torch.Tensor) -> torch.Tensor:
    """Sec. 3.2: rho = the global average of the log-variance map u over its last dimension."""
    return u.mean(-1)


def pairwise_logits(rho: torch.Tensor, w1: torch.Tensor, b1: torch.Tensor, w2: torch.Tensor,
                    b2: torch.Tensor) -> torch.Tensor:
    """Eq. 3: pi_theta([rho_ego, rho_i]) per agent and modality, a two-layer MLP per modality.

    rho [B, A, M]; w1 [M, 2, H], b1 [M, H], w2 [M, H, 2], b2 [M, 2] -> logits [B, A, M, 2]
    (k = 0 reject, k = 1 accept)."""
    pair = torch.stack([rho[:, :1].expand_as(rho), rho], dim=-1)
    h = torch.relu(torch.einsum("bamk,mkh->bamh", pair, w1) + b1)
    return torch.einsum("bamh,mhk->bamk", h, w2) + b2


def select(logits: torch.Tensor, tau: float, training: bool) -> torch.Tensor:
    """Eq. 4-5: the accept decision Z in {0, 1} [B, A, M]. Training: Gumbel-softmax straight
    through, Z = stopgrad(onehot(argmax(l + g)) - p) + p, so gradients reach the logits;
    evaluation: argmax of the logits, no noise."""
    if training:
        return F.gumbel_softmax(logits, tau=tau, hard=True)[..., 1]
    return (logits[..., 1] > logits[..., 0]).to(logits.dtype)


def budget_top_k(select: torch.Tensor, score: torch.Tensor, k) -> torch.Tensor:
    """A bandwidth budget on a selection: per frame and modality, of the collaborators Z accepts
    (agents 1.., [B, A, M]) keep the ``k`` with the highest ``score``; the ego's row is its own data
    and is kept as it is. ``k`` is one int for the batch (an evaluation's budget) or a tensor [B],
    one per frame (training under sampled budgets, ``gumbel_top_k_select``). Per modality, so every
    ranking spends the same bytes (a LiDAR map weighs far more than a camera vector) and scores
    are only compared within a modality (an image's u and a point cloud's u have different
    scales). Ties go to the lower agent slot. Kept entries keep their value, straight-through
    gradient included."""
    collab, score = select[:, 1:], score[:, 1:]
    if not torch.is_tensor(k) and collab.shape[1] <= int(k):
        return select
    ranked = torch.where(collab > 0, score.float(), torch.full_like(score.float(), -torch.inf))
    order = torch.argsort(ranked, dim=1, descending=True, stable=True)
    slots = torch.arange(collab.shape[1], device=order.device).view(1, -1, 1).expand_as(order)
    position = torch.empty_like(order).scatter_(1, order, slots)  # each entry's place in its ranking
    limit = torch.as_tensor(k, device=order.device).view(-1, 1, 1)
    keep = position < limit
    return torch.cat([select[:, :1], collab * keep.to(collab.dtype)], dim=1)


def gumbel_top_k_select(logits: torch.Tensor, tau: float, k: torch.Tensor, eligible: torch.Tensor) -> torch.Tensor:
    """Eq. 4-5 under a budget, for training (``method.train_budget``; not in the paper): the accept
    decision Z [B, A, M] of ``select`` (Gumbel-softmax straight through, the same noise draw as
    ``F.gumbel_softmax``) on the ``eligible`` sources [B, A, M], of which at most ``k[b]``
    collaborators per frame and modality are kept,
    those with the largest perturbed accept margin (l_1 + g_1) - (l_0 + g_0). Ranking by the
    perturbed logits is the Gumbel top-k trick, a sample of k sources without replacement from
    pi_theta (Kool et al., 2019), so the model trains on the subsets an evaluation budget keeps."""
    gumbels = -torch.empty_like(logits).exponential_().log()
    perturbed = logits + gumbels
    soft = (perturbed / tau).softmax(-1)[..., 1]
    hard = (perturbed[..., 1] > perturbed[..., 0]).to(soft.dtype)
    z = (hard - soft.detach() + soft) * eligible.to(soft.dtype)
    return budget_top_k(z, perturbed[..., 1] - perturbed[..., 0], k)


def inverse_variance_fusion(f: torch.Tensor, u: torch.Tensor, z: torch.Tensor, bound: float):
    """Eq. 6-7, elementwise over D: f_fused = sum_i z_i w_i f_i / sum_i z_i w_i with w = exp(-u).

    f, u [B, A, M, D]; z [B, A, M, 1] (0/1 decisions, straight-through values allowed), or
    z [B, A, M, D] when modalities of different sizes are laid side by side along D (M = 1).
    With f and u maps flattened to D, this is the per-cell fusion of spatial maps (docs/method.md).
    Returns (fused feature [B, M, D], fused log-variance -log sum_i z_i w_i [B, M, D], present
    [B, M]). The max of -u over the chosen agents is subtracted before exp (no overflow);
    where no agent is chosen the feature is 0, the log-variance ``bound`` and present False.
    """
    chosen = z.detach() > 0
    neg_u = (-u).masked_fill(~chosen, float("-inf"))
    ref = neg_u.amax(dim=1, keepdim=True).detach()
    ref = torch.where(torch.isfinite(ref), ref, torch.zeros_like(ref))
    w = z * torch.exp(torch.where(chosen, -u - ref, torch.zeros_like(u)))  # 0 where not chosen
    denom = w.sum(dim=1)  # [B, M, D]
    any_chosen = chosen.any(dim=1)  # [B, M, 1], or [B, M, D] when z is given per element
    safe = denom.clamp_min(1e-30)
    fused = torch.where(any_chosen, (w * f).sum(dim=1) / safe, torch.zeros_like(denom))
    fused_u = torch.where(any_chosen, -(torch.log(safe) + ref.squeeze(1)), torch.full_like(denom, bound))
    return fused, fused_u, any_chosen.any(-1)


def selection_supervision(prob: torch.Tensor, corrupted: torch.Tensor, weight: torch.Tensor,
                          balanced: bool = False) -> torch.Tensor:
    """The selection supervision term (``method.selection_supervision``; not in the paper): the
    binary cross-entropy of pi_theta's accept probability (Eq. 3) against "this source is not
    corrupted", averaged over the sources of ``weight`` (the eligible collaborator links): the
    oracle selection (accept exactly the clean sources) distilled into a policy that reads the
    tokens alone. The flags are the training target only; the decision never reads them.
    ``balanced`` (``method.selection_supervision_balanced``): the clean and the corrupted sources
    each carry half of the weight (the mean of the two classes' mean BCE; one class alone when the
    batch lacks the other), so the learned threshold does not follow the training corruption
    rate p: the policy then accepts where a source looks clean more likely than corrupted.
    prob, weight float [...], corrupted bool [...] -> scalar."""
    target = (~corrupted).to(prob.dtype)
    p = prob.clamp(1e-6, 1 - 1e-6)
    bce = -(target * p.log() + (1 - target) * (1 - p).log())
    if not balanced:
        return (bce * weight).sum() / weight.sum().clamp_min(1.0)
    per_class = [((bce * w).sum() / w.sum(), w.sum() > 0) for w in (weight * target, weight * (1 - target))]
    present = [loss for loss, has in per_class if has]
    return torch.stack(present).mean() if present else (bce * weight).sum()


def feature_nll(u: torch.Tensor, f: torch.Tensor, f_clean: torch.Tensor, scale: torch.Tensor | float = 1.0,
                beta: float = 0.0) -> torch.Tensor:
    """The feature_nll uncertainty objective (not in the paper), per source, mean over D:

        mean_d [ stopgrad(exp(u))^beta * (stopgrad((f - f_clean)^2 / scale) * exp(-u) + u) ]

    the Gaussian negative log-likelihood (up to constants) of the feature the same encoder gives
    the *uncorrupted* input, under the predicted log-variance u: minimised at
    u = log((f - f_clean)^2 / scale), so u rises exactly where a corruption moves the feature.
    ``scale`` (the spread of the clean features, detached) makes the error relative: features
    have no fixed scale, and an absolute error of small features would put every u at its lower
    bound, clean or not. The error is detached, so only u learns from this term (f is kept
    informative by the task loss and cannot collapse onto f_clean).

    ``beta`` > 0 is beta-NLL (Seitzer et al., ICLR 2022): each element's NLL weighted by its
    detached variance to the power beta, so elements already predicted uncertain do not dominate the
    gradient; the minimiser is the same, only how fast each element gets there changes. beta = 0 is
    the plain NLL (the default), beta = 1 gives the mean gradient of a squared error.
    f, u, f_clean [..., D] -> [...]."""
    err = ((f - f_clean).square() / scale).detach()
    nll = err * torch.exp(-u) + u
    if beta:
        nll = torch.exp(beta * u.detach()) * nll
    return nll.mean(-1)


QUANT_HEADER_BYTES = 8  # the float32 minimum and maximum sent with each quantised map or vector


def quantise(x: torch.Tensor, bits: int) -> torch.Tensor:
    """Uniform affine quantisation of each row of ``x`` [..., D] to ``bits`` bits and back (the value
    the receiver decodes): the row's minimum and maximum are sent as float32, the D values as integers
    in [0, 2^bits - 1] rounded to nearest. |x - quantise(x)| <= (max - min) / (2 (2^bits - 1)) per row;
    a constant row is exact. Not in the paper (its stated future work: compressing the messages)."""
    if not 1 <= int(bits) <= 16:
        raise ValueError(f"a message is quantised to 1-16 bits per value, got {bits}")
    levels = float(2 ** int(bits) - 1)
    lo = x.amin(-1, keepdim=True)
    span = x.amax(-1, keepdim=True) - lo
    step = torch.where(span > 0, span / levels, torch.ones_like(span))
    return lo + torch.round((x - lo) / step) * step


def quantised_bytes(values: int, bits: int) -> int:
    """Bytes of one quantised map or vector of ``values`` values: packed bits plus its header."""
    return -(-int(values) * int(bits) // 8) + QUANT_HEADER_BYTES
