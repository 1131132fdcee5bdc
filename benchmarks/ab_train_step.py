"""DoubleDQN's compiled training steps per CPU second, for one tree of the code.

Builds the model directly (not through the Hydra config), so that two trees whose config
groups differ compare alike: ``cpu_time_ab.sh`` composes the config from the installed
package's ``conf/``, which an older tree's schema may not accept. Agent2 on
``TruckHighway-v0``, a 100,000-transition memory, learning from step 1,000, ε fixed at 0.1
(the greedy action comes with the compiled update), past the compile; the main thread's CPU
time (``time.thread_time``) of ``reps`` blocks of ``steps`` training steps::

    git worktree add --detach /tmp/before <ref>
    for t in /tmp/before "$PWD" "$PWD" /tmp/before; do
      (cd "$t" && python "$OLDPWD/benchmarks/ab_train_step.py" "$t" cnn 3000 3)
    done
"""

from __future__ import annotations

import json
import sys
import time


def main() -> None:
    tree, net, steps, reps = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
    sys.path.insert(0, tree)
    import gymnasium as gym
    import torch as th

    import truck_lanes

    assert truck_lanes.__file__ is not None and truck_lanes.__file__.startswith(tree), (
        f"truck_lanes imported from {truck_lanes.__file__}, not from {tree}"
    )
    from truck_lanes.agents.dqn import DoubleDQN, paper_policy_kwargs
    from truck_lanes.agents.networks import net_policy_kwargs
    from truck_lanes.agents.vec_env import wrap_single_env

    th.set_num_threads(1)
    th.set_flush_denormal(True)
    env = wrap_single_env(gym.make("TruckHighway-v0", agent="agent2"))
    model = DoubleDQN(
        env=env,
        policy_kwargs=paper_policy_kwargs(net_policy_kwargs(net)),
        buffer_size=100_000,
        learning_starts=1000,
        seed=0,
        compile_update=True,
        exploration_initial_eps=0.1,
        exploration_final_eps=0.1,
    )
    model.learn(1200)  # past the compile
    rates = []
    for _ in range(reps):
        t0 = time.thread_time()
        model.learn(steps, reset_num_timesteps=False)
        rates.append(steps / (time.thread_time() - t0))
    print(json.dumps({"tree": tree, "net": net, "train_steps_per_cpu_s": rates}))


if __name__ == "__main__":
    main()
