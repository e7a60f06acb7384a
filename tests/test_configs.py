"""Every yaml of every group composes into its schema; bad keys fail with a clear message."""
from __future__ import annotations

from pathlib import Path

import pytest
from hydra.errors import ConfigCompositionException
from omegaconf import OmegaConf

from a2maml import contract as C
from tests.conftest import CONF_DIR, compose_config

# shared/: fragments merged into group configs by their defaults lists, not a group of its own
GROUPS = sorted(p.name for p in Path(CONF_DIR).iterdir() if p.is_dir() and p.name not in ("experiment", "shared"))


def _options(group):
    return sorted(p.stem for p in (Path(CONF_DIR) / group).glob("*.yaml"))


@pytest.mark.parametrize("group,option", [(g, o) for g in GROUPS for o in _options(g)])
def test_every_config_composes_into_its_schema(group, option):
    from a2maml.config import SCHEMAS
    from a2maml.methods import METHODS

    cfg = compose_config([f"{group}={option}"])
    if group in ("preset", "loop"):
        return  # global overrides of other groups; composing them is the test
    obj = OmegaConf.to_object(cfg[group])
    expected = METHODS[cfg.method.name].config_cls if group == "method" else SCHEMAS[group]
    assert isinstance(obj, expected), (group, option, type(obj))
    if group == "method":
        assert option == cfg.method.name, "a method yaml's name must be its registry key and file name"


@pytest.mark.parametrize("option", _options("experiment"))
def test_experiments_compose(option):
    compose_config([f"+experiment={option}"])


def test_registered_methods_all_have_a_yaml():
    from a2maml.methods import METHODS

    assert sorted(METHODS) == _options("method")


def test_unknown_key_is_refused_with_its_name():
    with pytest.raises(ConfigCompositionException, match="no_such_key"):
        compose_config(["trainer.no_such_key=1"])
    with pytest.raises(ConfigCompositionException, match="lr"):
        compose_config(["trainer.lr=fast"])


def test_unknown_method_is_refused():
    with pytest.raises(ConfigCompositionException, match="not_a_method"):
        compose_config(["method=not_a_method"])


def test_paper_preset_sets_paper_sizes():
    cfg = compose_config(["preset=paper"])
    assert cfg.encoder.rgb.backbone == "resnet18" and cfg.encoder.feature_dim == 512
    assert cfg.scenario.sim.camera.height == 224 and cfg.trainer.epochs == 200 and cfg.trainer.batch_size == 32


@pytest.mark.parametrize("launcher,target", [("local2", "joblib"), ("slurm", "submitit")])
def test_launchers_compose(launcher, target):
    from a2maml.config import register_configs
    from hydra import compose, initialize_config_dir

    register_configs()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose("config", overrides=[f"hydra/launcher={launcher}"], return_hydra_config=True)
    assert target in cfg.hydra.launcher._target_.lower()


def test_long_override_lists_give_short_distinct_run_directory_names():
    from a2maml.config import MAX_DIRNAME, short_dirname

    base = "+".join(f"scenario.sim.lidar.channels-{i}" for i in range(12))
    a, b = short_dirname(base + "+trainer.lr-0.1"), short_dirname(base + "+trainer.lr-0.2")
    assert len(a) == len(b) == MAX_DIRNAME and a != b and a[:50] == base[:50]
    assert short_dirname("trainer.lr-0.1") == "trainer.lr-0.1"


def _hydra_value(override: str):
    from hydra.core.override_parser.overrides_parser import OverridesParser

    return OverridesParser.create().parse_override(override).value()


def test_run_directory_names_pass_back_unquoted_as_run_dir(tmp_path):
    """A default run directory (the overrides joined into its name) is typed back as
    ``run_dir=<dir>`` without quoting: Hydra's grammar refuses '=' and ',' unquoted."""
    from hydra import compose, initialize_config_dir

    from a2maml.config import DIRNAME_ITEM_SEP, DIRNAME_KV_SEP, register_configs, short_dirname

    register_configs()
    overrides = ["trainer.epochs=2", "eval.controls=[ego,none]", "corruption.noise_std=[0.1,0.2]",
                 "data.path=/data/x", "method.fusion_dim=32"]
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose("config", overrides=overrides, return_hydra_config=True)
    sep = cfg.hydra.job.config.override_dirname
    assert (sep.kv_sep, sep.item_sep) == (DIRNAME_KV_SEP, DIRNAME_ITEM_SEP)  # one source, tested
    joined = DIRNAME_ITEM_SEP.join(sorted(o.replace("=", DIRNAME_KV_SEP, 1) for o in overrides))
    for name in (short_dirname(joined), short_dirname(joined, world_size=2), short_dirname("trainer.epochs-2")):
        run_dir = f"outputs/a2maml/overtaking/p0.3/seed0/{name}"
        assert _hydra_value(f"run_dir={run_dir}") == run_dir
        assert "/" not in name and len(name) <= 120
    # two names that differ only in characters the sanitiser replaced stay distinct
    assert short_dirname("eval.controls-[ego]") != short_dirname("eval.controls-(ego)")


