"""The common trainer end to end on tiny simulator data: outputs, resume, checkpoints, u bounds."""
from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from a2maml import contract as C
from tests.conftest import TINY, compose_config
from a2maml.identity import fingerprint
from trainers.train import run
from trainers.checkpoint import CheckpointError, load_checkpoint


def _cfg(tmp_path, data_cache, *extra, name="run"):
    return compose_config([*TINY, f"data.cache_dir={data_cache}", f"run_dir={tmp_path / name}", *extra])


def test_run_writes_metrics_config_and_checkpoints(tmp_path, data_cache):
    cfg = _cfg(tmp_path, data_cache)
    result = run(cfg)
    run_dir = tmp_path / "run"
    def no_nan(token):  # strict JSON: an undefined metric is null, never NaN (docs/reliability.md)
        raise AssertionError(f"metrics.json holds {token}")

    metrics = json.loads((run_dir / "metrics.json").read_text(), parse_constant=no_nan)
    for key in ("adr", "eir", "package_size_kib", "ece", "precision", "f1", "auroc",
                "accept_rate_clean", "accept_rate_corrupted", "adr_onset", "trail_detect", "detect_lead"):
        assert key in metrics
    assert 0.0 <= metrics["adr"] <= 1.0 and metrics["package_size_kib"] > 0
    # the validation split (TINY: 1 trail) is evaluated beside the test split, under its own corruption
    assert 0.0 <= metrics["val_adr"] <= 1.0 and "val_auroc" in metrics and "val_accept_rate_clean" in metrics
    assert metrics["val_eir"] != metrics["eir"] or metrics["val_ece"] != metrics["ece"]
    # and the threshold-dependent ones again at the validation-matched brake rate
    assert 0.0 < metrics["matched_threshold"] < 1.0 and 0.0 <= metrics["matched_adr"] <= 1.0
    assert {"matched_eir", "matched_adr_onset", "matched_precision"} <= set(metrics) and "matched_auroc" not in metrics
    # the dataset's metadata control (a2maml/data/metadata_control.py), fitted once and cached beside it
    assert {"metadata_fleet_auroc", "metadata_ego_auroc", "metadata_fleet_frame_auroc"} <= set(metrics)
    assert list(Path(metrics["dataset"]).parent.glob(Path(metrics["dataset"]).name + ".metadata_control-*.json"))
    from a2maml.metrics import json_metrics

    assert metrics == json.loads(json_metrics(result))  # what the run returns, undefined values as null
    assert OmegaConf.load(run_dir / "config.yaml").method.name == "a2maml"
    for name in ("last.pt", "best.pt"):  # plain tensors and containers only
        ckpt = torch.load(run_dir / "checkpoints" / name, weights_only=True)
        assert ckpt["fingerprint"] == fingerprint(cfg)
    # the csv logger: every epoch's loss terms and learning rate, and the epoch's evaluation
    scalars = run_dir / "logs" / "scalars"
    epochs = cfg.trainer.epochs
    steps = lambda name: [int(r.split(",")[0]) for r in (scalars / f"{name}.csv").read_text().split()]
    for name in ("train/loss_task", "train/lr"):
        assert steps(name) == list(range(epochs)), name
    for name in ("eval/adr", "eval/auroc"):  # at least after the last epoch
        assert steps(name) and steps(name)[-1] == epochs - 1, name
    lr = float((scalars / "train/lr.csv").read_text().split()[0].split(",")[1])
    assert 0 < lr <= cfg.trainer.lr


class _Crash(RuntimeError):
    pass


def _crash_after_first_epoch(trainer):
    if trainer.epoch == 1:
        raise _Crash("simulated kill")


def test_resume_after_a_crash_gives_the_uninterrupted_result(tmp_path, data_cache):
    extra = ["trainer.epochs=3"]
    straight = run(_cfg(tmp_path, data_cache, *extra, name="straight"))
    crashed_cfg = _cfg(tmp_path, data_cache, *extra, name="crashed")
    with pytest.raises(_Crash):
        run(crashed_cfg, trainer_hooks={"post_epoch": [_crash_after_first_epoch]})
    assert (tmp_path / "crashed" / "checkpoints" / "last.pt").exists()
    resumed = run(_cfg(tmp_path, data_cache, *extra, "resume=true", name="crashed"))
    for key in ("adr", "eir", "auroc", "ece", "package_size_kib"):
        assert resumed[key] == pytest.approx(straight[key], abs=0, nan_ok=True), key
    a = torch.load(tmp_path / "straight" / "checkpoints" / "last.pt", weights_only=True)["model"]
    b = torch.load(tmp_path / "crashed" / "checkpoints" / "last.pt", weights_only=True)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_checkpoint_from_another_config_is_refused(tmp_path, data_cache):
    cfg = _cfg(tmp_path, data_cache, "trainer.epochs=1")
    run(cfg)
    other = _cfg(tmp_path, data_cache, "trainer.epochs=1", "method.fusion_dim=32")
    with pytest.raises(CheckpointError, match="another config"):
        load_checkpoint(tmp_path / "run" / "checkpoints" / "last.pt", fingerprint(other))
    with pytest.raises(CheckpointError, match="another config"):
        run(_cfg(tmp_path, data_cache, "trainer.epochs=2", "method.fusion_dim=32", "resume=true"))


