# @package hydra.launcher
# Local multirun on this machine: 2 worker processes (hydra-joblib-launcher, a dependency).
#   python recipes/paper_table.py -m "tasks=[PointGoal1],[PointGoal2]" \
#       hydra/launcher=joblib_local threads=1
defaults:
  - joblib                  # the plugin's schema (hydra_plugins.hydra_joblib_launcher)

n_jobs: 2                   # concurrent jobs: one per core here (use threads=1 in each job)
prefer: processes           # one process per job (torch threads stay per process)
verbose: 0                  # > 0 prints joblib's progress messages
