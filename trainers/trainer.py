"""The common supervised trainer shared by every method.

Adam + cosine annealing over epochs, losses as a TensorDict of ``loss_*``
entries (summed), hooks named as TorchRL's trainer names them
(``pre_epoch``, ``process_optim_batch``, ``post_loss``, ``post_optim``,
``post_steps``, ``post_epoch``), evaluation every N epochs, atomic ``best.pt``
and ``last.pt`` checkpoints that load with ``torch.load(weights_only=True)``,
exact resume, TorchRL loggers, tqdm progress, optional bf16 autocast on GPU,
and DDP when launched by ``torchrun`` (gloo on CPU, NCCL on GPU).

Determinism: the data order of epoch e is a permutation seeded by
(seed, e); training corruption uses stream 1 + e (test: stream 0); the torch
RNG state (Gumbel and feature noise) is saved with each checkpoint. A run
resumed from epoch e's checkpoint therefore ends bit-identical to an
uninterrupted run (tests/test_training.py).
"""
from __future__ import annotations

import json
import math
import os
import time
import warnings
from collections import defaultdict
from pathlib import Path
from typing import Callable

import torch
from tensordict import TensorDictBase
from tqdm.auto import tqdm

from a2maml import contract as C
from a2maml.data.corruption import SensorCorruption
from a2maml.data.storage import iterate_batches
from a2maml.evaluation import TEST_STREAM, VAL_STREAM, autocast, evaluate_budgets, evaluate_controls, \
    evaluate_pose_errors, score_method
from a2maml.heldout import evaluate_heldout
from a2maml.metrics import EvalMetrics
from trainers.checkpoint import atomic_save, load_checkpoint
from trainers.devices import init_distributed, resolve_device

HOOKS = ("pre_epoch", "process_optim_batch", "post_loss", "post_optim", "post_steps", "post_epoch")


def class_balance_weight(train: TensorDictBase) -> torch.Tensor:
    """n_no_brake / n_brake over the training frames: BCE's pos_weight for balanced classes."""
    label = train.get(C.LABEL)
    pos = float((label > 0.5).sum())
    if pos == 0 or pos == label.numel():
        warnings.warn(f"trainer.class_balance: the training split has {int(pos)} brake frames of "
                      f"{label.numel()}, so there is nothing to balance; brake frames keep weight 1")
        return torch.tensor(1.0)
    return torch.tensor((label.numel() - pos) / pos)


def clean_sensor_copy(batch: TensorDictBase) -> TensorDictBase:
    """The agents' sensor entries before corruption ([B, A] batch): the training target of
    ``method.uncertainty_objective=feature_nll`` (a2maml/methods/a2maml.py); never a model input."""
    agents = batch.get(C.AGENTS)
    return agents.select(*[m for m in C.MODALITIES if m in agents.keys()]).clone()


class TrainStep(torch.nn.Module):
    """forward(batch) -> (total loss, {loss_*}): plain tensors out, so DDP can track which
    parameters took part (it cannot look inside a TensorDict)."""

    def __init__(self, method: torch.nn.Module):
        super().__init__()
        self.method = method

    def forward(self, batch):
        losses = self.method.losses(self.method(batch))
        return sum(losses.values()), losses.to_dict()


