# SLURM cluster sweeps: one array task per run via submitit, hydra-submitit-launcher.
#   python -m truck_lanes.run -m experiment=paper_highway hydra/launcher=slurm \
#       hydra.launcher.partition=<partition> [hydra.launcher.account=<account>]
# Every field below may be overridden on the command line as hydra.launcher.<field>=<value>;
# the full list is hydra_plugins.hydra_submitit_launcher.config.SlurmQueueConf.
defaults:
  - submitit_slurm

# Partition (sbatch --partition); null = the cluster's default partition.
partition: null
# Account to charge (sbatch --account); null = your default account.
account: null
# Wall-clock limit per run [min] (sbatch --time). A 2M-step CNN run takes 1-2 h and the 3M-step
# Agent2-FCNN run about 3 h on one core of the development machine (rates in docs/training.md); the limit
# leaves room for slower nodes.
timeout_min: 720
# One core per run: training is single-threaded (docs/training.md, "Facts measured on the development machine").
cpus_per_task: 1
# Memory per run [GB]: the 500k-transition replay buffer takes about 0.1 GB, torch + numba
# about 1 GB.
mem_gb: 4
# Array tasks running at once.
array_parallelism: 20
# Commands run in the sbatch script before the run starts: one thread per BLAS/OpenMP pool.
# Prepend e.g. "source /path/to/venv/bin/activate" or "module load ..." for your cluster.
setup:
  - export OMP_NUM_THREADS=1
  - export MKL_NUM_THREADS=1
# Requeues of a run that hits timeout_min. The paper experiments set resume: true, so a
# requeued run continues from its last checkpoint; raise this (e.g. 3) on short partitions.
max_num_timeout: 0
# submitit's logs and pickles, per job; skipped by python -m experiments.aggregate.
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
