"""Shared pieces of the one-shot command lines (``evaluate``, ``render``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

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


def quiet_defaults() -> list[Any]:
    """Hydra defaults list that turns off Hydra's own logging and log files."""
    return [
        "_self_",
        {"override hydra/job_logging": "disabled"},
        {"override hydra/hydra_logging": "disabled"},
    ]


def quiet_hydra() -> dict[str, Any]:
    """Hydra settings for a command that writes only its own outputs, in the caller's folder."""
    return {"run": {"dir": "."}, "output_subdir": None, "job": {"chdir": False}}
