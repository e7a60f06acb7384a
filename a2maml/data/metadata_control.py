"""The metadata control: gradient-boosted trees on every non-sensor input a method receives.

Why. The ``blind`` method (a2maml/methods/blind.py) is a learned sensor-blind control: it shares
the training recipe of the sensor methods, so a recipe that underfits the metadata gives a weak
floor (gradient-boosted trees on the same inputs score up to 0.2 AUROC above it). A result says
something about the sensors only where it clears the *strongest* model that reads no sensor, so
the report also fits this control, a strong off-the-shelf tabular learner, and checks against the
stronger of the two (trainers/report/claims.py).

What it reads (the data contract's inputs without a sensor array; docs/data.md): per agent slot
its pose (x, y, yaw in the ego frame), speed, ``valid``, ``in_range``, each modality's
``available`` flag and, where the data has it, the message ``delay``; one row per frame with the
slots as columns (slot-major). What the ego cannot receive is missing (NaN, which the trees
handle natively): a collaborator's values where it is not linked (not valid, out of range, or a
broken, non-finite message, as ``methods.base.drop_broken_messages`` treats it). Variants:

* ``fleet``: every slot: what a collaborative method receives besides sensors;
* ``ego``: slot 0 only (the ego's speed and its sensor flags): what the single agent receives
  besides its sensors, the control the single agent must clear;
* ``fleet_frame``: ``fleet`` plus the frame's index in its trail, which no model reads (a model
  with a memory of the trail could infer it): reported as information, checked against nothing.

How. scikit-learn's ``HistGradientBoostingClassifier`` (fixed ``random_state``, no early stopping,
so a fit is a function of its data), trained on the train split, one setting of ``GRID`` chosen on
the validation split's AUROC (the grid's first setting where the data has no validation split),
scored on the test split (AUROC as ``EvalMetrics`` computes it). It depends on the dataset
(and its ``data.balance``) only, never on a method, a training seed or the sensor corruption, so
it is fitted once per dataset and cached as JSON beside the dataset directory
(``<dataset>.metadata_control-<key>.json``, written atomically; the key covers the balance, the
grid, the variants, this module's version and scikit-learn's). Message faults
(``corruption.message_p``) are not applied: the control sees the messages as sent.
"""
from __future__ import annotations

import itertools
import logging
import math
import time
from pathlib import Path
from typing import Mapping

import numpy as np
import torch
from tensordict import TensorDictBase

from .. import contract as C
from ..metrics import json_metrics
from ..results import ResultFileError, read_result, write_atomic
from .storage import config_hash

log = logging.getLogger("a2maml")

VARIANTS = ("fleet", "ego", "fleet_frame")
# the hyper-parameters chosen on validation (max_iter read off staged predictions of one fit); the
# first of each is the fallback without a val split
GRID = {"learning_rate": (0.05, 0.1), "max_leaf_nodes": (31, 15), "max_iter": (300, 100, 200)}
RANDOM_STATE = 0
# measured on the 2-core VM under load: 24 training frames fit 7x slower on 2 threads than on 1
FRAMES_PER_THREAD = 10_000
METADATA_PREFIX = "metadata_"  # every result key of the control starts so
METADATA_FILE = "metadata_control.json"  # a finished run's copy (trainers/metadata_control.py)
VERSION = 1  # bump when the features or the fit change: old cache files are then not read
NOTE = ("gradient-boosted trees on the non-sensor inputs (a2maml/data/metadata_control.py): fitted on train, "
        "chosen on val, scored on test; depends on the dataset only")


def prefix(variant: str) -> str:
    """The result-file prefix of a variant: ``metadata_<variant>`` (``metadata_fleet_auroc``, ...)."""
    if variant not in VARIANTS:
        raise ValueError(f"unknown metadata control variant {variant!r}; choose from {list(VARIANTS)}")
    return f"metadata_{variant}"


def _modalities(split: TensorDictBase) -> list[str]:
    group = split.get(C.AGENTS)
    return [m for m in C.MODALITIES if C.available_key(m)[1:] in group.keys(include_nested=True)]