class Trainer:
    def __init__(self, model: torch.nn.Module, train: TensorDictBase, test: TensorDictBase,
                 corruption: SensorCorruption, cfg, run_dir: Path, seed: int, fingerprint: str,
                 logger=None, val: TensorDictBase | None = None):
        self.cfg = cfg
        # best.pt is chosen on the validation split when there is one, never on test (test metrics are reported, not chosen on);
        # without one, on the test split's F1 (reported metrics are the last epoch's either way)
        self.val_td = val
        self.last_val: dict | None = None  # the validation metrics of the model after the last epoch
        # that model's scored validation and test passes (EvalMetrics): the matched-rate metrics
        # are computed from them without another forward pass (train.py); None after a resume
        self.last_scores: dict[str, EvalMetrics] = {}
        self.run_dir = Path(run_dir)
        self.ckpt_dir = self.run_dir / "checkpoints"
        self.seed = seed
        self.fingerprint = fingerprint
        self.logger = logger
        self.train_td, self.test_td = train, test
        self.corruption = corruption
        self.train_corruption = corruption.for_training()  # corruption.train_*: augmented strengths, training only
        self.device = resolve_device(cfg.device, int(os.environ.get("LOCAL_RANK", "0")))
        self.dist = init_distributed(self.device)
        self.method = model.to(self.device)  # unwrapped: evaluation, state_dict
        if cfg.class_balance and self.method.objective.terms["task"].brake_weight is None:  # fixed when the model is built, not here
            raise ValueError("trainer.class_balance=true needs a model built with its brake weight: "
                             "build_model(cfg, num_agents, brake_weight=class_balance_weight(train))")
        self.step = TrainStep(self.method)
        if self.dist.world > 1:
            ids = [self.device.index] if self.device.type == "cuda" else None
            self.step = torch.nn.parallel.DistributedDataParallel(self.step, device_ids=ids, find_unused_parameters=True)
        if cfg.compile:  # the same module, traced: parameters, state_dict and evaluation are the eager method's
            self.step = torch.compile(self.step, backend=cfg.compile_backend)
        self.optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(self.optimizer, T_max=max(cfg.epochs, 1))
        self.hooks: dict[str, list[Callable]] = defaultdict(list)
        self.epoch = 0  # next epoch to run
        self.best = -math.inf
        self.history: list[dict] = []
        self.train_seconds = 0.0
        self.train_frames = 0
        self.eval_seconds = 0.0  # scoring passes inside fit, this process only (the run's time profile)

    # ---------------------------------------------------------------- hooks
    def register_op(self, hook: str, fn: Callable) -> None:
        if hook not in HOOKS:
            raise ValueError(f"unknown hook {hook!r}; choose from {HOOKS}")
        self.hooks[hook].append(fn)

    def _run_hooks(self, hook: str, *args):
        for fn in self.hooks[hook]:
            out = fn(*args)
            if out is not None:
                args = (out, *args[1:])
        return args[0] if args else None

    # ----------------------------------------------------------- checkpoints
    def state(self) -> dict:
        return {
            "model": self.method.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "epoch": self.epoch,
            "best": self.best,
            "history": json.dumps(self.history),
            "rng": torch.get_rng_state(),
            "fingerprint": self.fingerprint,
            "train_seconds": self.train_seconds,
            "train_frames": self.train_frames,
            "num_agents": int(self.method.num_agents),  # rebuilds the model without its data (trainers/experiment.py)
        }

    def save(self, name: str) -> None:
        if self.dist.main:
            self.ckpt_dir.mkdir(parents=True, exist_ok=True)
            atomic_save(self.state(), self.ckpt_dir / name)

    def restore(self, path: Path) -> None:
        ckpt = load_checkpoint(path, self.fingerprint)
        self.method.load_state_dict(ckpt["model"])
        self.optimizer.load_state_dict(ckpt["optimizer"])
        self.scheduler.load_state_dict(ckpt["scheduler"])
        self.epoch = int(ckpt["epoch"])
        self.best = float(ckpt["best"])
        self.history = json.loads(ckpt["history"])
        self.train_seconds = float(ckpt["train_seconds"])
        self.train_frames = int(ckpt["train_frames"])
        torch.set_rng_state(ckpt["rng"])

    # -------------------------------------------------------------- training
    def _autocast(self):
        return autocast(self.device, self.cfg.amp)

    def train_epoch(self, bar) -> dict:
        self.method.train()
        if hasattr(self.method, "set_epoch"):  # e.g. A2MAML's policy warm-up
            self.method.set_epoch(self.epoch)
        gen = torch.Generator().manual_seed(self.seed * 100_003 + self.epoch)
        sums, steps = defaultdict(float), 0
        start = time.perf_counter()
        frames = 0
        for batch in iterate_batches(self.train_td, self.cfg.batch_size, shuffle=True, generator=gen,
                                     shard=(self.dist.rank, self.dist.world)):
            clean = clean_sensor_copy(batch) if self.method.needs_clean_inputs else None
            batch = self.train_corruption(batch, stream=1 + self.epoch)
            if clean is not None:  # the feature_nll objective's target: the encoders on the uncorrupted input
                batch.set(C.CLEAN, clean)
            batch = batch.to(self.device)
            batch = self._run_hooks("process_optim_batch", batch)
            with self._autocast():
                _, losses = self.step(batch)
            losses = self._run_hooks("post_loss", losses)
            total = sum(losses.values())
            if not torch.isfinite(total):
                raise FloatingPointError(f"non-finite loss at epoch {self.epoch}: {losses}")
            self.optimizer.zero_grad(set_to_none=True)
            total.backward()
            if self.cfg.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(self.method.parameters(), self.cfg.grad_clip)
            self.optimizer.step()
            self._run_hooks("post_optim", self)
            for k, v in losses.items():
                sums[k] += float(v.detach())
            steps += 1
            frames += batch.batch_size[0]
            bar.update(1)
            bar.set_postfix(epoch=self.epoch, loss=f"{float(total.detach()):.3f}", refresh=False)
        self.scheduler.step()
        self.train_seconds += time.perf_counter() - start
        self.train_frames += frames * self.dist.world
        return {k: v / max(steps, 1) for k, v in sums.items()}

    def score(self, td: TensorDictBase | None = None, batch_size: int = 256, stream: int = TEST_STREAM,
              control: Callable[[TensorDictBase], TensorDictBase] | None = None) -> EvalMetrics:
        """The corrupted test split (corruption stream 0), or ``td``, scored (``score_method``)."""
        td = self.test_td if td is None else td
        return score_method(self.method, td, self.corruption, self.device, stream, batch_size, self.cfg.amp, control)

    def evaluate(self, td: TensorDictBase | None = None, batch_size: int = 256, stream: int = TEST_STREAM,
                 control: Callable[[TensorDictBase], TensorDictBase] | None = None) -> dict:
        """Metrics on the corrupted test split (corruption stream 0), or on ``td``; deterministic."""
        return self.score(td, batch_size, stream, control).compute()

    def evaluate_controls(self, controls, shuffle_seed: int = 0) -> dict:
        """The test metrics under each sensor-blind control (``<prefix>_<metric>``)."""
        return evaluate_controls(self.method, self.test_td, self.corruption, self.device, controls, shuffle_seed,
                                 amp=self.cfg.amp)

    def evaluate_pose_errors(self, sigmas) -> dict:
        """The test metrics under each test-time localisation error (``pose_error<sigma>_<metric>``)."""
        return evaluate_pose_errors(self.method, self.test_td, self.corruption, self.device, sigmas, amp=self.cfg.amp)

    def evaluate_heldout(self, eval_cfg, val: TensorDictBase | None) -> dict:
        """The held-out fault protocol's metrics (a2maml/heldout.py; {} with ``eval.heldout`` off)."""
        return evaluate_heldout(self.method, val, self.test_td, self.corruption, self.device, eval_cfg, amp=self.cfg.amp)

    def evaluate_budgets(self, budgets, ranks) -> dict:
        """The test metrics under each bandwidth budget and ranking (``budget<K>_<rank>_<metric>``)."""
        return evaluate_budgets(self.method, self.test_td, self.corruption, self.device, budgets, ranks,
                                amp=self.cfg.amp)

    def steps_per_epoch(self) -> int:
        n = self.train_td.batch_size[0] // self.dist.world
        return math.ceil(n / self.cfg.batch_size)

    def fit(self, resume: bool = False) -> dict:
        last = self.ckpt_dir / "last.pt"
        if resume and last.exists():
            self.restore(last)
        total_steps = self.cfg.epochs * self.steps_per_epoch()
        bar = tqdm(total=total_steps, initial=self.epoch * self.steps_per_epoch(), desc="train",
                   disable=not (self.cfg.progress and self.dist.main), dynamic_ncols=True)
        metrics = self.history[-1]["eval"] if self.history and "eval" in self.history[-1] else {}
        while self.epoch < self.cfg.epochs:
            self._run_hooks("pre_epoch", self)
            bar.total = bar.n + (self.cfg.epochs - self.epoch) * self.steps_per_epoch()  # a hook may add frames (DAgger)
            losses = self.train_epoch(bar)
            record = {"epoch": self.epoch, **losses, "lr": self.scheduler.get_last_lr()[0]}
            is_last = self.epoch + 1 == self.cfg.epochs
            if is_last or (self.epoch + 1) % max(self.cfg.eval_every, 1) == 0:
                scored = time.perf_counter()
                scores = self.score()
                metrics = record["eval"] = scores.compute()
                bar.set_postfix(epoch=self.epoch, loss=f"{losses.get('loss_task', 0):.3f}",
                                adr=f"{metrics['adr']:.3f}", eir=f"{metrics['eir']:.3f}")
                chooser, val_scores = metrics, None
                if self.val_td is not None:
                    val_scores = self.score(self.val_td, stream=VAL_STREAM)
                    chooser = record["val"] = val_scores.compute()
                    if is_last:
                        self.last_val = chooser
                if is_last:
                    self.last_scores = {"test": scores, "val": val_scores}
                self.eval_seconds += time.perf_counter() - scored
                score = chooser["f1"] if math.isfinite(chooser["f1"]) else -math.inf
                if score > self.best or not (self.ckpt_dir / "best.pt").exists():
                    self.best = score
                    self.epoch += 1
                    self.save("best.pt")
                    self.epoch -= 1
            self.history.append(record)
            self._log(record)
            self._run_hooks("post_steps", self)
            self.epoch += 1
            self.save("last.pt")
            self._run_hooks("post_epoch", self)
        bar.close()
        return metrics

    def _log(self, record: dict) -> None:
        if self.logger is None or not self.dist.main:
            return
        step = record["epoch"]
        for k, v in record.items():
            if k.startswith("loss") or k == "lr":
                self.logger.log_scalar(f"train/{k}", float(v), step=step)
        for k, v in record.get("eval", {}).items():
            if isinstance(v, float) and math.isfinite(v):
                self.logger.log_scalar(f"eval/{k}", v, step=step)

    def throughput(self) -> float:
        return self.train_frames / self.train_seconds if self.train_seconds else float("nan")
