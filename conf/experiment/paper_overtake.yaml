# @package _global_
# The paper's overtaking study (Hoel et al. 2018, Sect. IV-C, Table II; docs/simulator.md, docs/results.md):
# 5 seeds x {Agent1, Agent2} with the CNN = 10 runs of 2M steps on the two-lane road with
# oncoming traffic.
#
#   python -m truck_lanes.run -m experiment=paper_overtake hydra/launcher=local
#
# Runs land in multirun/paper_overtake/overtake/<agent>-cnn/seed<k>/ (docs/CONTRACTS.md).
# Choose the launcher on the command line, never here (docs/training.md, "Facts measured on the development machine"); see docs/sweeps.md.
defaults:
  - override /env: overtake
  - override /net: cnn

experiment_name: paper_overtake
# Rerunning the sweep continues each run from its last checkpoint (see paper_highway.yaml).
resume: true

hydra:
  mode: MULTIRUN
  sweeper:
    params:
      agent: agent2,agent1
      seed: 0,1,2,3,4
