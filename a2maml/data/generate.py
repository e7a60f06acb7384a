"""Expert rollouts of the built-in simulator, through TorchRL, into memmap datasets.

``ensure_dataset`` is what the trainer calls: it returns the directory of the
dataset for (scenario, simulator config, data config), generating it when it
is missing. The directory name carries a hash of everything that shaped the
data, so a changed config can never silently reuse stale frames; an existing
directory is validated (complete, hash, file sizes) before it is used.
"""
from __future__ import annotations

import ast
import contextlib

import dataclasses
import hashlib
import threading
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from tqdm.auto import tqdm

from .. import __version__, filelock
from .. import contract as C
from .. import sim as sim_pkg
from ..sim import SimConfig
from ..sim.env import DrivingEnv
from ..sim.behaviour import BehaviourPolicy
from ..sim.scenarios import SCENARIOS, check_config
from .storage import FORMAT_VERSION, SPLIT_IDS, DatasetDir, SplitWriter, config_hash, open_dataset

SCENARIO_IDS = {name: cls.id for name, cls in SCENARIOS.items()}  # stored with every frame (C.SCENARIO)
INFO_KEYS = ("expert_brake", "hazard_present", "hazard_visible", "lidar_hazard_hit", "zone_distance")


# the seed streams of trails: the stored splits, and "dagger", the trails a model drives while it
# trains (a2maml/closed_loop/dagger.py), which no stored split holds
TRAIL_STREAMS = {**SPLIT_IDS, "dagger": max(SPLIT_IDS.values()) + 1}


def trail_seed(data_seed: int, split: str, trail: int) -> int:
    """Seed of one trail: trails of different splits never share a seed."""
    return int(np.random.SeedSequence([data_seed, TRAIL_STREAMS[split], trail]).generate_state(1)[0])


# modules of a2maml/sim that make no frame (analysis, drawing): editing them keeps the cached data
NOT_GENERATION = ("labelstats.py", "viz.py")


_AST_LOCK = threading.Lock()


def code_digest(paths) -> str:
    """Hash of what Python files do: their syntax trees without docstrings, in the given order.

    An edited comment or docstring, or code moved between lines, keeps every cached dataset and
    reference drive this hash names; a change to the code does not (tests/test_code_digest.py)."""
    digest = hashlib.sha256()
    for path in paths:
        with _AST_LOCK:  # CPython's parser is not safe from two threads at once (a SystemError)
            tree = ast.parse(Path(path).read_text(), filename=str(path))
        for node in ast.walk(tree):
            body = getattr(node, "body", None)
            if (isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and body
                    and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant)
                    and isinstance(body[0].value.value, str)):
                node.body = body[1:] or [ast.Pass()]
        digest.update(ast.dump(tree).encode())
    return digest.hexdigest()[:12]


def simulator_code_hash() -> str:
    """Hash of the simulator's and this module's code: a code change also invalidates cached data."""
    root = Path(sim_pkg.__file__).parent
    sources = [p for p in root.rglob("*.py") if p.relative_to(root).as_posix() not in NOT_GENERATION]
    return code_digest(sorted(sources, key=lambda p: p.relative_to(root).as_posix()) + [Path(__file__)])


def generation_config(scenario: str, sim: SimConfig, trails: dict[str, int], seed: int) -> dict[str, Any]:
    """Everything that determines the frames; its hash names the dataset directory."""
    return {
        "scenario": scenario,
        "sim": dataclasses.asdict(sim),
        "trails": dict(trails),
        "seed": int(seed),
        "generator": f"a2maml-sim {__version__}",
        "generator_code": simulator_code_hash(),
    }


def _numpy_info_reader_cls():
    from torchrl.envs.gym_like import default_info_dict_reader

    class NumpyInfoReader(default_info_dict_reader):
        """TorchRL's info reader expects numpy values; the simulator's info holds Python scalars too."""

        def __call__(self, info_dict, tensordict):
            return super().__call__({k: np.asarray(v) for k, v in info_dict.items()}, tensordict)

    return NumpyInfoReader


