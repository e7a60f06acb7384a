"""Train and evaluate one method on one scenario: ``python -m trainers.train`` / ``a2maml-train``.

    python -m trainers.train                                   # A2MAML, overtaking, p=0.3, quick preset
    python -m trainers.train method=v2x_vit scenario=left_turn corruption.p=0.5 seed=2
    python -m trainers.train -m method=a2maml,single_agent seed=0,1,2,3
    torchrun --nproc_per_node=2 -m trainers.train trainer.epochs=2

Generates the scenario's dataset when it is missing, trains with the common
trainer, evaluates on the corrupted test split, and again under each
sensor-blind control of ``eval.controls`` (``sensors_none_*``, ``sensors_ego_*``,
``shuffle_meta_*``; a2maml/data/controls.py), writes ``metrics.json`` and the
resolved ``config.yaml`` into the run directory and prints a metrics table
(trainers/training.py).
"""
from __future__ import annotations

import json
import logging
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from omegaconf import DictConfig
from omegaconf.errors import OmegaConfBaseException

from a2maml.config import register_configs
from a2maml.distributed import adopt_slurm_ddp
from a2maml.identity import unresolved_coordinates
from trainers.checks import SettingError, check_run_config
from trainers.cluster import failure_record, job_record
from trainers.experiment import CONF_DIR, Experiment
from trainers.run_dir import main_rank, run_dir_lock, write_atomic
from trainers.training import train

log = logging.getLogger("a2maml")
register_configs()


def run(cfg: DictConfig, run_dir: Path | None = None, trainer_hooks: dict | None = None) -> dict:
    """Everything the Hydra app does, callable from tests with a composed config."""
    if run_dir is None:
        run_dir = Path(cfg.run_dir) if cfg.get("run_dir") else Path(HydraConfig.get().runtime.output_dir)
    # `srun -n N python -m trainers.train`: each SLURM task one DDP rank, as under torchrun
    adopt_slurm_ddp()
    run_dir.mkdir(parents=True, exist_ok=True)
    with run_dir_lock(run_dir):
        # job.json: which run this is and where its logs are, so the report can list a failed
        # job with its log (trainers/cluster.py); rewritten when the job ends.
        record = {**unresolved_coordinates(cfg), **job_record(run_dir), "status": "running"}
        if main_rank():
            write_atomic(run_dir / "job.json", json.dumps(record, indent=2))
        try:
            try:  # what no run can use, refused before any work (the corruption settings are checked
                check_run_config(cfg)  # as the experiment builds them)
                experiment = Experiment(cfg, run_dir)
            except (ValueError, OmegaConfBaseException) as err:
                raise SettingError(str(err).strip()) from err
            result = train(experiment, trainer_hooks)
        except Exception as err:
            log.error("run failed: %s: %s (run directory %s)", type(err).__name__, err, run_dir)
            if main_rank():
                try:
                    write_atomic(run_dir / "job.json", json.dumps(failure_record(record, err), indent=2))
                except OSError as again:  # a full disk: the run's own error is the one to show
                    log.error("%s", again)
            raise
        if main_rank():
            write_atomic(run_dir / "job.json", json.dumps({**record, "status": "done"}, indent=2))
        return result


@hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="config")
def main(cfg: DictConfig) -> float:
    try:
        return run(cfg)["adr"]
    except SettingError as err:
        if HydraConfig.get().mode == RunMode.MULTIRUN:
            raise  # the sweep's launcher reports the failed run; its job.json holds the reason
        raise SystemExit(f"a2maml-train: {err}") from None  # one line naming the key, not a traceback


if __name__ == "__main__":
    main()
