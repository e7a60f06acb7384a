"""Cluster runs: SLURM tasks as DDP ranks, threads per CPU, job.json and the report's
list of failed jobs; and, where a one-node SLURM can be started here, the submitit launcher and
srun end to end (slow)."""
from __future__ import annotations

import json
import math
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from a2maml.distributed import cpu_threads, first_host, slurm_ddp_env, world_size
from tests.conftest import TINY

ROOT = Path(__file__).resolve().parents[1]
SLURM_SCRIPT = ROOT / "benchmarks" / "cluster" / "slurm_local.sh"
# metrics that measure the machine, not the model
UNTIMED = {"wall_seconds", "train_frames_per_s", "commit", "dataset"}

STEP = {"SLURM_PROCID": "1", "SLURM_LOCALID": "1", "SLURM_STEP_ID": "0", "SLURM_STEP_NUM_TASKS": "2",
        "SLURM_NTASKS": "2", "SLURM_JOB_ID": "4242", "SLURM_STEP_NODELIST": "node07"}


def test_a_slurm_task_becomes_a_ddp_rank():
    env = slurm_ddp_env(STEP)
    assert env == {"WORLD_SIZE": "2", "RANK": "1", "LOCAL_RANK": "1", "MASTER_ADDR": "node07",
                   "MASTER_PORT": str(20000 + 4242)}
    assert world_size(STEP) == 2
    # a MASTER_PORT / MASTER_ADDR the user exported wins over the derived one
    assert slurm_ddp_env({**STEP, "MASTER_PORT": "29999", "MASTER_ADDR": "head"})["MASTER_PORT"] == "29999"
    assert slurm_ddp_env({**STEP, "MASTER_PORT": "29999", "MASTER_ADDR": "head"})["MASTER_ADDR"] == "head"


@pytest.mark.parametrize("change", [
    {"WORLD_SIZE": "4"},              # torchrun inside the allocation already set everything
    {"SLURM_STEP_NUM_TASKS": "1"},    # one task: not distributed
    {"SLURM_STEP_ID": None},          # the batch script itself, not a job step
    {"SLURM_PROCID": None},           # not under SLURM at all
])
def test_nothing_is_translated_outside_a_multi_task_step(change):
    environ = {k: v for k, v in {**STEP, **change}.items() if v is not None}
    assert slurm_ddp_env(environ) == {}
    assert world_size(environ) == int(change.get("WORLD_SIZE", 1))


def test_first_host_of_a_node_list_without_scontrol(monkeypatch):
    monkeypatch.setattr(shutil, "which", lambda name: None)
    assert first_host("gpu[03-08,11],cpu1") == "gpu03"
    assert first_host("gpu[11,12]") == "gpu11"
    assert first_host("vm") == "vm"


def test_one_torch_thread_per_cpu_slurm_gave(monkeypatch):
    monkeypatch.setenv("SLURM_CPUS_PER_TASK", "3")
    assert cpu_threads(0) == 3 and cpu_threads(2) == 2  # an explicit trainer.num_threads wins
    monkeypatch.delenv("SLURM_CPUS_PER_TASK")
    assert cpu_threads(0) == 0  # torch's default outside SLURM


def test_job_json_records_a_finished_and_a_failed_run(tmp_path, data_cache):
    from omegaconf import OmegaConf

    from trainers.train import run
    from tests.conftest import compose_config

    cfg = compose_config([*TINY, "trainer.epochs=1", f"data.cache_dir={data_cache}", f"run_dir={tmp_path / 'ok'}"])
    run(cfg, Path(cfg.run_dir))
    job = json.loads((tmp_path / "ok" / "job.json").read_text())
    assert job["status"] == "done" and job["method"] == "a2maml" and job["seed"] == 0 and job["p"] == 0.3
    assert job["log"].endswith("train.log") and job["host"] == socket.gethostname()

    bad = compose_config([*TINY, "trainer.lr=-1", f"data.cache_dir={data_cache}", f"run_dir={tmp_path / 'bad'}"])
    with pytest.raises(ValueError, match="trainer.lr must be > 0"):
        run(bad, Path(bad.run_dir))
    job = json.loads((tmp_path / "bad" / "job.json").read_text())
    assert job["status"] == "failed" and "trainer.lr must be > 0, got -1.0" in job["error"]
    assert "check_run_config" in job["traceback"]
    assert OmegaConf.select(bad, "method.name") == job["method"]


