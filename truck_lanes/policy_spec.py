"""Turn a command-line policy spec into a policy: a scripted driver or a trained model."""

from __future__ import annotations

from pathlib import Path

from truck_lanes.envs.policies import SCRIPTED, Policy, make_policy


def build_policy(spec: str, scenario: str, agent: str | None = None, seed: int = 0) -> Policy:
    """``reference``, ``stay``, ``random``, or a path to a trained model ``.zip``.

    Raises:
        FileNotFoundError: A model path that does not exist.
        ValueError: An unknown policy name, naming the allowed ones.
    """
    if spec not in SCRIPTED and (spec.endswith(".zip") or Path(spec).exists()):
        from truck_lanes.agents.policy import load_policy  # lazy: torch, SB3

        return load_policy(spec)
    return make_policy(spec, scenario, agent, seed=seed)
