"""trainer.amp: bf16 autocast on the CPU as on a GPU (a speed option that changes numbers; its paired
validation comparison is in docs/benchmarks.md)."""
from __future__ import annotations

import math

import torch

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


def test_a_run_with_amp_trains_its_convolutions_in_bf16_and_reports_finite_metrics(tmp_path, data_cache, monkeypatch):
    dtypes = set()
    forward = torch.nn.Conv2d.forward

    def record(self, x):
        y = forward(self, x)
        if torch.is_grad_enabled():  # the training pass (evaluation runs under no_grad)
            dtypes.add(y.dtype)
        return y

    monkeypatch.setattr(torch.nn.Conv2d, "forward", record)
    cfg = compose_config([*TINY, "trainer.amp=true", "trainer.epochs=1", "eval.controls=[]",
                          f"data.cache_dir={data_cache}", f"run_dir={tmp_path / 'run'}"])
    metrics = run(cfg)
    assert dtypes == {torch.bfloat16}
    assert all(math.isfinite(metrics[k]) for k in ("val_auroc", "auroc", "adr", "val_adr"))
