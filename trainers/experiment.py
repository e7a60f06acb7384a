"""The one assembly point from a config to the objects of a run (issue 14).

Training, evaluation, the qualitative figure, the benchmarks and the tests all turn a config
into a model, a corruption and data here, and a finished run is rebuilt in two lines::

    from trainers.experiment import load_run
    run = load_run("outputs/a2maml/overtaking/p0.3/seed0")   # run.cfg, run.model (eval mode), run.corruption

``load_run`` refuses a checkpoint made with another config, as training and evaluation do.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from omegaconf import DictConfig, OmegaConf

from a2maml.config import EvalConfig, register_configs
from a2maml.data.corruption import CorruptionConfig, SensorCorruption
from a2maml.methods import METHODS, EncoderConfig, build_method
from a2maml.methods.base import Method

CONF_DIR = str(Path(__file__).resolve().parents[1] / "conf")


def compose(overrides: Sequence[str] = ()) -> DictConfig:
    """``conf/config.yaml`` composed with Hydra overrides, outside a Hydra app (tests, benchmarks, notebooks)."""
    from hydra import compose as hydra_compose, initialize_config_dir

    register_configs()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        return hydra_compose("config", overrides=list(overrides))


def typed(node, schema):
    """A config node as its dataclass; a stored config.yaml (plain yaml) is checked against the schema too."""
    return OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(schema), node))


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


# the flat encoder keys of runs made before the per-modality groups (session 10) -> encoder.<modality>
_LEGACY_RGB = {"rgb_backbone": "backbone", "rgb_widths": "widths", "rgb_weights_path": "weights_path"}
_LEGACY_LIDAR = {"lidar_backbone": "backbone", "lidar_ego_frame": "ego_frame", "point_scale": "point_scale",
                 "lidar_max_points": "max_points", "lidar_ground_z": "ground_z", "lidar_points": "points",
                 "lidar_k": "k", "lidar_bev_extent": "extent", "lidar_bev_cell": "cell",
                 "lidar_bev_strides": "strides", "lidar_bev_channels": "channels"}


def legacy_encoder(node):
    """A stored run's encoder node in today's form: an older config.yaml had every modality's
    settings as flat keys (``rgb_backbone``, ``lidar_bev_widths``, ...). The stored file and its
    fingerprint stay as they are; only the model is built from the converted node."""
    if "rgb_backbone" not in node and "lidar_backbone" not in node:
        return node
    old = OmegaConf.to_container(node, resolve=True)
    new = {k: old[k] for k in ("modalities", "feature_dim", "log_var_bound", "norm") if k in old}
    new["rgb"] = {v: old[k] for k, v in _LEGACY_RGB.items() if k in old}
    new["lidar"] = {v: old[k] for k, v in _LEGACY_LIDAR.items() if k in old}
    bev = old.get("lidar_backbone") == "bev"  # one ``widths`` per backbone now
    new["lidar"]["widths"] = old.get("lidar_bev_widths" if bev else "lidar_widths")
    if new["rgb"].get("backbone") == "resnet18":
        new["rgb"].pop("widths", None)
    return OmegaConf.create(new)


def build_corruption(cfg: DictConfig) -> SensorCorruption:
    return SensorCorruption(typed(cfg.corruption, CorruptionConfig))


@dataclass
class Run:
    """A finished (or checkpointed) run rebuilt from its directory."""

    path: Path
    cfg: DictConfig
    model: Method  # weights of ``checkpoint``, in eval mode, on the CPU
    corruption: SensorCorruption
    checkpoint: dict  # the loaded checkpoint (epoch, history, ...)

    def data(self):
        """The run's splits, as training saw them (a2maml.data.sources.load_data)."""
        from a2maml.data.sources import load_data

        return load_data(self.cfg.data, self.cfg.scenario)


def run_cli_args(args: Sequence[str], own: Sequence[str], prog: str, usage: str) -> tuple[dict, list[str]] | None:
    """The ``key=value`` arguments of a run-directory command (``a2maml-evaluate``, ``a2maml-drive``):
    (the command's own keys, the config overrides), or None for --help. A bare word is an error."""
    if any(a in ("-h", "--help") for a in args):
        return None
    bad = [a for a in args if "=" not in a]
    if bad:
        raise SystemExit(f"{prog}: expected key=value arguments, got {bad}\n{usage}")
    pairs = [a.split("=", 1) for a in args]
    if [k for k, _ in pairs].count("run") > 1:
        raise SystemExit(f"{prog}: name one run directory with run=<dir>\n{usage}")
    return {k: v for k, v in pairs if k in own}, [a for a, (k, _) in zip(args, pairs) if k not in own]


def cli_int(kv: dict, name: str, default: int | None, prog: str, usage: str, low: int | None = None) -> int | None:
    """``kv[name]`` of a run-directory command as an integer (``default`` where absent), at least
    ``low`` when given; otherwise a clear SystemExit naming the key."""
    if name not in kv:
        return default
    try:
        value = int(kv[name])
    except ValueError:
        raise SystemExit(f"{prog}: {name} must be an integer, got {kv[name]!r}\n{usage}") from None
    if low is not None and value < low:
        raise SystemExit(f"{prog}: {name} must be >= {low}, got {value}")
    return value


def run_config(run_dir: Path, overrides: Sequence[str] = ()) -> DictConfig:
    """The run's resolved config.yaml with ``overrides``; runs older than the ``eval`` group get its defaults."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise FileNotFoundError(f"run directory {run_dir} does not exist")
    path = run_dir / "config.yaml"
    if not path.is_file():
        raise FileNotFoundError(f"{run_dir} has no config.yaml (written by trainers.train when a run finishes); "
                                "is this a run directory?")
    cfg = OmegaConf.load(path)
    if "eval" not in cfg:
        cfg.eval = OmegaConf.structured(EvalConfig)
    cfg = OmegaConf.merge(cfg, OmegaConf.from_dotlist(list(overrides)))
    cfg.eval = OmegaConf.merge(OmegaConf.structured(EvalConfig), cfg.eval)  # typed: a misspelt key fails here
    return cfg


def load_run(run_dir: str | Path, checkpoint: str = "last.pt", overrides: Sequence[str] = ()) -> Run:
    """Rebuild a run's model from ``<run_dir>/config.yaml`` and ``checkpoints/<checkpoint>``."""
    from trainers.train import fingerprint
    from trainers.trainer import load_checkpoint

    run_dir = Path(run_dir)
    cfg = run_config(run_dir, overrides)
    ckpt_path = run_dir / "checkpoints" / checkpoint
    if not ckpt_path.is_file():
        raise FileNotFoundError(f"{ckpt_path} does not exist (the run did not finish an epoch, or its "
                                "checkpoints were not kept)")
    ckpt = load_checkpoint(ckpt_path, fingerprint(cfg))  # refuses another config's checkpoint
    model = build_model(cfg, ckpt.get("num_agents"))
    model.load_state_dict(ckpt["model"])
    return Run(run_dir, cfg, model.eval(), build_corruption(cfg), ckpt)
