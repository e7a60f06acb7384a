"""Gymnasium / TorchRL compatibility of the simulator env."""
from __future__ import annotations

import os
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # run without install

from a2maml.sim import DrivingEnv, register_envs  # noqa: E402

IDS = ["a2maml/Overtaking-v0", "a2maml/LeftTurn-v0", "a2maml/RedLightViolation-v0"]
SMALL = {"episode_length": 6, "camera": {"height": 12, "width": 12}, "lidar": {"channels": 4, "azimuth_steps": 16}}


def test_register_envs_idempotent():
    ids = register_envs()
    assert ids == IDS
    register_envs()  # a second call must not raise
    for i in IDS:
        assert i in gym.registry


@pytest.mark.parametrize("env_id", IDS)
def test_gymnasium_check_env(env_id):
    from gymnasium.utils.env_checker import check_env

    register_envs()
    env = gym.make(env_id, config=SMALL, render_mode="rgb_array").unwrapped
    assert isinstance(env, DrivingEnv)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env, skip_render_check=False)
    obs, info = env.reset(seed=5)
    assert env.observation_space.contains(obs)
    img = env.render()
    assert img.ndim == 3 and img.shape[2] == 3 and img.dtype == np.uint8


@pytest.mark.parametrize("env_id", IDS)
def test_torchrl_check_env_specs(env_id):
    from torchrl.envs import GymWrapper
    from torchrl.envs.utils import check_env_specs

    register_envs()
    env = GymWrapper(gym.make(env_id, config=SMALL))
    check_env_specs(env, seed=0)
    td = env.rollout(4)
    assert td["agents", "rgb", "pixels"].shape[-3:] == (3, 12, 12)


def test_seeding_reproducible():
    env = DrivingEnv("left_turn", SMALL)
    o1, i1 = env.reset(seed=11)
    o2, i2 = env.reset(seed=11)
    assert i1["trail_seed"] == i2["trail_seed"] == 11
    assert np.array_equal(o1["agents"]["lidar"]["points"], o2["agents"]["lidar"]["points"])
    env.reset(seed=3)
    a = env.reset()[1]["trail_seed"]
    env.reset(seed=3)
    b = env.reset()[1]["trail_seed"]
    assert a == b  # unseeded resets draw the trail from the seeded np_random
    assert env.reset(options={"trail_seed": 42})[1]["trail_seed"] == 42
