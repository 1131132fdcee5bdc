# @package _global_
# An ensemble of K randomized-prior Double DQNs (Hoel, Wolff & Laine, IV 2020;
# docs/ensemble.md):
#
#   python -m truck_lanes.run algo=ensemble agent=agent2 net=cnn env=highway seed=0
algo:
  name: ensemble
  # Hoel et al. 2020: ten members.
  n_members: 10
  # beta, for this package's reward scale (docs/ensemble.md, "The prior scale beta").
  prior_scale: 90.0
train:
  # No epsilon-greedy: the member drawn at the start of each episode acts greedily, which is
  # the ensemble's exploration (the author's GreedyQPolicy for the ensemble agent).
  exploration_initial_eps: 0.0
  exploration_final_eps: 0.0
hydra:
  run:
    dir: outputs/${env.name}/${agent.name}-${net.name}-ensemble/seed${seed}
  sweep:
    subdir: ${env.name}/${agent.name}-${net.name}-ensemble/seed${seed}
