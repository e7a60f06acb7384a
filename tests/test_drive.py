"""Closed-loop driving: reference policies on real trails, a tiny model run end to
end (deterministic), and clear errors."""
from __future__ import annotations

import json

import pytest

from a2maml.data.generate import trail_seed
from a2maml.sim import SimConfig
from tests.conftest import TINY, compose_config
from a2maml.closed_loop.driver import drive, summarize
from trainers.drive import drive_run
from trainers.train import run


def _conflicting_seeds(scenario, n):
    """Test-split seeds whose hazard is on a conflicting course (hazard_present)."""
    from a2maml.sim import make_sim

    sim, out, k = make_sim(scenario, SimConfig()), [], 0
    while len(out) < n:
        seed = trail_seed(0, "test", k)
        sim.reset(seed)
        if sim.trail.hazard_present:
            out.append(seed)
        k += 1
    return out


def test_never_brake_collides_where_the_expert_does_not_and_always_brake_never_finishes():
    cfg = SimConfig(episode_length=100)
    seeds = _conflicting_seeds("red_light", 3)
    expert = drive("red_light", cfg, seeds, "expert")
    never = drive("red_light", cfg, seeds, "never_brake")
    always = drive("red_light", cfg, seeds, "always_brake")
    assert not any(log.collided for log in expert)
    assert sum(log.collided for log in never) >= 2  # a conflicting hazard hits a never-braking ego
    assert summarize(expert, expert)["success_rate"] == 1.0 and summarize(expert, expert)["progress"] == 1.0
    s_always = summarize(always, expert)
    assert s_always["success_rate"] == 0.0 and s_always["goal_rate"] == 0.0 and s_always["collision_rate"] == 0.0
    assert s_always["false_brake_rate"] == 1.0 and s_always["progress"] < 0.5
    s_never = summarize(never, expert)
    assert not s_never["false_brake_rate"] > 0  # 0, or NaN where the expert wanted to brake at every frame
    assert s_never["collision_rate"] >= 2 / 3


def test_a_tiny_run_drives_deterministically_and_writes_its_files(tmp_path, data_cache):
    run_dir = tmp_path / "run"
    run(compose_config([*TINY, f"data.cache_dir={data_cache}", f"run_dir={run_dir}", "method=single_agent",
                        "trainer.epochs=1", "corruption.message_p=0.5"]))  # faulty messages reach the driving batches too
    first = drive_run(run_dir, "model", trails=2, frames=12)
    again = drive_run(run_dir, "model", trails=2, frames=12, out=tmp_path / "again")
    keys = ("collision_rate", "success_rate", "goal_rate", "progress", "false_brake_rate", "brake_margin")
    for k in keys:
        assert f"model_{k}" in first
        assert first[f"model_{k}"] == again[f"model_{k}"] or (first[f"model_{k}"] != first[f"model_{k}"])
    for k in ("collision_rate", "success_rate", "goal_rate"):
        assert 0.0 <= first[f"model_{k}"] <= 1.0
    drive_run(run_dir, "expert", trails=2, frames=12)
    stored = json.loads((run_dir / "drive.json").read_text())
    assert "model_progress" in stored and stored["expert_collision_rate"] == 0.0  # policies add up in one file
    # a reference pass defaults to the trails the drive after training takes (eval.drive_trails), and
    # one on other trails than the model rows' drops those rows: one drive.json, one set of trails
    drive_run(run_dir, "never_brake", frames=12, out=tmp_path / "refs", overrides=("eval.drive_trails=1",))
    assert json.loads((tmp_path / "refs" / "drive.json").read_text())["never_brake_trails"] == 1
    drive_run(run_dir, "never_brake", trails=1, frames=12, out=tmp_path / "again")
    refs = json.loads((tmp_path / "again" / "drive.json").read_text())
    assert refs["never_brake_trails"] == refs["expert_trails"] == 1 and not any(k.startswith("model_") for k in refs)
    rows = (run_dir / "drive_model.csv").read_text().splitlines()
    assert len(rows) == 3 and rows[0].startswith("trail,seed,frames")
    # the trails driven in two forked processes: every trail keeps its index and its corruption draws
    sharded = drive_run(run_dir, "model", trails=2, frames=12, out=tmp_path / "sharded", workers=2)
    assert (tmp_path / "sharded" / "drive_model.csv").read_text() == (tmp_path / "again" / "drive_model.csv").read_text()
    for k, v in again.items():
        if k.startswith("model_"):
            assert sharded[k] == v or (sharded[k] != sharded[k] and v != v), k  # equal, or both NaN
    with pytest.raises(SystemExit, match="workers must be an integer >= 1"):
        drive_run(run_dir, "model", trails=2, frames=12, workers=0)
    from trainers.drive import main

    for bad in ("workers=two", "trails=2.5"):
        with pytest.raises(SystemExit, match=f"{bad.split('=')[0]} must be an integer"):
            main([f"run={run_dir}", bad])


