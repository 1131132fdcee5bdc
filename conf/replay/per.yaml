# Proportional prioritized experience replay (Schaul, Quan, Antonoglou & Silver, "Prioritized
# Experience Replay", ICLR 2016, https://arxiv.org/abs/1511.05952; docs/training.md):
# P(i) = p_i^alpha / sum_k p_k^alpha with p_i = |delta_i| + eps, IS weights
# w_i = (N P(i))^-beta / max_j w_j. The defaults of alpha, beta0, beta_steps and eps, with
# their sources, are those of truck_lanes.agents.config.ReplayConfig (`--help` shows them).
#
#   python -m truck_lanes.run replay=per agent=agent2 net=cnn env=highway seed=0
#   python -m truck_lanes.run replay=per replay.alpha=0.7
name: per
