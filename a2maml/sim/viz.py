"""Matplotlib figure of one frame: top-down map, every agent's camera and LiDAR BEV."""
from __future__ import annotations

import numpy as np


def plot_frame(obs: dict, info: dict, topdown: np.ndarray | None = None, title: str | None = None):
    """Return a matplotlib ``Figure``: the map (if given), then per agent slot
    its camera image (top row) and LiDAR points in bird's-eye view coloured by
    height (bottom row), with availability and hazard visibility in the titles."""
    from matplotlib.figure import Figure  # no pyplot: works headless, leaves the backend alone

    ag = obs["agents"]
    A = ag["valid"].shape[0]
    n_cols = A + (1 if topdown is not None else 0)
    fig = Figure(figsize=(2.6 * n_cols, 5.4))
    vis = np.asarray(info.get("hazard_visible", np.zeros((A, 2), np.int8)))
    if topdown is not None:
        ax = fig.add_subplot(2, n_cols, 1)
        ax.imshow(topdown)
        ax.set_title("top-down")
        ax.axis("off")
        ax = fig.add_subplot(2, n_cols, n_cols + 1)
        ax.axis("off")
        lines = [f"expert_brake: {info.get('expert_brake')}", f"hazard_present: {info.get('hazard_present')}",
                 f"trail {info.get('trail_seed')}  frame {info.get('frame')}",
                 "legend: ego green, collab blue,", "hazard red, occluder orange"]
        ax.text(0.0, 1.0, "\n".join(lines), va="top", fontsize=8, transform=ax.transAxes)
    off = 1 if topdown is not None else 0
    for a in range(A):
        name = "ego" if a == 0 else f"collab {a}"
        if not ag["valid"][a]:
            name += " (empty)"
        ax = fig.add_subplot(2, n_cols, off + a + 1)
        if ag["rgb"]["available"][a]:
            ax.imshow(np.transpose(ag["rgb"]["pixels"][a], (1, 2, 0)))
        else:
            ax.text(0.5, 0.5, "no RGB", ha="center", va="center", transform=ax.transAxes)
        ax.set_title(f"{name}\nrgb sees hazard: {int(vis[a, 0])}", fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
        ax = fig.add_subplot(2, n_cols, n_cols + off + a + 1)
        if ag["lidar"]["available"][a]:
            m = ag["lidar"]["mask"][a].astype(bool)
            p = ag["lidar"]["points"][a][m]
            # BEV with x forward pointing up, y left pointing left
            ax.scatter(-p[:, 1], p[:, 0], c=p[:, 2], s=1.5, cmap="viridis")
            ax.set_aspect("equal")
            ax.set_xlim(-40, 40)
            ax.set_ylim(-40, 40)
        else:
            ax.text(0.5, 0.5, "no LiDAR", ha="center", va="center", transform=ax.transAxes)
        ax.set_title(f"lidar sees hazard: {int(vis[a, 1])}", fontsize=8)
        ax.tick_params(labelsize=6)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig
