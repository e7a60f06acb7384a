"""The one assembly point from a config to the objects of a run.

Training, evaluation, driving, the figures, the benchmarks and the tests all turn a config into a
model, a corruption and data here, and a finished run is rebuilt in two lines::

    from trainers.experiment import load_run
    run = load_run("outputs/a2maml/overtaking/p0.3/seed0")   # run.cfg, run.model (eval mode), run.corruption

``load_run`` refuses a checkpoint made with another config, as training and evaluation do. The
run's identity (fingerprint, sweep coordinates) comes from a2maml/identity.py.
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

from hydra import compose as hydra_compose, initialize_config_dir
from omegaconf import DictConfig, OmegaConf

from a2maml.compat import legacy_encoder, with_eval_group
from a2maml.config import EvalConfig, register_configs, typed
from a2maml.data.corruption import CorruptionConfig, SensorCorruption
from a2maml.data.sources import load_data
from a2maml.identity import RunKey, fingerprint
from a2maml.methods import METHODS, EncoderConfig, build_method
from a2maml.methods.base import Method
from trainers.checkpoint import load_checkpoint

# absolute, so the commands find their configs from any working directory (console scripts too)
CONF_DIR = str(Path(__file__).resolve().parents[1] / "conf")


def compose(overrides: Sequence[str] = (), config_name: str = "config") -> DictConfig:
    """``conf/<config_name>.yaml`` composed with Hydra overrides, outside a Hydra app (tests, benchmarks, notebooks)."""
    register_configs()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        return hydra_compose(config_name, overrides=list(overrides))


def num_agents_of(cfg: DictConfig) -> int:
    """Agent slots of the config's data without opening it: 1 + max_collaborators for the simulator."""
    return 1 + int(cfg.scenario.sim.max_collaborators)


def build_model(cfg: DictConfig, num_agents: int | None = None, brake_weight=None) -> Method:
    """The method of ``cfg.method`` with ``cfg.encoder``, for ``num_agents`` agent slots.
    ``brake_weight``: the task BCE's weight of brake frames (``trainer.class_balance``;
    trainers.trainer.class_balance_weight of the training split), fixed in the task loss at
    construction (a2maml/objectives.py), never by the trainer."""
    if cfg.method.name not in METHODS:
        raise ValueError(f"unknown method {cfg.method.name!r}; registered: {sorted(METHODS)}")
    method_cfg = typed(cfg.method, METHODS[cfg.method.name].config_cls)
    return build_method(method_cfg, typed(legacy_encoder(cfg.encoder), EncoderConfig),
                        num_agents_of(cfg) if num_agents is None else int(num_agents), brake_weight=brake_weight)


def build_corruption(cfg: DictConfig) -> SensorCorruption:
    return SensorCorruption(typed(cfg.corruption, CorruptionConfig))


class Experiment:
    """One run: its config and directory, its identity, and the objects built from them.

    ``Experiment(cfg, run_dir)`` is a run about to train (trainers/training.py builds its model);
    ``Experiment.from_run_dir(path)`` rebuilds a finished (or checkpointed) run with the weights of
    its checkpoint, in eval mode, on the CPU."""

    def __init__(self, cfg: DictConfig, path: Path, model: Method | None = None,
                 corruption: SensorCorruption | None = None, checkpoint: dict | None = None):
        self.cfg, self.path = cfg, Path(path)
        self.model, self.checkpoint = model, checkpoint
        self.corruption = build_corruption(cfg) if corruption is None else corruption
        self._data = None

    @classmethod
    def from_run_dir(cls, run_dir: str | Path, checkpoint: str = "last.pt",
                     overrides: Sequence[str] = ()) -> "Experiment":
        """Rebuild a run's model from ``<run_dir>/config.yaml`` and ``checkpoints/<checkpoint>``."""
        run_dir = Path(run_dir)
        cfg = run_config(run_dir, overrides)
        ckpt_path = run_dir / "checkpoints" / checkpoint
        if not ckpt_path.is_file():
            raise FileNotFoundError(f"{ckpt_path} does not exist (the run did not finish an epoch, or its "
                                    "checkpoints were not kept)")
        ckpt = load_checkpoint(ckpt_path, fingerprint(cfg))  # refuses another config's checkpoint
        model = build_model(cfg, ckpt.get("num_agents"))
        model.load_state_dict(ckpt["model"])
        return cls(cfg, run_dir, model.eval(), checkpoint=ckpt)

    @property
    def fingerprint(self) -> str:
        return fingerprint(self.cfg)

    @property
    def key(self) -> RunKey:
        return RunKey.of_config(self.cfg)

    def data(self):
        """The run's splits, as training saw them (a2maml.data.sources.load_data), loaded once."""
        if self._data is None:
            self._data = load_data(self.cfg.data, self.cfg.scenario)
        return self._data


def run_config(run_dir: Path, overrides: Sequence[str] = ()) -> DictConfig:
    """The run's resolved config.yaml with ``overrides``; runs older than the ``eval`` group get its defaults."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise FileNotFoundError(f"run directory {run_dir} does not exist")
    path = run_dir / "config.yaml"
    if not path.is_file():
        raise FileNotFoundError(f"{run_dir} has no config.yaml (written by trainers.train when a run finishes); "
                                "is this a run directory?")
    cfg = with_eval_group(OmegaConf.load(path), EvalConfig)
    cfg = OmegaConf.merge(cfg, OmegaConf.from_dotlist(list(overrides)))
    cfg.eval = OmegaConf.merge(OmegaConf.structured(EvalConfig), cfg.eval)  # typed: a misspelt key fails here
    return cfg


def load_run(run_dir: str | Path, checkpoint: str = "last.pt", overrides: Sequence[str] = ()) -> Experiment:
    """A finished run rebuilt from its directory (``Experiment.from_run_dir``)."""
    return Experiment.from_run_dir(run_dir, checkpoint, overrides)
