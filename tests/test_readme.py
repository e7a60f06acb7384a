"""Every command in the README's bash blocks, run in a tiny form from a fresh working directory
(the documented commands must work as written): each must exit 0, and none may overwrite a file another one wrote.

The tiny form appends the test sizes (tests/conftest.py's TINY) as Hydra overrides, cuts the
experiment sweeps to one job per method list entry of overtaking seed 0, and gives the
placeholder arguments (``<run dir>``, ``multirun/<date>``) the directories the earlier
commands wrote. A README command this file does not know how to shrink fails the test, so
a new example cannot go untested.
"""
from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from tests.conftest import TINY

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
HYDRA_APPS = ("a2maml-train", "python -m trainers.train", "python -m trainers.generate", "torchrun")


def readme_commands() -> list[str]:
    """The command lines of the README's ```bash blocks, comments cut, `a && b` chains split."""
    out = []
    for block in re.findall(r"```bash\n(.*?)```", README.read_text(), re.S):
        for line in block.splitlines():
            line = re.split(r"\s+#\s", line)[0].strip()
            out += [part.strip() for part in line.split("&&") if part.strip()]
    return out


def tiny_form(cmd: str, tmp: Path, state: dict) -> str | None:
    """The command at test size, or None when this suite must not run it (install steps, itself)."""
    if cmd.startswith(("python3 -m venv", ". .venv", "pip install")) or cmd.startswith("pytest"):
        return None  # .ci/run installs from a fresh clone and runs the suites
    cache = f"data.cache_dir={tmp / 'cache'}"
    tiny = " ".join(shlex.quote(o) for o in [*TINY, cache])
    if cmd.startswith("python -m a2maml.sim.labelstats"):
        return f"{cmd} --train-trails 3 --test-trails 3 --meta-trails 12"
    if cmd.startswith("python -m trainers.report"):
        return f"python -m trainers.report {shlex.quote(state['sweep'])}"
    if cmd.startswith("python -m trainers.paired"):  # the first experiment sweep (table1: its first two methods)
        return cmd.replace("multirun/<date>", shlex.quote(state["sweep"])) + " resamples=20"
    if cmd.startswith("python -m trainers.filmstrip"):
        return f"python -m trainers.filmstrip {shlex.quote(state['sweep'])} --out {shlex.quote(str(tmp / 'filmstrips'))}"
    if cmd.startswith("python -m trainers.drive"):
        return cmd.replace("<run dir>", shlex.quote(state["run_dir"])) + " trails=2 frames=8"
    if cmd.startswith("python -m trainers.evaluate"):
        return cmd.replace("<run dir>", shlex.quote(state["run_dir"])) + f" {cache}"
    if not cmd.startswith(HYDRA_APPS):
        raise AssertionError(f"README command {cmd!r} has no tiny form in tests/test_readme.py")
    if "trainer.device=cuda" in cmd and not torch.cuda.is_available():
        cmd = cmd.replace("trainer.device=cuda", "trainer.device=cpu")  # the same command on this machine
    if cmd.startswith("torchrun"):
        cmd = cmd.replace("torchrun", "torchrun --master_port=29531", 1)
    if "+experiment=" in cmd:  # its first two methods, first scenario and seed; other lists kept
        name = re.search(r"\+experiment=(\w+)", cmd).group(1)
        params = OmegaConf.load(ROOT / "conf" / "experiment" / f"{name}.yaml").hydra.sweeper.params
        cut = {"method": 2, "scenario": 1, "seed": 1}
        # quoted: Hydra would read an unquoted list as a sweep over its own config
        shrink = [shlex.quote(f"hydra.sweeper.params.{k}='{','.join(str(params[k]).split(',')[:n])}'")
                  for k, n in cut.items()]
        sweep = str(tmp / f"sweep_{name}")  # the README's multirun/<date>: one directory per command
        state.setdefault("sweep", sweep)  # the report example reads the first
        drive = "eval.drive_trails=2 eval.drive_frames=12"  # the presets drive after training
        return f"{cmd} {tiny} {' '.join(shrink)} {drive} hydra.sweep.dir={sweep}"
    return f"{cmd} {tiny}"


@pytest.mark.slow
def test_every_readme_command_runs_in_a_tiny_form_and_none_overwrites_another(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT), "HYDRA_FULL_ERROR": "1", "OMP_NUM_THREADS": "1"}
    if shutil.which("a2maml-train") is None:  # not installed with pip -e: the module is the same app
        env["PATH"] = f"{tmp_path / 'bin'}{os.pathsep}{env['PATH']}"
        (tmp_path / "bin").mkdir()
        script = tmp_path / "bin" / "a2maml-train"
        script.write_text(f"#!/bin/sh\nexec {sys.executable} -m trainers.train \"$@\"\n")
        script.chmod(0o755)
    work = tmp_path / "work"
    work.mkdir()
    commands = readme_commands()
    assert any(c.startswith("a2maml-train") for c in commands) and len(commands) >= 10, commands
    state: dict = {}
    written: dict[Path, str] = {}
    ran = 0
    for cmd in commands:
        tiny = tiny_form(cmd, tmp_path, state)
        if tiny is None:
            continue
        before = {p: p.stat().st_mtime_ns for p in work.rglob("metrics.json")}
        proc = subprocess.run(tiny, shell=True, cwd=work, env=env, capture_output=True, text=True, timeout=900)
        assert proc.returncode == 0, f"{cmd!r} failed as {tiny!r}:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
        ran += 1
        after = {p: p.stat().st_mtime_ns for p in work.rglob("metrics.json")}
        changed = [p for p, t in after.items() if before.get(p) != t]
        for p in changed:
            assert p not in written, f"{cmd!r} rewrote {p}, written by {written.get(p)!r}"
            written[p] = cmd
        if cmd == "a2maml-train":  # the main job: the run the evaluate example reads
            assert len(changed) == 1, changed
            state["run_dir"] = str(changed[0].parent)
    assert ran >= 10
    assert (Path(state["sweep"]) / "results.md").is_file()  # the report of the experiment sweeps
    assert (Path(state["run_dir"]) / "controls.json").is_file()  # trainers.evaluate's output
    assert (Path(state["run_dir"]) / "drive.json").is_file()  # trainers.drive's output
    assert list(Path(state["sweep"]).rglob("drive.json"))  # the presets drive after training
    assert list((tmp_path / "filmstrips").glob("fig_filmstrip_*.png"))  # trainers.filmstrip's output
