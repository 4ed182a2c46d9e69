# Ray on this machine: the launcher starts a Ray instance for the sweep and stops it at the end.
#   python train/discrete.py -m hydra/launcher=ray_local kernel.precision=[1,1],[1,4]
# Needs the cluster extra: pip install -e ".[train,cluster]". Each job takes one CPU
# (hydra.launcher.ray.remote.num_cpus), so as many jobs run at once as the machine has cores.
defaults:
  - ray
ray:
  init:
    address: null
  remote:
    num_cpus: 1
