"""No dead settings: every field of a method's and an encoder's config changes the model it builds.

For every registered method, each config field in turn is set to another valid value and the
model is rebuilt with the same seed; its signature (parameter shapes and values, the forward's
outputs in training and evaluation mode with the same noise, the loss terms and their gradients,
the package size)
must differ from the default model's. A field that is not passed on, or reaches its module under
a constructor default instead of the config's value, fails here (the mutation sample
found the blind baseline's dropout and three LiDAR settings dropped on the way, unnoticed).
Fields without an effect on the model by design are listed with the reason.
"""
from __future__ import annotations

import dataclasses

import pytest
import torch

from a2maml import contract as C
from a2maml.methods import METHODS, build_method
from a2maml.objectives import UNCERTAINTY_OBJECTIVES
from a2maml.testing import random_batch
from tests.test_baselines import method_config

AGENTS = 3
SIZES = dict(height=16, width=16, points=64)
NOT_IN_THE_MODEL = {"name": "the registry key, not a setting"}
SELECTION_ONLY = ("policy_hidden", "policy_per_modality", "gumbel_tau", "comm_weight", "policy_warmup_epochs",
                  "selection_supervision", "selection_supervision_balanced", "selection_target", "selection_error_threshold", "train_budget",
                  "train_budget_share")
# (method, field) -> why the field cannot change that method's model
NO_EFFECT_BY_DESIGN = {
    **{(m, f): "selection is off in this method" for m in ("single_agent", "a2maml_wo_selection", "a2maml_wo_both")
       for f in SELECTION_ONLY},
    **{("single_agent", f): "no collaborator is read" for f in ("selection", "selection_oracle", "bytes_per_value")},
    ("blind", "hazard_weight"): "no sensor feature to probe",
    ("blind", "hazard_map_weight"): "no LiDAR map to probe",
    ("a2maml_oracle", "gumbel_tau"): "the oracle's choice reads the corruption flags, not the policy's logits",
    ("a2maml_oracle", "policy_hidden"): "the oracle's choice reads the corruption flags, not the policy's logits",
    ("a2maml_oracle", "policy_per_modality"): "the oracle's choice reads the corruption flags, not the policy's logits",
    ("a2maml_oracle", "comm_weight"): "the oracle's choice has no gradient to pay for",
    ("a2maml_oracle", "policy_warmup_epochs"): "the oracle has no policy to warm up",
    ("a2maml_oracle", "selection"): "selection_oracle selects by the flags whatever method.selection says",
    ("a2maml_oracle", "selection_supervision"): "the oracle has no learned policy to supervise",
    ("a2maml_oracle", "selection_supervision_balanced"): "the oracle has no learned policy to supervise",
    ("a2maml_oracle", "selection_target"): "the oracle has no learned policy to supervise",
    ("a2maml_oracle", "selection_error_threshold"): "the oracle has no learned policy to supervise",
    ("a2maml_oracle", "train_budget"): "the oracle's choice reads the corruption flags, not the policy's logits",
    ("a2maml_oracle", "train_budget_share"): "the oracle's choice reads the corruption flags, not the policy's logits",
}
# another valid value for fields whose neighbours are not valid (heads must divide the width)
ALTERNATIVE = {"threshold": lambda v: 0.5 if v < 0.5 else 0.1, "heads": lambda v: v // 2 if v > 1 else 2, "aggregation": lambda v: "max" if v != "max" else "mean",
               "uncertainty_objective": lambda v: next(o for o in sorted(UNCERTAINTY_OBJECTIVES) if o != v),
               "clean_pass_norm": lambda v: "shared" if v != "shared" else "own",
               "clean_pass_sources": lambda v: "all" if v != "all" else "needed",
               "selection_target": lambda v: "feature_error" if v != "feature_error" else "corrupted",
               # far below any flagged source's feature error (the two passes' statistics differ there)
               "selection_error_threshold": lambda v: v * 1e-3,
               # above confidence x request of an untrained probe (about 0.25 everywhere): cells are then kept back
               "confidence_threshold": lambda v: 0.3 if v < 0.3 else 0.01}


