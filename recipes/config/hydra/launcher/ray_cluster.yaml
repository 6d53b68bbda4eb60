# @package hydra.launcher
# Multirun on an existing Ray cluster. Needs `pip install hydra-ray-launcher` (and ray; not
# dependencies of this project). Start the cluster first (`ray start --head` on the head node,
# `ray start --address=HEAD:6379` on the workers) and run the sweep on a node of it; the working
# tree and the artifacts directory must be on a filesystem all nodes see.
#   python recipes/paper_table.py -m 'tasks=[PointGoal1],[PointGoal2],[CarGoal1],[CarGoal2]' \
#       hydra/launcher=ray_cluster profile=paper threads=4
_target_: hydra_plugins.hydra_ray_launcher.ray_launcher.RayLauncher
ray:
  init:                     # keyword arguments of ray.init
    address: auto           # connect to the running cluster (null: start a local one)
  remote:                   # resources of each job (ray.remote options)
    num_cpus: 4             # PLACEHOLDER: cores per job (match threads=...)
    num_gpus: 0             # GPUs per job (with device=cuda)
