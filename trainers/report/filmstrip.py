"""The filmstrip figure: one test trail per scenario, every method's ego driving it (trainers/filmstrip.py)."""
from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from a2maml.closed_loop.driver import TracePoint, drive
from a2maml.closed_loop.thresholds import brake_threshold, drive_rule
from a2maml.config import typed
from a2maml.data.generate import trail_seed
from a2maml.identity import fingerprint
from a2maml.results import ResultFileError, read_result
from a2maml.sim import SimConfig, make_sim
from a2maml.sim.actors import BUILDING, HAZARD
from a2maml.sim.geometry import box_corners
from a2maml.sim.simulator import ROLE_COLOURS
from trainers.experiment import load_run


REFERENCES = ("expert", "never_brake")
SEARCH_TRAILS = 48  # test trails searched for a dangerous, solvable one
PANELS = 4
OFFSET = 0.5  # metres between the drawn paths of two policies (x and y), so equal paths stay visible


def pick_trail(scenario: str, sim_cfg: SimConfig, data_seed: int, search: int = SEARCH_TRAILS) -> int:
    """The first test trail seed where the expert does not collide and ``never_brake`` does
    (searched four trails at a time: a reference drive renders every sensor of every frame)."""
    seeds = [trail_seed(data_seed, "test", k) for k in range(search)]
    for start in range(0, search, 4):
        chunk = seeds[start:start + 4]
        for seed, e, n in zip(chunk, drive(scenario, sim_cfg, chunk, "expert"), drive(scenario, sim_cfg, chunk, "never_brake")):
            if n.collided and not e.collided:
                return seed
    return seeds[0]


def run_threshold(run) -> float:
    """The brake threshold the run drove with (drive.json, same model), else its own rule's value."""
    path = run.path / "drive.json"
    if os.path.lexists(path):
        try:
            stored = read_result(path)
        except ResultFileError:  # a damaged drive.json: the run's own rule gives the threshold
            stored = {}
        if stored.get("fingerprint") == fingerprint(run.cfg) and isinstance(stored.get("model_threshold"), float) \
                and math.isfinite(stored["model_threshold"]):
            return stored["model_threshold"]
    return brake_threshold(drive_rule(run.cfg), run.cfg, run.model, run.corruption)


def traces(run_dirs: dict[str, Path], frames: int | None = None) -> tuple[str, SimConfig, int, dict]:
    """Drive one trail with every run of ``run_dirs`` (label -> run dir, one scenario) and the references."""
    runs = {label: load_run(d) for label, d in run_dirs.items()}
    first = next(iter(runs.values())).cfg
    scenario = first.scenario.name
    if any(r.cfg.scenario.name != scenario for r in runs.values()):
        raise ValueError(f"a filmstrip shows one scenario; got {sorted({r.cfg.scenario.name for r in runs.values()})}")
    sim_cfg = typed(first.scenario.sim, SimConfig)
    sim_cfg.episode_length = int(first.eval.drive_frames if frames is None else frames)
    seed = pick_trail(scenario, sim_cfg, int(first.data.seed))
    out = {}
    for label in REFERENCES:
        out[label] = [[]]
        drive(scenario, sim_cfg, [seed], label, trace=out[label])
    for label, run in runs.items():
        out[label] = [[]]
        drive(scenario, sim_cfg, [seed], "model", run.model, run.corruption, threshold=run_threshold(run),
              trace=out[label])
    return scenario, sim_cfg, seed, {k: v[0] for k, v in out.items()}


def panel_frames(trace: dict[str, list[TracePoint]], panels: int = PANELS) -> list[int]:
    """Evenly spaced moments from the start to shortly after the conflict: where ``never_brake``
    collided (1.5 s after it), else to the end of the trail."""
    last = max(p.frame for points in trace.values() for p in points)
    crash = [p.frame for p in trace["never_brake"] if p.collided]
    end = min(last, crash[0] + 15) if crash else last
    return sorted({int(f) for f in np.linspace(0, end, panels).round()})


def world_at(scenario: str, sim_cfg: SimConfig, seed: int, expert: list[TracePoint], frames: list[int]):
    """The world's actors (poses, sizes, roles) at each frame, replayed with the expert's actions."""
    sim = make_sim(scenario, sim_cfg)
    sim.reset(seed)
    states, actions = {}, {p.frame: p.brake for p in expert}
    for t in range(max(frames) + 1):
        if t in frames:
            x, y, yaw = sim.poses()
            states[t] = (x.copy(), y.copy(), yaw.copy())
        if sim.done:
            break
        sim.step(actions.get(t, 0))
    return sim, states


def _window(trace: dict[str, list[TracePoint]], last: int) -> tuple[float, float, float, float]:
    """Every ego and the hazard up to frame ``last``, 10 m around: (x0, x1, y0, y1)."""
    shown = [p for pts in trace.values() for p in pts if p.frame <= last]
    xs = [p.ego_x for p in shown] + [p.hazard_x for p in shown if math.isfinite(p.hazard_x)]
    ys = [p.ego_y for p in shown] + [p.hazard_y for p in shown if math.isfinite(p.hazard_y)]
    return min(xs) - 10.0, max(xs) + 10.0, min(ys) - 10.0, max(ys) + 10.0