def other_value(name: str, value):
    if name in ALTERNATIVE:
        return ALTERNATIVE[name](value)
    if isinstance(value, bool):
        return not value
    if isinstance(value, int):
        return value * 2 if value else 1
    if isinstance(value, float):
        return value * 0.5 if value else 0.25
    if isinstance(value, list):
        return [other_value(name, v) for v in value]
    raise AssertionError(f"no other value known for {name}={value!r}: add it to ALTERNATIVE")


def make_batch():
    td = random_batch(5, AGENTS, seed=3, **SIZES)
    g = torch.Generator().manual_seed(4)
    td.set(C.DELAY, torch.rand(5, AGENTS, generator=g) * 0.3)  # V2X-ViT's delay term must be seen
    for m in C.MODALITIES:
        td.set(C.hazard_visible_key(m), torch.rand(5, AGENTS, generator=g) < 0.5)  # the hazard probe's target
        td.set(C.corrupted_key(m), torch.rand(5, AGENTS, generator=g) < 0.5)  # what the oracle's choice reads
    # the hazard map loss's target: some returns off the hazard
    td.set(C.LIDAR_HAZARD_HIT, td.get(C.LIDAR_MASK) & (torch.rand(td.get(C.LIDAR_MASK).shape, generator=g) < 0.1))
    # the sensors as corrupted in training: the first frame's cameras blacked out after the clean copy
    # was taken (what feature_nll compares with, and what clean_pass_norm normalises differently)
    pixels = td.get(C.RGB_PIXELS).clone()
    pixels[0] = 0
    td.set(C.RGB_PIXELS, pixels)
    return td


def signature(method_cfg, enc_cfg) -> list[torch.Tensor]:
    torch.manual_seed(0)
    model = build_method(method_cfg, enc_cfg, AGENTS)
    if hasattr(model, "set_epoch"):
        model.set_epoch(1)  # the default warm-up (one epoch) is over, a longer one is not
    parts = [torch.tensor([float(p.numel()) for p in model.parameters()])]
    parts += [p.detach().flatten() for p in model.parameters()]
    for train in (True, False):
        model.train(train)
        torch.manual_seed(1)  # the same Gumbel noise, dropout and sampling for both models
        out = model(make_batch())
        parts += [v.detach().float().flatten() for _, v in sorted(out.items(True, True), key=lambda kv: str(kv[0]))
                  if isinstance(v, torch.Tensor) and v.is_floating_point()]
        losses = model.losses(out)
        parts += [v.detach().flatten() for _, v in sorted(losses.items())]
        if train:  # the gradients too: a straight-through temperature changes only them
            model.zero_grad()
            sum(losses.values()).backward()
            parts += [p.grad.flatten() for p in model.parameters() if p.grad is not None]
    return parts


def same(a: list[torch.Tensor], b: list[torch.Tensor]) -> bool:
    return len(a) == len(b) and all(x.shape == y.shape and torch.equal(x, y) for x, y in zip(a, b))


# the base model of a method, and per field what else it needs (a pose code is for vector features)
BASE = ("method.hazard_weight=0.2",)
FIELD_BASE = {"train_budget_share": ("method.train_budget=true",), "pose_embedding": ("encoder/lidar=pointnet",), "selection_error_threshold": ("method.selection_target=feature_error",)}


def check_effect(base, changed, no_effect_reason: str | None, what: str) -> None:
    """The changed setting must change the model, or, when listed without effect, must not."""
    if no_effect_reason is not None:
        assert same(base, changed), f"{what}: listed as without effect ({no_effect_reason}) but has one"
    else:
        assert not same(base, changed), f"{what}: the same model"


def method_fields(name):
    method_cfg, _ = method_config(name, *BASE)
    return [f.name for f in dataclasses.fields(method_cfg) if f.name not in NOT_IN_THE_MODEL]


CASES = [(n, f) for n in sorted(METHODS) for f in method_fields(n)]