def test_drive_errors_are_clear(tmp_path, data_cache):
    from trainers.drive import main

    with pytest.raises(SystemExit, match="run=<dir>"):
        main(["policy=expert"])
    with pytest.raises(SystemExit, match="unknown policy"):
        main([f"run={tmp_path}", "policy=sometimes"])
    with pytest.raises(SystemExit, match="no config.yaml"):
        main([f"run={tmp_path}"])
    run_dir = tmp_path / "run"
    run(compose_config([*TINY, f"data.cache_dir={data_cache}", f"run_dir={run_dir}", "method=blind",
                        "trainer.epochs=1"]))
    with pytest.raises(SystemExit, match="another config"):
        main([f"run={run_dir}", "method.fusion_dim=32", "trails=1", "frames=4"])
    (run_dir / "checkpoints" / "last.pt").unlink()
    with pytest.raises(SystemExit, match="last.pt does not exist"):
        main([f"run={run_dir}", "trails=1"])


def test_reference_passes_are_driven_once_and_cached(tmp_path, monkeypatch):
    """A model-free pass is the same for every run of a scenario: the second call reads the cache
    (driving would fail here), a torn cache file is driven again, another config has its own file."""
    import a2maml.closed_loop.references as D

    cfg = SimConfig(episode_length=12)
    seeds = [trail_seed(0, "test", k) for k in range(2)]
    first = D.reference_logs("red_light", cfg, seeds, "never_brake", tmp_path)
    files = list((tmp_path / "drive").glob("red_light-never_brake-*.json"))
    assert len(files) == 1
    monkeypatch.setattr(D, "drive", lambda *a, **k: (_ for _ in ()).throw(AssertionError("drove again")))
    assert D.reference_logs("red_light", cfg, seeds, "never_brake", tmp_path) == first
    monkeypatch.undo()
    files[0].write_text('[{"trail": 0')  # torn
    assert D.reference_logs("red_light", cfg, seeds, "never_brake", tmp_path) == first
    D.reference_logs("red_light", SimConfig(episode_length=13), seeds, "never_brake", tmp_path)
    assert len(list((tmp_path / "drive").glob("red_light-never_brake-*.json"))) == 2


