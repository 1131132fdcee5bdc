# @package _global_
# The paper's highway study (Hoel et al. 2018, Sect. IV-A, Table II; docs/training.md, docs/results.md):
# 5 seeds x {Agent1, Agent2} x {FCNN, CNN} = 20 runs of 2M steps (3M for Agent2-FCNN, set by
# conf/agent_net/agent2_fcnn.yaml), each evaluated every 50k steps on 1,000 episodes.
#
#   python -m truck_lanes.run -m experiment=paper_highway hydra/launcher=local
#
# Runs land in multirun/paper_highway/highway/<agent>-<net>/seed<k>/ (docs/CONTRACTS.md).
# Choose the launcher on the command line (hydra/launcher=local or =slurm, docs/sweeps.md),
# never here (docs/training.md, "Facts measured on the development machine"). A command-line value replaces the swept one, e.g.
# `... -m experiment=paper_highway agent=agent2 net=fcnn seed=3` reruns a single run.
defaults:
  - override /env: highway

experiment_name: paper_highway
# Rerunning the sweep (or a SLURM requeue after a timeout) continues each run from its last
# checkpoint; a run without one starts from scratch, a finished one is left as it is.
resume: true

hydra:
  mode: MULTIRUN
  sweeper:
    params:
      # The longest runs (FCNN, Agent2 first) go first, so a parallel sweep ends sooner.
      net: fcnn,cnn
      agent: agent2,agent1
      seed: 0,1,2,3,4
