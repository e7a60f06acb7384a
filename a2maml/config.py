"""Structured-config schemas of every Hydra group, registered in Hydra's ConfigStore.

Each yaml in ``conf/<group>/`` opts into its schema through its defaults list
(``defaults: [<schema name>, _self_]``), so a misspelt key fails at composition
with Hydra's message naming the key. Method schemas come from the method
registry, so a new method's dataclass is registered with it.
tests/test_configs.py composes every yaml of every group into its schema.
"""
from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass, field
from typing import Any, Optional

from hydra.core.config_store import ConfigStore
from omegaconf import OmegaConf

from . import distributed
from .byte_curve import DEFAULT_BITS as DEFAULT_CURVE_BITS, DEFAULT_BITS_THRESHOLDS as DEFAULT_CURVE_BITS_THRESHOLDS, \
    DEFAULT_BUDGETS as DEFAULT_CURVE_BUDGETS, DEFAULT_THRESHOLDS as DEFAULT_CURVE_THRESHOLDS
from .data.balance import BalanceConfig
from .data.controls import CONTROLS
from .data.corruption import CorruptionConfig
from .heldout import HELDOUT_DEFAULTS
from .methods import METHODS, EncoderConfig
from .sim.config import SimConfig


@dataclass
class ScenarioConfig:
    name: str = "???"
    sim: SimConfig = field(default_factory=SimConfig)


@dataclass
class DataConfig:
    source: str = "sim"  # sim (the built-in simulator, generated on first use) | autocast (converted recordings)
    cache_dir: str = "${oc.env:A2MAML_CACHE,.a2maml_cache}"  # datasets by config hash (sim only)
    # trails per split (sim only; presets override: quick 384/96 of 40 frames, paper 24 of 180 frames)
    train_trails: int = 32
    test_trails: int = 16
    val_trails: int = 0  # held-out trails for choices (variants, hyper-parameters); 0 = no validation split
    seed: int = 0  # the simulator's seed (sim only; conversion has its own, conf/autocast.yaml)
    path: Optional[str] = None  # explicit dataset directory (required for autocast: the converted directory)
    progress: bool = True  # a progress bar while generating
    # which stored frames train and score: none = all; kinematics = as many brake as no-brake frames
    # per (ego speed, zone distance) cell, so the ego's motion alone predicts nothing
    balance: BalanceConfig = field(default_factory=BalanceConfig)


@dataclass
class TrainerConfig:
    epochs: int = 10  # paper: 200 (preset=paper)
    batch_size: int = 32
    lr: float = 1e-3
    weight_decay: float = 0.0
    eval_every: int = 1  # evaluate on the test split every N epochs (and always after the last)
    grad_clip: float = 0.0  # 0 = off
    device: str = "auto"  # auto | cpu | cuda | cuda:N
    amp: bool = False  # mixed precision: bf16 autocast on GPU and CPU (not bit-identical; docs/benchmarks.md)
    num_threads: int = 0  # 0 = torch default
    # reuse: glibc keeps freed memory for the next step instead of faulting in fresh pages (about a
    # sixth of a quick training step on a VM; same numbers); system: glibc's defaults (a2maml/runtime.py)
    allocator: str = "reuse"
    progress: bool = True  # tqdm bar with loss and metrics
    compile: bool = False  # torch.compile the training step (forward + loss); evaluation runs eagerly
    compile_backend: str = "inductor"  # any of torch.compiler.list_backends(); "eager" only traces (tests)
    class_balance: bool = False  # BCE weights brake frames by n_no_brake / n_brake of the train split (docs/method.md)
    # DAgger-style aggregation (a2maml/closed_loop/dagger.py, docs/closed_loop.md): in each of dagger_rounds
    # rounds, spread evenly over training (a2maml.closed_loop.dagger.dagger_epochs: before epochs 1, 2, 3 of 4),
    # the model being trained drives dagger_trails new simulator trails of dagger_frames steps, the
    # omniscient expert labels every frame it visits, and those frames join the training set for
    # the remaining epochs: states an open-loop model meets only when it drives (a stopped ego with
    # the road clear) become training data. 0 = off (the paper's open-loop training). Simulator only
    dagger_rounds: int = 0
    dagger_trails: int = 64
    dagger_frames: int = 100  # the closed loop's trail length (eval.drive_frames' default)
    dagger_threshold: str = "val_rate"  # the brake rule while it drives (as eval.drive_threshold)


@dataclass
class LoggerConfig:
    backend: str = "csv"  # csv | tensorboard | wandb | mlflow (torchrl.record.loggers.get_logger)
    project: str = "a2maml"
    kwargs: dict[str, Any] = field(default_factory=dict)  # passed on to the backend