def test_eval_drive_after_training_and_on_a_skip_done_hit(tmp_path, data_cache, monkeypatch):
    import trainers.drive as D

    run_dir = tmp_path / "run"
    args = [*TINY, f"data.cache_dir={data_cache}", f"run_dir={run_dir}", "method=single_agent", "trainer.epochs=1",
            "eval.drive=true", "eval.drive_trails=2", "eval.drive_frames=12", "eval.controls=[]"]
    metrics = run(compose_config(args))
    drive = json.loads((run_dir / "drive.json").read_text())
    assert drive["fingerprint"] == metrics["fingerprint"] and drive["model_trails"] == 2 and drive["frames"] == 12
    assert {"model_collision_rate", "expert_collision_rate", "expert_success_rate"} <= set(drive)
    assert drive["expert_success_rate"] == 1.0 and drive["expert_progress"] == 1.0
    # the model-free rows come with the model's pass: the report's reference rows need no extra drive
    # (12 frames: too short for always_brake's success to be 0 on every trail, test_never_brake_... checks that)
    assert drive["always_brake_progress"] < 1.0 and drive["always_brake_false_brake_rate"] == 1.0
    assert 0.0 <= drive["never_brake_collision_rate"] <= 1.0 and not drive["never_brake_false_brake_rate"] > 0
    # skip_done with the same drive settings: nothing is driven again
    monkeypatch.setattr(D, "drive_run", lambda *a, **k: (_ for _ in ()).throw(AssertionError("drove again")))
    run(compose_config([*args, "skip_done=true"]))
    monkeypatch.undo()
    # other drive settings on a finished run: driven (and the checkpoint fingerprint still matches)
    run(compose_config([*args, "skip_done=true", "eval.drive_trails=3"]))
    assert json.loads((run_dir / "drive.json").read_text())["model_trails"] == 3
    # val_drive on a finished run, then other selection settings: each drives with this config's
    # settings (not those stored with the run), the same settings again do not
    vd = [*args, "skip_done=true", "eval.drive_trails=3", "eval.drive_threshold=val_drive", "eval.drive_select_trails=1"]
    run(compose_config([*vd, "eval.drive_select_factors=[1.0]"]))
    stored = json.loads((run_dir / "drive.json").read_text())
    assert stored["model_threshold_rule"] == "val_drive" and stored["select_trails"] == 1 and stored["select_factors"] == "1"
    assert stored["select_objective"] == "safe_success" and stored["model_threshold_factor"] == 1.0
    run(compose_config([*vd, "eval.drive_select_factors=[0.5,1.0]"]))
    stored = json.loads((run_dir / "drive.json").read_text())
    assert stored["select_factors"] == "0.5,1" and "select_f0.5_success_rate" in stored
    monkeypatch.setattr(D, "drive_run", lambda *a, **k: (_ for _ in ()).throw(AssertionError("drove again")))
    run(compose_config([*vd, "eval.drive_select_factors=[0.5,1.0]"]))


@pytest.mark.parametrize("override, message", [
    ("eval.drive_trails=0", "eval.drive_trails must be an integer >= 1"),
    ("eval.drive_frames=0", "eval.drive_frames must be an integer >= 1"),
    ("eval.drive_select_trails=0", "eval.drive_select_trails must be an integer >= 1"),
    ("eval.drive_select_factors=[]", "eval.drive_select_factors must be a list of brake-rate factors > 0 that holds 1.0"),
    ("eval.drive_select_factors=[1.0,-0.5]", "eval.drive_select_factors must be a list of brake-rate factors > 0"),
    ("eval.drive_select_factors=[0.5,0.7]", "eval.drive_select_factors must be a list of brake-rate factors > 0 that holds 1.0"),
    ("eval.drive_select_objective=speed", "eval.drive_select_objective must be one of \\['safe_success', 'success'\\]"),
    ("eval.drive_threshold=val_median", "eval.drive_threshold must be a probability"),
    # a DAgger round takes a fixed rule: a closed-loop choice each round would cost more than the round
    ("trainer.dagger_threshold=val_drive", "trainer.dagger_threshold must be a probability in \\(0, 1\\) or one of \\['val_rate'\\]"),
])
def test_eval_drive_settings_are_checked_before_training(tmp_path, data_cache, override, message):
    with pytest.raises(ValueError, match=message):
        run(compose_config([*TINY, f"data.cache_dir={data_cache}", f"run_dir={tmp_path / 'r'}", "eval.drive=true",
                            override]))


def test_eval_drive_with_a_validation_rule_needs_a_validation_split(tmp_path, data_cache):
    for rule in ("val_rate", "val_drive"):
        with pytest.raises(ValueError, match=f"eval.drive_threshold={rule} needs a validation split"):
            run(compose_config([*TINY, f"data.cache_dir={data_cache}", f"run_dir={tmp_path / rule}", "eval.drive=true",
                                "trainer.dagger_rounds=0", "data.val_trails=0", f"eval.drive_threshold={rule}"]))


def test_eval_drive_refuses_recorded_data():
    from trainers.checks import check_run_config

    cfg = compose_config(["data=autocast", "data.path=/nonexistent", "eval.drive=true"])
    with pytest.raises(ValueError, match="eval.drive=true needs the built-in simulator"):
        check_run_config(cfg)