def _ground(sim, window) -> np.ndarray:
    """The ground texture over the window, about 320 pixels across."""
    x0, x1, y0, y1 = window
    res = max(x1 - x0, y1 - y0) / 320
    u = x0 + (np.arange(int((x1 - x0) / res)) + 0.5) * res
    v = y1 - (np.arange(int((y1 - y0) / res)) + 0.5) * res
    gx, gy = np.meshgrid(u, v)
    return sim.ground.lookup(gx.ravel(), gy.ravel()).reshape(len(v), len(u), 3).astype(np.uint8)


def _draw_world(ax, sim, state) -> None:
    """The world without the ego at one moment (each policy draws its own)."""
    x, y, yaw = state
    corners = box_corners(x, y, yaw, sim.dims[:, 0], sim.dims[:, 1])
    for i in range(1, len(x)):
        role = HAZARD if i == sim.trail.hazard else sim.roles[i]
        ax.fill(*corners[i].T, color=np.array(ROLE_COLOURS[role]) / 255, ec="k", lw=0.4,
                zorder=1 if sim.roles[i] == BUILDING else 2)


def _draw_egos(ax, trace: dict[str, list[TracePoint]], t: int, first_panel: bool, colours) -> None:
    """Each policy's ego path up to frame ``t``, its marker (filled: braking), first brake and collision."""
    labels = list(trace)
    for k, label in enumerate(labels):
        pts = [p for p in trace[label] if p.frame <= t]
        if not pts:
            continue
        c = colours(k % 10)
        shift = (k - (len(labels) - 1) / 2) * OFFSET  # side by side where the paths coincide
        px, py = np.array([p.ego_x for p in pts]) + shift, np.array([p.ego_y for p in pts]) + shift
        ax.plot(px, py, color=c, lw=1.5, zorder=3, label=label if first_panel else None)
        now = pts[-1]
        ax.plot(px[-1], py[-1], "o", ms=6, zorder=4, mec=c, mfc=c if now.brake else "white")
        first = next((i for i, p in enumerate(pts) if p.brake), None)
        if first is not None:
            ax.plot(px[first], py[first], "*", ms=10, color=c, zorder=4)
        if now.collided:
            ax.plot(px[-1], py[-1], "x", ms=12, mew=2.5, color=c, zorder=5)


def filmstrip(run_dirs: dict[str, Path], path: Path, frames: int | None = None) -> Path:
    """Draw the filmstrip of ``run_dirs`` (label -> run dir of one scenario) into ``path`` (PNG);
    ``frames``: the trail's length (default: the runs' ``eval.drive_frames``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenario, sim_cfg, seed, trace = traces(run_dirs, frames)
    moments = panel_frames(trace)
    sim, states = world_at(scenario, sim_cfg, seed, trace["expert"], moments)
    x0, x1, y0, y1 = window = _window(trace, moments[-1])
    ground = _ground(sim, window)
    colours = plt.get_cmap("tab10")
    aspect = float(np.clip((y1 - y0) / (x1 - x0), 0.25, 1.5))
    fig, axes = plt.subplots(len(moments), 1, figsize=(9.0, 9.0 * aspect * len(moments) + 1.0), squeeze=False)
    for ax, t in zip(axes[:, 0], moments):
        ax.imshow(ground, extent=(x0, x1, y0, y1))
        _draw_world(ax, sim, states[t])
        _draw_egos(ax, trace, t, t == moments[0], colours)
        ax.set_title(f"t = {t * sim_cfg.dt:.1f} s", fontsize=9)
        ax.set_xlim(x0, x1)
        ax.set_ylim(y0, y1)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.legend(loc="lower center", ncol=min(len(trace), 6), fontsize=8, frameon=False)
    fig.suptitle(f"{scenario}, test trail {seed}: o ego (filled: braking), * first brake, x collision", fontsize=10)
    fig.tight_layout(rect=(0, 0.6 / fig.get_figheight(), 1, 1 - 0.4 / fig.get_figheight()))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def sweep_filmstrips(runs: list[dict], out: Path, seed: int | None = None, p: float | None = None,
                     frames: int | None = None) -> list[Path]:
    """One filmstrip per scenario of ``runs`` (trainers.report.gather's records) from the runs of
    one seed and p (the lowest of each, unless named) that kept their checkpoints."""
    kept = [r for r in runs if (Path(r["_dir"]) / "checkpoints" / "last.pt").is_file()]
    if not kept:
        return []
    seed = min(int(r["seed"]) for r in kept) if seed is None else seed
    p = min(float(r["p"]) for r in kept) if p is None else p
    paths = []
    for scenario in sorted({r["scenario"] for r in kept}):
        chosen = {r["method"]: Path(r["_dir"]) for r in sorted(kept, key=lambda r: r["method"])
                  if r["scenario"] == scenario and int(r["seed"]) == seed and float(r["p"]) == p}
        if chosen:
            paths.append(filmstrip(chosen, out / f"fig_filmstrip_{scenario}.png", frames))
    return paths
