"""Structured-config schemas of every Hydra group, registered in Hydra's ConfigStore.

Each yaml in ``conf/<group>/`` opts into its schema through its defaults list
(``defaults: [<schema name>, _self_]``), so a misspelt key fails at composition
with Hydra's message naming the key. Method schemas come from the method
registry, so a new method's dataclass is registered with it.
tests/test_configs.py composes every yaml of every group into its schema.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Optional

from hydra.core.config_store import ConfigStore

from .data.controls import CONTROLS
from .data.corruption import CorruptionConfig
from .methods import METHODS, EncoderConfig
from .sim.config import SimConfig


@dataclass
class ScenarioConfig:
    name: str = "???"
    sim: SimConfig = field(default_factory=SimConfig)


@dataclass
class DataConfig:
    source: str = "sim"  # sim | autocast
    cache_dir: str = ".a2maml_cache"
    train_trails: int = 32
    test_trails: int = 16
    val_trails: int = 0  # held-out trails for choices (hyper-parameters, variants); 0 = no validation split
    seed: int = 0
    path: Optional[str] = None  # explicit dataset directory (e.g. converted AutoCastSim data)
    progress: bool = True


@dataclass
class TrainerConfig:
    epochs: int = 10
    batch_size: int = 32
    lr: float = 1e-3
    weight_decay: float = 0.0
    eval_every: int = 1
    grad_clip: float = 0.0
    device: str = "auto"  # auto | cpu | cuda | cuda:N
    amp: bool = False  # mixed precision (bf16 on GPU)
    num_threads: int = 0  # 0 = torch default
    progress: bool = True
    compile: bool = False
    class_balance: bool = False  # weight brake frames by n_no_brake / n_brake of the training split


@dataclass
class LoggerConfig:
    backend: str = "csv"  # csv | tensorboard | wandb | mlflow
    project: str = "a2maml"
    kwargs: dict[str, Any] = field(default_factory=dict)


@dataclass
class EvalConfig:
    """Evaluation only (not in the checkpoint fingerprint, trains nothing differently):
    the sensor-blind controls run on the test split after training (a2maml/data/controls.py)."""

    controls: list[str] = field(default_factory=lambda: list(CONTROLS))  # subset of none | ego | shuffle_meta
    shuffle_seed: int = 0  # seed of shuffle_meta's donor frames (the same for every run and method)


SCHEMAS = {
    "scenario": ScenarioConfig,
    "data": DataConfig,
    "encoder": EncoderConfig,
    "corruption": CorruptionConfig,
    "trainer": TrainerConfig,
    "logger": LoggerConfig,
    "eval": EvalConfig,
}


def register_configs() -> None:
    cs = ConfigStore.instance()
    for group, node in SCHEMAS.items():
        cs.store(group=group, name=f"{group}_schema", node=node)
    for name, entry in METHODS.items():
        cs.store(group="method", name=f"{name}_schema", node=entry.config_cls)
