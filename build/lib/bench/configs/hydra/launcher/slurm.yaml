# SLURM through Hydra's submitit launcher: one SLURM job per multirun job, each job one node with
# `gpus_per_node` GPUs and as many tasks, which bench.train joins into one DDP process group
# (bench.distributed reads SLURM's task variables through submitit when RANK is not set). E.g.
#   python -m bench.train -m hydra/launcher=slurm hydra.launcher.partition=gpu \
#       model=pointpillars,pillarbin,second_lite seed=0,1,2 device=cuda
# Override any sbatch field on the command line (hydra.launcher.account=..., timeout_min=...).
defaults:
  - submitit_slurm

gpus_per_node: 4
tasks_per_node: ${.gpus_per_node}
cpus_per_task: 8
mem_gb: 64
nodes: 1
timeout_min: 720
# SLURM sends USR1 this long before the time limit; the loop checkpoints on it, and with
# max_num_timeout > 0 submitit requeues the job, which resumes (the loop is run with resume=true).
signal_delay_s: 120
max_num_timeout: 0