@pytest.mark.parametrize("name,field", CASES, ids=[f"{n}.{f}" for n, f in CASES])
def test_every_method_setting_changes_the_model(name, field):
    method_cfg, enc_cfg = method_config(name, *BASE, *FIELD_BASE.get(field, ()))
    base = signature(method_cfg, enc_cfg)
    changed = dataclasses.replace(method_cfg, **{field: other_value(field, getattr(method_cfg, field))})
    check_effect(base, signature(changed, enc_cfg), NO_EFFECT_BY_DESIGN.get((name, field)),
                 f"method={name}: method.{field}={getattr(changed, field)!r} vs {getattr(method_cfg, field)!r}")


SHARED = ("feature_dim", "log_var_bound", "norm", "rgb.widths", "lidar.widths")
# backbone -> (overrides of the base model, the settings that backbone reads); the point nets
# subsample only clouds above max_points, so their base keeps fewer than the test's 64 returns
ENCODER_SETTINGS = {
    "bev": ((), SHARED + ("lidar.ground_z", "lidar.extent", "lidar.cell", "lidar.strides", "lidar.channels")),
    "pointnet": (("encoder.lidar.max_points=32",), SHARED + ("lidar.point_scale", "lidar.max_points", "lidar.ground_z",
                                                             "lidar.ego_frame")),
    "point_transformer": (("encoder.lidar.max_points=32", "encoder.lidar.ground_z=-1.3"),
                          ("lidar.widths", "lidar.point_scale", "lidar.max_points", "lidar.ground_z", "lidar.points",
                           "lidar.k", "lidar.ego_frame")),
}
# settings a backbone does not read, by design (the checks below also pin that they have no effect)
ENCODER_NO_EFFECT = {("bev", "lidar.point_scale"): "the raster is in metres: the network unit cancels",
                     ("bev", "lidar.max_points"): "the raster takes every return"}
ENCODER_CASES = [(b, p) for b, (_, paths) in ENCODER_SETTINGS.items() for p in paths] + list(ENCODER_NO_EFFECT)
ENCODER_ALTERNATIVE = {"norm": lambda v: "group" if v != "group" else "batch",
                       "lidar.extent": lambda v: [v[0], v[1] - 16.0, v[2], v[3]],
                       "lidar.strides": lambda v: [2, 1, 2] if v != [2, 1, 2] else [1, 2, 2],
                       "lidar.points": lambda v: [16, 8], "lidar.k": lambda v: v // 2,
                       "lidar.max_points": lambda v: v // 2}


@pytest.mark.parametrize("backbone,path", ENCODER_CASES, ids=[f"{b}.{p}" for b, p in ENCODER_CASES])
def test_every_encoder_setting_changes_the_model(backbone, path):
    overrides = ENCODER_SETTINGS[backbone][0]
    method_cfg, enc_cfg = method_config("a2maml", f"encoder/lidar={backbone}", *overrides)
    base = signature(method_cfg, enc_cfg)
    *parents, leaf = path.split(".")
    node = enc_cfg
    for p in parents:
        node = getattr(node, p)
    old = getattr(node, leaf)
    new = ENCODER_ALTERNATIVE[path](old) if path in ENCODER_ALTERNATIVE else \
        ENCODER_ALTERNATIVE.get(leaf, lambda v: other_value(leaf, v))(old)
    changed_node = dataclasses.replace(node, **{leaf: new})
    changed = dataclasses.replace(enc_cfg, **{parents[0]: changed_node}) if parents else changed_node
    check_effect(base, signature(method_cfg, changed), ENCODER_NO_EFFECT.get((backbone, path)),
                 f"encoder/lidar={backbone}: encoder.{path}={new!r} vs {old!r}")


@pytest.mark.parametrize("backbone", sorted(ENCODER_SETTINGS))
def test_encoder_norm_reaches_every_backbone(backbone):
    """``encoder.norm=group`` leaves no batch statistics in any encoder (a backbone built under its
    own default norm would keep a BatchNorm, and the feature_nll pass would depend on the batch)."""
    method_cfg, enc_cfg = method_config("a2maml", f"encoder/lidar={backbone}", "encoder.norm=group")
    model = build_method(method_cfg, enc_cfg, AGENTS)
    batch_norms = [name for name, module in model.named_modules() if isinstance(module, torch.nn.modules.batchnorm._BatchNorm)]
    assert not batch_norms, f"encoder/lidar={backbone} encoder.norm=group still has {batch_norms}"
