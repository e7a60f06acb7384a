"""The held-out fault protocol: a model scored under fault families it was not trained with.

ImageNet-C's protocol (Hendrycks and Dietterich, ICLR 2019), and RCP-Bench's and Robo3D's for
collaborative and LiDAR perception: the families are split into the *trained* set (the training
corruption's ``corruption.rgb_types`` and ``corruption.lidar_types``: the paper's five types by
default), a *validation-held-out* set (``eval.heldout_val``), on which every choice of a method or
a setting is made, and a *test-held-out* set (``eval.heldout_test``), only reported. After
training (``eval.heldout=true``) or on a finished run (``python -m trainers.evaluate run=<dir>
eval.heldout=true``) the model is scored on the validation split under the validation-held-out
families and on the test split under the test-held-out ones:

* the same instances fail as under the trained corruption (the same p, per agent and modality,
  the same stream of each split: the fire draws are the same hashes), only the family differs:
  drawn uniformly from the held-out set, its severity uniformly from ``eval.heldout_severities``;
  a modality with no family in a set stays clean there;
* the draws are counter-based hashes (a2maml/hashing.py), so no random number the existing
  evaluation uses is consumed or moved: every other metric of a run stays bit-identical;
* keys ``heldout_val_<metric>`` and ``heldout_test_<metric>`` (auroc, adr, rho_auroc_<m>,
  accept_rate_<m>_corrupted and _clean, per family rho_auroc_<m>_<family> and
  accept_rate_<m>_<family>), ``heldout_<split>_matched_<metric>`` at the brake probability
  where the model brakes on the validation-held-out frames as often as the expert (a choice,
  made on validation-held-out);
* ``eval.heldout_per_family``: each family alone as well (``heldout_<split>_<family>_<metric>``,
  AUROC, matched ADR, rho AUROC and accept rates), one pass per family;
* faults of the messages' content (``eval.heldout_messages``: stale, replay, latency,
  a2maml/data/messages.py), each alone at ``eval.heldout_message_p`` per linked collaborator on
  top of the trained sensor corruption: ``message_<kind>_<metric>`` (test split) and
  ``val_message_<kind>_<metric>`` (validation split).
"""
from __future__ import annotations

import logging

from dataclasses import replace

import torch
from tensordict import TensorDictBase

from .data.corruption import PAPER_TYPES, CorruptionConfig, SensorCorruption
from .data.health import (DEFAULT_QUANTILE as DEFAULT_GATE_QUANTILE, HEALTH_PREFIX, HEALTH_TOKEN_PREFIX, HealthGate,
                          HealthToken, check_grade)
from .data.consistency import (CONSISTENCY_PREFIX, DEFAULT_QUANTILE as DEFAULT_CONSISTENCY_QUANTILE, ConsistencyGate,
                               TooFewMessages)
from .data.messages import CONTENT_FAULT_TYPES, ContentFaults, check_content_faults
from .methods.base import has_token_stage, raised_uncertainty
from .evaluation import TEST_STREAM, VAL_STREAM, score_method
from .metrics import MATCHED_PREFIX, THRESHOLD_METRICS, EvalMetrics
from .modalities.faults import FAULT_FAMILIES, check_severities

log = logging.getLogger(__name__)
HELDOUT_PREFIX = {"val": "heldout_val", "test": "heldout_test"}
MESSAGE_PREFIX = {"val": "val_message", "test": "message"}
# the defaults: each set mixes noise, blur, weather, digital and occlusion kinds of both modalities
# (ImageNet-C keeps speckle noise, Gaussian blur, spatter and saturate for validation, the rest for test)
DEFAULT_HELDOUT_VAL = ("speckle_noise", "defocus_blur", "haze", "contrast", "pixelate", "occlusion",
                       "fog_scatter", "range_noise", "wet_ground")
DEFAULT_HELDOUT_TEST = ("shot_noise", "impulse_noise", "glass_blur", "zoom_blur", "snow", "frost", "brightness", "jpeg",
                        "elastic", "lens_dirt", "snow_scatter", "beam_missing", "crosstalk", "motion_distortion",
                        "incomplete_echo", "sector_occlusion")
