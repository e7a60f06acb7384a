"""Test-time rejection on trained runs: does rejecting corrupted sources help or hurt?

    python benchmarks/diagnostics/reject_at_test.py <run dir> [<run dir> ...]

Each run (a finished training run with its checkpoints/last.pt, e.g. an a2maml_wo_selection run of
a sweep) is evaluated on its test split, under its own test corruption, with its own selection
stage and then with a stage that rejects the collaborator modalities of the named corruption types
(by the diagnostic flags, as the oracle does). Writes reject_at_test.json beside this script (the
run paths as given) and prints one line per run.
"""
import sys, json, torch
sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[2]))
from a2maml import contract as C
from a2maml.models import stages as S
from a2maml.data.sources import load_data
from a2maml.data.corruption import CORRUPTION_TYPES
from trainers.experiment import load_run
from trainers.trainer import TEST_STREAM, evaluate_method
torch.set_num_threads(1)

class RejectTypes(S._SelectionBase):
    def __init__(self, modalities, reject):  # reject: {modality: [type names]} (None = every corrupted)
        super().__init__(modalities)
        self.reject = reject
        self.in_keys = self.in_keys + [C.corruption_type_key(m) for m in modalities]
    def forward(self, td):
        bad = []
        for m in self.modalities:
            kind = td.get(C.corruption_type_key(m)).long()
            names = self.reject.get(m, [])
            hit = torch.zeros_like(kind, dtype=torch.bool)
            for n in names:
                hit |= kind == CORRUPTION_TYPES[m].index(n)
            bad.append(hit)
        z = (S.eligible(td, self.modalities) & ~torch.stack(bad, 2)).float()
        return self._write(td, S._with_ego(z, td, self.modalities), z)

ARMS = {"accept_all": None, "reject_all_corrupted": {"rgb": list(CORRUPTION_TYPES["rgb"]), "lidar": list(CORRUPTION_TYPES["lidar"])},
        "reject_blackouts": {"rgb": ["blackout"], "lidar": ["blackout"]},
        "reject_rgb_noise_blur": {"rgb": ["gaussian_noise", "motion_blur"]},
        "reject_lidar_ray_drop": {"lidar": ["ray_drop"]}}
out = {}
for run_dir in sys.argv[1:]:
    run = load_run(run_dir)
    data = load_data(run.cfg.data, run.cfg.scenario)
    model = run.model
    idx = next(i for i, s in enumerate(model.pipeline.module) if isinstance(s, S._SelectionBase))
    orig = model.pipeline.module[idx]
    res = {}
    for arm, rej in ARMS.items():
        model.pipeline.module[idx] = orig if rej is None else RejectTypes(model.modalities, rej)
        m = evaluate_method(model, data.test, run.corruption, torch.device("cpu"), TEST_STREAM)
        res[arm] = round(float(m["auroc"]), 4)
    model.pipeline.module[idx] = orig
    out[run_dir] = res
    print(run_dir, res, flush=True)
json.dump(out, open(__import__("pathlib").Path(__file__).with_name("reject_at_test.json"), "w"), indent=1)
