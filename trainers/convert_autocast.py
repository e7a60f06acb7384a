"""Convert AutoCastSim recordings into an a2maml dataset: ``python -m trainers.convert_autocast``.

    python -m trainers.convert_autocast root=/data/AutoCastSim out=/data/a2maml-autocast
    python -m trainers.convert_autocast root=... out=... rgb_sensor=Left image_size=[48,48] on_error=raise
    python -m trainers.train data=autocast data.path=/data/a2maml-autocast

Reads ``<root>/{Train,Val}/<trace_id>/episode_<trace_id:05d>/`` (docs/autocast.md),
writes the memmap format that ``a2maml.data.storage.open_dataset`` reads, with
splits ``train`` and ``test``. Resumable: rerun the same command after an
interruption and finished episodes are kept. Bad frames are skipped and
counted (``on_error=skip``) or stop the run (``on_error=raise``); the summary
is printed and stored in ``<out>/meta.json``.
"""
from __future__ import annotations

import sys

import hydra
from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig

from a2maml.data.autocast import AutocastConfig, AutocastError, convert
from a2maml.data.storage import DatasetError
from trainers import experiment
from trainers.experiment import CONF_DIR


def register_configs() -> None:
    ConfigStore.instance().store(name="autocast_schema", node=AutocastConfig)


register_configs()


def compose(overrides=()) -> DictConfig:
    """conf/autocast.yaml with overrides, outside a Hydra app (tests, notebooks)."""
    return experiment.compose(overrides, config_name="autocast")


@hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="autocast")
def main(cfg: DictConfig) -> None:
    try:
        convert(cfg)
    except (AutocastError, DatasetError, ValueError, OSError) as err:  # OSError: an out path that cannot be made
        print(f"convert_autocast: error: {err}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