def metadata_features(split: TensorDictBase, variant: str, modalities: list[str] | None = None) -> np.ndarray:
    """[N, F] float32 features of ``variant`` for the frames of ``split`` (read: pose, speed, valid,
    in_range, availability flags, delay if present, frame_id for ``fleet_frame``; never a sensor
    array or a diagnostic key). Unlinked collaborators' values are NaN."""
    prefix(variant)
    modalities = _modalities(split) if modalities is None else modalities
    pose, speed = split.get(C.POSE).float(), split.get(C.SPEED).float()
    valid, in_range = split.get(C.VALID).bool(), split.get(C.IN_RANGE).bool()
    values = [pose, speed.unsqueeze(-1)]
    if C.DELAY in split.keys(include_nested=True):
        values.append(split.get(C.DELAY).float().unsqueeze(-1))
    values += [split.get(C.available_key(m)).float().unsqueeze(-1) for m in modalities]
    values = torch.cat(values, dim=-1)  # [N, A, K]
    finite = torch.isfinite(values).all(-1)
    linked = valid & in_range & finite
    linked[:, 0] = True  # the ego's own row (a non-finite one is an input error for every method)
    values = torch.where(linked.unsqueeze(-1), values, torch.full_like(values, float("nan")))
    flags = torch.stack([valid.float(), (in_range & finite).float()], dim=-1)
    rows = torch.cat([values, flags], dim=-1)  # [N, A, K + 2]
    if variant == "ego":
        rows = rows[:, :1]
    out = rows.reshape(rows.shape[0], -1)
    if variant == "fleet_frame":
        out = torch.cat([out, split.get(C.FRAME_ID).float().unsqueeze(-1)], dim=-1)
    return out.numpy().astype(np.float32)


def _labels(split: TensorDictBase) -> np.ndarray:
    return (split.get(C.LABEL).float() > 0.5).numpy().astype(np.int64)


def auroc(scores: np.ndarray, labels: np.ndarray) -> float:
    """AUROC as the runs' metrics compute it (torchmetrics); NaN with one class only."""
    from torchmetrics.functional.classification import binary_auroc  # as a2maml.metrics does

    if labels.size == 0 or labels.min() == labels.max():
        return float("nan")
    return float(binary_auroc(torch.as_tensor(scores, dtype=torch.float32), torch.as_tensor(labels)))


def _settings(grid: Mapping[str, tuple]) -> list[dict]:
    keys = [k for k in grid if k != "max_iter"]
    return [dict(zip(keys, combo)) for combo in itertools.product(*(grid[k] for k in keys))]


class Fitted:
    """A fitted classifier and the feature columns it reads: a column with no value on the train
    split (a slot that is never linked there) carries nothing and is dropped (the binning needs one)."""

    def __init__(self, model, keep: np.ndarray):
        self.model, self.keep = model, keep

    def columns(self, features: np.ndarray) -> np.ndarray:
        return features[:, self.keep]


def fit(features: np.ndarray, labels: np.ndarray, setting: Mapping, max_iter: int) -> Fitted:
    """One HistGradientBoostingClassifier, deterministic (fixed random_state, no early stopping)."""
    from sklearn.ensemble import HistGradientBoostingClassifier  # deferred: only this control needs scikit-learn

    keep = ~np.isnan(features).all(axis=0)
    model = HistGradientBoostingClassifier(early_stopping=False, random_state=RANDOM_STATE, max_iter=int(max_iter),
                                           **setting)
    return Fitted(model.fit(features[:, keep], labels), keep)


def predict(fitted: Fitted, features: np.ndarray, iterations: int | None = None) -> np.ndarray:
    """The brake probability of each frame, after ``iterations`` boosting iterations (all: None)."""
    model, x = fitted.model, fitted.columns(features)
    if iterations is None or iterations >= model.n_iter_:
        return model.predict_proba(x)[:, 1]
    for i, prob in enumerate(model.staged_predict_proba(x), start=1):
        if i == iterations:
            return prob[:, 1]
    raise ValueError(f"the model has {model.n_iter_} iterations, not {iterations}")


def _staged_scores(fitted: Fitted, features: np.ndarray, labels: np.ndarray, stages: list[int]) -> dict[int, float]:
    """Validation AUROC after each number of iterations in ``stages`` (one pass over the stages)."""
    out = {}
    for i, prob in enumerate(fitted.model.staged_predict_proba(fitted.columns(features)), start=1):
        if i in stages:
            out[i] = auroc(prob[:, 1], labels)
    return out


