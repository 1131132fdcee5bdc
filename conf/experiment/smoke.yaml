# @package _global_
# A tiny end-to-end run for tests and demos (well under a minute on one core).
experiment_name: smoke
train:
  total_timesteps: 2500
  learning_starts: 500
  buffer_size: 10000
  target_update_interval: 500
  exploration_steps: 2000
eval:
  freq: 1000
  n_episodes: 50
progress_interval_s: 5.0
hydra:
  run:
    dir: outputs/smoke/${env.name}/${agent.name}-${net.name}/seed${seed}
