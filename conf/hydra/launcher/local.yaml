# Local parallel sweeps: one process per run via joblib (loky backend), hydra-joblib-launcher.
#   python -m truck_lanes.run -m experiment=paper_highway hydra/launcher=local [hydra.launcher.n_jobs=4]
# Each run trains with one torch thread (docs/training.md, "Facts measured on the development machine": two single-thread runs scale almost perfectly
# on two cores), so n_jobs should be at most the number of free cores.
defaults:
  - joblib

# Runs at once. 2 = the cores of the development machine; -1 = every core.
n_jobs: 2
# One sweep job per task: the runs last hours, batching buys nothing.
batch_size: 1
pre_dispatch: n_jobs
# Print a line per finished run.
verbose: 10
