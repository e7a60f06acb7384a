"""The accuracy-per-byte curve of one trained model (``eval.byte_curve``; docs/method.md "What a
message costs").

Communication is compared the way the field compares it (Where2comm, CodeFilling): accuracy against
log2 of the bytes the ego receives per frame, one point per operating point of the selection. For a
model with a learned policy pi_theta (Eq. 3) the operating points are, with no retraining:

* ``threshold<t>``: accept a collaborator's modality where pi_theta's accept probability exceeds t
  (Eq. 5's argmax is t = 0.5); t = 0 accepts every eligible source, t = 1 none;
* ``budget<K>``: at most K collaborators per modality and frame, the K with the highest accept
  probability among those Eq. 5 accepted (``eval.budgets``'s machinery, rank ``policy``);
* ``bits<b>``: f and u sent at b bits per value at the model's own selection, and
  ``bits<b>_threshold<t>`` at each threshold t of ``eval.byte_curve_bits_thresholds``.

Each point is scored on the validation split (for the validation-matched brake rate) and on the
test split, each under its usual corruption stream; each split is corrupted and encoded once for
all points, so a point costs less than one evaluation pass (``score_points``). It is written as
``curve_<kind><value>_{auroc,matched_adr,bytes,log2_bytes}``, with the validation split's
``val_auroc`` and ``val_bytes``, on which an operating point is chosen (the report's "chosen on
validation" table; the test numbers only report it). Models without a learned policy (the
baselines, accept-all, the oracle) are points of the figure: their own test metrics.
"""
from __future__ import annotations

import contextlib
import math

import torch
from tensordict import TensorDictBase

from . import contract as C
from .data.corruption import SensorCorruption
from .data.storage import iterate_batches
from .evaluation import TEST_STREAM, VAL_STREAM, autocast, matched_metrics, score_method
from .methods.base import drop_broken_messages, message_precision, selection_budget, validate_batch
from .metrics import BYTES_PER_FRAME, LOG2_BYTES_PER_FRAME, MATCHED_PREFIX, EvalMetrics
from .models import stages as S

CURVE_PREFIX = "curve"
CURVE_KINDS = ("threshold", "budget", "bits")
CURVE_METRICS = ("auroc", f"{MATCHED_PREFIX}_adr", "bytes", "log2_bytes", "val_auroc", "val_bytes")
# the defaults of eval.byte_curve_thresholds and eval.byte_curve_budgets (a2maml/config.py)
DEFAULT_THRESHOLDS = (0.0, 0.02, 0.05, 0.1, 0.2, 0.35, 0.5, 0.65, 0.8, 0.9, 0.95, 0.98, 1.0)
DEFAULT_BUDGETS = (0, 1, 2)
DEFAULT_BITS = (8, 4)
# the thresholds at which quantised messages are scored too (eval.byte_curve_bits_thresholds)
DEFAULT_BITS_THRESHOLDS = (0.0, 0.2, 0.5, 0.8, 0.9)


def curve_prefix(kind: str, value, threshold: float | None = None) -> str:
    """``curve_threshold0.5``, ``curve_budget1``, ``curve_bits8``, ``curve_bits8_threshold0.2``: the
    metrics.json prefix of one point (``threshold`` only for quantised messages)."""
    if kind not in CURVE_KINDS:
        raise ValueError(f"a curve point is one of {CURVE_KINDS}, got {kind!r}")
    if threshold is not None and kind != "bits":
        raise ValueError("only a quantised point (kind 'bits') takes a threshold beside its value")
    if kind == "threshold":
        return f"{CURVE_PREFIX}_{kind}{float(value):g}"
    at = "" if threshold is None else f"_threshold{float(threshold):g}"
    return f"{CURVE_PREFIX}_{kind}{int(value)}{at}"


def quantisable(method) -> bool:
    """Whether ``method`` sends f and u maps that ``message_precision`` can quantise."""
    inner = method.module if hasattr(method, "module") else method
    return hasattr(inner, "message_bits") and getattr(inner.cfg, "communicate", True)