@pytest.mark.parametrize("variant,delta", [
    ("a2maml_wo_selection", ["method.selection=false"]),
    ("a2maml_wo_bayesian", ["method.bayesian_fusion=false"]),
    ("a2maml_wo_both", ["method.selection=false", "method.bayesian_fusion=false"]),
    ("single_agent", ["method.selection=false", "method.communicate=false"]),
])
def test_ablations_are_a2maml_plus_their_documented_delta(variant, delta):
    """The ablation and single-agent yamls are deltas of conf/method/a2maml.yaml, so a
    change to A2MAML's defaults reaches them (they were full copies)."""
    from tests.conftest import compose_config

    got = OmegaConf.to_container(compose_config([f"method={variant}"]).method)
    want = OmegaConf.to_container(compose_config(["method=a2maml", *delta]).method)
    assert got == {**want, "name": variant}


def test_config_facts_are_written_once():
    """The head's fields live in conf/shared/method_head.yaml, the simulator's in SimConfig."""
    conf = Path(__file__).resolve().parents[1] / "conf"
    head = OmegaConf.load(conf / "shared" / "method_head.yaml")
    for f in sorted((conf / "method").glob("*.yaml")):
        own = OmegaConf.load(f)
        assert not set(head) & set(own), f"{f.name} repeats {sorted(set(head) & set(own))}"
    for f in sorted((conf / "scenario").glob("*.yaml")):
        assert "sim" not in OmegaConf.load(f), f"{f.name} repeats SimConfig's defaults"
    from a2maml.config import SCHEMAS

    for group in ("data", "trainer", "corruption", "eval", "logger"):  # the schema holds the defaults
        default = OmegaConf.structured(SCHEMAS[group])
        for f in sorted((conf / group).glob("*.yaml")):
            own = OmegaConf.load(f)
            repeats = [k for k in own if k != "defaults" and k in default and own[k] == default[k]]
            assert not repeats, f"{group}/{f.name} repeats its schema's defaults {repeats}"


def test_each_modality_backbone_registry_is_mirrored_by_its_config_group():
    """conf/encoder/<modality>/ holds one yaml per backbone of that modality's unit, named after it."""
    from a2maml.modalities import MODALITY_UNITS

    assert sorted(MODALITY_UNITS) == sorted(C.MODALITIES)
    for m, unit in MODALITY_UNITS.items():
        assert _options(f"encoder/{m}") == sorted(unit.backbones), m


@pytest.mark.parametrize("modality,option", [(m, o) for m in C.MODALITIES for o in _options(f"encoder/{m}")])
def test_every_backbone_config_composes_into_its_modality_schema_and_builds(modality, option):
    from a2maml.modalities import MODALITY_UNITS

    cfg = compose_config([f"encoder/{modality}={option}"])
    enc = OmegaConf.to_object(cfg.encoder)
    settings = enc.settings(modality)
    assert isinstance(settings, MODALITY_UNITS[modality].config_cls) and settings.backbone == option
    assert MODALITY_UNITS[modality].build_backbone(settings, enc.norm).name == option
    with pytest.raises(Exception, match="widht"):  # a misspelt setting is refused with its name
        compose_config([f"encoder/{modality}={option}", f"encoder.{modality}.widht=3"])


def test_a_run_directory_of_the_flat_encoder_keys_builds_the_same_model():
    """Runs written before the per-modality groups stored flat keys (``lidar_bev_widths``, ...):
    a2maml.compat.legacy_encoder turns them into today's node with the same values."""
    from a2maml.compat import legacy_encoder
    from a2maml.config import typed
    from a2maml.methods import EncoderConfig

    flat = OmegaConf.create({
        "modalities": ["rgb", "lidar"], "rgb_backbone": "small_cnn", "rgb_widths": [16, 32, 64],
        "rgb_weights_path": None, "lidar_backbone": "bev", "lidar_widths": [32, 64, 128],
        "lidar_points": [512, 128], "lidar_k": 16, "lidar_max_points": 256, "lidar_ground_z": -1.3,
        "feature_dim": 64, "log_var_bound": 6.0, "point_scale": 50.0, "lidar_ego_frame": True,
        "lidar_bev_extent": [-16.0, 112.0, -48.0, 48.0], "lidar_bev_cell": 2.0, "lidar_bev_widths": [16, 32, 32],
        "lidar_bev_strides": [1, 2, 2], "lidar_bev_channels": 8, "norm": "batch"})
    earlier = ["encoder.rgb.u_stats=false"]  # a flat-key run predates u_stats
    assert typed(legacy_encoder(flat), EncoderConfig) == typed(compose_config(earlier).encoder, EncoderConfig)
    flat.lidar_backbone = "pointnet"
    assert typed(legacy_encoder(flat), EncoderConfig) == typed(
        compose_config(["encoder/lidar=pointnet", *earlier]).encoder, EncoderConfig)


