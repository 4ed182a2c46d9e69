# Slurm through submitit: each job of a sweep is one Slurm job. Fill in the partition (and the
# rest as your cluster needs) on the command line or in a copy of this file:
#   python train/discrete.py -m hydra/launcher=slurm hydra.launcher.partition=gpu \
#       hydra.launcher.timeout_min=30 hydra.launcher.gpus_per_node=1 device=cuda kernel.precision=[1,1],[1,4]
# Needs the cluster extra: pip install -e ".[train,cluster]". sbatch passes this shell's environment
# (the venv, PYTHONPATH) to the jobs; results land in hydra.sweep.dir, which the nodes must share.
# hydra/launcher=submitit_local runs the same jobs as local processes (no Slurm needed).
defaults:
  - submitit_slurm
partition: null  # required: the sweep refuses to start without it
timeout_min: 60
cpus_per_task: 2
gpus_per_node: 0
mem_gb: 8
nodes: 1
tasks_per_node: 1
