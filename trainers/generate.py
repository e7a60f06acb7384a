"""Generate (or find) a scenario's dataset: ``python -m trainers.generate scenario=<name> [overrides]``.

Prints the dataset directory, then per split its label balance, occlusion statistics and
how many braking trails start mid-brake (no visible onset).
Uses the same config tree as training (scenario.sim.*, data.*).
"""
from __future__ import annotations

import json

import hydra
from omegaconf import DictConfig

from a2maml.config import register_configs
from a2maml.data.sources import load_data
from a2maml.data.stats import occlusion_stats, onset_stats
from a2maml.data.storage import read_meta
from a2maml.runtime import configure_allocator
from trainers.experiment import CONF_DIR

register_configs()


def run(cfg: DictConfig) -> str:
    configure_allocator(cfg)
    data = load_data(cfg.data, cfg.scenario)
    meta = read_meta(data.path)
    splits = [("train", data.train), ("test", data.test)] + ([("val", data.val)] if data.val is not None else [])
    summary = {split: {**meta["splits"][split], "frames_after_balance": int(td.batch_size[0]), **occlusion_stats(td),
                       **onset_stats(td)} for split, td in splits}
    for info in summary.values():
        info.pop("files", None)
    print(str(data.path))
    print(json.dumps(summary, indent=2))
    return str(data.path)


@hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="config")
def main(cfg: DictConfig) -> str:
    return run(cfg)


if __name__ == "__main__":
    main()
