# @package _global_
# Prioritized experience replay for Agent2-CNN on both cases (docs/training.md,
# "Prioritized experience replay"): 2 cases x seeds 0, 1, 2 = 6 runs of the paper's 2M steps,
# evaluated like the grid's (every 50k steps on 1,000 episodes), to compare with the uniform
# grid runs of the same seeds:
#
#   python -m truck_lanes.run -m experiment=per hydra/launcher=local
#   python experiments/collect_run.py multirun_per results/runs_per
#   python experiments/per_comparison.py      # results/per/: figures and table
#
# Runs land in multirun_per/<env>/agent2-cnn/seed<k>/, outside the folders that
# experiments/aggregate.py searches by default (results/runs, multirun, outputs): its run key
# (env, agent, net, seed) has no replay, so a PER run there would pass for a grid run. For the
# same reason they are collected into results/runs_per/<env>/agent2-cnn/seed<k>/.
defaults:
  - override /agent: agent2
  - override /net: cnn
  - override /replay: per

experiment_name: per
resume: true

hydra:
  mode: MULTIRUN
  sweep:
    dir: multirun_per
  sweeper:
    params:
      env: highway,overtake
      seed: 0,1,2
