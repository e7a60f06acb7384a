"""Is motion blur visible in what the camera's u reads?

    python benchmarks/diagnostics/u_probe.py <run dir> [--train-mode] [hidden ...]

For a trained run, the camera encoder is frozen in eval mode and u's head is refitted from
scratch as a probe on what it reads (the pooled feature and, with u_stats, each block's spatial
mean and std): feature_nll's objective mean(err * exp(-u) + u), err = (f - f_clean)^2 / spread,
on the first 2048 training frames under the run's corruption (stream 1), then scored on the first
1024 test frames (the test stream): rho's AUROC of each corruption type against clean sources.
A linear probe (hidden 0, the default head) against one with a hidden ReLU layer says whether the
information is there and only a linear u cannot use it. ``--train-mode`` fits the probe on what
u reads while training: the backbone's BatchNorm with each batch's own statistics (batches of the
run's trainer.batch_size frames, corrupted and clean passes apart, as feature_nll's own clean pass
does), scored as before in eval mode. Prints one line per probe.
"""
import sys, torch
sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[2]))
from torchmetrics.functional.classification import binary_auroc
from a2maml import contract as C
from a2maml.models import stages as S
from a2maml.data.sources import load_data
from a2maml.data.corruption import CORRUPTION_TYPES
from a2maml.models.encoders import GaussianHead
from a2maml.objectives import clean_spread
from trainers.experiment import load_run
from trainers.trainer import TEST_STREAM
torch.set_num_threads(1)
run = load_run(sys.argv[1]); data = load_data(run.cfg.data, run.cfg.scenario)
train_mode = "--train-mode" in sys.argv
hiddens = [int(h) for h in sys.argv[2:] if h != "--train-mode"] or [0, 64]
enc = next(s for s in run.model.eval().pipeline.module if isinstance(s, S.GaussianEncoder) and s.modality == "rgb")


def backbone_in_train_mode(x, rows, frames, agents):
    """The backbone on each training batch's sources with that batch's own BatchNorm statistics
    (the running statistics put back after)."""
    saved = {k: v.clone() for k, v in enc.backbone.state_dict().items()}
    enc.backbone.train()
    batch = rows // agents // frames  # which training batch each source is in
    out = torch.cat([enc.backbone(x[batch == b]) for b in batch.unique()])
    enc.backbone.eval(); enc.backbone.load_state_dict(saved)
    return out


@torch.no_grad()
def sources(td, stream, train=False):
    """h (what u reads), the per-element relative error of f, and the corruption type, per source holding a camera."""
    clean = td.clone()
    cor = run.corruption(td.clone(), stream=stream)
    have = (cor.get(C.available_key("rgb")) & cor.get(C.VALID)).flatten()
    rows = have.nonzero().squeeze(1)
    x, _, _ = enc._prepare(cor, rows)
    xc, _, _ = enc._prepare(clean, rows)
    if train:
        frames = run.cfg.trainer.batch_size
        agents = cor.get(C.VALID).shape[1]
        h, hc = (backbone_in_train_mode(v, rows, frames, agents) for v in (x, xc))
    else:
        h, hc = enc.backbone(x), enc.backbone(xc)
    f, fc = enc.head(h)[0], enc.head(hc)[0]
    err = (f - fc) ** 2 / clean_spread(fc, torch.ones(len(fc), dtype=torch.bool))
    kind = cor.get(C.corruption_type_key("rgb")).flatten()[rows].long()
    err[kind < 0] = 0  # clean_pass_norm=exact: an untouched source is its own target
    return h, err, kind


train = sources(data.train[:2048], 1, train_mode)
test = sources(data.test[:1024], TEST_STREAM)
for hidden in hiddens:
    torch.manual_seed(0)
    head = GaussianHead(enc.backbone.out_dim, enc.feature_dim, enc.bound, getattr(enc.backbone, "stats_dim", 0), hidden)
    opt = torch.optim.Adam(head.log_var.parameters(), lr=3e-3)
    h, err, _ = train
    for step in range(1500):
        idx = torch.randint(0, len(h), (256,))
        u = head(h[idx])[1]
        loss = (err[idx] * torch.exp(-u) + u).mean()
        opt.zero_grad(); loss.backward(); opt.step()
    with torch.no_grad():
        h, err, kind = test
        u = head(h)[1]
        rho = u.mean(1)
        test_loss = float((err * torch.exp(-u) + u).mean())
    clean = kind < 0
    line = [f"hidden {hidden:3d}: test objective {test_loss:.3f}", f"rho clean {float(rho[clean].mean()):+.2f}"]
    for k, name in enumerate(CORRUPTION_TYPES["rgb"]):
        sel = kind == k
        if sel.any():
            target = torch.cat([torch.zeros(int(clean.sum())), torch.ones(int(sel.sum()))]).long()
            auc = float(binary_auroc(torch.cat([rho[clean], rho[sel]]), target))
            line.append(f"{name} rho {float(rho[sel].mean()):+.2f} AUROC {auc:.2f}")
    print(" | ".join(line))