def make_torchrl_env(scenario: str, sim: SimConfig):
    """The scenario's gymnasium env behind TorchRL's GymWrapper, reading the expert's info."""
    from torchrl.data import Composite, Unbounded
    from torchrl.envs import GymWrapper

    _NumpyInfoReader = _numpy_info_reader_cls()

    env = GymWrapper(DrivingEnv(scenario, sim), categorical_action_encoding=True)
    num_agents = 1 + sim.max_collaborators
    info_spec = Composite(
        expert_brake=Unbounded(shape=(), dtype=torch.int64),
        hazard_present=Unbounded(shape=(), dtype=torch.bool),
        hazard_visible=Unbounded(shape=(num_agents, 2), dtype=torch.int8),
        lidar_hazard_hit=Unbounded(shape=(num_agents, sim.lidar.num_points), dtype=torch.int8),
        zone_distance=Unbounded(shape=(), dtype=torch.float32),
    )
    env.set_info_dict_reader(_NumpyInfoReader(list(INFO_KEYS), spec=info_spec))
    return env


def expert_policy() -> TensorDictModule:
    """Acts as the privileged expert: copies its brake decision, read from the env's info."""
    return TensorDictModule(lambda brake: brake.clone(), in_keys=["expert_brake"], out_keys=["action"])


def behaviour_policy(sim: SimConfig, seed: int) -> TensorDictModule:
    """The ego's driver for trail ``seed`` (a2maml.sim.behaviour): the expert on a share of
    the trails, a random segment policy on the others; the expert's label is recorded either way."""
    driver = BehaviourPolicy(sim.behaviour, seed, sim.episode_length)
    frame = [0]

    def act(brake: torch.Tensor) -> torch.Tensor:
        action = driver.act(frame[0], int(brake))
        frame[0] += 1
        return torch.full_like(brake, action)

    return TensorDictModule(act, in_keys=["expert_brake"], out_keys=["action"])


def frames_from_rollout(ro: TensorDict, scenario_id: int, trail_id: int, first_index: int,
                        record_every: int = 1) -> TensorDict:
    """Rollout [T] (GymWrapper layout) -> contract frames with the agent dimension set: every
    ``record_every``-th frame (0, k, 2k, ...), FRAME_ID the frame's index in the trail."""
    frame_ids = torch.arange(0, ro.batch_size[0], record_every, dtype=torch.int64)
    ro = ro[frame_ids]
    steps = ro.batch_size[0]
    agents_in = ro[C.AGENTS]
    num_agents = agents_in["valid"].shape[-1]
    as_bool = lambda x: x.to(torch.bool)
    visible = ro["hazard_visible"].to(torch.bool)
    agents = TensorDict(
        {
            "rgb": {
                "pixels": agents_in["rgb", "pixels"].to(torch.uint8),
                "available": as_bool(agents_in["rgb", "available"]),
                "hazard_visible": visible[..., 0],
            },
            "lidar": {
                "points": agents_in["lidar", "points"].to(torch.float32),
                "mask": as_bool(agents_in["lidar", "mask"]),
                "available": as_bool(agents_in["lidar", "available"]),
                "hazard_visible": visible[..., 1],
                "hazard_hit": ro["lidar_hazard_hit"].to(torch.bool),
            },
            "valid": as_bool(agents_in["valid"]),
            "in_range": as_bool(agents_in["in_range"]),
            "pose": agents_in["pose"].to(torch.float32),
            "speed": agents_in["speed"].to(torch.float32),
        },
        batch_size=[steps, num_agents],
    )
    return TensorDict(
        {
            C.AGENTS: agents,
            C.LABEL: ro["expert_brake"].to(torch.float32).reshape(steps),
            C.HAZARD_PRESENT: ro["hazard_present"].to(torch.bool).reshape(steps),
            C.ZONE_DISTANCE: ro["zone_distance"].to(torch.float32).reshape(steps),
            C.SCENARIO_ID: torch.full((steps,), scenario_id, dtype=torch.int64),
            C.TRAIL_ID: torch.full((steps,), trail_id, dtype=torch.int64),
            C.FRAME_ID: frame_ids,
            C.INDEX: torch.arange(first_index, first_index + steps, dtype=torch.int64),
        },
        batch_size=[steps],
    )


def rollout_trail(env, seed: int, steps: int, policy: TensorDictModule | None = None) -> tuple[TensorDict, bool]:
    """(observations of one trail [T] with the expert's info, whether it ended in a collision).

    TorchRL's rollout keeps the observation reached by the last step only under
    ``"next"``; a trail of T observations is T - 1 steps, so it is appended, unless
    the last step collided: a crashed state is no driving decision, so such a trail
    keeps the frames before the collision only.
    """
    env.set_seed(seed)
    with torch.no_grad():
        ro = env.rollout(steps, policy=policy or expert_policy(), break_when_any_done=True)
    keys = [C.AGENTS, *INFO_KEYS]
    collided = bool(ro["next", "terminated"][-1].item())
    if collided:
        return ro.select(*keys), True
    return torch.cat([ro.select(*keys), ro["next"][-1:].select(*keys)], dim=0), False


