"""The prior scale β for this package's rewards: ``python -m experiments.prior_scale``.

Randomized priors add β·p_k(s, a) to each member's Q-values, p_k a fixed random network.
What matters is the size of β·p against the spread of the Q-values the members learn. Hoel et
al. (IV 2020) used β = 50 with Keras networks (Glorot-uniform weights, zero biases) and a
reward of at most about 1 per decision with γ = 0.99, as here. This script measures, on
observations of a trained Agent2-CNN's own highway episodes:

* the Q-values of that model: their mean, and their spread over actions and states;
* the output spread of random networks of the same architecture, std over members of
  p_k(s, a), with torch's default initialisation (what :class:`EnsembleDQN` draws) and with
  the author's Glorot-uniform weights and zero biases;

and gives the β that makes our β·p as large as the author's 50·p, relative to the Q-values.
It prints a Markdown table (results/ensemble/prior_scale.md).
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.dqn.policies import QNetwork
from torch import nn

import truck_lanes  # noqa: F401  (registers the envs)
from truck_lanes.agents import DoubleDQN, net_policy_kwargs

AUTHOR_BETA = 50.0
MODEL = "results/runs/highway/agent2-cnn/seed0/final_model.zip"


def observations(model: DoubleDQN, n_episodes: int, seed: int) -> np.ndarray:
    env = gym.make("TruckHighway-v0", agent="agent2")
    out = []
    for i in range(n_episodes):
        obs, _ = env.reset(seed=seed + i)
        done = False
        while not done:
            out.append(obs)
            action = int(model.greedy_actions(obs[None])[0])
            obs, _, term, trunc, _ = env.step(action)
            done = term or trunc
    return np.asarray(out, dtype=np.float32)


def random_nets(env_space: gym.spaces.Box, k: int, glorot: bool) -> list[QNetwork]:
    kw = net_policy_kwargs("cnn")
    nets = []
    for _ in range(k):
        extractor = kw["features_extractor_class"](env_space, **kw["features_extractor_kwargs"])
        net = QNetwork(
            env_space,
            gym.spaces.Discrete(6),
            extractor,
            extractor.features_dim,
            net_arch=kw["net_arch"],
            activation_fn=kw["activation_fn"],
        )
        if glorot:
            for m in net.modules():
                if isinstance(m, nn.Linear):
                    nn.init.xavier_uniform_(m.weight)
                    nn.init.zeros_(m.bias)
        nets.append(net)
    return nets


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--members", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    th.manual_seed(args.seed)
    model = DoubleDQN.load(MODEL, device="cpu")
    obs = observations(model, args.episodes, 10_000_000 + args.seed)
    x = th.as_tensor(obs)
    with th.no_grad():
        q = model.q_values(x)
        spread = {}
        for name, glorot in (("torch default", False), ("Glorot, zero bias", True)):
            nets = random_nets(model.observation_space, args.members, glorot)  # type: ignore[arg-type]
            p = th.stack([n(x) for n in nets])  # (K, N, A)
            spread[name] = float(p.std(dim=0).mean())
    q_std_actions = float(q.std(dim=1).mean())
    rows = [
        ("observations (greedy episodes of " + MODEL + ")", f"{len(obs):,}"),
        ("mean Q of the trained model", f"{float(q.mean()):.2f}"),
        ("std of Q over states", f"{float(q.std(dim=0).mean()):.2f}"),
        ("std of Q over the 6 actions, mean over states", f"{q_std_actions:.3f}"),
        ("std over members of p_k(s, a), torch default init", f"{spread['torch default']:.4f}"),
        (
            "std over members of p_k(s, a), Glorot weights, zero bias (author)",
            f"{spread['Glorot, zero bias']:.4f}",
        ),
    ]
    ratio = spread["Glorot, zero bias"] / spread["torch default"]
    beta = AUTHOR_BETA * ratio
    print("| quantity | value |\n|---|---|")
    for k, v in rows:
        print(f"| {k} | {v} |")
    print(
        f"\nβ·p as large as the author's 50·p: β = 50 × {ratio:.3f} = {beta:.1f}; "
        f"then β·std_k(p) = {beta * spread['torch default']:.2f} against a mean Q of "
        f"{float(q.mean()):.1f}."
    )


if __name__ == "__main__":
    main()