def test_the_report_says_why_a_run_has_no_metrics(tmp_path):
    from a2maml.identity import RunKey
    from trainers.report.gather import describe_job, unfinished_jobs

    def job(name, seed, status, **extra):
        d = tmp_path / name
        d.mkdir()
        (d / "job.json").write_text(json.dumps({"method": "blind", "scenario": "overtaking", "p": 0.3, "seed": seed,
                                                "status": status, "log": str(d / "train.log"), **extra}))
        return d

    job("failed", 1, "failed", error="ValueError: trainer.lr must be > 0, got -1.0",
        scheduler_log={"stdout": "/sweep/.submitit/6_1/6_1_0_log.out", "stderr": "/sweep/.submitit/6_1/6_1_0_log.err"})
    job("killed", 2, "running", started="2026-12-15T10:00:00", host="node07", slurm_job_id="99")
    finished = job("finished", 3, "done")
    (finished / "metrics.json").write_text("{}")
    (tmp_path / "torn").mkdir()
    (tmp_path / "torn" / "job.json").write_text('{"method": ')  # a half-written record is skipped, not a crash
    jobs = unfinished_jobs(tmp_path)
    assert set(jobs) == {RunKey("blind", "overtaking", 0.3, 1), RunKey("blind", "overtaking", 0.3, 2)}
    failed = describe_job(jobs[RunKey("blind", "overtaking", 0.3, 1)])
    assert failed.startswith("**failed** (ValueError: trainer.lr must be > 0")
    assert str(tmp_path / "failed" / "train.log") in failed and "/sweep/.submitit/6_1/6_1_0_log.err" in failed
    assert "/sweep/.submitit/6_1/6_1_0_log.out" in failed
    killed = describe_job(jobs[RunKey("blind", "overtaking", 0.3, 2)])
    assert killed.startswith("**unfinished**") and "SLURM job 99" in killed and "node07" in killed
    assert describe_job(None).startswith("never started")


