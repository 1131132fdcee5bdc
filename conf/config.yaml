# Primary config of `python -m truck_lanes.run`. The schema (types, defaults = the paper's
# hyperparameters) is truck_lanes.agents.config.RunConfig, registered as `run_schema`.
defaults:
  - run_schema
  # Before the groups, so that an experiment can override hydra.run.dir and the like.
  - _self_
  - agent: agent2
  - net: cnn
  - env: highway
  # Uniform replay (the paper) or prioritized (replay=per, docs/training.md).
  - replay: uniform
  # Double DQN (the paper) or an ensemble of them (algo=ensemble, docs/ensemble.md).
  - algo: dqn
  # The paper's run length for this agent/net pair (3M steps for Agent2-FCNN).
  - optional agent_net: ${agent}_${net}
  - experiment: null

hydra:
  job:
    chdir: false
  # truck_lanes.run writes .hydra/ itself once the run directory is accepted, so that a
  # refused resume leaves the folder byte for byte as it was (docs/runs.md).
  output_subdir: null
  job_logging:
    handlers:
      file:
        # run.log is opened at the first line logged, not before the checks.
        delay: true
  run:
    dir: outputs/${env.name}/${agent.name}-${net.name}/seed${seed}
  sweep:
    dir: multirun/${experiment_name}
    subdir: ${env.name}/${agent.name}-${net.name}/seed${seed}