def test_skip_done_reuses_a_finished_run_of_the_same_config_only(tmp_path, data_cache):
    first = run(_cfg(tmp_path, data_cache, "trainer.epochs=1"))

    def never(*_):
        raise AssertionError("skip_done trained again")

    again = run(_cfg(tmp_path, data_cache, "trainer.epochs=1", "skip_done=true"),
                trainer_hooks={"pre_epoch": [never]})
    assert json.dumps(again, sort_keys=True) == json.dumps(first, sort_keys=True)  # NaN-safe
    with pytest.raises(ValueError, match="another config"):
        run(_cfg(tmp_path, data_cache, "trainer.epochs=2", "skip_done=true"))


def test_u_stays_off_its_bound(tmp_path, data_cache):
    from a2maml.data.sources import load_data
    from a2maml.methods import build_method

    cfg = _cfg(tmp_path, data_cache, "trainer.epochs=3")
    run(cfg)
    model = build_method(OmegaConf.to_object(cfg.method), OmegaConf.to_object(cfg.encoder), 4)
    model.load_state_dict(torch.load(tmp_path / "run" / "checkpoints" / "last.pt", weights_only=True)["model"])
    model.eval()
    batch = load_data(cfg.data, cfg.scenario).test[:64]
    with torch.no_grad():
        out = model(batch)
    bound = cfg.encoder.log_var_bound
    for m in C.MODALITIES:
        avail = out[C.available_key(m)] & out[C.VALID]
        u = out[C.AGENTS, m, "log_var"][avail]
        assert (u.abs() > 0.9 * bound).float().mean() < 0.01, (m, u.min(), u.max())


def test_unknown_method_and_bad_scenario_config_fail_clearly(tmp_path, data_cache):
    from hydra.errors import ConfigCompositionException

    with pytest.raises(ConfigCompositionException, match="method"):
        _cfg(tmp_path, data_cache, "method=nope")
    with pytest.raises(ValueError, match="collaborators"):
        run(_cfg(tmp_path, data_cache, "scenario.sim.max_collaborators=-1"))


def test_cli_main_job_prints_a_metrics_table(tmp_path, data_cache):
    out = subprocess.run(
        [sys.executable, "-m", "trainers.train", *TINY, "trainer.epochs=1", f"data.cache_dir={data_cache}",
         f"hydra.run.dir={tmp_path / 'cli'}", "method=single_agent"],
        capture_output=True, text=True, timeout=300, cwd=Path(__file__).resolve().parents[1])
    assert out.returncode == 0, out.stderr[-2000:]
    assert "| adr | eir |" in out.stdout
    assert (tmp_path / "cli" / "metrics.json").exists()


@pytest.mark.slow
def test_ddp_two_cpu_processes(tmp_path, data_cache):
    out = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--master_port=29517",
         "-m", "trainers.train", *TINY, "trainer.epochs=2", f"data.cache_dir={data_cache}",
         f"hydra.run.dir={tmp_path / 'ddp'}", "trainer.num_threads=1"],
        capture_output=True, text=True, timeout=600, cwd=Path(__file__).resolve().parents[1])
    assert out.returncode == 0, out.stderr[-3000:]
    metrics = json.loads((tmp_path / "ddp" / "metrics.json").read_text())
    assert 0.0 <= metrics["adr"] <= 1.0


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["overtaking", "left_turn", "red_light"])
def test_every_method_trains_and_evaluates_on_every_scenario(tmp_path, data_cache, scenario):
    from a2maml.methods import METHODS

    for method in sorted(METHODS):
        result = run(_cfg(tmp_path, data_cache, f"method={method}", f"scenario={scenario}", "trainer.epochs=1",
                          name=f"{method}-{scenario}"))
        assert result["method"] == method and 0.0 <= result["eir"] <= 1.0
        assert result["package_size_kib"] >= 0.0


def test_zero_collaborators_runs_end_to_end(tmp_path, data_cache):
    result = run(_cfg(tmp_path, data_cache, "scenario.sim.min_collaborators=0", "scenario.sim.max_collaborators=0",
                      "trainer.epochs=1"))
    assert result["package_size_kib"] == 0.0 and 0.0 <= result["eir"] <= 1.0


def test_no_validation_split_means_no_val_metrics(tmp_path, data_cache):
    metrics = run(_cfg(tmp_path, data_cache, "data.val_trails=0", "trainer.epochs=1"))
    assert "adr" in metrics and not [k for k in metrics if k.startswith(("val_", "matched_"))]


class _ScoreByIndex(torch.nn.Module):
    """A stand-in model whose brake logit is the frame index (higher index, surer brake)."""

    def forward(self, td):
        from a2maml import contract as C

        td.set(C.LOGIT, td.get(C.INDEX).float() - 10.0)
        return td


def test_the_matched_threshold_brakes_on_validation_as_often_as_the_expert():
    from a2maml import contract as C
    from a2maml.testing import random_batch
    from a2maml.evaluation import evaluate_matched, matched_threshold

    val = random_batch(20, 2, height=8, width=8, points=8, seed=1)
    val.set(C.LABEL, (torch.arange(20) % 4 == 0).float())  # the expert brakes on 5 of 20 frames
    model = _ScoreByIndex()
    threshold = matched_threshold(model, val, None, torch.device("cpu"))
    probs = torch.sigmoid(torch.arange(20).float() - 10.0)
    assert int((probs > threshold).sum()) == 5  # the model's 5 surest frames, whichever they are
    val.set(C.LABEL, torch.zeros(20))
    assert evaluate_matched(model, val, val, None, torch.device("cpu")) == {}  # one class: no rate to match
    with pytest.raises(ValueError, match="brake rate is 0.000"):
        matched_threshold(model, val, None, torch.device("cpu"))


def test_class_balance_weights_brake_frames_by_the_label_ratio():
    from tensordict import TensorDict

    from a2maml import contract as C
    from tests.conftest import compose_config
    from trainers.experiment import build_model
    from trainers.trainer import class_balance_weight

    train = TensorDict({C.LABEL: torch.tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0])}, batch_size=[6])
    w = class_balance_weight(train)
    assert float(w) == pytest.approx(2.0)  # 4 no-brake / 2 brake frames
    logit, label = torch.tensor([0.3, -1.2, 2.0]), torch.tensor([1.0, 0.0, 1.0])
    td = TensorDict({"logit": logit, C.LABEL: label}, batch_size=[3])
    from a2maml.objectives import TaskLoss

    plain = float(TaskLoss()(td)["loss_task"])
    by_hand = -(2.0 * label * torch.nn.functional.logsigmoid(logit)
                + (1 - label) * torch.nn.functional.logsigmoid(-logit)).mean()
    assert float(TaskLoss(w)(td)["loss_task"]) == pytest.approx(float(by_hand), rel=1e-6)
    assert float(TaskLoss(w)(td)["loss_task"]) > plain
    model = build_model(compose_config(["method=single_agent"]), 4, brake_weight=w)  # fixed when built
    assert float(model.objective.terms["task"](td)["loss_task"]) == pytest.approx(float(by_hand), rel=1e-6)
    assert "brake_weight" not in str(list(model.state_dict()))  # never saved: the fingerprint covers it
    with pytest.warns(UserWarning, match="nothing to balance"):
        assert float(class_balance_weight(TensorDict({C.LABEL: torch.zeros(4)}, batch_size=[4]))) == 1.0


def test_class_balance_changes_training_end_to_end(tmp_path, data_cache):
    both_labels = "data.seed=2"  # the tiny test split of data seed 0 has no brake frame
    plain = run(_cfg(tmp_path, data_cache, "trainer.epochs=1", both_labels, "trainer.class_balance=false",
                     name="plain"))
    balanced = run(_cfg(tmp_path, data_cache, "trainer.epochs=1", both_labels, "trainer.class_balance=true",
                        name="bal"))
    assert plain["auroc"] > 0 and plain["ece"] != balanced["ece"]


def test_compiled_training_gives_the_eager_result(tmp_path, data_cache):
    """trainer.compile=true traces the training step with torch.compile (the key was
    accepted and never read); the "eager" backend runs the traced graph op by op, so the run must
    give the uncompiled run's numbers."""
    eager = run(_cfg(tmp_path, data_cache, "method=single_agent", "trainer.epochs=1", name="eager"))
    traced = run(_cfg(tmp_path, data_cache, "method=single_agent", "trainer.epochs=1", "trainer.compile=true",
                      "trainer.compile_backend=eager", name="compiled"))
    for key in ("auroc", "ece", "loss_task" if "loss_task" in eager else "adr"):
        assert traced[key] == pytest.approx(eager[key], abs=1e-5), key


