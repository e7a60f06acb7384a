"""Contact sheets of the fault library: every family at every severity, one sheet per modality.

    python benchmarks/diagnostics/fault_sheets.py [out_dir]   # default docs/images

Takes the ego's camera image and LiDAR scan of one built-in simulator frame (overtaking, after 15
expert steps, seed 3: the frame of docs/images/overtaking.png) at the paper preset's 224-pixel
camera, applies each family of a2maml/modalities/faults.py at severities 1-5 through the
corruption stage (p = 1, one family, one severity) and draws a grid: the clean input first, then a
row per family. Writes faults_rgb.png (images) and faults_lidar.png (bird's-eye views of the
returns, coloured by height). Deterministic: the draws are the corruption's hashes.
"""
from __future__ import annotations

import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402
from tensordict import TensorDict  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
from a2maml import contract as C  # noqa: E402
from a2maml.data.corruption import CorruptionConfig, SensorCorruption  # noqa: E402
from a2maml.modalities.faults import SEVERITIES, families  # noqa: E402
from a2maml.sim import SimConfig, make_sim  # noqa: E402
from a2maml.sim.config import CameraConfig  # noqa: E402


def ego_frame(frame: int = 15, seed: int = 3) -> TensorDict:
    """The ego's sensors of one overtaking frame as a [1, 1] agents batch."""
    sim = make_sim("overtaking", SimConfig(camera=CameraConfig(height=224, width=224)))
    obs, info = sim.reset(seed=seed)
    for _ in range(frame):
        obs, _, _, _, info = sim.step(info["expert_brake"])
    ag = obs["agents"]
    one = lambda x, dtype=None: torch.as_tensor(x[:1]).to(dtype or torch.as_tensor(x).dtype)[None]  # noqa: E731
    group = {"rgb": {"pixels": one(ag["rgb"]["pixels"]), "available": torch.ones(1, 1, dtype=torch.bool)},
             "lidar": {"points": one(ag["lidar"]["points"]), "mask": one(ag["lidar"]["mask"], torch.bool),
                       "available": torch.ones(1, 1, dtype=torch.bool)},
             "valid": torch.ones(1, 1, dtype=torch.bool)}
    return TensorDict({C.AGENTS: TensorDict(group, batch_size=[1, 1]), C.INDEX: torch.tensor([seed])}, [1])


def faulted(td: TensorDict, family: str, modality: str, severity: int) -> TensorDict:
    cfg = CorruptionConfig(p=1.0, rgb_types=[family] if modality == "rgb" else [],
                           lidar_types=[family] if modality == "lidar" else [], severities=[severity])
    return SensorCorruption(cfg)(td.clone())


def draw(td: TensorDict, modality: str, ax) -> None:
    ax.set_xticks([])
    ax.set_yticks([])
    if modality == "rgb":
        ax.imshow(td[C.RGB_PIXELS][0, 0].permute(1, 2, 0).numpy())
        return
    pts, mask = td[C.LIDAR_POINTS][0, 0], td[C.LIDAR_MASK][0, 0]
    p = pts[mask]
    ax.scatter(-p[:, 1], p[:, 0], c=p[:, 2], s=1.5, cmap="viridis", vmin=-2, vmax=2)
    ax.set_xlim(-40, 40)
    ax.set_ylim(-30, 60)
    ax.set_aspect("equal")


def sheet(td: TensorDict, modality: str, out: Path) -> Path:
    names = families(modality)
    fig, axes = plt.subplots(len(names) + 1, len(SEVERITIES), figsize=(1.6 * len(SEVERITIES), 1.6 * (len(names) + 1)))
    for j, ax in enumerate(axes[0]):
        if j == 0:
            draw(td, modality, ax)
            ax.set_title("clean", fontsize=7)
        else:
            ax.axis("off")
    for i, name in enumerate(names, start=1):
        for j, s in enumerate(SEVERITIES):
            draw(faulted(td, name, modality, s), modality, axes[i, j])
            if i == 1:
                axes[i, j].set_title(f"severity {s}", fontsize=7)
        axes[i, 0].set_ylabel(name, fontsize=7)
    fig.tight_layout(pad=0.2)
    path = out / f"faults_{modality}.png"
    fig.savefig(path, dpi=56)
    plt.close(fig)
    return path


def main() -> None:
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else ROOT / "docs" / "images"
    out.mkdir(parents=True, exist_ok=True)
    td = ego_frame()
    for modality in ("rgb", "lidar"):
        print(sheet(td, modality, out))


if __name__ == "__main__":
    main()
