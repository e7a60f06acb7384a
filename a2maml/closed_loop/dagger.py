"""DAgger-style data aggregation while training (``trainer.dagger_rounds``; docs/closed_loop.md).

An open-loop classifier trained on frames where another policy drove meets, once it drives,
states its training data rarely holds: after a false alarm the ego is slow or stopped next to a
conflict zone with the road clear, which looks like the frames where the expert brakes, so the
model keeps braking (over-braking: success below never-braking's). DAgger (Ross
et al., 2011) closes that gap: the learner drives, the expert labels the states the learner
visits, and those states join the training data.

Before each epoch ``e`` of ``dagger_epochs(trainer.dagger_rounds, trainer.epochs)`` (rounds
spread evenly over training) the model being trained drives
``trainer.dagger_trails`` fresh simulator trails of ``trainer.dagger_frames`` steps (seeds of
their own stream, ``trail_seed(data.seed, "dagger", round * trails + k)``: no stored split holds
them), with the run's sensor corruption under epoch ``e``'s training stream and the brake rule
``trainer.dagger_threshold`` (as ``eval.drive_threshold``; ``val_rate`` reads the validation
split). The omniscient expert labels every ``record_every``-th frame it visits (the scenario's
``sim.record_every``, as the stored splits), and those uncorrupted frames are appended to the
training split for the remaining epochs; training corruption is applied to them on the fly like
to every other frame. The test and validation splits are untouched, so the open-loop metrics
keep their meaning.

Each round's frames are written to ``<run dir>/dagger/round<r>`` (the dataset format of
a2maml.data.storage, keyed by the run's fingerprint), so a resumed run reads the frames its
model drove instead of driving again with a model it no longer has.
"""
from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path

import torch
from tensordict import TensorDictBase

from .. import contract as C
from ..data.generate import SCENARIO_IDS, trail_seed
from ..data.storage import FORMAT_VERSION, DatasetDir, DatasetError, SplitWriter, config_hash, open_dataset
from ..sim import SimConfig
from .driver import drive
from .thresholds import DAGGER_THRESHOLD_RULES, BrakeRule, brake_threshold

log = logging.getLogger("a2maml")


