"""Figure 3 of the paper from a trained A2MAML run: inputs, corruption, tokens rho, accept/reject."""
from __future__ import annotations

from pathlib import Path

import torch

from a2maml import contract as C
from a2maml.data.corruption import CORRUPTION_TYPES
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
    names = CORRUPTION_TYPES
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


def uncertainty_figure(run_dir: Path, path: Path) -> Path | None:
    """The uncertainty pictures of a trained run: the distribution of rho for clean sensors and each
    corruption type (per modality), and for one frame the ego's, one collaborator's and the fused
    LiDAR u maps (mean over channels) on the ego-centred grid. None if the run has no LiDAR map."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cfg, model, test, corruption = load_run(run_dir)
    encoder = next((s for s in model.pipeline if getattr(s, "map_shape", None) is not None), None)  # the map encoder
    if encoder is None:
        return None
    outs = []
    with torch.no_grad():
        for batch in iterate_batches(test, 512, shuffle=False):
            outs.append(model(corruption(batch, stream=0)))
    out = torch.cat(outs)
    fig, axes = plt.subplots(1, 5, figsize=(19, 3.6))
    names = CORRUPTION_TYPES
    for ax, m in zip(axes[:2], C.MODALITIES):
        if C.rho_key(m) not in out.keys(include_nested=True):
            ax.set_axis_off()
            continue
        have = out[C.available_key(m)] & out[C.VALID]
        rho, kind = out[C.rho_key(m)][have], out[C.corruption_type_key(m)][have].long()
        for k, label in [(-1, "clean"), *enumerate(names[m])]:
            values = rho[kind == k]
            if len(values):
                ax.hist(values.numpy(), bins=40, alpha=0.5, density=True, label=f"{label} ({len(values)})")
        ax.set_title(f"{m}: rho by corruption type (test)")
        ax.set_xlabel("rho = mean of u")
        ax.legend(fontsize=7)
    m = encoder.modality  # the map modality (LiDAR)
    # a frame where a linked collaborator has a clean LiDAR and the ego's is corrupted or absent if any
    lid = out[C.available_key(m)] & out[C.VALID]
    collab_ok = (lid & ~out[C.corrupted_key(m)] & out[C.IN_RANGE])[:, 1:]
    score = collab_ok.any(1).float() * 2 + (out[C.corrupted_key(m)][:, 0] | ~lid[:, 0]).float()
    i = int(score.argmax())
    j = 1 + int(collab_ok[i].float().argmax())
    c, h, w = encoder.map_shape
    maps = [("ego (agent 0)", out[C.log_var_key(m)][i, 0]), (f"collaborator {j}", out[C.log_var_key(m)][i, j]),
            ("fused (Eq. 7)", out[C.fused_key(encoder.modality, C.FUSED_LOG_VAR)][i])]
    x0, x1, y0, y1 = encoder.backbone.extent
    for ax, (title, u) in zip(axes[2:], maps):
        image = u.view(c, h, w).mean(0).numpy()
        # rows run forward (x), columns left (y): show forward up, left to the left
        shown = ax.imshow(image[::-1, ::-1], extent=(y1, y0, x0, x1), cmap="magma", vmin=-encoder.bound,
                          vmax=encoder.bound, aspect="auto")
        ax.set_title(f"frame {i}: u map, {title}", fontsize=9)
        ax.set_xlabel("y (m, left +)")
        ax.set_ylabel("x (m, forward)")
        ax.plot([0], [0], "c^")
    fig.colorbar(shown, ax=axes[2:], fraction=0.02)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90, bbox_inches="tight")
    plt.close(fig)
    return path
