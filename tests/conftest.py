"""Shared fixtures: Hydra-composed configs and models at test sizes."""
from __future__ import annotations

import os

import pytest

# Under pytest-xdist (`-n auto`, the README's test command) each worker runs one torch thread and the
# processes a test starts inherit one OpenMP thread: N workers on N cores, not N x N threads fighting.
if os.environ.get("PYTEST_XDIST_WORKER"):
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(int(os.environ["OMP_NUM_THREADS"]))

from trainers.experiment import CONF_DIR  # noqa: E402,F401  (tests read the same conf/ as the apps)


def compose_config(overrides=()):
    from trainers.experiment import compose

    return compose(overrides)


def build(method: str = "a2maml", num_agents: int = 4, overrides=()):
    from trainers.experiment import build_model

    return build_model(compose_config([f"method={method}", *overrides]), num_agents)


# data.balance.mode=none: tiny splits have too few frames per kinematic cell (tests/test_balance.py covers it);
# hazard_prob=0.8: the 1-trail validation and 2-trail test splits of every scenario then hold brake and
# no-brake frames, so the tests score a defined AUROC and ADR (a one-class split scores NaN)
TINY = ["data.balance.mode=none", "scenario.sim.hazard_prob=0.8", "data.train_trails=3", "data.test_trails=2", "data.val_trails=1",
        "scenario.sim.episode_length=30", "scenario.sim.camera.height=24", "scenario.sim.camera.width=24",
        "scenario.sim.lidar.channels=8", "scenario.sim.lidar.azimuth_steps=32",
        "trainer.epochs=2", "trainer.progress=false", "data.progress=false",
        "trainer.dagger_rounds=3", "trainer.dagger_trails=2", "trainer.dagger_frames=12"]  # loop=dagger's rounds: one tiny one


@pytest.fixture(scope="session")
def data_cache(tmp_path_factory):
    """One dataset cache for the whole test run (tiny datasets are generated once)."""
    return tmp_path_factory.mktemp("a2maml_cache")


@pytest.fixture
def tiny_cfg(tmp_path, data_cache):
    """A run config small enough for seconds-long end-to-end tests."""
    return compose_config([*TINY, f"data.cache_dir={data_cache}", f"run_dir={tmp_path / 'run'}"])
