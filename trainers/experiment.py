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
from omegaconf import DictConfig, ListConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from a2maml.compat import legacy_encoder, with_eval_group
from a2maml.config import EvalConfig, register_configs, typed
from a2maml.data.corruption import CorruptionConfig, SensorCorruption
from a2maml.data.sources import load_data
from a2maml.identity import NOT_RESULT_KEYS, RunKey, fingerprint
from a2maml.methods import METHODS, EncoderConfig, build_method
from a2maml.methods.base import Method
from trainers.checkpoint import CheckpointError, load_checkpoint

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
        changed = model_overrides(overrides)
        if changed and fingerprint(cfg) != fingerprint(run_config(run_dir, [o for o in overrides if o not in changed])):
            raise CheckpointError(f"checkpoint {ckpt_path} was made with another config: {', '.join(changed)} "
                                  f"change{'s' if len(changed) == 1 else ''} what the run trained (its fingerprint); "
                                  f"only {', '.join(NOT_RESULT_KEYS)} may change on a finished run")
        ckpt = load_checkpoint(ckpt_path, fingerprint(cfg))  # refuses another config's checkpoint
        if not isinstance(ckpt.get("model"), dict):
            raise CheckpointError(f"checkpoint {ckpt_path} holds no model weights (no 'model' state dict)")
        model = build_model(cfg, ckpt.get("num_agents"))
        try:
            model.load_state_dict(ckpt["model"])
        except (RuntimeError, KeyError, TypeError) as err:
            raise CheckpointError(f"checkpoint {ckpt_path} does not fit the model of {run_dir / 'config.yaml'}: "
                                  f"{str(err).splitlines()[0][:300]}") from None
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


class RunConfigError(ValueError):
    """A run directory's config.yaml, or an override of it, that cannot rebuild the run."""


def _interpolations(node, prefix: str = "") -> list[str]:
    """The dotted keys of ``node`` whose value is an interpolation or a resolver call (``${...}``)."""
    found = []
    items = node.items_ex(resolve=False) if isinstance(node, DictConfig) else enumerate(node)
    for key, _ in items:
        dotted = f"{prefix}{key}"
        if OmegaConf.is_interpolation(node, key):
            found.append(dotted)
            continue
        child = node._get_node(key)
        if isinstance(child, (DictConfig, ListConfig)):
            found += _interpolations(child, dotted + ".")
        elif isinstance(child._value(), str) and "${" in child._value():  # a string interpolation
            found.append(dotted)
    return found


def _load_config_yaml(path: Path) -> DictConfig:
    """config.yaml as data: a mapping of the run's groups, with no interpolation to resolve (trainers.train
    writes it resolved; one there came from elsewhere and would read the environment or decide paths)."""
    try:
        cfg = OmegaConf.load(path)
    except Exception as err:  # noqa: BLE001 - YAML's and OmegaConf's own errors for a torn or tagged file
        raise RunConfigError(f"{path} cannot be read ({str(err).splitlines()[0][:200]}); is it torn?") from None
    missing = [k for k in ("method", "scenario", "data", "corruption", "trainer", "seed")
               if not isinstance(cfg, DictConfig) or k not in cfg]
    if missing:
        raise RunConfigError(f"{path} is not a run's config (no {', '.join(missing)}): empty, torn or foreign")
    found = _interpolations(cfg)
    if found:
        raise RunConfigError(f"{path}: key {found[0]} holds an interpolation (${{...}}); a run's config.yaml is "
                             "written resolved and is read as data, never resolved from the environment: "
                             "replace it by its value, or pass the value on the command line")
    return cfg


def _override_key(item) -> str:
    return str(item).split("=", 1)[0].lstrip("+~")


def _check_overrides(cfg: DictConfig, overrides: Sequence[str], path: Path) -> None:
    """Every override names a key of the run's config (``eval.*`` is typed below): a misspelt key is
    named, not reported as a checkpoint of another config."""
    for item in overrides:
        key = _override_key(item)
        if key.split(".")[0] != "eval" and OmegaConf.select(cfg, key, default=_ABSENT) is _ABSENT:
            raise RunConfigError(f"override {item!r}: {key} is not a key of the run's config {path}")


def model_overrides(overrides: Sequence[str]) -> list[str]:
    """The overrides that change what a run trained (keys inside its fingerprint)."""
    return [str(o) for o in overrides
            if not any(_override_key(o) == k or _override_key(o).startswith(k + ".") for k in NOT_RESULT_KEYS)]


_ABSENT = object()


def run_config(run_dir: Path, overrides: Sequence[str] = ()) -> DictConfig:
    """The run's config.yaml with ``overrides``; runs older than the ``eval`` group get its defaults.
    The file is data: an interpolation in it is refused, a recorded ``data.cache_dir`` that does not
    exist is refused unless ``data.cache_dir=`` is passed (the run directory never decides where
    datasets and caches are written)."""
    run_dir = Path(run_dir)
    if run_dir.exists() and not run_dir.is_dir():
        raise FileNotFoundError(f"run directory {run_dir} is a file, not a directory")
    if not run_dir.is_dir():
        raise FileNotFoundError(f"run directory {run_dir} does not exist")
    path = run_dir / "config.yaml"
    if not path.is_file():
        raise FileNotFoundError(f"{run_dir} has no config.yaml (written by trainers.train when a run finishes); "
                                "is this a run directory?")
    cfg = _load_config_yaml(path)
    _check_overrides(cfg, overrides, path)
    cfg = with_eval_group(cfg, EvalConfig)
    try:
        cfg = OmegaConf.merge(cfg, OmegaConf.from_dotlist(list(overrides)))
        cfg.eval = OmegaConf.merge(OmegaConf.structured(EvalConfig), cfg.eval)  # typed: a misspelt key fails here
    except OmegaConfBaseException as err:
        raise RunConfigError(f"{str(err).splitlines()[0]} (an override of {path})") from None
    passed = any(_override_key(o) == "data.cache_dir" for o in overrides)
    cache = cfg.data.get("cache_dir")
    if not passed and cache is not None and not Path(str(cache)).is_dir():
        raise RunConfigError(f"{path} records data.cache_dir={cache}, which does not exist here; pass "
                             "data.cache_dir=<dir> to say where the run's dataset is (or may be generated)")
    return cfg


def load_run(run_dir: str | Path, checkpoint: str = "last.pt", overrides: Sequence[str] = ()) -> Experiment:
    """A finished run rebuilt from its directory (``Experiment.from_run_dir``)."""
    return Experiment.from_run_dir(run_dir, checkpoint, overrides)
