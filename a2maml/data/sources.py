"""Data sources selected by ``data.source``: each returns the train, test and (optional) val frames.

* ``sim``: the built-in simulator; generated on first use into
  ``data.cache_dir/<scenario>-<hash>`` (or read from ``data.path``), validated.
* ``autocast``: a directory converted from AutoCastSim recordings by
  ``python -m trainers.convert_autocast`` (same memmap format), at ``data.path``.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict

from .balance import BalanceConfig, balance_split
from .storage import DatasetError, config_hash, open_dataset


@dataclass
class Data:
    path: Path
    train: TensorDict
    test: TensorDict
    val: Optional[TensorDict] = None  # held-out trails for choices; never used to train or to report
    stored_frames: Optional[dict] = None  # frames per split before balancing (data.balance)


def _splits(path: Path, splits: dict, want_val: bool = False) -> Data:
    missing = [s for s in ("train", "test") + (("val",) if want_val else ()) if s not in splits]
    if missing:
        raise DatasetError(f"{path} lacks the split(s) {missing}")
    return Data(path, splits["train"], splits["test"], splits.get("val"))


def load_sim(data: DictConfig, scenario: DictConfig) -> Data:
    from ..sim import SimConfig  # deferred: recorded data loads without the simulator (gymnasium)
    from .generate import ensure_dataset, generation_config  # deferred: and without torchrl

    if scenario is None:
        raise ValueError("data.source=sim generates the scenario's trails: load_data needs the scenario section")
    sim = OmegaConf.to_object(scenario.sim)
    if not isinstance(sim, SimConfig):
        sim = SimConfig.from_dict(sim)
    trails = {"train": int(data.train_trails), "test": int(data.test_trails)}
    want_val = int(data.val_trails) > 0
    if want_val:  # only then: configs without a val split keep their dataset hash
        trails["val"] = int(data.val_trails)
    if data.path:
        expected = config_hash(generation_config(scenario.name, sim, trails, int(data.seed)))
        path = Path(data.path)
        return _splits(path, open_dataset(path, expected_hash=expected), want_val)
    path, splits = ensure_dataset(data.cache_dir, scenario.name, sim, trails, int(data.seed),
                                  progress=bool(data.progress))
    return _splits(path, splits, want_val)


def load_autocast(data: DictConfig, scenario: DictConfig | None = None) -> Data:
    if not data.path:
        raise ValueError("data.source=autocast needs data.path=<directory written by trainers.convert_autocast>")
    path = Path(data.path)
    return _splits(path, open_dataset(path))  # a converted "val" split is used when present


SOURCES: dict[str, Callable[[DictConfig, Optional[DictConfig]], Data]] = {"sim": load_sim, "autocast": load_autocast}


def load_data(data_cfg: DictConfig, scenario_cfg: DictConfig | None = None) -> Data:
    """The source's splits, each balanced by ``data.balance`` (a2maml/data/balance.py), from the
    config's own sections: ``load_data(cfg.data, cfg.scenario)`` (the scenario for the simulator)."""
    if "source" not in data_cfg:
        raise TypeError("load_data takes the config's sections, load_data(cfg.data, cfg.scenario); "
                        f"got a node without data.source (keys {sorted(data_cfg)[:6]})")
    if data_cfg.source not in SOURCES:
        raise ValueError(f"unknown data.source {data_cfg.source!r}; choose from {sorted(SOURCES)}")
    balance = data_cfg.get("balance")
    # a run written before balancing existed has no data.balance: it used every frame
    balance = BalanceConfig(**OmegaConf.to_container(balance)) if balance is not None else BalanceConfig(mode="none")
    balance.validate()  # before the source generates anything
    data = SOURCES[data_cfg.source](data_cfg, scenario_cfg)
    data.stored_frames = {name: int(td.batch_size[0]) for name, td in
                          (("train", data.train), ("test", data.test), ("val", data.val)) if td is not None}
    data.train = balance_split(data.train, balance, "train")
    data.test = balance_split(data.test, balance, "test")
    if data.val is not None:
        data.val = balance_split(data.val, balance, "val")
    return data