def generate_dataset(
    path: Path,
    scenario: str,
    sim: SimConfig,
    trails: dict[str, int],
    seed: int,
    progress: bool = True,
) -> Path:
    """Roll out the expert for every trail of every split and write the dataset at ``path``."""
    check_config(scenario, sim)
    gen_cfg = generation_config(scenario, sim, trails, seed)
    target = DatasetDir(path)
    staging = target.begin()
    env = make_torchrl_env(scenario, sim)
    steps = sim.episode_length
    meta: dict[str, Any] = {
        "format": FORMAT_VERSION,
        "config": gen_cfg,
        "config_hash": config_hash(gen_cfg),
        "splits": {},
    }
    started = time.perf_counter()
    total = sum(trails.values())
    bar = tqdm(total=total * steps, desc=f"generate {scenario}", unit="frame", disable=not progress)
    for split, n_trails in trails.items():
        writer = None
        cursor = 0
        counts = {"collisions": 0, "expert_collisions": 0, "expert_trails": 0}
        for trail in range(n_trails):
            seed_k = trail_seed(seed, split, trail)
            policy = behaviour_policy(sim, seed_k)
            ro, collided = rollout_trail(env, seed_k, steps, policy)
            expert_drove = BehaviourPolicy(sim.behaviour, seed_k, steps).expert_drives
            counts["expert_trails"] += int(expert_drove)
            counts["collisions"] += int(collided)
            if collided and expert_drove:
                if sim.expert_knows == "all":
                    raise RuntimeError(
                        f"{scenario} trail {trail} ({split}) ended after {ro.batch_size[0]} of {steps} "
                        "frames: the omniscient expert collided; this is a simulator bug"
                    )
                # a fleet-grounded expert can be too late when no connected sensor sees the
                # hazard in time: the frames before are still valid samples, counted here
                counts["expert_collisions"] += 1
            frames = frames_from_rollout(ro, SCENARIO_IDS[scenario], trail, cursor, sim.record_every)
            if writer is None:
                writer = SplitWriter(staging / split, frames[0], n_trails * -(-steps // sim.record_every))
            writer.write(frames)
            cursor += frames.batch_size[0]
            bar.update(steps)
        meta["splits"][split] = {"trails": n_trails, **counts, **writer.close(trim=True)}
    bar.close()
    env.close()
    meta["generation_seconds"] = round(time.perf_counter() - started, 3)
    target.commit(meta)
    return path


def dataset_dir(cache_dir: str | Path, scenario: str, sim: SimConfig, trails: dict[str, int], seed: int) -> Path:
    gen_cfg = generation_config(scenario, sim, trails, seed)
    return Path(cache_dir).expanduser() / f"{scenario}-{config_hash(gen_cfg)}"


def ensure_dataset(
    cache_dir: str | Path,
    scenario: str,
    sim: SimConfig,
    trails: dict[str, int],
    seed: int,
    progress: bool = True,
) -> tuple[Path, dict[str, TensorDict]]:
    """Return (directory, {split: memmap frames}), generating the dataset when it is missing."""
    if scenario not in SCENARIO_IDS:
        raise ValueError(f"unknown scenario {scenario!r}; choose from {sorted(SCENARIO_IDS)}")
    if any(n <= 0 for n in trails.values()):
        raise ValueError(f"every split needs at least one trail, got {trails}")
    check_config(scenario, sim)
    path = dataset_dir(cache_dir, scenario, sim, trails, seed)
    expected = config_hash(generation_config(scenario, sim, trails, seed))
    if not path.exists():
        with generation_lock(path):  # parallel sweep workers: one generates, the others wait
            if not path.exists():
                generate_dataset(path, scenario, sim, trails, seed, progress=progress)
    return path, open_dataset(path, expected_hash=expected)


@contextlib.contextmanager
def generation_lock(path: Path):
    """An exclusive advisory lock on ``<path>.lock`` (a2maml.filelock; a no-op where flock is absent).

    Without it, two workers of a joblib sweep that need the same missing dataset
    would write into the same staging directory.
    """
    if not filelock.LOCKS:  # pragma: no cover - Windows
        yield
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    lock = path.with_name(path.name + ".lock")
    with filelock.exclusive_lock(lock) as held:
        if not held:  # some cluster file systems (Lustre, NFS) refuse flock
            warnings.warn(f"cannot lock {lock}; parallel workers may generate this dataset twice (each in its "
                          "own staging directory, so the result stays whole)", stacklevel=3)
        yield
