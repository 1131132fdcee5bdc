# @package _global_
# Does train.precision=bf16 learn like fp32? (docs/training.md, "The FCNN update, `train.precision=bf16` and the rollout")
# Agent2-FCNN on the highway, 2 seeds x {fp32, bf16}, 1M steps each, the paper's settings
# otherwise; compare the evaluation curves (evaluations.csv) with the seed-to-seed spread.
#
#   python -m truck_lanes.run -m experiment=bf16_check hydra/launcher=local
#
# Runs land in multirun/bf16_check/highway/agent2-fcnn-<precision>/seed<k>/.
defaults:
  - override /agent: agent2
  - override /net: fcnn
  - override /env: highway

experiment_name: bf16_check
resume: true
train:
  total_timesteps: 1000000

hydra:
  mode: MULTIRUN
  sweep:
    subdir: ${env.name}/${agent.name}-${net.name}-${train.precision}/seed${seed}
  sweeper:
    params:
      train.precision: fp32,bf16
      seed: 0,1
