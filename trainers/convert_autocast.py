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
from pathlib import Path

import hydra
from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig

from a2maml.data.autocast import AutocastConfig, AutocastError, convert
from a2maml.data.storage import DatasetError

# absolute, so the app finds its configs from any working directory (console scripts too)
CONF_DIR = str(Path(__file__).resolve().parents[1] / "conf")


def register_configs() -> None:
    ConfigStore.instance().store(name="autocast_schema", node=AutocastConfig)


register_configs()


def compose(overrides=()) -> DictConfig:
    """conf/autocast.yaml with overrides, outside a Hydra app (tests, notebooks)."""
    from pathlib import Path

    from hydra import compose as _compose
    from hydra import initialize_config_dir

    conf = str(Path(__file__).resolve().parents[1] / "conf")
    with initialize_config_dir(config_dir=conf, version_base="1.3"):
        return _compose("autocast", overrides=list(overrides))


@hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="autocast")
def main(cfg: DictConfig) -> None:
    try:
        convert(cfg)
    except (AutocastError, DatasetError, ValueError, OSError) as err:  # OSError: an out path that cannot be made
        print(f"convert_autocast: error: {err}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