def test_a_finished_run_is_rebuilt_from_its_directory_in_two_lines(tmp_path, data_cache):
    """trainers.experiment.load_run: the model of config.yaml with the last checkpoint's
    weights gives the run's own test metrics; another config's checkpoint is refused."""
    from trainers.experiment import load_run
    from a2maml.evaluation import TEST_STREAM, evaluate_method

    result = run(_cfg(tmp_path, data_cache, "method=single_agent", "trainer.epochs=1"))
    rebuilt = load_run(tmp_path / "run")
    again = evaluate_method(rebuilt.model, rebuilt.data().test, rebuilt.corruption, torch.device("cpu"), TEST_STREAM)
    assert again["auroc"] == pytest.approx(result["auroc"], abs=1e-6, nan_ok=True)
    assert again["ece"] == pytest.approx(result["ece"], abs=1e-6)
    assert rebuilt.checkpoint["num_agents"] == rebuilt.model.num_agents
    with pytest.raises(CheckpointError, match="another config"):
        load_run(tmp_path / "run", overrides=["method.fusion_dim=32"])


def test_an_unreadable_checkpoint_is_refused_with_its_path(tmp_path):
    bad = tmp_path / "last.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match=r"cannot load checkpoint .*last\.pt: "):
        load_checkpoint(bad, "any")


def test_the_progress_bar_shows_the_task_loss_and_the_evaluation(tmp_path, data_cache, capsys):
    run(_cfg(tmp_path, data_cache, "trainer.progress=true"))
    err = capsys.readouterr().err
    # after each evaluation: the epoch's task loss (a BCE, never 0 on real labels) beside ADR and EIR
    shown = re.findall(r"adr=\d\.\d{3}, eir=\d\.\d{3}, epoch=\d+, loss=(\d+\.\d{3})", err)  # tqdm sorts the keys
    assert shown and all(float(v) > 0 for v in shown), err[-500:]


def test_an_epoch_reports_the_mean_of_its_step_losses_and_a_positive_throughput(tmp_path, data_cache):
    """The history's loss terms are the mean over the epoch's optimisation steps (what the
    post_loss hook sees), the throughput a positive frame rate; and eval.budgets are evaluated on
    the test split of a selecting method (budget keys beside the plain ones), as is eval.pose_errors
    on a run trained with faulty messages."""
    seen = []

    def record(losses):
        seen.append({k: float(v.detach()) for k, v in losses.items()})
        return losses

    epochs = []
    result = run(_cfg(tmp_path, data_cache, "trainer.epochs=1", "trainer.batch_size=16", "eval.budgets=[0]",
                      "eval.pose_errors=[4]", "corruption.message_p=0.3"),
                 trainer_hooks={"post_loss": [record], "pre_epoch": [lambda trainer: epochs.append(trainer.epoch)]})
    assert epochs == [0]  # the hook gets the trainer
    assert len(seen) >= 2
    history = json.loads(torch.load(tmp_path / "run" / "checkpoints" / "last.pt", weights_only=True)["history"])
    mean = sum(s["loss_task"] for s in seen) / len(seen)
    assert history[0]["loss_task"] == pytest.approx(mean, rel=1e-6)
    assert result["train_frames_per_s"] > 0
    # the time profile: every phase measured, the parts of fit within it, all within the wall time
    t = {k.removeprefix("seconds_"): v for k, v in result.items() if k.startswith("seconds_")}
    assert set(t) == {"data", "fit", "controls", "train_steps", "eval_passes", "dagger"}
    assert t["train_steps"] > 0 and t["eval_passes"] > 0 and t["dagger"] == 0.0
    assert t["train_steps"] + t["eval_passes"] <= t["fit"] and t["data"] + t["fit"] + t["controls"] <= result["wall_seconds"]
    # budget 0: the tokens only (a float per modality and link), far below the accepted features
    assert 0.0 <= result["budget0_rho_adr"] <= 1.0
    assert 0 < result["budget0_rho_package_size_kib"] < 0.1 * result["package_size_kib"]
    # trained and tested under faulty messages (a2maml/data/messages.py), then the test-time pose error
    assert 0.0 <= result["accept_rate_message_fault"] <= 1.0
    assert 0.0 <= result["pose_error4_auroc"] <= 1.0 and result["pose_error4_frames"] == result["frames"]