def check_byte_curve(eval_cfg) -> tuple[list[float], list[int], list[int]]:
    """``eval.byte_curve_thresholds``, ``eval.byte_curve_budgets`` and ``eval.byte_curve_bits`` checked
    (before anything is trained); ([], [], []) with ``eval.byte_curve`` off. ``bits_thresholds``
    checks ``eval.byte_curve_bits_thresholds``."""
    if not bool(getattr(eval_cfg, "byte_curve", False)):
        return [], [], []
    bits_thresholds(eval_cfg)
    thresholds = [float(t) for t in getattr(eval_cfg, "byte_curve_thresholds", DEFAULT_THRESHOLDS)]
    budgets = [int(b) for b in getattr(eval_cfg, "byte_curve_budgets", DEFAULT_BUDGETS)]
    bits = [int(b) for b in getattr(eval_cfg, "byte_curve_bits", DEFAULT_BITS)]
    if any(not 1 <= b <= 16 for b in bits):
        raise ValueError(f"eval.byte_curve_bits are bits per value in 1-16, got {bits}")
    bad = [t for t in thresholds if not 0.0 <= t <= 1.0]
    if bad:
        raise ValueError(f"eval.byte_curve_thresholds are accept probabilities in [0, 1], got {bad}")
    if any(b < 0 for b in budgets):
        raise ValueError(f"eval.byte_curve_budgets are numbers of collaborators >= 0, got {budgets}")
    if not thresholds and not budgets and not bits:
        raise ValueError("eval.byte_curve=true with no threshold, no budget and no bit width: give "
                         "byte_curve_thresholds, byte_curve_budgets or byte_curve_bits")
    return thresholds, budgets, bits


def bits_thresholds(eval_cfg) -> list[float]:
    """``eval.byte_curve_bits_thresholds`` checked: accept probabilities in [0, 1]."""
    values = [float(t) for t in getattr(eval_cfg, "byte_curve_bits_thresholds", DEFAULT_BITS_THRESHOLDS)]
    bad = [t for t in values if not 0.0 <= t <= 1.0]
    if bad:
        raise ValueError(f"eval.byte_curve_bits_thresholds are accept probabilities in [0, 1], got {bad}")
    return values


def learned_policy(method) -> S.SelectionPolicy | None:
    """The model's learned selection stage (a DistributedDataParallel wrapper is looked through), or None."""
    inner = method.module if hasattr(method, "module") else method
    return next((m for m in inner.modules() if isinstance(m, S.SelectionPolicy)), None)


def threshold_stage(method):
    """The stage whose ``accept_threshold`` sets the model's operating point: A2MAML's learned policy
    (its accept probability), or Where2comm's confidence map (confidence x request); None otherwise."""
    inner = method.module if hasattr(method, "module") else method
    return next((m for m in inner.modules() if hasattr(m, "accept_threshold") and isinstance(m, S.Stage)), None)


@contextlib.contextmanager
def accept_threshold(method, threshold: float):
    """Evaluate ``method`` accepting where pi_theta's accept probability exceeds ``threshold``
    (instead of Eq. 5's argmax), or, for Where2comm, sending the cells whose confidence x request
    exceeds it; restored on exit. ValueError without such a stage."""
    policy = threshold_stage(method)
    if policy is None:
        raise ValueError(f"{type(method).__name__} has no learned selection policy to threshold")
    saved = policy.accept_threshold
    try:
        policy.accept_threshold = float(threshold)
        yield method
    finally:
        policy.accept_threshold = saved


def curve_point(method, val: TensorDictBase | None, test: TensorDictBase, corruption: SensorCorruption | None,
                device: torch.device, amp: bool = False) -> dict:
    """One point as the model stands: test AUROC, ADR at the validation-matched brake rate (NaN
    without a usable validation split) and bytes per frame (and its log2) on the test split."""
    scored = score_method(method, test, corruption, device, TEST_STREAM, amp=amp)
    metrics = scored.compute()
    matched = {}
    if val is not None and val.batch_size[0]:
        matched = matched_metrics(score_method(method, val, corruption, device, VAL_STREAM, amp=amp), scored)
    return {"auroc": metrics["auroc"], f"{MATCHED_PREFIX}_adr": matched.get(f"{MATCHED_PREFIX}_adr", math.nan),
            "bytes": metrics[BYTES_PER_FRAME], "log2_bytes": metrics[LOG2_BYTES_PER_FRAME]}


@contextlib.contextmanager
def _quantised_at(method, bits: int, threshold: float):
    with message_precision(method, bits), accept_threshold(method, threshold):
        yield method


