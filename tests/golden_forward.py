"""Golden forward passes (refactors must not change behaviour).

For every registered method: built at seed 0 from its yaml (small encoders), evaluated in eval
mode on a fixed random batch; its logits, its training losses and the package bytes are pinned
in tests/golden/forward.json. Regenerate only for an intended behaviour change, and say so in
the commit:  python -m tests.golden_forward
"""
from __future__ import annotations

import json
from pathlib import Path

import torch

from a2maml import contract as C
from a2maml.methods import METHODS
from a2maml.testing import random_batch

GOLDEN = Path(__file__).resolve().parent / "golden" / "forward.json"
# the other LiDAR backbones, pinned on A2MAML (each method above runs the default BEV encoder)
VARIANTS = {"a2maml+pointnet": ("a2maml", "encoder/lidar=pointnet"),
            "a2maml+point_transformer": ("a2maml", "encoder/lidar=point_transformer")}


def cases() -> dict[str, tuple[str, ...]]:
    return {**{m: (m,) for m in sorted(METHODS)}, **VARIANTS}


def golden_outputs(method: str, *overrides: str) -> dict:
    from tests.conftest import build

    torch.manual_seed(0)
    model = build(method, overrides=overrides)
    batch = random_batch(batch=6, height=24, width=24, points=128, seed=7)
    inputs = set(batch.keys(include_nested=True, leaves_only=True))
    model.eval()
    with torch.no_grad():
        out = model(batch.clone())
        logits = out.get(C.LOGIT)  # "logit"
        package = float(model.package_bytes(out).sum())
        # every intermediate the stages wrote (features, u, rho, selections, fused maps): a sum
        # and a mean absolute value each, so a change inside the pipeline shows even where the
        # untrained head's logits barely move
        written = {"/".join(k) if isinstance(k, tuple) else k: out.get(k).double()
                   for k in out.keys(include_nested=True, leaves_only=True) if k not in inputs}
        stats = {k: [round(float(v.sum()), 4), round(float(v.abs().mean()), 6)] for k, v in sorted(written.items())
                 if v.is_floating_point()}
    model.train()
    torch.manual_seed(1)  # Gumbel noise and dropout of the training pass
    with torch.no_grad():
        losses = model.losses(model(batch.clone()))
    return {"logits": [round(float(x), 6) for x in logits],
            "losses": {k: round(float(v), 6) for k, v in sorted(losses.items())},
            "package_bytes": round(package, 3), "intermediates": stats}


def main() -> None:
    GOLDEN.parent.mkdir(exist_ok=True)
    GOLDEN.write_text(json.dumps({name: golden_outputs(*case) for name, case in cases().items()}, indent=1,
                                 sort_keys=True) + "\n")
    print(f"wrote {GOLDEN}")


if __name__ == "__main__":
    main()
