"""Per corruption type, how far the corruption moves a trained run's features: eval mode, the first
512 test frames, (f - f_clean)^2 / the clean spread per source, quantiles, and the mean token.

    python benchmarks/diagnostics/feature_error_by_type.py <run dir>
"""
import sys, torch
sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[2]))
from a2maml import contract as C
from a2maml.models import stages as S
from a2maml.data.sources import load_data
from a2maml.data.corruption import CORRUPTION_TYPES
from a2maml.objectives import clean_spread
from trainers.experiment import load_run
from trainers.trainer import TEST_STREAM
torch.set_num_threads(1)
run = load_run(sys.argv[1]); data = load_data(run.cfg.data, run.cfg.scenario)
model = run.model.eval()
td = data.test[:512].clone()
clean_td = td.clone()
cor = run.corruption(td, stream=TEST_STREAM)
encs = [s for s in model.pipeline.module if isinstance(s, S.GaussianEncoder)]
with torch.no_grad():
    a = cor.clone(); b = clean_td.clone()
    for e in encs: a = e(a); b = e(b)
for e in encs:
    m = e.modality
    f, fc = a.get(C.feature_key(m)), b.get(C.feature_key(m))
    have = (cor.get(C.available_key(m)) & cor.get(C.VALID))
    have_c = (clean_td.get(C.available_key(m)) & clean_td.get(C.VALID))
    sp = clean_spread(fc, have_c)
    err = ((f - fc) ** 2 / sp).flatten(2).mean(-1)  # per source [B, A]: vectors and maps alike
    kind = cor.get(C.corruption_type_key(m)).long()
    u = a.get(C.log_var_key(m)).flatten(2).mean(-1)  # rho, the token
    print(m, "spread", float(sp))
    for k in [-1] + list(range(len(CORRUPTION_TYPES[m]))):
        sel = have_c & (kind == k)
        if sel.sum() == 0: continue
        x = err[sel]; name = "clean" if k < 0 else CORRUPTION_TYPES[m][k]
        q = torch.quantile(x, torch.tensor([0.1, 0.5, 0.9]))
        # does the token follow the error it is trained on? Spearman's rank correlation within the type
        rank = lambda v: v.argsort().argsort().float()
        r = float(torch.corrcoef(torch.stack([rank(x), rank(u[sel])]))[0, 1]) if k >= 0 and sel.sum() > 2 else float("nan")
        print(f"  {name:15s} n={int(sel.sum()):5d} err q10/50/90 {q[0]:.3f} {q[1]:.3f} {q[2]:.3f}  rho {float(u[sel].mean()):.2f}"
              f"  frac<1 {float((x<1).float().mean()):.2f}  spearman(err, rho) {r:+.2f}")
