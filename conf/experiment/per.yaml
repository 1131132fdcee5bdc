# @package _global_
# Prioritized experience replay for Agent2-CNN on both cases (issue 12; docs/training.md,
# "Prioritized experience replay"): 2 cases x seeds 0, 1, 2 = 6 runs of the paper's 2M steps,
# evaluated like the grid's (every 50k steps on 1,000 episodes), to compare with the uniform
# grid runs of the same seeds:
#
#   python -m truck_lanes.run -m experiment=per hydra/launcher=local
#   python experiments/collect_run.py multirun/per results/runs_per
#   python experiments/per_comparison.py      # results/per/: figures and table
#
# Runs land in multirun/per/<env>/agent2-cnn/seed<k>/. They are kept out of results/runs, whose
# layout has no replay level: results/runs_per/<env>/agent2-cnn/seed<k>/ holds them.
defaults:
  - override /agent: agent2
  - override /net: cnn
  - override /replay: per

experiment_name: per
resume: true

hydra:
  mode: MULTIRUN
  sweeper:
    params:
      env: highway,overtake
      seed: 0,1,2
