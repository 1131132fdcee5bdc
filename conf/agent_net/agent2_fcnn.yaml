# @package _global_
# The paper trained Agent2-FCNN for 3M steps (the other variants 2M).
train:
  total_timesteps: 3000000
