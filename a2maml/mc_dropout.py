"""MC dropout as the reference uncertainty (Gal and Ghahramani, ICML 2016).

A model trained with ``encoder.dropout`` > 0 keeps its dropout layers at evaluation for
``eval.mc_dropout_passes`` = T stochastic passes of its encoders; a source's score is the variance of
its feature f over the T passes, averaged over f's elements (a map's cells and channels): the
epistemic uncertainty a reviewer compares a learned log-variance token with. It is scored as the
token is, in place of rho (how well it tells broken from clean sources, ``rho_auroc_<m>`` and per
family), under the trained corruption and the held-out sets: ``mcdrop_rho_*``, ``val_mcdrop_rho_*``,
``heldout_<split>_mcdrop_rho_*``. The decision itself is the deterministic one: the policy still reads
the paper's token and the prediction uses no dropout, so the accuracy and the accept rates are those
of the plain evaluation; only the score that ranks the sources is another. A source with no encoded
input (missing or not finite) gets the largest score. The passes draw from a fixed seed inside a
forked generator: two evaluations give the same numbers and the caller's random stream is untouched.
"""
from __future__ import annotations

import contextlib
import logging

import torch
from tensordict import TensorDictBase
from torch import nn

from . import contract as C
from .evaluation import TEST_STREAM, VAL_STREAM
from .heldout import fault_cases, score_cases, check_heldout, setting
from .models import stages as S

log = logging.getLogger(__name__)
MC_DROPOUT_PREFIX = "mcdrop"
MC_DROPOUT_SEED = 20161  # the stochastic passes' dropout masks (any fixed value: the score must not move between runs)
UNENCODED_SCORE = 1e6  # a source the encoder could not read: more uncertain than any variance of a real feature


def dropout_encoders(method: nn.Module) -> list[S.GaussianEncoder]:
    """The method's encoders that were built with dropout (``encoder.dropout`` > 0)."""
    return [m for m in method.modules() if isinstance(m, S.GaussianEncoder) and m.dropout is not None]


def check_passes(passes) -> int:
    if isinstance(passes, bool) or not isinstance(passes, int) or passes == 1 or passes < 0:
        raise ValueError(f"eval.mc_dropout_passes must be 0 (off) or an integer >= 2 (a variance needs two "
                         f"passes), got {passes!r}")
    return passes


@torch.no_grad()
def feature_variance(encoder: S.GaussianEncoder, td: TensorDictBase, passes: int) -> torch.Tensor:
    """[B, A]: the variance of ``encoder``'s f over ``passes`` passes with its dropout on, mean over f's
    elements; ``UNENCODED_SCORE`` where the encoder left the source out (u = +bound everywhere)."""
    was_training = encoder.dropout.training
    encoder.dropout.train()  # only the dropout layer: BatchNorm keeps its running statistics
    try:
        features = []
        for _ in range(passes):
            out = encoder(td.select(*encoder.in_keys, strict=False).copy())
            features.append(out.get(C.feature_key(encoder.modality)).float())
    finally:
        encoder.dropout.train(was_training)
    score = torch.stack(features).var(0).mean(-1)
    unencoded = (out.get(C.log_var_key(encoder.modality)) >= encoder.bound).all(-1)
    return torch.where(unencoded, torch.full_like(score, UNENCODED_SCORE), score)


@contextlib.contextmanager
def mc_dropout_token(method: nn.Module, passes: int):
    """Evaluate ``method`` with each source's token in the *output* replaced by its MC-dropout feature
    variance (``feature_variance``), after the pipeline has decided with the paper's token: what the
    metrics read as rho is then the MC score. The method must have dropout encoders (ValueError)."""
    encoders = dropout_encoders(method)
    if not encoders:
        raise ValueError(f"{type(method).__name__} has no encoder with dropout (train it with encoder.dropout > 0)")
    check_passes(passes)
    plain = type(method).forward

    def forward(td: TensorDictBase) -> TensorDictBase:
        out = plain(method, td)
        device = out.get(C.LOGIT).device
        # a GPU's dropout draws from that device's generator: fork it too, or its stream would move
        with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
            torch.manual_seed(MC_DROPOUT_SEED)
            for enc in encoders:
                out.set(C.rho_key(enc.modality), feature_variance(enc, td, passes))
        return out

    try:
        method.forward = forward
        yield method
    finally:
        method.__dict__.pop("forward", None)


MC_DROPOUT_METRICS = ("rho_",)  # what the MC score changes: how the sources rank (accuracy is the plain pass's)


def evaluate_mc_dropout(method, val: TensorDictBase | None, test: TensorDictBase, corruption, device: torch.device,
                        eval_cfg, amp: bool = False) -> dict:
    """``eval.mc_dropout_passes`` = T > 0: the MC-dropout score in place of the token, under the trained
    corruption (``mcdrop_rho_*`` on test, ``val_mcdrop_rho_*``) and, with ``eval.heldout``, under the
    held-out sets (``heldout_<split>_mcdrop_rho_*``). {} where T = 0, and where the model has no
    dropout encoder (logged: nothing to sample)."""
    passes = check_passes(setting(eval_cfg, "mc_dropout_passes"))
    if not passes:
        return {}
    if not dropout_encoders(method):
        log.warning("eval.mc_dropout_passes=%d is not evaluated: %s was trained without encoder.dropout, so its "
                    "encoders have no dropout to sample", passes, type(method).__name__)
        return {}
    splits = {"val": (val, VAL_STREAM), "test": (test, TEST_STREAM)}
    splits = {k: v for k, v in splits.items() if v[0] is not None and v[0].batch_size[0] > 0}
    cases = fault_cases(corruption, check_heldout(eval_cfg, corruption.config), splits, eval_cfg, MC_DROPOUT_PREFIX)
    with mc_dropout_token(method, passes):
        out = score_cases(method, splits, cases, device, amp, None, MC_DROPOUT_METRICS)
    return {k: v for k, v in out.items() if f"{MC_DROPOUT_PREFIX}_matched_" not in k}
