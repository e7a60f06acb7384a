"""The evaluation protocol: how a model is scored on a split, the same for training and evaluation.

Every score reads the split in order, in batches, under the split's corruption stream (the test
split's is ``TEST_STREAM``, the validation split's ``VAL_STREAM``; training epoch e uses 1 + e),
so two calls, two processes or two methods see the identical faults. On top of the plain score:
the metrics at the validation-matched brake rate (``matched_*``), the sensor-blind controls
(``<control>_*``, a2maml/data/controls.py), test-time localisation errors (``pose_error<sigma>_*``)
and bandwidth budgets (``budget<K>_<rank>_*``).
"""
from __future__ import annotations

from typing import Callable

import torch
from tensordict import TensorDictBase

from . import contract as C
from .data.controls import CONTROL_PREFIX, check_controls, check_pose_errors, make_control, pose_error, \
    pose_error_prefix
from .data.corruption import SensorCorruption
from .data.storage import iterate_batches
from .methods.base import has_selection_stage, selection_budget
from .metrics import MATCHED_PREFIX, THRESHOLD_METRICS, EvalMetrics, rate_matched_threshold
from .models.stages import BUDGET_RANKS

TEST_STREAM = 0  # corruption stream of the test split; training epoch e uses 1 + e
VAL_STREAM = 0x7FFFFFFF  # the validation split's: no training epoch reaches it


def autocast(device: torch.device, amp: bool):
    """bf16 autocast when ``amp``, on a GPU or the CPU (oneDNN's bf16 convolutions); a no-op on
    other devices and without ``amp``."""
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=bool(amp) and device.type in AMP_DEVICES)


AMP_DEVICES = ("cuda", "cpu")  # where trainer.amp autocasts to bf16


@torch.no_grad()
def score_method(method, td: TensorDictBase, corruption: SensorCorruption | None, device: torch.device,
                 stream: int = TEST_STREAM, batch_size: int = 256, amp: bool = False,
                 control: Callable[[TensorDictBase], TensorDictBase] | None = None,
                 threshold: float = 0.5) -> EvalMetrics:
    """``method`` scored on ``td`` under corruption ``stream`` (none without ``corruption``), then
    ``control`` (a sensor-blind control of a2maml/data/controls.py, or None), braking above
    ``threshold``: the filled EvalMetrics, which can score again at another threshold; deterministic."""
    method.eval()
    metrics = EvalMetrics(method.modalities, threshold=threshold)
    for batch in iterate_batches(td, batch_size, shuffle=False):
        if corruption is not None:
            batch = corruption(batch, stream=stream)
        if control is not None:  # on top of the test corruption: the control is the only difference
            batch = control(batch)
        batch = batch.to(device)
        with autocast(device, amp):
            out = method(batch)
        metrics.update(out.to("cpu"))  # the accounting is in the output (C.PACKAGE_BYTES, C.LINK)
    return metrics


def evaluate_method(method, td: TensorDictBase, corruption: SensorCorruption | None, device: torch.device,
                    stream: int = TEST_STREAM, batch_size: int = 256, amp: bool = False,
                    control: Callable[[TensorDictBase], TensorDictBase] | None = None,
                    threshold: float = 0.5) -> dict:
    """The metrics of ``score_method`` as plain floats."""
    return score_method(method, td, corruption, device, stream, batch_size, amp, control, threshold).compute()


