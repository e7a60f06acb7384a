# SLURM through submitit: python -m trainers.train +experiment=table1 hydra/launcher=slurm preset=paper
# (pip install -e ".[cluster]"; adjust partition and resources to your cluster)
defaults:
  - submitit_slurm

timeout_min: 240
cpus_per_task: 8
gpus_per_node: 1
tasks_per_node: 1
mem_gb: 32
nodes: 1
partition: null
