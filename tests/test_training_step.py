"""Settings of the training step: trainer.amp (bf16 autocast on the CPU as on a GPU; a speed option
that changes numbers, its paired validation comparison in docs/benchmarks.md) and the training
split's own corruption strengths (corruption.train_*)."""
from __future__ import annotations

import math

import torch

from a2maml.data.corruption import SensorCorruption
from a2maml.evaluation import autocast
from tests.conftest import TINY, compose_config
from trainers.train import run


def test_amp_autocasts_to_bf16_on_the_cpu_and_not_without_it():
    cpu = torch.device("cpu")
    conv = torch.nn.Conv2d(2, 3, 3)
    x = torch.randn(1, 2, 8, 8)
    with autocast(cpu, True):
        assert conv(x).dtype == torch.bfloat16
    with autocast(cpu, False):
        assert conv(x).dtype == torch.float32


def test_a_run_trains_under_amp_and_the_training_ranges_and_evaluates_on_the_evaluation_ranges(tmp_path, data_cache,
                                                                                                  monkeypatch):
    """One tiny run for two settings of the training step: with trainer.amp its training convolutions
    are bf16 and its metrics finite; with corruption=augment its training batches (stream 1, epoch 0)
    are corrupted at the training ranges and every evaluation pass at the evaluation ranges."""
    dtypes, streams = set(), []
    forward, corrupt = torch.nn.Conv2d.forward, SensorCorruption.forward

    def record_conv(self, x):
        y = forward(self, x)
        if torch.is_grad_enabled():  # the training pass (evaluation runs under no_grad)
            dtypes.add(y.dtype)
        return y

    def record_corruption(self, td, stream=0):
        streams.append((stream, tuple(self.config.noise_std)))
        return corrupt(self, td, stream)

    monkeypatch.setattr(torch.nn.Conv2d, "forward", record_conv)
    monkeypatch.setattr(SensorCorruption, "forward", record_corruption)
    cfg = compose_config([*TINY, "trainer.amp=true", "corruption=augment", "trainer.epochs=1", "eval.controls=[]",
                          f"data.cache_dir={data_cache}", f"run_dir={tmp_path / 'run'}"])
    metrics = run(cfg)
    assert dtypes == {torch.bfloat16}
    assert all(math.isfinite(metrics[k]) for k in ("val_auroc", "auroc", "adr", "val_adr"))
    assert {r for stream, r in streams if stream == 1} == {(0.02, 0.6)}
    assert {r for stream, r in streams if stream != 1} == {(0.25, 0.6)}