# the eval settings of the protocol and their defaults (a2maml.config.EvalConfig's fields take them
# from here; a stored config.yaml written before they existed reads these)
HELDOUT_DEFAULTS = {"health_gate": False, "health_gate_quantile": DEFAULT_GATE_QUANTILE, "health_token": False,
                    "health_token_grade": 0.0,
                    "consistency_gate": False, "consistency_gate_quantile": DEFAULT_CONSISTENCY_QUANTILE, "clean": False,
                    "heldout": False, "heldout_val": list(DEFAULT_HELDOUT_VAL), "heldout_test": list(DEFAULT_HELDOUT_TEST),
                    "heldout_severities": [1, 2, 3, 4, 5], "heldout_per_family": False,
                    "heldout_messages": list(CONTENT_FAULT_TYPES), "heldout_message_p": 0.3, "heldout_message_lag": 2,
                    "mc_dropout_passes": 0}


def setting(eval_cfg, name: str):
    """``eval.<name>`` of a config node or dataclass, or its default where the node lacks it."""
    value = eval_cfg.get(name, None) if hasattr(eval_cfg, "get") else getattr(eval_cfg, name, None)
    return HELDOUT_DEFAULTS[name] if value is None else value


# per family, the metrics kept (the mixed pass keeps every metric)
FAMILY_METRICS = ("auroc", "adr", "rho_auroc_", "accept_rate_")


def _families(names, key: str) -> list[str]:
    names = list(names)
    if not names:
        raise ValueError(f"{key} is empty: name at least one fault family (a2maml/modalities/faults.py)")
    bad = [n for n in names if n not in FAULT_FAMILIES]
    if bad:
        raise ValueError(f"{key}: unknown fault family {bad}; choose from {sorted(FAULT_FAMILIES)}")
    return names


def check_heldout(eval_cfg, corruption: CorruptionConfig) -> dict[str, list[str]] | None:
    """The held-out sets {"val": [...], "test": [...]} of ``eval`` checked against the trained set of
    ``corruption`` (None where ``eval.heldout`` is off); a one-line ValueError naming the key for an
    unknown family, a severity outside 1-5, a set that overlaps the trained set or the other, an
    empty set, a bad message setting."""
    for key in ("health_gate_quantile", "consistency_gate_quantile"):
        quantile = setting(eval_cfg, key)
        if not isinstance(quantile, (int, float)) or isinstance(quantile, bool) or not 0.0 < float(quantile) < 1.0:
            raise ValueError(f"eval.{key} must be a number in (0, 1), got {quantile!r}")
    check_grade(setting(eval_cfg, "health_token_grade"))
    if not bool(setting(eval_cfg, "heldout")):
        return None
    sets = {"val": _families(setting(eval_cfg, "heldout_val"), "eval.heldout_val"),
            "test": _families(setting(eval_cfg, "heldout_test"), "eval.heldout_test")}
    check_severities(setting(eval_cfg, "heldout_severities"), "eval.heldout_severities")
    trained = {t for m in PAPER_TYPES for t in corruption.types(m)}
    for split, names in sets.items():
        both = sorted(set(names) & trained)
        if both:
            raise ValueError(f"eval.heldout_{split}: {both} are in the trained set (corruption.<modality>_types); "
                             "a held-out family must not be trained with")
    both = sorted(set(sets["val"]) & set(sets["test"]))
    if both:
        raise ValueError(f"eval.heldout_test: {both} are also in eval.heldout_val; the two sets must not overlap")
    check_content_faults(setting(eval_cfg, "heldout_messages"), setting(eval_cfg, "heldout_message_p"),
                         setting(eval_cfg, "heldout_message_lag"))
    return sets


def heldout_corruption(corruption: CorruptionConfig, families, severities) -> SensorCorruption:
    """The run's corruption with its types replaced by ``families`` (each to its modality; a modality
    without one stays clean) at ``severities``; p, mode, seed and the message faults kept."""
    by_modality = {m: [f for f in families if FAULT_FAMILIES[f].modality == m] for m in PAPER_TYPES}
    return SensorCorruption(replace(corruption, rgb_types=by_modality.get("rgb", []),
                                    lidar_types=by_modality.get("lidar", []), severities=list(severities)))


def _prefixed(prefix: str, metrics: dict, keep=None) -> dict:
    return {f"{prefix}_{k}": v for k, v in metrics.items() if keep is None or k.startswith(keep)}


def _matched(prefix: str, scored: EvalMetrics, threshold: float | None) -> dict:
    if threshold is None:
        return {}
    return {f"{prefix}_{MATCHED_PREFIX}_{k}": v for k, v in scored.at_threshold(threshold).items()
            if k.startswith(THRESHOLD_METRICS)}