@dataclass
class EvalConfig:
    """Evaluation only (not in the checkpoint fingerprint, trains nothing differently):
    the sensor-blind controls run on the test split after training (a2maml/data/controls.py)."""

    controls: list[str] = field(default_factory=lambda: list(CONTROLS))  # subset of none | ego | shuffle_meta
    shuffle_seed: int = 0  # seed of shuffle_meta's donor frames (the same for every run and method)
    # a binding bandwidth budget: the test metrics again with at most K collaborators
    # per modality and frame, ranked by each of budget_ranks (models.stages.BUDGET_RANKS), written
    # as budget<K>_<rank>_<metric>; methods without a selection stage are skipped
    budgets: list[int] = field(default_factory=list)
    budget_ranks: list[str] = field(default_factory=lambda: ["policy", "rho", "random", "oracle"])
    # test-time localisation error (a2maml/data/messages.py): the test metrics again with every
    # collaborator's pose off by N(0, sigma) m in x, y and N(0, sigma) deg in yaw, for each sigma,
    # written as pose_error<sigma>_<metric> (docs/corruption.md "Faults in the messages")
    pose_errors: list[float] = field(default_factory=list)
    # the accuracy-per-byte curve of a model with a learned policy (a2maml/byte_curve.py, docs/method.md
    # "What a message costs"), opt-in: one validation and test pass per accept threshold on pi_theta's
    # accept probability and per budget K (rank policy), written as curve_<kind><value>_<metric>
    byte_curve: bool = False
    byte_curve_thresholds: list[float] = field(default_factory=lambda: list(DEFAULT_CURVE_THRESHOLDS))
    byte_curve_budgets: list[int] = field(default_factory=lambda: list(DEFAULT_CURVE_BUDGETS))
    # f and u quantised to each bit width (any method that sends them, learned policy or not)
    byte_curve_bits: list[int] = field(default_factory=lambda: list(DEFAULT_CURVE_BITS))
    # ... and, for a model with a threshold to set, at each of these accept thresholds too
    byte_curve_bits_thresholds: list[float] = field(default_factory=lambda: list(DEFAULT_CURVE_BITS_THRESHOLDS))
    # the held-out fault protocol (a2maml/heldout.py, docs/corruption.md "Held-out faults"), opt-in:
    # the validation split under the heldout_val families, the test split under the heldout_test ones
    # (the same p, per agent and modality), each family at a severity of heldout_severities;
    # heldout_per_family adds one pass per family; heldout_messages, each alone on top of the trained
    # corruption, faults heldout_message_p of the linked collaborators' messages' content
    # (lag: stored frames back), written as heldout_val_*, heldout_test_*, message_<kind>_*
    # the sensor health gate (a2maml/data/health.py, docs/method.md), opt-in: the model scored again
    # with every collaborator source whose raw-sensor descriptor lies beyond the health_gate_quantile
    # of clean validation sources dropped (gate_*; with heldout, heldout_<split>_gate_*, message_<kind>_gate_*)
    health_gate: bool = HELDOUT_DEFAULTS["health_gate"]
    health_gate_quantile: float = HELDOUT_DEFAULTS["health_gate_quantile"]
    # the same check as an uncertainty (a2maml/data/health.py HealthToken), opt-in: the source is kept but
    # its u raised to a broken source's token, so the policy and the fusion judge it (htoken_*; with
    # heldout, heldout_<split>_htoken_*); methods with an uncertainty token only
    health_token: bool = HELDOUT_DEFAULTS["health_token"]
    # > 0: a flagged source raised by the share 1 - (threshold / score)**grade of the gap, not all of it
    # (a source just past the check moves little); 0: every flagged source raised fully
    health_token_grade: float = HELDOUT_DEFAULTS["health_token_grade"]
    # the cross-agent consistency gate (a2maml/data/consistency.py, docs/method.md), opt-in: the model
    # scored again with every collaborator message whose LiDAR returns nobody else sees where they
    # overlap (a share below the consistency_gate_quantile of honest validation messages) dropped
    # (consistency_*, and message_<kind>_consistency_* for each fault of heldout_messages)
    # MC dropout as the reference uncertainty (a2maml/mc_dropout.py), opt-in, for a model trained with
    # encoder.dropout > 0: T stochastic encoder passes, each source scored by its feature's variance in
    # place of the token (mcdrop_rho_*; with heldout, heldout_<split>_mcdrop_rho_*); 0 = off
    mc_dropout_passes: int = HELDOUT_DEFAULTS["mc_dropout_passes"]
    consistency_gate: bool = HELDOUT_DEFAULTS["consistency_gate"]
    consistency_gate_quantile: float = HELDOUT_DEFAULTS["consistency_gate_quantile"]
    heldout: bool = HELDOUT_DEFAULTS["heldout"]
    # the test split with no fault at all, the same model (clean_auroc, clean_adr, clean_f1): the
    # reference a drop under faults is measured from; eval.heldout scores it too
    clean: bool = HELDOUT_DEFAULTS["clean"]
    heldout_val: list[str] = field(default_factory=lambda: list(HELDOUT_DEFAULTS["heldout_val"]))
    heldout_test: list[str] = field(default_factory=lambda: list(HELDOUT_DEFAULTS["heldout_test"]))
    heldout_severities: list[int] = field(default_factory=lambda: list(HELDOUT_DEFAULTS["heldout_severities"]))
    heldout_per_family: bool = HELDOUT_DEFAULTS["heldout_per_family"]
    heldout_messages: list[str] = field(default_factory=lambda: list(HELDOUT_DEFAULTS["heldout_messages"]))
    heldout_message_p: float = HELDOUT_DEFAULTS["heldout_message_p"]
    heldout_message_lag: int = HELDOUT_DEFAULTS["heldout_message_lag"]
    # the metadata control (a2maml/data/metadata_control.py): gradient-boosted trees on every
    # non-sensor input, fitted once per dataset (cached beside it), written as metadata_<variant>_auroc
    metadata_control: bool = True
    # closed-loop driving after training (a2maml/closed_loop, docs/closed_loop.md): the run's model
    # brakes the ego on drive_trails test trails of drive_frames steps; writes drive.json
    drive: bool = False
    drive_trails: int = 48
    drive_frames: int = 100  # 10 s: every conflict of a trail falls inside it (recorded trails hold 40 frames)
    # brake when the model's brake probability exceeds this: a probability ("0.5" = the head's
    # literal decision), "val_rate" (the expert's brake rate on the validation split; a2maml/closed_loop/thresholds.py),
    # chosen on the validation trails (docs/closed_loop.md: higher success in all 6 runs compared),
    # or "val_drive": of the thresholds that brake drive_select_factors times as often as the
    # expert on the validation frames, the one that finishes the most of drive_select_trails
    # validation trails driven in closed loop; with drive_select_objective=safe_success among
    # those that collide there no more than val_rate's (docs/closed_loop.md, "val_drive")
    drive_threshold: str = "val_rate"
    drive_select_trails: int = 24
    drive_select_factors: list[float] = field(default_factory=lambda: [0.5, 0.7, 0.85, 1.0])
    drive_select_objective: str = "safe_success"  # or "success": every candidate, whatever it collides


