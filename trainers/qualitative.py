"""Figure 3 of the paper from a trained A2MAML run: inputs, corruption, tokens rho, accept/reject."""
from __future__ import annotations

from pathlib import Path

import torch

from a2maml import contract as C
from a2maml.data.corruption import RGB_TYPES, LIDAR_TYPES
from a2maml.data.storage import iterate_batches
from trainers import experiment


def load_run(run_dir: Path):
    """A run's model (last checkpoint, refused if made with another config), test split and corruption."""
    run = experiment.load_run(run_dir)
    return run.cfg, run.model, run.data().test, run.corruption


def pick_frame(out) -> int:
    """A frame where some collaborator modality is corrupted and rejected while a clean one is accepted."""
    score = torch.zeros(out.batch_size[0])
    for m in C.MODALITIES:
        if C.select_key(m) not in out.keys(include_nested=True):
            continue
        sel = out[C.select_key(m)][:, 1:] > 0.5
        bad = out[C.corrupted_key(m)][:, 1:]
        ok = out[C.available_key(m)][:, 1:] & out[C.VALID][:, 1:] & ~bad
        score += 2.0 * (bad & ~sel).any(1).float() + (ok & sel).any(1).float()
    return int(score.argmax())


def selection_figure(run_dir: Path, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cfg, model, test, corruption = load_run(run_dir)
    batch = next(iterate_batches(test, 512, shuffle=False))
    with torch.no_grad():
        out = model(corruption(batch, stream=0))
    i = pick_frame(out)
    frame = out[i]
    agents = int(frame[C.VALID].sum())
    fig, axes = plt.subplots(2, agents, figsize=(3.0 * agents, 6.2), squeeze=False)
    names = {"rgb": RGB_TYPES, "lidar": LIDAR_TYPES}
    for a in range(agents):
        info = []
        for m in C.MODALITIES:
            if not bool(frame[C.available_key(m)][a]):
                info.append(f"{m}: absent")
                continue
            kind = int(frame[C.corruption_type_key(m)][a])
            rho = float(frame[C.rho_key(m)][a])
            sel = "ego" if a == 0 else ("ACCEPT" if float(frame[C.select_key(m)][a]) > 0.5 else "reject")
            info.append(f"{m}: {names[m][kind] if kind >= 0 else 'clean'}, rho={rho:.2f}, {sel}")
        ax = axes[0, a]
        if bool(frame[C.available_key("rgb")][a]):
            ax.imshow(frame[C.RGB_PIXELS][a].permute(1, 2, 0).numpy())
        ax.set_title(("ego" if a == 0 else f"collaborator {a}") + "\n" + "\n".join(info), fontsize=7)
        ax.axis("off")
        ax = axes[1, a]
        pts = frame[C.LIDAR_POINTS][a][frame[C.LIDAR_MASK][a]]
        ax.scatter(pts[:, 1].neg(), pts[:, 0], s=1, c=pts[:, 2], cmap="viridis")
        ax.set_xlim(-40, 40)
        ax.set_ylim(-40, 40)
        ax.set_aspect("equal")
        ax.set_title("LiDAR (BEV, x forward)", fontsize=7)
    label = int(frame[C.LABEL])
    prob = float(torch.sigmoid(frame[C.LOGIT]))
    fig.suptitle(f"{cfg.scenario.name}, test frame {i}: expert brake = {label}, A2MAML p(brake) = {prob:.2f}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