def _same_metrics(a: dict, b: dict) -> list[str]:
    same = lambda x, y: x == y or (isinstance(x, float) and isinstance(y, float) and math.isnan(x) and math.isnan(y))
    timing = lambda k: k.startswith("seconds_") or k.endswith("_seconds")  # metadata_control_seconds: a fit's time
    return [k for k in a if k not in UNTIMED and not timing(k) and not same(a[k], b.get(k))]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_slurm_step_tasks_train_as_torchrun_ranks(tmp_path, data_cache):
    """Two processes with the variables srun gives a 2-task step (no SLURM needed) train exactly
    the run torchrun's two processes train, in the same ``ddp2`` directory naming."""
    args = ["-m", "trainers.train", *TINY, "trainer.epochs=2", f"data.cache_dir={data_cache}", "trainer.num_threads=1"]
    torchrun = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2",
                               f"--master_port={_free_port()}", *args, f"hydra.run.dir={tmp_path / 'torchrun'}"],
                              capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert torchrun.returncode == 0, torchrun.stderr[-3000:]
    base = {k: v for k, v in os.environ.items() if not k.startswith(("SLURM_", "WORLD_SIZE", "RANK", "MASTER_"))}
    step = {**STEP, "SLURM_STEP_NODELIST": "127.0.0.1", "MASTER_PORT": str(_free_port())}
    procs = [subprocess.Popen([sys.executable, *args, f"hydra.run.dir={tmp_path / 'srun'}"], cwd=ROOT,
                              env={**base, **step, "SLURM_PROCID": str(r), "SLURM_LOCALID": str(r)},
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for r in (0, 1)]
    outs = [p.communicate(timeout=600) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs[0][1][-3000:] + outs[1][1][-3000:]
    a = json.loads((tmp_path / "torchrun" / "metrics.json").read_text())
    b = json.loads((tmp_path / "srun" / "metrics.json").read_text())
    assert _same_metrics(a, b) == []
    assert not (tmp_path / "srun" / "logs.previous-1").exists()  # rank 1 never moves rank 0's logs


@pytest.fixture(scope="module")
def local_slurm():
    """A one-node SLURM on this machine (benchmarks/cluster/slurm_local.sh), or a skip that says why."""
    if os.geteuid() != 0:
        pytest.skip("a local SLURM needs root (benchmarks/cluster/slurm_local.sh writes /etc/slurm and starts daemons)")
    was_up = subprocess.run(["bash", str(SLURM_SCRIPT), "status"], capture_output=True, text=True).returncode == 0
    if not was_up:
        try:  # the script bounds its package install to about 13 min
            start = subprocess.run(["bash", str(SLURM_SCRIPT), "start"], capture_output=True, text=True, timeout=900)
        except subprocess.TimeoutExpired:
            pytest.skip("a local SLURM did not start within 15 min (package install or daemons)")
        if start.returncode != 0:
            pytest.skip(f"a local SLURM cannot be started here: {(start.stderr or start.stdout).strip()[-500:]}")
    yield
    if not was_up:  # leave the machine as it was
        subprocess.run(["bash", str(SLURM_SCRIPT), "stop"], capture_output=True, text=True, timeout=120)


@pytest.mark.slow
def test_submitit_sweep_on_a_local_slurm_with_a_failed_job(tmp_path, data_cache, local_slurm):
    """A 4-job multirun (2 methods x 2 seeds) through hydra/launcher=slurm completes and
    reports; a job given a bad override is listed as failed with its log."""
    sweep = tmp_path / "sweep"
    launcher = ["hydra/launcher=slurm", "hydra.launcher.cpus_per_task=1", "hydra.launcher.mem_gb=2",
                "hydra.launcher.timeout_min=20"]
    common = [*TINY, "trainer.epochs=1", f"data.cache_dir={data_cache}", *launcher]
    ok = subprocess.run([sys.executable, "-m", "trainers.train", "-m", "method=a2maml,blind", "seed=0,1", *common,
                         f"hydra.sweep.dir={sweep}"], capture_output=True, text=True, timeout=900, cwd=ROOT)
    assert ok.returncode == 0, ok.stderr[-3000:]
    runs = sorted(sweep.rglob("metrics.json"))
    assert len(runs) == 4
    jobs = [json.loads((r.parent / "job.json").read_text()) for r in runs]
    assert all(j["status"] == "done" and j.get("slurm_job_id") and Path(j["scheduler_log"]["stderr"]).is_file()
               for j in jobs), jobs
    bad = subprocess.run([sys.executable, "-m", "trainers.train", "-m", "method=blind", "seed=5", "trainer.lr=-1",
                          *common, f"hydra.sweep.dir={sweep / 'bad'}"], capture_output=True, text=True, timeout=900,
                         cwd=ROOT)
    assert bad.returncode != 0 and "trainer.lr must be > 0" in bad.stderr
    rep = subprocess.run([sys.executable, "-m", "trainers.report", str(sweep)], capture_output=True, text=True,
                         timeout=300, cwd=ROOT)
    assert rep.returncode == 0, rep.stderr[-3000:]
    text = (sweep / "results.md").read_text()
    assert "## AUROC" in text and "4 finished runs" in text
    missing = text.split("## Missing or failed runs (1)")[1]
    line = next(x for x in missing.splitlines() if x.startswith("- blind / overtaking / p=0.3 / seed=5"))
    assert "**failed** (SettingError: trainer.lr must be > 0, got -1.0)" in line
    train_log, out_log, err_log = map(Path, line.split("`")[1::2])
    assert train_log.name == "train.log" and out_log.name.endswith("_log.out") and err_log.name.endswith("_log.err")
    assert err_log.is_file()
    assert all("run failed: SettingError: trainer.lr must be > 0" in p.read_text() for p in (train_log, out_log))


@pytest.mark.slow
def test_srun_ddp_matches_torchrun_on_a_local_slurm(tmp_path, data_cache, local_slurm):
    args = ["-m", "trainers.train", *TINY, "trainer.epochs=2", f"data.cache_dir={data_cache}", "trainer.num_threads=1"]
    torchrun = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2",
                               f"--master_port={_free_port()}", *args, f"hydra.run.dir={tmp_path / 'torchrun'}"],
                              capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert torchrun.returncode == 0, torchrun.stderr[-3000:]
    srun = subprocess.run(["srun", "-n", "2", "-c", "1", "--mem=2G", "--time=20", sys.executable, *args,
                           f"hydra.run.dir={tmp_path / 'srun'}"], capture_output=True, text=True, timeout=900,
                          cwd=ROOT)
    assert srun.returncode == 0, srun.stderr[-3000:]
    a = json.loads((tmp_path / "torchrun" / "metrics.json").read_text())
    b = json.loads((tmp_path / "srun" / "metrics.json").read_text())
    assert _same_metrics(a, b) == [] and a["fingerprint"] == b["fingerprint"]
