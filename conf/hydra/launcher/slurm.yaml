# SLURM through Hydra's submitit plugin (pip install -e ".[cluster]"; docs/cluster.md):
#   python -m trainers.train -m +experiment=table1 hydra/launcher=slurm \
#       hydra.launcher.partition=<yours> hydra.launcher.cpus_per_task=4 hydra.launcher.mem_gb=16
# Every job is one array task; its stdout/stderr go to <sweep dir>/.submitit/<job id>/, and the
# run directory's job.json names them (trainers.report lists a failed job with its log).
# trainer.num_threads=0 (the default) gives each job one torch thread per CPU it was given.
defaults:
  - submitit_slurm

partition: null         # null: the cluster's default partition
timeout_min: 60         # a quick-preset run takes minutes on a CPU; preset=paper wants hours and a GPU
cpus_per_task: 2
gpus_per_node: 0        # >= 1 on a GPU partition (trainer.device=auto then picks cuda)
tasks_per_node: 1       # > 1: one DDP rank per task (trainers/cluster.py), e.g. with nodes > 1
mem_gb: 8
nodes: 1
array_parallelism: 256  # jobs of one sweep that may run at once
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