def test_the_brake_threshold_is_a_probability_or_the_validation_brake_rate(tmp_path, data_cache):
    import torch

    from a2maml import contract as C
    from a2maml.data.sources import load_data
    from a2maml.data.storage import iterate_batches
    from a2maml.closed_loop.thresholds import brake_threshold
    from trainers.experiment import load_run
    from a2maml.evaluation import VAL_STREAM

    run_dir = tmp_path / "run"
    run(compose_config([*TINY, f"data.cache_dir={data_cache}", f"run_dir={run_dir}", "method=single_agent",
                        "trainer.epochs=1", "eval.controls=[]"]))
    r = load_run(run_dir)
    assert brake_threshold("0.7", r.cfg, r.model, r.corruption) == 0.7
    for bad in ("1.5", "0", "median"):
        with pytest.raises(ValueError, match="eval.drive_threshold must be a probability in \\(0, 1\\) or one of"):
            brake_threshold(bad, r.cfg, r.model, r.corruption)
    cut = brake_threshold("val_rate", r.cfg, r.model, r.corruption)
    # at the threshold the model brakes on the validation frames as often as the expert does
    val = load_data(r.cfg.data, r.cfg.scenario).val
    probs, labels = [], []
    with torch.no_grad():
        for batch in iterate_batches(val, 256, shuffle=False):
            batch = r.corruption(batch, stream=VAL_STREAM)
            probs.append(torch.sigmoid(r.model.eval()(batch).get(C.LOGIT)))
            labels.append(batch.get(C.LABEL))
    probs, labels = torch.cat(probs), torch.cat(labels)
    assert abs(float((probs > cut).float().mean()) - float(labels.mean())) <= 1.5 / len(labels)
    driven = drive_run(run_dir, "model", trails=2, frames=12, threshold="val_rate")
    assert driven["model_threshold"] == pytest.approx(cut) and driven["model_threshold_rule"] == "val_rate"
    val_drive = drive_run(run_dir, "model", trails=2, frames=12, split="val", threshold="0.5")
    assert (run_dir / "drive_val.json").is_file() and val_drive["model_threshold"] == 0.5
    with pytest.raises(SystemExit, match="split must be one of"):
        drive_run(run_dir, "model", trails=2, frames=12, split="train")

    # val_drive: candidates brake f times as often as the expert on the validation frames; the one
    # that finishes the most validation trails in closed loop drives, and drive.json records the choice
    from a2maml.metrics import rate_matched_threshold

    cuts = {f: rate_matched_threshold(probs, labels, factor=f) for f in (0.5, 1.0, 2.0)}
    assert cuts[1.0] == pytest.approx(cut) and cuts[0.5] >= cuts[1.0] >= cuts[2.0]
    assert abs(float((probs > cuts[0.5]).float().mean()) - 0.5 * float(labels.mean())) <= 1.5 / len(labels)
    chosen = drive_run(run_dir, "model", trails=2, frames=12, threshold="val_drive",
                       overrides=("eval.drive_select_trails=2", "eval.drive_select_factors=[0.5,1.0,2.0]"))
    assert chosen["model_threshold_rule"] == "val_drive" and chosen["select_trails"] == 2
    factor = chosen["model_threshold_factor"]
    assert chosen["model_threshold"] == pytest.approx(chosen[f"select_f{factor:g}_threshold"])
    for f in (0.5, 1.0, 2.0):
        assert chosen[f"select_f{f:g}_threshold"] == pytest.approx(cuts[f], abs=1e-6)
        assert chosen[f"select_f{f:g}_success_rate"] <= chosen[f"select_f{factor:g}_success_rate"]
    # the selection rows are the first validation trails driven under the validation corruption stream
    from a2maml.closed_loop.references import reference_logs
    from a2maml.config import typed

    sim_cfg = typed(r.cfg.scenario.sim, SimConfig)
    sim_cfg.episode_length = 12
    seeds = [trail_seed(int(r.cfg.data.seed), "val", k) for k in range(2)]
    logs = drive(r.cfg.scenario.name, sim_cfg, seeds, "model", r.model, r.corruption, threshold=cuts[1.0],
                 stream=VAL_STREAM)
    rows = summarize(logs, reference_logs(r.cfg.scenario.name, sim_cfg, seeds, "expert", None))
    for k in ("success_rate", "collision_rate", "progress"):
        assert chosen[f"select_f1_{k}"] == pytest.approx(rows[k]), k
    again = drive_run(run_dir, "model", trails=2, frames=12, threshold="val_rate")
    assert not any(k.startswith("select_") for k in again) and "model_threshold_factor" not in again
    with pytest.raises(ValueError, match="val_drive needs the run's config"):
        brake_threshold("val_drive", None, r.model, r.corruption, val=val)


