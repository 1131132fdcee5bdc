"""Find run directories and tell which variant (env, agent, net, seed) each one holds.

Shared by ``aggregate.py`` and ``collect_run.py``. A run directory is any folder that holds an
``evaluations.csv`` (docs/CONTRACTS.md). Its variant is read, in this order, from

1. ``.hydra/hydra.yaml`` (``hydra.runtime.choices`` of the ``env``/``agent``/``net`` groups),
2. ``.hydra/config.yaml`` (the ``seed`` and ``experiment_name`` fields, and ``env``/``agent``/
   ``net`` nodes, given as a string or as a mapping with a ``name`` or ``id`` field),
3. the directory names of the contract layout ``.../<env>/<agent>-<net>/seed<k>``.

The first source that names a field wins; later sources fill only the gaps. This module never
imports the ``truck_lanes`` package: ``experiments/`` reads results, nothing more.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

EVALUATIONS_CSV = "evaluations.csv"
"""File name of a run's evaluation log (docs/CONTRACTS.md)."""

ENVS = ("highway", "overtake")
"""Canonical scenario names, as in ``conf/env/<name>.yaml``."""

_SEED_DIR = re.compile(r"^seed[_=-]?(\d+)$")
_VARIANT_DIR = re.compile(r"^(agent\d+)[-_](\w+)$")
_SKIP_PARTS = frozenset({".submitit", ".hydra", "tb", "__pycache__"})


@dataclass(frozen=True)
class RunInfo:
    """Which variant a run directory holds.

    Attributes:
        path: The run directory (the folder holding ``evaluations.csv``).
        env: Scenario, ``"highway"`` or ``"overtake"``.
        agent: ``"agent1"`` or ``"agent2"``.
        net: ``"cnn"`` or ``"fcnn"``.
        seed: Training seed.
        experiment: The Hydra experiment the run came from (``experiment_name`` of its config,
            e.g. ``"paper_highway"`` or ``"smoke"``), or ``None`` when not recorded.
    """

    path: Path
    env: str
    agent: str
    net: str
    seed: int
    experiment: str | None = None

    @property
    def variant(self) -> str:
        """The ``<agent>-<net>`` name used for folders and table rows."""
        return f"{self.agent}-{self.net}"

    @property
    def key(self) -> tuple[str, str, str, int]:
        """``(env, agent, net, seed)``, which identifies a run across roots."""
        return (self.env, self.agent, self.net, self.seed)

    def relative_dir(self) -> Path:
        """The contract's layout below a root: ``<env>/<agent>-<net>/seed<k>``."""
        return Path(self.env) / self.variant / f"seed{self.seed}"


def find_run_dirs(roots: Iterable[Path]) -> list[Path]:
    """Return every directory below ``roots`` that holds an ``evaluations.csv``.

    Folders that Hydra, submitit or TensorBoard own (``.hydra``, ``.submitit``, ``tb``) are
    skipped. A root that does not exist is ignored; a root that is itself a run directory counts.

    Args:
        roots: Folders to search recursively.

    Returns:
        The run directories, sorted, each listed once.
    """
    found: set[Path] = set()
    for root in roots:
        root = Path(root)
        if not root.is_dir():
            continue
        for csv in root.rglob(EVALUATIONS_CSV):
            if csv.is_file() and not _SKIP_PARTS.intersection(csv.relative_to(root).parts[:-1]):
                found.add(csv.parent.resolve())
    return sorted(found)


def _load_yaml(path: Path) -> Any:
    if not path.is_file():
        return None
    with path.open(encoding="utf-8") as f:
        return yaml.safe_load(f)


def _normalise_env(value: str) -> str:
    """Map ``"highway"``, ``"TruckHighway-v0"``, ``"overtaking"`` ... to a name in :data:`ENVS`."""
    low = value.lower()
    if "overtak" in low:
        return "overtake"
    if "highway" in low:
        return "highway"
    return value


def _name_of(node: Any) -> str | None:
    """The name of a config-group node: the node itself if a string, else its name/id field."""
    if isinstance(node, str):
        return node
    if isinstance(node, Mapping):
        for field in ("name", "id", "scenario"):
            value = node.get(field)
            if isinstance(value, str) and "${" not in value:
                return value
    return None


def _from_hydra_yaml(run_dir: Path) -> dict[str, Any]:
    data = _load_yaml(run_dir / ".hydra" / "hydra.yaml")
    if not isinstance(data, Mapping):
        return {}
    choices = (data.get("hydra") or {}).get("runtime", {}).get("choices", {}) or {}
    return {k: str(choices[k]) for k in ("env", "agent", "net") if choices.get(k) is not None}


def _from_config_yaml(run_dir: Path) -> dict[str, Any]:
    data = _load_yaml(run_dir / ".hydra" / "config.yaml")
    if not isinstance(data, Mapping):
        return {}
    out: dict[str, Any] = {}
    for group in ("env", "agent", "net"):
        name = _name_of(data.get(group))
        if name is not None:
            out[group] = name
    seed = data.get("seed")
    if isinstance(seed, int) and not isinstance(seed, bool):
        out["seed"] = seed
    experiment = data.get("experiment_name")
    if isinstance(experiment, str) and "${" not in experiment:
        out["experiment"] = experiment
    return out


def _from_dir_names(run_dir: Path) -> dict[str, Any]:
    out: dict[str, Any] = {}
    parts = run_dir.parts
    if parts and (m := _SEED_DIR.match(parts[-1])):
        out["seed"] = int(m.group(1))
    if len(parts) >= 2 and (m := _VARIANT_DIR.match(parts[-2])):
        out["agent"], out["net"] = m.group(1), m.group(2)
    if len(parts) >= 3:
        env = _normalise_env(parts[-3])
        if env in ENVS:
            out["env"] = env
    return out


def read_run_info(run_dir: Path) -> RunInfo:
    """Work out which variant a run directory holds.

    Args:
        run_dir: A folder holding ``evaluations.csv``.

    Returns:
        The run's variant.

    Raises:
        ValueError: If env, agent, net or seed cannot be found in any of the three sources.
    """
    run_dir = Path(run_dir)
    info: dict[str, Any] = {}
    for source in (_from_hydra_yaml, _from_config_yaml, _from_dir_names):
        for key, value in source(run_dir).items():
            info.setdefault(key, value)
    missing = [k for k in ("env", "agent", "net", "seed") if k not in info]
    if missing:
        raise ValueError(
            f"cannot tell the {', '.join(missing)} of run directory {run_dir}: no "
            ".hydra/hydra.yaml or .hydra/config.yaml names it, and the path does not follow "
            "<env>/<agent>-<net>/seed<k> (docs/CONTRACTS.md)"
        )
    return RunInfo(
        path=run_dir,
        env=_normalise_env(str(info["env"])),
        agent=str(info["agent"]).lower(),
        net=str(info["net"]).lower(),
        seed=int(info["seed"]),
        experiment=info.get("experiment"),
    )
