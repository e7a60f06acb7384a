"""Guarantees the documentation makes that a plausible bug would break without failing any other
test: DAgger's labels are the expert's, and every corruption strength follows its random draw."""
from __future__ import annotations

import torch

from a2maml import contract as C
from a2maml.closed_loop.driver import drive
from a2maml.config import typed
from a2maml.data.corruption import CorruptionConfig, SensorCorruption
from a2maml.data.generate import trail_seed
from a2maml.sim import SimConfig
from a2maml.testing import random_batch
from tests.conftest import TINY, compose_config


def test_dagger_frames_carry_the_experts_brake_not_the_models():
    """The learner drives, the expert labels what it visits (Ross et al., 2011): a model that never
    brakes drives into the hazards, and the frames it records are labelled brake where the expert
    would brake, which its own decisions never are."""
    from trainers.experiment import build_model

    cfg = compose_config([*TINY, "method=single_agent"])
    sim_cfg = typed(cfg.scenario.sim, SimConfig)
    sim_cfg.episode_length = 40
    model = build_model(cfg).eval()
    seeds = [trail_seed(0, "dagger", k) for k in range(4)]
    record: list = []
    drive(cfg.scenario.name, sim_cfg, seeds, "model", model, SensorCorruption(CorruptionConfig(p=0.0)),
                 threshold=1.0, record=record, record_every=1)  # a probability is never above 1: it never brakes
    labels = torch.cat([td.get(C.LABEL) for td in record])
    assert labels.numel() > 0 and labels.max() == 1.0, "no frame of the never-braking rollouts is labelled brake"
    assert 0.0 < labels.mean() < 1.0


def _uniform_batch(n: int = 400) -> "torch.Tensor":
    td = random_batch(n, 2, 16, 16, 128, seed=0, p_missing=0.0)
    td[C.AGENTS, "valid"][:] = True
    for m in C.MODALITIES:
        td[C.available_key(m)][:] = True
    td[C.LIDAR_MASK][:] = True
    td[C.RGB_PIXELS][:] = 128  # mid-grey: the added noise is never clipped at 0 or 255
    return td


def _spread(values: torch.Tensor, low: float, high: float) -> tuple[float, float]:
    """Where the lowest and highest values sit in [low, high], as fractions of the range."""
    return (float(values.min()) - low) / (high - low), (float(values.max()) - low) / (high - low)


def test_the_camera_noise_strength_spreads_over_its_range():
    low, high = 0.02, 0.1  # std as a fraction of 255: at most 26 levels around 128, never clipped
    cfg = CorruptionConfig(p=1.0, rgb_types=["gaussian_noise"], lidar_types=["blackout"], noise_std=[low, high])
    clean = _uniform_batch()
    out = SensorCorruption(cfg)(clean.clone())
    noise = (out[C.RGB_PIXELS].float() - clean[C.RGB_PIXELS].float()).flatten(2).std(-1) / 255  # [frames, agents]
    lo, hi = _spread(noise.flatten(), low, high)
    assert lo < 0.2 and hi > 0.8, f"noise std covers only {lo:.2f}-{hi:.2f} of corruption.noise_std"


def test_the_lidar_ray_drop_fraction_spreads_over_its_range():
    low, high = 0.6, 0.95
    cfg = CorruptionConfig(p=1.0, rgb_types=["blackout"], lidar_types=["ray_drop"], drop_fraction=[low, high])
    clean = _uniform_batch()
    out = SensorCorruption(cfg)(clean.clone())
    dropped = 1 - out[C.LIDAR_MASK].float().flatten(2).mean(-1)  # [frames, agents], 128 rays each
    lo, hi = _spread(dropped.flatten(), low, high)
    assert lo < 0.2 and hi > 0.8, f"drop fraction covers only {lo:.2f}-{hi:.2f} of corruption.drop_fraction"
