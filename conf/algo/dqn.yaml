# Double DQN, as in the paper (Hoel et al. 2018; docs/training.md).
name: dqn