def _threshold(scored: EvalMetrics) -> float | None:
    try:
        return scored.rate_matched_threshold("the validation-held-out frames")
    except ValueError:  # one class only: no brake rate to match
        return None


CLEAN_PREFIX = "clean"  # the test split with no fault at all: clean_<metric>
CLEAN_METRICS = ("auroc", "adr", "f1")


@torch.no_grad()
def evaluate_clean(method, test: TensorDictBase, device: torch.device, amp: bool = False) -> dict:
    """The same model on the test split without any sensor or message fault: ``clean_auroc``,
    ``clean_adr``, ``clean_f1``, the reference a drop under faults is measured from."""
    scored = score_method(method, test, None, device, TEST_STREAM, amp=amp)
    return _prefixed(CLEAN_PREFIX, scored.compute(), CLEAN_METRICS)


@torch.no_grad()
def evaluate_heldout(method, val: TensorDictBase | None, test: TensorDictBase, corruption: SensorCorruption,
                     device: torch.device, eval_cfg, amp: bool = False) -> dict:
    """The held-out protocol's metrics (module docstring) and the clean test split's
    (``evaluate_clean``); with ``eval.clean`` alone only the clean ones; {} where both are off."""
    sets = check_heldout(eval_cfg, corruption.config)
    if sets is None:
        return evaluate_clean(method, test, device, amp) if bool(setting(eval_cfg, "clean")) else {}
    severities = list(setting(eval_cfg, "heldout_severities"))
    splits = {"val": (val, VAL_STREAM), "test": (test, TEST_STREAM)}
    splits = {k: v for k, v in splits.items() if v[0] is not None and v[0].batch_size[0] > 0}
    out, scored = {}, {}
    for split, (td, stream) in splits.items():
        scored[split] = score_method(method, td, heldout_corruption(corruption.config, sets[split], severities),
                                     device, stream, amp=amp)
        out.update(_prefixed(HELDOUT_PREFIX[split], scored[split].compute()))
    threshold = _threshold(scored["val"]) if "val" in scored else None
    out[f"{HELDOUT_PREFIX['val']}_{MATCHED_PREFIX}_threshold"] = float("nan") if threshold is None else threshold
    for split, metrics in scored.items():
        out.update(_matched(HELDOUT_PREFIX[split], metrics, threshold))
    if bool(setting(eval_cfg, "heldout_per_family")):
        for split, (td, stream) in splits.items():
            for family in sets[split]:
                one = score_method(method, td, heldout_corruption(corruption.config, [family], severities), device,
                                   stream, amp=amp)
                prefix = f"{HELDOUT_PREFIX[split]}_{family}"
                out.update(_prefixed(prefix, one.compute(), FAMILY_METRICS))
                out.update(_matched(prefix, one, threshold))
    out.update(evaluate_content_faults(method, splits, corruption, device, eval_cfg, threshold, amp))
    out.update(evaluate_clean(method, test, device, amp))
    return out


def evaluate_content_faults(method, splits: dict, corruption: SensorCorruption, device: torch.device, eval_cfg,
                            threshold: float | None, amp: bool = False, gate=None, detect: bool = False) -> dict:
    """Each fault of ``eval.heldout_messages`` alone on top of the trained sensor corruption, per split;
    with a ``gate``, the gate sees the faulted messages and the keys are ``..._<gate.prefix>_*``
    (``gate`` for the health gate), and with ``detect`` also the gate's detection metrics."""
    out = {}
    p, lag = float(setting(eval_cfg, "heldout_message_p")), int(setting(eval_cfg, "heldout_message_lag"))
    for kind in check_content_faults(setting(eval_cfg, "heldout_messages"), p, lag):
        for split, (td, stream) in splits.items():
            control = ContentFaults(td, kind, p, int(corruption.config.seed), stream, lag)
            prefix = f"{MESSAGE_PREFIX[split]}_{kind}" + ("" if gate is None else f"_{gate.prefix}")
            if gate is not None:
                gate.records = [] if detect else None
            one = score_method(method, td, corruption, device, stream, amp=amp, control=_chain(control, gate))
            out.update(_prefixed(prefix, one.compute(), None if gate is None else GATE_METRICS))
            out.update(_matched(prefix, one, threshold))
            if detect:
                out.update({f"{MESSAGE_PREFIX[split]}_{kind}_{k}": v for k, v in gate.detection_metrics().items()})
    return out