def test_a_composed_config_survives_the_pickling_of_a_sweeps_workers():
    """hydra/launcher=local2 (joblib, loky) sends each job's config to a worker with cloudpickle;
    the encoder schema is built from the modality registry, and must arrive as the worker's own
    class (a copy of it failed every run of a sweep: "EncoderConfig is not a subclass of EncoderConfig")."""
    import pickle

    import cloudpickle

    from a2maml.methods import EncoderConfig
    from trainers.experiment import build_model

    assert pickle.loads(pickle.dumps(EncoderConfig)) is EncoderConfig
    assert cloudpickle.loads(cloudpickle.dumps(EncoderConfig)) is EncoderConfig
    build_model(cloudpickle.loads(cloudpickle.dumps(compose_config([]))), 4)


def test_an_added_key_at_its_earlier_value_or_without_effect_keeps_the_fingerprint():
    """method.selection_supervision and method.clean_pass_norm were added after runs were published: at 0 (the earlier behaviour), or on a
    variant without a learned policy (nothing to supervise), a run keeps the fingerprint it had
    without the key, so published runs still resume, skip and evaluate; on A2MAML it is a new result."""
    from a2maml.identity import fingerprint

    def without_key(overrides):  # the config as an older run directory stores it
        cfg = OmegaConf.create(OmegaConf.to_container(compose_config(overrides), resolve=True))
        del cfg.method["selection_supervision"], cfg.method["clean_pass_norm"]
        return fingerprint(cfg)

    earlier = ["method.clean_pass_norm=own", "encoder.rgb.u_stats=false"]  # their published defaults (a2maml/compat.py)
    for method in ("single_agent", "a2maml_wo_selection", "a2maml_wo_both", "a2maml_oracle"):
        run = [f"method={method}", *earlier]
        assert fingerprint(compose_config(run)) == without_key(run), method
    paper = ["method=a2maml", "method.selection_supervision=0", *earlier]
    assert fingerprint(compose_config(paper)) == without_key(paper)
    assert fingerprint(compose_config(["method=a2maml", *earlier])) != without_key(["method=a2maml", *earlier])
    shared = [*paper, "method.clean_pass_norm=shared"]
    assert fingerprint(compose_config(shared)) != without_key(shared)
    wo_bayesian = ["method=a2maml_wo_bayesian", *earlier]  # keeps the learned policy: the weight matters
    assert fingerprint(compose_config(wo_bayesian)) != without_key(wo_bayesian)


def test_encoder_rgb_u_stats_at_its_earlier_value_keeps_the_fingerprint():
    """encoder.rgb.u_stats was added later (a key three levels deep): false, the earlier model,
    hashes as a run directory without the key does; true is a different result."""
    from a2maml.identity import fingerprint

    def without_key(overrides):
        cfg = OmegaConf.create(OmegaConf.to_container(compose_config(overrides), resolve=True))
        del cfg.encoder.rgb["u_stats"]
        return fingerprint(cfg)

    off = ["encoder.rgb.u_stats=false"]
    assert fingerprint(compose_config(off)) == without_key(off)
    on = ["encoder.rgb.u_stats=true"]
    assert fingerprint(compose_config(on)) != without_key(on)


def test_scenario_sim_lookout_off_keeps_the_fingerprint_of_runs_without_the_key():
    """scenario.sim.lookout was added later: off (the default, the same trails as before), a run
    hashes as an older run directory, which lacks the key; on is a new result."""
    from a2maml.identity import fingerprint

    def without_key(overrides):
        cfg = OmegaConf.create(OmegaConf.to_container(compose_config(overrides), resolve=True))
        del cfg.scenario.sim["lookout"]
        return fingerprint(cfg)

    for scenario in ("left_turn", "overtaking"):
        off = [f"scenario={scenario}"]
        assert fingerprint(compose_config(off)) == without_key(off)
    on = ["scenario=left_turn", "scenario.sim.lookout=true"]
    assert fingerprint(compose_config(on)) != without_key(on)


def test_encoder_rgb_u_hidden_at_zero_keeps_the_fingerprint_of_runs_without_the_key():
    """encoder.rgb.u_hidden was added later: 0 (the linear head) hashes as a run directory
    without the key; a hidden layer is a different result."""
    from a2maml.identity import fingerprint

    def without_key(overrides):
        cfg = OmegaConf.create(OmegaConf.to_container(compose_config(overrides), resolve=True))
        del cfg.encoder.rgb["u_hidden"]
        return fingerprint(cfg)

    assert fingerprint(compose_config([])) == without_key([])
    on = ["encoder.rgb.u_hidden=64"]
    assert fingerprint(compose_config(on)) != without_key(on)
