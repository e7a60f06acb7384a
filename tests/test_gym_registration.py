"""The Gymnasium ids as Gymnasium users expect them: importing ``a2maml.sim`` registers them, and
``gym.make("a2maml.sim:<id>")`` works in a fresh interpreter (Gymnasium imports the module first)."""
from __future__ import annotations

import os
import subprocess
import sys
import warnings

import gymnasium as gym
import pytest

import a2maml.sim
from a2maml.sim import SCENARIOS, register_envs

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
IDS = [cls.env_id for cls in SCENARIOS.values()]
SCENARIOS_BY_ID = {cls.env_id: name for name, cls in SCENARIOS.items()}
SMALL = {"episode_length": 6, "camera": {"height": 12, "width": 12}, "lidar": {"channels": 4, "azimuth_steps": 16}}


def fresh_python(code: str) -> str:
    """Run ``code`` in a new interpreter (nothing of a2maml imported yet); returns its stdout."""
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    return done.stdout


def test_the_ids_are_the_three_scenarios():
    assert sorted(IDS) == ["a2maml/LeftTurn-v0", "a2maml/Overtaking-v0", "a2maml/RedLightViolation-v0"]
    for env_id in IDS:
        assert env_id in gym.registry  # registered by the import at the top of this file


def test_registration_is_idempotent():
    before = {i: gym.registry[i] for i in IDS}
    assert sorted(register_envs()) == sorted(IDS)
    assert sorted(register_envs()) == sorted(IDS)
    assert {i: gym.registry[i] for i in IDS} == before


def test_importing_a2maml_sim_registers_the_ids():
    out = fresh_python(
        "import gymnasium as gym\n"
        "before = [i for i in gym.registry if i.startswith('a2maml/')]\n"
        "import a2maml\n"
        "after_package = [i for i in gym.registry if i.startswith('a2maml/')]\n"
        "import a2maml.sim\n"
        "after_sim = sorted(i for i in gym.registry if i.startswith('a2maml/'))\n"
        "print(len(before), len(after_package), ','.join(after_sim))\n")
    assert out.split() == ["0", "0", ",".join(sorted(IDS))]


def test_module_colon_form_in_a_fresh_interpreter():
    out = fresh_python(
        "import gymnasium as gym\n"
        f"env = gym.make('a2maml.sim:a2maml/LeftTurn-v0', config={SMALL!r})\n"
        "obs, info = env.reset(seed=0)\n"
        "obs, reward, terminated, truncated, info = env.step(0)\n"
        "print(type(env.unwrapped).__name__, env.unwrapped.scenario)\n")
    assert out.split() == ["DrivingEnv", "left_turn"]


@pytest.mark.parametrize("module", ["", "a2maml.sim:"])
@pytest.mark.parametrize("env_id", IDS)
def test_each_env_resets_and_steps(env_id, module):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the passive env checker's notes on unbounded boxes
        env = gym.make(module + env_id, config=SMALL)
        obs, info = env.reset(seed=0)
        assert env.observation_space.contains(obs)
        assert "expert_brake" in info
        for action in (0, 1):
            obs, reward, terminated, truncated, info = env.step(action)
            assert env.observation_space.contains(obs)
            if terminated or truncated:
                break
    assert isinstance(env.unwrapped, a2maml.sim.DrivingEnv)
    assert env.unwrapped.scenario == SCENARIOS_BY_ID[env_id]
    env.close()