# the metrics kept behind the health gate (besides its own detection metrics)
GATE_METRICS = ("auroc", "adr", "f1", "package_size_kib", "bytes_per_frame")


def _chain(*controls):
    """One control applying ``controls`` in order (a message fault, then the gate that sees its result);
    None ones are skipped."""
    def apply(batch):
        for c in controls:
            if c is not None:
                batch = c(batch)
        return batch
    return apply


@torch.no_grad()
def evaluate_health_gate(method, train: TensorDictBase, val: TensorDictBase | None, test: TensorDictBase,
                         corruption: SensorCorruption, device: torch.device, eval_cfg, amp: bool = False) -> dict:
    """The sensor health check (a2maml/data/health.py), fitted on the clean train split, in its two uses.

    ``eval.health_gate``: ``method`` behind the gate: ``gate_<metric>`` under the trained corruption
    (test split, and ``gate_matched_*`` at the brake rate matched on the gated validation frames), the
    gate's own ``gate_detect_auroc_<m>`` and ``gate_drop_rate_<m>_{corrupted,clean}``; with
    ``eval.heldout`` the same under the held-out sets (``heldout_<split>_gate_*``) and each message
    fault (``message_<kind>_gate_*``).

    ``eval.health_token``: ``method`` with the u of every source the gate would drop raised to a
    broken source's token (health.HealthToken; methods with an uncertainty token only):
    ``htoken_<metric>`` and ``val_htoken_<metric>`` with rho's AUROC and the accept rates, and with
    ``eval.heldout`` ``heldout_<split>_htoken_*``. {} where both are off."""
    use_gate, use_token = bool(setting(eval_cfg, "health_gate")), bool(setting(eval_cfg, "health_token"))
    if use_token and not has_token_stage(method):
        log.info("eval.health_token: %s has no uncertainty token; only the gate applies to it", type(method).__name__)
        use_token = False
    if not (use_gate or use_token):
        return {}
    gate = HealthGate.fit(train, val, method.modalities, float(setting(eval_cfg, "health_gate_quantile")))
    splits = {"val": (val, VAL_STREAM), "test": (test, TEST_STREAM)}
    splits = {k: v for k, v in splits.items() if v[0] is not None and v[0].batch_size[0] > 0}
    sets = check_heldout(eval_cfg, corruption.config)
    out = {}
    if use_gate:
        out.update(score_cases(method, splits, fault_cases(corruption, sets, splits, eval_cfg, HEALTH_PREFIX), device, amp,
                                gate, GATE_METRICS))
        gate.records = None
        if sets is not None and "test" in splits:  # the message faults behind the gate, test split
            out.update(evaluate_content_faults(method, {"test": splits["test"]}, corruption, device, eval_cfg, None,
                                               amp, gate=gate))
    if use_token:
        reference = _broken_token(method, splits.get("val") or (train, VAL_STREAM), corruption, device, amp)
        if reference is None:
            log.warning("eval.health_token is not evaluated: the trained corruption breaks too few validation "
                        "sources (at least %d per modality) to tell what a broken source's token is", MIN_BROKEN)
            return out
        token = HealthToken(gate, reference, float(setting(eval_cfg, "health_token_grade")))
        with raised_uncertainty(method, token):
            out.update(score_cases(method, splits, fault_cases(corruption, sets, splits, eval_cfg, HEALTH_TOKEN_PREFIX),
                                    device, amp, None, TOKEN_METRICS))
        out.update({f"{HEALTH_TOKEN_PREFIX}_reference_rho_{m}": v for m, v in reference.items()})
        out[f"{HEALTH_TOKEN_PREFIX}_grade"] = token.grade  # which form wrote the htoken_* keys
    return out


def fault_cases(corruption: SensorCorruption, sets, splits: dict, eval_cfg, prefix: str) -> list:
    """Per case, the corruption of each split and the prefix of its metrics: the trained corruption
    (``<prefix>_*`` on test, ``val_<prefix>_*``) and, with the held-out sets, theirs
    (``heldout_<split>_<prefix>_*``)."""
    cases = [({"val": corruption, "test": corruption}, {"val": f"val_{prefix}", "test": prefix})]
    if sets is not None:
        severities = list(setting(eval_cfg, "heldout_severities"))
        cases.append(({split: heldout_corruption(corruption.config, sets[split], severities) for split in splits},
                      {split: f"{HELDOUT_PREFIX[split]}_{prefix}" for split in splits}))
    return cases


