agent:
  name: agent1
net:
  name: cnn
  hidden:
  - 64
  n_filters:
  - 32
  - 32
  conv_impl: linear
env:
  name: overtake
  id: TruckOvertake-v0
  sim: {}
  reward: {}
train:
  total_timesteps: 2000000
  learning_rate: 0.00025
  rmsprop_alpha: 0.9
  rmsprop_eps: 1.0e-07
  gamma: 0.99
  buffer_size: 500000
  learning_starts: 50000
  batch_size: 32
  target_update_interval: 30000
  train_freq: 1
  gradient_steps: 1
  exploration_initial_eps: 0.0
  exploration_final_eps: 0.0
  exploration_steps: 500000
  max_grad_norm: null
  drop_last_transition: true
  shield_penalty: null
  compile_update: true
  precision: fp32
eval:
  freq: 50000
  n_episodes: 1000
  seed_base: null
  save_replay_buffer: true
replay:
  name: uniform
  alpha: 0.6
  beta0: 0.4
  beta_steps: 2000000
  eps: 1.0e-06
algo:
  name: ensemble
  n_members: 10
  prior_scale: 90.0
seed: 2
safety: 'off'
resume: false
experiment_name: default
device: cpu
torch_threads: 1
flush_denormal: true
progress_interval_s: 30.0
verbose: 0