def _settings(method, thresholds, budgets, bits=(), bits_at=()) -> list[tuple[str, object]]:
    """(prefix, context manager factory) of every point: thresholds, budgets, bit widths, then each
    bit width at each threshold of ``bits_at``."""
    inner = method.module if hasattr(method, "module") else method
    return ([(curve_prefix("threshold", t), lambda t=t: accept_threshold(inner, t)) for t in thresholds]
            + [(curve_prefix("budget", k), lambda k=k: selection_budget(inner, k, "policy")) for k in budgets]
            + [(curve_prefix("bits", b), lambda b=b: message_precision(inner, b)) for b in bits]
            + [(curve_prefix("bits", b, t), lambda b=b, t=t: _quantised_at(inner, b, t)) for b in bits for t in bits_at])


@torch.no_grad()
def score_points(method, td: TensorDictBase, corruption: SensorCorruption | None, device: torch.device,
                 settings, stream: int, batch_size: int = 256, amp: bool = False) -> list[EvalMetrics]:
    """``score_method`` of every setting at once: each batch is corrupted, checked and encoded once
    (the stages before the selection, Eq. 2 and the tokens, do not depend on the setting: evaluation
    draws no noise), then the selection, fusion, head and byte count run once per setting. The same
    metrics as one ``score_method`` pass per setting (tests/test_bandwidth.py)."""
    inner = method.module if hasattr(method, "module") else method
    inner.eval()
    stages = list(inner.pipeline.module)
    # the first stage a setting changes: the selection (or Where2comm's cell choice); the encoders before it run once
    cut = next(i for i, st in enumerate(stages) if isinstance(st, S._SelectionBase) or hasattr(st, "accept_threshold"))
    metrics = [EvalMetrics(inner.modalities) for _ in settings]
    for batch in iterate_batches(td, batch_size, shuffle=False):
        batch = (corruption(batch, stream=stream) if corruption is not None else batch).to(device)
        validate_batch(batch, inner.modalities, inner.encoded)
        with autocast(device, amp):
            batch = drop_broken_messages(batch)
            for stage in stages[:cut]:  # encoders and tokens: once per batch
                batch = stage(batch)
            for (_, setting), scored in zip(settings, metrics):  # each stage rewrites every key it writes
                with setting():
                    out = batch
                    for stage in stages[cut:]:
                        out = stage(out)
                    out.set(C.PACKAGE_BYTES, inner.package_bytes(out).float())
                    out.set(C.LINK, inner.links(out))
                    scored.update(out.to("cpu"))
    return metrics


def evaluate_byte_curve(method, val: TensorDictBase | None, test: TensorDictBase,
                        corruption: SensorCorruption | None, device: torch.device, eval_cfg,
                        amp: bool = False) -> dict:
    """Every point of ``eval.byte_curve`` on one trained model, keyed ``curve_<kind><value>_<metric>``;
    {} with ``eval.byte_curve`` off or for a model without a learned policy. The test and validation
    splits are each encoded once for all points (``score_points``)."""
    thresholds, budgets, bits = check_byte_curve(eval_cfg)
    if threshold_stage(method) is None:  # accept-all and the oracle: no policy to sweep, their messages to quantise
        thresholds = []
    if learned_policy(method) is None:  # a budget ranks by pi_theta's accept probability
        budgets = []
    if not quantisable(method):
        bits = []
    # quantised messages at other thresholds: for a model with a threshold to set
    bits_at = bits_thresholds(eval_cfg) if thresholds else []
    settings = _settings(method, thresholds, budgets, bits, bits_at)
    if not settings:
        return {}
    tests = score_points(method, test, corruption, device, settings, TEST_STREAM, amp=amp)
    vals = (score_points(method, val, corruption, device, settings, VAL_STREAM, amp=amp)
            if val is not None and val.batch_size[0] else [None] * len(settings))
    out = {}
    for (prefix, _), scored, val_scored in zip(settings, tests, vals):
        metrics = scored.compute()
        matched = matched_metrics(val_scored, scored)
        val_metrics = val_scored.compute() if val_scored is not None else {}
        point = {"auroc": metrics["auroc"], f"{MATCHED_PREFIX}_adr": matched.get(f"{MATCHED_PREFIX}_adr", math.nan),
                 "bytes": metrics[BYTES_PER_FRAME], "log2_bytes": metrics[LOG2_BYTES_PER_FRAME],
                 "val_auroc": val_metrics.get("auroc", math.nan), "val_bytes": val_metrics.get(BYTES_PER_FRAME, math.nan)}
        out.update({f"{prefix}_{name}": v for name, v in point.items()})
    return out
