# Proportional prioritized experience replay (Schaul, Quan, Antonoglou & Silver, "Prioritized
# Experience Replay", ICLR 2016, https://arxiv.org/abs/1511.05952; docs/training.md):
# P(i) = p_i^alpha / sum_k p_k^alpha with p_i = |delta_i| + eps, IS weights
# w_i = (N P(i))^-beta / max_j w_j.
#
#   python -m truck_lanes.run replay=per agent=agent2 net=cnn env=highway seed=0
name: per
# Schaul et al. 2016, Table 3 (hyperparameters of the proportional variant on Atari).
alpha: 0.6
# Schaul et al. 2016, Table 3 (beta_0 of the proportional variant), annealed linearly to 1.
beta0: 0.4
# Absolute env steps to reach beta = 1 (like train.exploration_steps, so it is right after a
# resume): the paper's 2M-step run, since Schaul et al. reach 1 at the end of learning (Sect. 3.4).
beta_steps: 2000000
# Schaul et al. 2016, Sect. 3.3: "a small positive constant" that keeps a transition with
# zero error sampleable; the value 1e-6 is that of OpenAI Baselines' DQN (prioritized_replay_eps).
eps: 1.0e-6
