# @package hydra.launcher
# SLURM cluster multirun via submitit. Needs `pip install hydra-submitit-launcher` (not a
# dependency of this project). Every job is one Hydra run; with the stage caches on a shared
# filesystem (artifacts=/shared/path/artifacts), a resubmitted sweep skips finished work.
#   python recipes/paper_table.py -m 'tasks=[PointGoal1],[PointGoal2],[CarGoal1],[CarGoal2]' \
#       hydra/launcher=submitit_slurm hydra.launcher.partition=cpu profile=paper
_target_: hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher
submitit_folder: ${hydra.sweep.dir}/.submitit/%j  # sbatch scripts and job logs
name: ${hydra.job.name}     # SLURM job name
partition: null             # PLACEHOLDER: your cluster's partition (sinfo -s), e.g. cpu or gpu
account: null               # PLACEHOLDER: accounting project, where the cluster requires one
qos: null                   # quality of service, where the cluster uses them
timeout_min: 1440           # PLACEHOLDER: wall-clock limit per job, minutes (one task row block)
cpus_per_task: 8            # PLACEHOLDER: cores per job (set threads to match, e.g. threads=8)
gpus_per_node: null         # GPUs per node (null: CPU jobs; with GPUs also pass device=cuda)
tasks_per_node: 1           # one Hydra job per SLURM task
nodes: 1                    # nodes per job
mem_gb: 16                  # PLACEHOLDER: memory per node in GB (a 200-episode dataset is ~0.1 GB)
constraint: null            # node features (sbatch --constraint)
exclude: null               # nodes to avoid (sbatch --exclude)
gres: null                  # generic resources (sbatch --gres), e.g. gpu:1
cpus_per_gpu: null          # sbatch --cpus-per-gpu
gpus_per_task: null         # sbatch --gpus-per-task
mem_per_gpu: null           # sbatch --mem-per-gpu
mem_per_cpu: null           # sbatch --mem-per-cpu (instead of mem_gb)
comment: null               # sbatch --comment
stderr_to_stdout: false     # one log file per job instead of two
signal_delay_s: 120         # USR1 this many seconds before the time limit
max_num_timeout: 3          # resubmissions after a timeout (safe: every stage resumes)
array_parallelism: 256      # jobs of the array running at once
additional_parameters: {}   # other sbatch options, e.g. {mail-type: END}
setup: null                 # shell lines run before the job, e.g. ["source .venv/bin/activate"]
