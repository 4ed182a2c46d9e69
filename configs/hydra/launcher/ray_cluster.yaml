# A Ray cluster started beforehand (`ray start --head` on the head node, `ray start --address=HEAD:PORT`
# on the others); the sweep's driver attaches to it and each job runs on whichever node has a free CPU.
#   ray start --head --port=6379 --num-cpus=2 --include-dashboard=false
#   python train/discrete.py -m hydra/launcher=ray_cluster kernel.precision=[1,1],[1,4]
#   ray stop
# RAY_ADDRESS=HOST:PORT picks another cluster than the one `ray start` left on this machine. Every
# node needs this checkout and its environment at the same path (results land in hydra.sweep.dir,
# which must be a shared folder when the cluster spans machines).
defaults:
  - ray
ray:
  init:
    address: auto
    # The Ray launcher sets a default object store size, which ray.init refuses when it attaches.
    object_store_memory: null
    runtime_env:
      env_vars:
        # The jobs import train/common as the entry point does (run_hydra puts train/ on PYTHONPATH).
        PYTHONPATH: ${oc.env:PYTHONPATH}
  remote:
    num_cpus: 1