@torch.no_grad()
def validation_probs(method, val: TensorDictBase, corruption: SensorCorruption | None, device: torch.device,
                     batch_size: int = 256, amp: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """``method``'s brake probabilities on the validation frames (their own corruption draws) and
    the frames' labels. Reads only the logit, so any model that writes one will do."""
    method.eval()
    probs, labels = [], []
    for batch in iterate_batches(val, batch_size, shuffle=False):
        batch = (corruption(batch, stream=VAL_STREAM) if corruption is not None else batch).to(device)
        with autocast(device, amp):
            probs.append(torch.sigmoid(method(batch).get(C.LOGIT).float()).cpu())
        labels.append(batch.get(C.LABEL).float().cpu())
    return torch.cat(probs), torch.cat(labels)


def matched_threshold(method, val: TensorDictBase, corruption: SensorCorruption | None, device: torch.device,
                      batch_size: int = 256, amp: bool = False) -> float:
    """The brake probability above which ``method`` brakes on the validation frames (their own
    corruption draws) exactly as often as the expert does there: the (1 - brake rate) quantile of its
    probabilities (``eval.drive_threshold=val_rate``'s rule, a2maml/closed_loop/thresholds.py). The class-balanced
    loss moves the head's 0.5 towards braking, by a different amount per method; at this threshold
    every method brakes at the same rate, so ADR compares detection, not calibration."""
    return rate_matched_threshold(*validation_probs(method, val, corruption, device, batch_size, amp))


def matched_metrics(val: EvalMetrics | None, test: EvalMetrics) -> dict:
    """The threshold-dependent test metrics (``matched_<metric>``) at the threshold where the model
    brakes on the validation frames as often as the expert (``matched_threshold``), from two
    scored splits, no forward pass; {} without validation frames or where they hold one class."""
    if val is None or not val.frames:
        return {}
    try:
        threshold = val.rate_matched_threshold()
    except ValueError:  # the validation frames hold one class: there is no brake rate to match
        return {}
    return {f"{MATCHED_PREFIX}_threshold": threshold,
            **{f"{MATCHED_PREFIX}_{k}": v for k, v in test.at_threshold(threshold).items()
               if k.startswith(THRESHOLD_METRICS)}}


def evaluate_matched(method, val: TensorDictBase | None, test: TensorDictBase, corruption: SensorCorruption | None,
                     device: torch.device, amp: bool = False) -> dict:
    """``matched_metrics`` of ``method`` on the two splits (a validation and a test pass); {} without
    a validation split, or where it holds one class only."""
    if val is None or val.batch_size[0] == 0:
        return {}
    labels = val.get(C.LABEL)
    if bool((labels > 0.5).all()) or not bool((labels > 0.5).any()):
        return {}
    return matched_metrics(score_method(method, val, corruption, device, VAL_STREAM, amp=amp),
                           score_method(method, test, corruption, device, TEST_STREAM, amp=amp))


def evaluate_controls(method, td: TensorDictBase, corruption: SensorCorruption, device: torch.device,
                      controls, shuffle_seed: int = 0, stream: int = TEST_STREAM, amp: bool = False) -> dict:
    """The metrics of ``evaluate_method`` under each control, keyed ``<prefix>_<metric>``
    (``sensors_none_auroc``, ``sensors_ego_adr``, ``shuffle_meta_auroc``, ...)."""
    out = {}
    for name in check_controls(controls):
        metrics = evaluate_method(method, td, corruption, device, stream, amp=amp,
                                  control=make_control(name, td, shuffle_seed))
        out.update({f"{CONTROL_PREFIX[name]}_{k}": v for k, v in metrics.items()})
    return out


def evaluate_pose_errors(method, td: TensorDictBase, corruption: SensorCorruption, device: torch.device,
                         sigmas, stream: int = TEST_STREAM, amp: bool = False) -> dict:
    """The metrics of ``evaluate_method`` with every collaborator's pose off by a localisation error
    of std sigma (m and deg) on top of the test corruption, for each sigma of ``sigmas``, keyed
    ``pose_error<sigma>_<metric>`` (a2maml.data.controls.pose_error; the draws are a function of
    the corruption seed, so every method meets the same errors)."""
    out = {}
    for sigma in check_pose_errors(sigmas):
        metrics = evaluate_method(method, td, corruption, device, stream, amp=amp,
                                  control=pose_error(sigma, int(corruption.config.seed)))
        out.update({f"{pose_error_prefix(sigma)}_{k}": v for k, v in metrics.items()})
    return out


def check_budgets(budgets, ranks) -> tuple[list[int], list[str]]:
    """``eval.budgets`` and ``eval.budget_ranks`` checked before anything is trained."""
    budgets, ranks = [int(b) for b in budgets], [str(r) for r in ranks]
    if any(b < 0 for b in budgets):
        raise ValueError(f"eval.budgets must be numbers of collaborator modalities >= 0, got {budgets}")
    unknown = [r for r in ranks if r not in BUDGET_RANKS]
    if unknown:
        raise ValueError(f"unknown eval.budget_ranks {unknown}; choose from {list(BUDGET_RANKS)}")
    return budgets, ranks


def evaluate_budgets(method, td: TensorDictBase, corruption: SensorCorruption, device: torch.device,
                     budgets, ranks, stream: int = TEST_STREAM, amp: bool = False) -> dict:
    """The metrics of ``evaluate_method`` with at most K collaborators per modality and frame, for
    each K of ``budgets`` and each ranking of ``ranks``, keyed ``budget<K>_<rank>_<metric>``
    ({} for a method without a selection stage: nothing to budget)."""
    budgets, ranks = check_budgets(budgets, ranks)
    inner = method.module if hasattr(method, "module") else method
    if not budgets or not has_selection_stage(inner):
        return {}
    out = {}
    for k in budgets:
        for rank in ranks:
            with selection_budget(inner, k, rank):
                metrics = evaluate_method(method, td, corruption, device, stream, amp=amp)
            out.update({f"budget{k}_{rank}_{name}": v for name, v in metrics.items()})
    return out