SCHEMAS = {
    "scenario": ScenarioConfig,
    "data": DataConfig,
    "encoder": EncoderConfig,
    "corruption": CorruptionConfig,
    "trainer": TrainerConfig,
    "logger": LoggerConfig,
    "eval": EvalConfig,
}


MAX_DIRNAME = 120  # characters of a run directory's override part; file systems allow 255
# Hydra joins a run's overrides with these (conf/config.yaml, hydra.job.config.override_dirname):
# '=' and ',' would make a name that cannot be passed back as an unquoted run_dir= override
DIRNAME_KV_SEP, DIRNAME_ITEM_SEP = "-", "+"
_DIRNAME_SAFE = re.compile(r"[^A-Za-z0-9._@+-]")  # what Hydra's override grammar and every file system take


def short_dirname(overrides: str, world_size=1) -> str:
    """A run directory's override part (Hydra's ``job.override_dirname``).

    Characters that a file system or Hydra's override grammar would refuse unquoted (list
    brackets, commas, quotes, '/', '=') become '_', with a hash of the original so two such
    names never collide; a name longer than MAX_DIRNAME characters is cut, with a hash of the
    whole. So ``run_dir=outputs/.../<name>`` can always be typed back unquoted.
    A DDP run (``WORLD_SIZE`` > 1) trains differently from the one-process run of its config, so
    it gets its own directory (``ddp<N>``) instead of replacing that run's results."""
    overrides = str(overrides or "")
    if int(world_size) > 1:
        ddp = f"ddp{int(world_size)}"
        overrides = f"{overrides}{DIRNAME_ITEM_SEP}{ddp}" if overrides else ddp
    safe = _DIRNAME_SAFE.sub("_", overrides)
    if safe == overrides and len(safe) <= MAX_DIRNAME:
        return safe
    digest = hashlib.blake2b(overrides.encode(), digest_size=6).hexdigest()
    return f"{safe[:MAX_DIRNAME - 13]}-{digest}"


def register_configs() -> None:
    if not OmegaConf.has_resolver("a2maml.dirname"):
        OmegaConf.register_new_resolver("a2maml.dirname", short_dirname)
    if not OmegaConf.has_resolver("a2maml.world_size"):  # torchrun's WORLD_SIZE or a SLURM step's tasks
        OmegaConf.register_new_resolver("a2maml.world_size", lambda: distributed.world_size())
    cs = ConfigStore.instance()
    for group, node in SCHEMAS.items():
        cs.store(group=group, name=f"{group}_schema", node=node)
    for name, entry in METHODS.items():
        cs.store(group="method", name=f"{name}_schema", node=entry.config_cls)


def typed(node, schema):
    """A config node as its dataclass; a stored config.yaml (plain yaml) is checked against the schema too."""
    return OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(schema), node))