def fit_variant(train: TensorDictBase, val: TensorDictBase | None, test: TensorDictBase, variant: str,
                grid: Mapping[str, tuple] | None = None) -> tuple[dict, object, int]:
    """(the variant's result keys, the chosen model, its iterations): each setting of ``grid`` fitted
    on train and scored on val (the iteration counts of ``max_iter`` read off one fit at the
    largest, as a model fitted with fewer iterations is the same trees cut short), the best on
    val scored on test."""
    grid = GRID if grid is None else grid
    mods = _modalities(train)
    x_train, y_train = metadata_features(train, variant, mods), _labels(train)
    settings, stages = _settings(grid), sorted(int(k) for k in grid["max_iter"])
    pre = prefix(variant)
    if len(np.unique(y_train)) < 2:  # one class: nothing to learn, every AUROC undefined
        return {f"{pre}_auroc": float("nan"), f"{pre}_val_auroc": float("nan")}, None, 0
    best, best_iter, best_val, best_model = settings[0], int(grid["max_iter"][0]), float("nan"), None
    if val is not None and val.batch_size[0] > 0:
        x_val, y_val = metadata_features(val, variant, mods), _labels(val)
        for setting in settings:
            model = fit(x_train, y_train, setting, stages[-1])
            for iterations, score in sorted(_staged_scores(model, x_val, y_val, stages).items()):
                if best_model is None or (math.isfinite(score) and not score <= best_val):  # ties: the first
                    best, best_iter, best_val, best_model = setting, iterations, score, model
    if best_model is None:
        best_model = fit(x_train, y_train, best, best_iter)
    test_score = auroc(predict(best_model, metadata_features(test, variant, mods), best_iter), _labels(test))
    out = {f"{pre}_auroc": test_score, f"{pre}_val_auroc": best_val, f"{pre}_max_iter": float(best_iter),
           **{f"{pre}_{k}": float(v) for k, v in best.items()}}
    return out, best_model, best_iter


def metadata_control(train: TensorDictBase, val: TensorDictBase | None, test: TensorDictBase, threads: int = 1,
                     grid: Mapping[str, tuple] | None = None, variants=VARIANTS) -> dict:
    """Every variant's result keys, fitted with at most ``threads`` threads (OpenMP): one per
    ``FRAMES_PER_THREAD`` training frames, as below that a thread costs more than it brings."""
    from threadpoolctl import threadpool_limits  # scikit-learn's own dependency

    started = time.perf_counter()
    out = {}
    threads = max(1, min(int(threads), int(train.batch_size[0]) // FRAMES_PER_THREAD))
    with threadpool_limits(limits=threads):
        for variant in variants:
            out.update(fit_variant(train, val, test, variant, grid)[0])
    out.update({f"metadata_control_frames_{name}": int(td.batch_size[0])
                for name, td in (("train", train), ("val", val), ("test", test)) if td is not None})
    out["metadata_control_seconds"] = time.perf_counter() - started
    return out


def balance_settings(data_cfg) -> dict | None:
    """The ``data.balance`` section of a run's data config as a dict (None where it has none)."""
    balance = data_cfg.get("balance") if data_cfg is not None else None
    return None if balance is None else {str(k): balance[k] for k in balance}


def cache_path(dataset: str | Path, balance: Mapping | None = None, grid: Mapping[str, tuple] | None = None) -> Path:
    """Where the control of ``dataset`` (under ``data.balance`` = ``balance``) is cached: beside it."""
    import sklearn  # deferred, as in fit

    grid = GRID if grid is None else grid
    balance = dict(balance) if balance is not None else {"mode": "none"}
    if balance.get("mode", "none") == "none":
        balance = {"mode": "none"}  # every frame: the bins and seed play no part
    key = config_hash({"balance": balance, "grid": {k: list(v) for k, v in grid.items()}, "variants": list(VARIANTS),
                       "version": VERSION, "sklearn": sklearn.__version__, "random_state": RANDOM_STATE})
    dataset = Path(dataset)
    return dataset.with_name(f"{dataset.name}.metadata_control-{key[:8]}.json")


def cached_metadata_control(data, balance: Mapping | None = None, threads: int = 1) -> dict:
    """The control of ``data`` (a2maml.data.sources.Data, balanced by ``balance``), read from its
    cache file when there is one, else fitted and cached (a cache that cannot be written is
    warned about, and the result returned all the same)."""
    path = cache_path(data.path, balance)
    if path.is_file():
        try:
            return {k: v for k, v in read_result(path).items() if k.startswith("metadata_")}
        except ResultFileError as err:
            log.warning("%s; fitting the metadata control again", err)
    result = metadata_control(data.train, data.val, data.test, threads)
    try:
        write_atomic(path, json_metrics({**result, "dataset": str(data.path), "note": NOTE}))
    except OSError as err:
        log.warning("%s: the metadata control is not cached", err)
    return result