def score_cases(method, splits: dict, cases: list, device, amp: bool, gate, keep) -> dict:
    """``method`` scored on every split of every case (behind ``gate`` where one is given, with its
    detection metrics), the metrics starting with ``keep`` kept, and the test split's at the brake
    rate matched on the same case's validation frames."""
    out = {}
    for corrupt, prefixes in cases:
        scored = {}
        for split, (td, stream) in splits.items():
            if gate is not None:
                gate.records = []
            scored[split] = score_method(method, td, corrupt[split], device, stream, amp=amp, control=gate)
            out.update(_prefixed(prefixes[split], scored[split].compute(), keep))
            if gate is not None:
                out.update({f"{prefixes[split]}_{k[len(gate.prefix) + 1:]}": v for k, v in gate.detection_metrics().items()})
        threshold = _threshold(scored["val"]) if "val" in scored else None
        if threshold is not None and "test" in scored:
            out.update(_matched(prefixes["test"], scored["test"], threshold))
    return out


MIN_BROKEN = 8  # broken validation sources per modality the health token's reference needs at least
# the metrics kept with the health token: the gate's, and how rho and the policy see the sources
TOKEN_METRICS = GATE_METRICS + ("rho_", "accept_rate_")


def _broken_token(method, split: tuple, corruption: SensorCorruption, device, amp: bool) -> dict[str, float] | None:
    """Per modality, the median token rho of the sources the trained corruption broke on ``split``
    (the validation split; the model as it is, no health check); None where any modality has fewer
    than ``MIN_BROKEN`` of them (no corruption, or p = 0)."""
    td, stream = split
    if td is None or not td.batch_size[0] or corruption.config.p <= 0:
        return None
    scored = score_method(method, td, corruption, device, stream, amp=amp)
    out = {}
    for m in method.modalities:
        rhos, kinds = scored.rho_instances.get(m, ([], []))
        broken = torch.cat(rhos)[torch.cat(kinds) >= 0] if rhos else torch.zeros(0)
        if broken.numel() < MIN_BROKEN:
            return None
        out[m] = float(broken.median())
    return out


@torch.no_grad()
def evaluate_consistency_gate(method, train: TensorDictBase, val: TensorDictBase | None, test: TensorDictBase,
                              corruption: SensorCorruption, device: torch.device, eval_cfg, amp: bool = False) -> dict:
    """``method`` behind the cross-agent consistency gate (a2maml/data/consistency.py), its threshold
    from the honest messages of the clean validation split (the train split where validation has fewer
    than 8 to score; never test; skipped with a warning where neither has them):
    ``consistency_<metric>`` under the trained corruption (test split) with the share of honest messages
    dropped, and per message fault of ``eval.heldout_messages`` (``eval.heldout_message_p``, ``_lag``)
    ``message_<kind>_consistency_<metric>`` and the gate's detection metrics
    (``message_<kind>_consistency_detect_auroc``, ``_drop_rate_{faulted,honest}``).
    {} where ``eval.consistency_gate`` is off."""
    if not bool(setting(eval_cfg, "consistency_gate")):
        return {}
    quantile = float(setting(eval_cfg, "consistency_gate_quantile"))
    gate, reason = None, "no validation or train frames to fit it on"
    for split in (val, train):  # validation's honest messages; the train split's where validation has too few
        if split is not None and split.batch_size[0]:
            try:
                gate = ConsistencyGate.fit(split, method.modalities, quantile)
                break
            except TooFewMessages as err:
                reason = err
    if gate is None:
        log.warning("eval.consistency_gate is not evaluated: %s", reason)
        return {}
    gate.records = []
    scored = score_method(method, test, corruption, device, TEST_STREAM, amp=amp, control=gate)
    out = _prefixed(CONSISTENCY_PREFIX, scored.compute(), GATE_METRICS)
    out.update(gate.detection_metrics())  # no message is faulted here: the honest drop rate
    out[f"{CONSISTENCY_PREFIX}_threshold"] = gate.threshold
    out.update(evaluate_content_faults(method, {"test": (test, TEST_STREAM)}, corruption, device, eval_cfg, None, amp,
                                       gate=gate, detect=True))
    gate.records = None
    return out