def dagger_epochs(rounds: int, epochs: int) -> list[int]:
    """The epochs before which the rounds drive: ``ceil(k * epochs / (rounds + 1))`` for k = 1 ..
    rounds, spread over training (4 epochs, 3 rounds: 1, 2, 3; 200 epochs, 3 rounds: 50, 100,
    150), each in 1 .. epochs - 1 (the model must have trained before it drives, and train after
    on what it adds); fewer epochs than that give fewer rounds (2 epochs: one round, before epoch 1)."""
    if rounds < 0:
        raise ValueError(f"trainer.dagger_rounds must be >= 0 (0 = off), got {rounds}")
    at = {-(-k * epochs // (rounds + 1)) for k in range(1, rounds + 1)}
    return sorted(e for e in at if 1 <= e < epochs)


def check_dagger(rounds: int, epochs: int, trails: int, frames: int) -> list[int]:
    """The aggregation epochs of ``trainer.dagger_rounds``, after checking its settings."""
    at = dagger_epochs(rounds, epochs)
    if rounds > 0 and (trails < 1 or frames < 2):
        raise ValueError(f"trainer.dagger_trails must be >= 1 and trainer.dagger_frames >= 2, got {trails} and {frames}")
    return at


class DaggerAggregation:
    """A ``pre_epoch`` hook of the Trainer: at each epoch of ``at`` it drives, labels and appends."""

    def __init__(self, scenario: str, sim_cfg: SimConfig, data_seed: int, val: TensorDictBase | None, corruption,
                 at: list[int], trails: int, frames: int, threshold, store: Path, fingerprint: str):
        self.scenario, self.data_seed, self.val, self.corruption = scenario, int(data_seed), val, corruption
        self.at, self.trails = list(at), int(trails)
        self.threshold = BrakeRule.parse(threshold, "trainer.dagger_threshold", DAGGER_THRESHOLD_RULES)
        self.sim_cfg = dataclasses.replace(sim_cfg, episode_length=int(frames))
        self.store, self.fingerprint = Path(store), fingerprint
        self.applied: set[int] = set()
        self.seconds = 0.0  # driving and labelling in this process (the run's time profile)

    def __call__(self, trainer) -> None:
        for r, epoch in enumerate(self.at):
            if epoch <= trainer.epoch and r not in self.applied:
                frames = self._frames(r, epoch, trainer)
                trainer.train_td = append_frames(trainer.train_td, frames)
                self.applied.add(r)

    def _key(self, r: int) -> str:
        return config_hash({"kind": "dagger", "fingerprint": self.fingerprint, "round": r})

    def _frames(self, r: int, epoch: int, trainer) -> TensorDictBase:
        path = self.store / f"round{r}"
        if path.exists():
            try:
                return open_dataset(path, expected_hash=self._key(r))["train"]
            except DatasetError as err:
                if epoch < trainer.epoch:
                    raise DatasetError(f"{err}; the run resumed after DAgger round {r} (epoch {epoch}) and the frames "
                                       "its model drove cannot be driven again: train the run from scratch") from err
        elif epoch < trainer.epoch:
            raise DatasetError(f"{path} is missing: the run resumed after DAgger round {r} (epoch {epoch}) and the "
                               "frames its model drove cannot be driven again: train the run from scratch")
        started = time.perf_counter()
        model = trainer.method
        cut = brake_threshold(self.threshold, None, model, self.corruption, val=self.val)
        seeds = [trail_seed(self.data_seed, "dagger", r * self.trails + k) for k in range(self.trails)]
        record: list = []
        logs = drive(self.scenario, self.sim_cfg, seeds, "model", model, self.corruption, device=trainer.device,
                     threshold=cut, stream=1 + epoch, record=record, record_every=self.sim_cfg.record_every)
        frames = torch.cat(record)
        # fresh ids after the training split's: the corruption key (INDEX) of every frame stays unique
        n = frames.batch_size[0]
        frames.set(C.INDEX, int(trainer.train_td.get(C.INDEX).max()) + 1 + torch.arange(n, dtype=torch.int64))
        frames.set(C.TRAIL_ID, int(trainer.train_td.get(C.TRAIL_ID).max()) + 1 + frames.get(C.TRAIL_ID))
        frames.set(C.SCENARIO_ID, torch.full((n,), SCENARIO_IDS[self.scenario], dtype=torch.int64))
        stats = {"round": r, "epoch": epoch, "frames": n, "brake_share": float(frames.get(C.LABEL).mean()),
                 "collision_rate": sum(x.collided for x in logs) / len(logs), "threshold": cut,
                 "seconds": round(time.perf_counter() - started, 1)}
        self.seconds += time.perf_counter() - started
        if trainer.dist.main:
            target = DatasetDir(path)
            staging = target.begin()
            writer = SplitWriter(staging / "train", frames[0], n)
            writer.write(frames)
            target.commit({"format": FORMAT_VERSION, "config": {"kind": "dagger", "round": r}, "config_hash": self._key(r),
                           "splits": {"train": {"trails": self.trails, **writer.close()}}, "dagger": stats})
        log.info("DAgger round %d before epoch %d: %d trails driven (collision %.2f, threshold %.3f), %d frames "
                 "added (brake share %.2f), %.1f s", r, epoch, self.trails, stats["collision_rate"], cut, n,
                 stats["brake_share"], stats["seconds"])
        return frames


def append_frames(train: TensorDictBase, frames: TensorDictBase) -> TensorDictBase:
    """The training split with ``frames`` appended; both must carry the same keys, shapes and dtypes."""
    want = {k: (train.get(k).dtype, tuple(train.get(k).shape[1:])) for k in train.keys(True, True)}
    have = {k: (frames.get(k).dtype, tuple(frames.get(k).shape[1:])) for k in frames.keys(True, True)}
    if want != have:
        diff = sorted(str(k) for k in set(want) ^ set(have)) or sorted(str(k) for k in want if want[k] != have.get(k))
        raise ValueError(f"DAgger frames do not match the training split's layout (keys {diff}): "
                         "trainer.dagger_rounds needs the built-in simulator's frames")
    return torch.cat([train.to_tensordict() if hasattr(train, "to_tensordict") else train,
                      frames.select(*train.keys(True, True))])