def test_val_drive_chooses_the_most_finished_trails_then_the_fewer_collisions_then_the_factor_nearest_1():
    from a2maml.closed_loop.thresholds import best_factor, check_select_factors

    def row(success, collision):
        return {"success_rate": success, "collision_rate": collision}

    risky = {0.5: row(0.6, 0.1), 0.7: row(0.5, 0.0), 1.0: row(0.4, 0.0)}
    assert best_factor(risky, "success") == 0.5
    assert best_factor(risky, "safe_success") == 0.7  # 0.5 collides more than val_rate's candidate
    assert best_factor({0.5: row(0.6, 0.2), 1.0: row(0.4, 0.1)}, "safe_success") == 1.0
    assert best_factor({0.5: row(0.5, 0.1), 0.7: row(0.5, 0.0), 1.0: row(0.4, 0.0)}, "success") == 0.7
    assert best_factor({0.5: row(0.5, 0.0), 0.7: row(0.5, 0.0), 1.0: row(0.5, 0.0)}) == 1.0
    assert best_factor({0.5: row(0.5, 0.0), 1.0: row(0.4, 0.0), 1.8: row(0.5, 0.0)}) == 1.8  # |log 1.8| < |log 0.5|
    with pytest.raises(ValueError, match="must hold the factor 1.0"):
        best_factor({0.5: row(0.5, 0.0)})
    with pytest.raises(ValueError, match="eval.drive_select_objective must be one of"):
        best_factor(risky, "fast")
    assert check_select_factors([1, 0.5]) == [1.0, 0.5]
    for bad in ([], [0.0, 1.0], ["a"], "0.5", [float("nan"), 1.0], [0.5]):
        with pytest.raises(ValueError, match="eval.drive_select_factors must be a list of brake-rate factors > 0"):
            check_select_factors(bad)


@pytest.mark.parametrize("rule", ["val_rate", "val_drive"])
def test_the_drive_after_training_from_memory_equals_a_reload_from_the_run_directory(tmp_path, data_cache, rule,
                                                                                      monkeypatch):
    """Training drives with the model, corruption and data it holds (it reads no checkpoint back);
    reloading the run from its config.yaml and last.pt gives the same drive.json and per-trail rows."""
    import trainers.drive

    run_dir = tmp_path / "run"
    drive = ["eval.drive=true", "eval.drive_trails=2", "eval.drive_frames=12", f"eval.drive_threshold={rule}",
             "eval.drive_select_trails=1", "eval.drive_select_factors=[1.0,0.5]"]
    with monkeypatch.context() as patch:
        patch.setattr(trainers.drive, "load_run", lambda *a, **k: pytest.fail("the drive after training reloaded the run"))
        run(compose_config([*TINY, f"data.cache_dir={data_cache}", f"run_dir={run_dir}", "trainer.epochs=1", *drive]))
    live = json.loads((run_dir / "drive.json").read_text())
    drive_run(run_dir, "model", trails=2, frames=12, threshold=rule, out=tmp_path / "reloaded",
              overrides=("eval.drive_select_trails=1", "eval.drive_select_factors=[1.0,0.5]"))
    reloaded = json.loads((tmp_path / "reloaded" / "drive.json").read_text())
    assert {k: v for k, v in live.items() if k.startswith(("model_", "select_"))} == \
        {k: v for k, v in reloaded.items() if k.startswith(("model_", "select_"))}
    assert (run_dir / "drive_model.csv").read_text() == (tmp_path / "reloaded" / "drive_model.csv").read_text()
    assert live["fingerprint"] == reloaded["fingerprint"] == json.loads((run_dir / "metrics.json").read_text())["fingerprint"]
