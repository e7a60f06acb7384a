# Root config of `python -m trainers.train` (a2maml-train). Every group has a schema
# (a2maml/config.py); compose any choice with overrides, e.g.
#   python -m trainers.train method=v2x_vit scenario=left_turn corruption.p=0.5 seed=1
defaults:
  - method: a2maml
  - scenario: overtaking
  - encoder: small
  - corruption: default
  - trainer: default
  - logger: csv
  - data: sim
  - eval: default
  - preset: quick
  - loop: open    # loop=dagger: DAgger rounds and the closed-loop evaluation (conf/loop/)
  - _self_

seed: 0          # model init, data order, gumbel noise; corruption has its own seed (corruption.seed)
resume: false    # continue from <run dir>/checkpoints/last.pt
skip_done: false # return a finished run's metrics.json instead of training again (same config only)
run_dir: null    # default: Hydra's output directory

hydra:
  run:
    # the overrides that are not in the path already name a sub-directory, so the README's
    # examples (main job, ablation, paper preset, ...) never share a run directory;
    # a run directory holding another config's finished run is refused (trainers/run_dir.py)
    # (cut to 120 characters plus a hash of the whole, and ddp<N> for a DDP run: a2maml.config.short_dirname)
    dir: outputs/${method.name}/${scenario.name}/p${corruption.p}/seed${seed}/${a2maml.dirname:${hydra:job.override_dirname},${a2maml.world_size:}}
  sweep:
    dir: multirun/${now:%Y-%m-%d_%H-%M-%S}
    # as run.dir: two jobs of one sweep that differ in any other key never share a directory
    subdir: ${method.name}/${scenario.name}/p${corruption.p}/seed${seed}/${a2maml.dirname:${hydra:job.override_dirname},${a2maml.world_size:}}
  job:
    chdir: false
    config:
      override_dirname:
        # not '=' and ',': a run directory's name must pass back unquoted as run_dir= (a2maml.config.DIRNAME_KV_SEP)
        kv_sep: "-"
        item_sep: "+"
        # keys already in the path, or that do not change results (the fingerprint's _NOT_RESULTS)
        exclude_keys: [method, scenario, corruption.p, seed, experiment, +experiment, trainer.progress, data.progress, trainer.num_threads, trainer.allocator,
                       trainer.device, data.cache_dir, logger, resume, skip_done, run_dir]
