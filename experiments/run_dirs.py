"""Find run directories and tell which run (env, agent, net, seed, ...) each one holds.

Shared by ``aggregate.py`` and ``collect_run.py``. A run directory is any folder that holds an
``evaluations.csv`` (docs/CONTRACTS.md). :func:`read_run_info` reads its identity from
``run.json`` (docs/runs.md), which the training run writes. For runs made before it did (the
0.1 archive, most of the 0.2 grid) :func:`synthesize_run_json` builds the same record from

1. ``.hydra/hydra.yaml`` (``hydra.runtime.choices`` of the ``env``/``agent``/``net`` groups),
2. ``.hydra/config.yaml`` (seed, experiment, total steps, the env's ``sim``/``reward``
   overrides, and ``env``/``agent``/``net`` nodes as a string or a mapping with a ``name``),
3. the directory names of the contract layout ``.../<env>/<agent>-<net>/seed<k>``,
4. ``run.log`` (the code version, and the closing ``done:`` lines: steps and wall time),

where the first source that names a field wins. This module never imports the
``truck_lanes`` package: ``experiments/`` reads results, nothing more.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

EVALUATIONS_CSV = "evaluations.csv"
"""File name of a run's evaluation log (docs/CONTRACTS.md)."""

RUN_JSON = "run.json"
"""File name of a run's self-description (docs/runs.md)."""

ENV_IDS = {
    "highway": "TruckHighway-v0",
    "overtake": "TruckOvertake-v0",
    "crossing": "TruckCrossing-v0",
}
"""``truck_lanes.ENV_IDS``, restated since this module reads runs without the package; a test
checks that the two agree."""

ENVS = ("highway", "overtake", "crossing")
"""Canonical scenario names, as in ``conf/env/<name>.yaml``."""

_SEED_DIR = re.compile(r"^seed[_=-]?(\d+)$")
# ``<agent>-<net>``; a run folder of ``algo=ensemble`` adds ``-ensemble`` (conf/algo).
_VARIANT_DIR = re.compile(r"^(agent\d+)[-_]([a-z0-9]+)(?:[-_](ensemble))?$")
_SKIP_PARTS = frozenset({".submitit", ".hydra", "tb", "__pycache__"})


@dataclass(frozen=True)
class RunInfo:
    """Which variant a run directory holds.

    Attributes:
        path: The run directory (the folder holding ``evaluations.csv``).
        env: Scenario, ``"highway"``, ``"overtake"`` or ``"crossing"``.
        agent: ``"agent1"`` or ``"agent2"``.
        net: ``"cnn"`` or ``"fcnn"``.
        seed: Training seed.
        experiment: The Hydra experiment the run came from (``experiment_name`` of its config,
            e.g. ``"paper_highway"`` or ``"smoke"``), or ``None`` when not recorded.
        record: The run's ``run.json`` content (read, or synthesized for older runs).
        synthesized: Whether ``record`` was synthesized (no ``run.json`` in the folder).
        replay: ``"uniform"`` (the paper's replay, also every run from before the ``replay``
            group) or ``"per"``; from ``run.json``, else from ``.hydra/config.yaml``.
        algo: ``"dqn"`` (Double DQN, also every run from before the ``algo`` group) or
            ``"ensemble"`` (docs/ensemble.md); from ``run.json``, else from
            ``.hydra/config.yaml``, else from a ``-ensemble`` run folder.
    """

    path: Path
    env: str
    agent: str
    net: str
    seed: int
    experiment: str | None = None
    record: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)
    synthesized: bool = True
    replay: str = "uniform"
    algo: str = "dqn"

    @property
    def status(self) -> str | None:
        """``"running"``, ``"finished"`` or ``"interrupted"`` when known."""
        value = self.record.get("status")
        return str(value) if value is not None else None

    @property
    def env_kwargs(self) -> dict[str, Any]:
        """``{"agent", "sim", "reward"}`` the env was built with."""
        return dict(self.record.get("env_kwargs") or {})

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


def check_roots(roots: Iterable[Path]) -> None:
    """Fail on a root folder that the user named but that does not exist.

    :func:`find_run_dirs` ignores missing roots (default roots may not exist yet); a command
    line that was given roots explicitly calls this first, so that a typo says the folder
    does not exist instead of "no evaluations.csv found".

    Raises:
        FileNotFoundError: naming the first missing root.
    """
    for root in roots:
        if not Path(root).exists():
            raise FileNotFoundError(f"{root} does not exist")
        if not Path(root).is_dir():
            raise NotADirectoryError(f"{root} is not a folder")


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
    if "crossing" in low:
        return "crossing"
    return value


def _name_of(node: Any) -> str | None:
    """The name of a config-group node: the node itself if a string, else its name/id field."""
    if isinstance(node, str):
        return node
    if isinstance(node, Mapping):
        for key in ("name", "id", "scenario"):
            value = node.get(key)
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
    replay = _name_of(data.get("replay"))
    if replay is not None:
        out["replay"] = replay
    algo = _name_of(data.get("algo"))
    if algo is not None:
        out["algo"] = algo
    return out


def _from_dir_names(run_dir: Path) -> dict[str, Any]:
    out: dict[str, Any] = {}
    parts = run_dir.parts
    if parts and (m := _SEED_DIR.match(parts[-1])):
        out["seed"] = int(m.group(1))
    if len(parts) >= 2 and (m := _VARIANT_DIR.match(parts[-2])):
        out["agent"], out["net"] = m.group(1), m.group(2)
        if m.group(3):
            out["algo"] = m.group(3)
    if len(parts) >= 3:
        env = _normalise_env(parts[-3])
        if env in ENVS:
            out["env"] = env
    return out


_DONE = re.compile(r"done: ([\d,]+) steps in (\d+):(\d\d):(\d\d)")
_VERSION = re.compile(r"truck_lanes (\d[\w.]*)(?:, git ([0-9a-f]+))?")
_LOG_TIME = re.compile(r"^\[(\d{4}-\d\d-\d\d) (\d\d:\d\d:\d\d)")


def _from_run_log(run_dir: Path) -> dict[str, Any]:
    path = run_dir / "run.log"
    if not path.is_file():
        return {}
    out: dict[str, Any] = {}
    wall = 0.0
    for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
        if "started" not in out and (m := _LOG_TIME.match(line)):
            out["started"] = f"{m.group(1)}T{m.group(2)}"
        if (m := _VERSION.search(line)) and "training " in line:
            out["truck_lanes_version"], out["git_commit"] = m.group(1), m.group(2)
        if m := _DONE.search(line):
            out["done_timesteps"] = int(m.group(1).replace(",", ""))
            wall += int(m.group(2)) * 3600 + int(m.group(3)) * 60 + int(m.group(4))
    if wall:
        out["wall_time_s"] = wall
    return out


def _last_evaluated_step(run_dir: Path) -> int | None:
    path = run_dir / EVALUATIONS_CSV
    if not path.is_file():
        return None
    lines = [ln for ln in path.read_text(encoding="utf-8").splitlines()[1:] if ln.strip()]
    try:
        return int(float(lines[-1].split(",")[0])) if lines else None
    except ValueError:
        return None


def synthesize_run_json(run_dir: Path) -> dict[str, Any]:
    """A ``run.json`` record for a run that has none, from its other files.

    Args:
        run_dir: A run directory.

    Returns:
        The record in the ``run.json`` format (docs/runs.md); keys that no file tells are
        ``None`` (``started``, ``updated``, ``git_commit`` ...).

    Raises:
        ValueError: If env, agent, net or seed cannot be found in any source.
    """
    run_dir = Path(run_dir)
    info: dict[str, Any] = {}
    for source in (_from_hydra_yaml, _from_config_yaml, _from_dir_names):
        for key, value in source(run_dir).items():
            info.setdefault(key, value)
    missing = [k for k in ("env", "agent", "net", "seed") if k not in info]
    if missing:
        raise ValueError(
            f"cannot tell the {', '.join(missing)} of run directory {run_dir}: it has no "
            "run.json, no .hydra/hydra.yaml or .hydra/config.yaml names it, and the path "
            "does not follow <env>/<agent>-<net>/seed<k> (docs/CONTRACTS.md)"
        )
    loaded = _load_yaml(run_dir / ".hydra" / "config.yaml")
    config: Mapping[str, Any] = loaded if isinstance(loaded, Mapping) else {}
    env_node: Mapping[str, Any] = config["env"] if isinstance(config.get("env"), Mapping) else {}
    train: Mapping[str, Any] = config["train"] if isinstance(config.get("train"), Mapping) else {}
    scenario = _normalise_env(str(info["env"]))
    agent = str(info["agent"]).lower()
    log = _from_run_log(run_dir)
    total = train.get("total_timesteps")
    done = log.get("done_timesteps", _last_evaluated_step(run_dir))
    status = None
    if isinstance(total, int) and isinstance(done, int):
        status = "finished" if done >= total else "interrupted"
    record: dict[str, Any] = {
        "format": 1,
        "env_id": env_node.get("id") or ENV_IDS.get(scenario, scenario),
        "scenario": scenario,
        "env_kwargs": {
            "agent": agent,
            "sim": dict(env_node.get("sim") or {}),
            "reward": dict(env_node.get("reward") or {}),
        },
        "agent": agent,
        "net": str(info["net"]).lower(),
        "seed": int(info["seed"]),
        "total_timesteps": total,
        "done_timesteps": done,
        "status": status,
        "last_checkpoint": None,
        "truck_lanes_version": log.get("truck_lanes_version"),
        "git_commit": log.get("git_commit"),
        "started": log.get("started"),
        "updated": None,
        "wall_time_s": log.get("wall_time_s"),
        "synthesized": True,
    }
    if info.get("experiment") is not None:
        record["experiment_name"] = info["experiment"]
    # Runs from before the replay group had the paper's uniform replay, and Double DQN.
    record["replay"] = info.get("replay", "uniform")
    record["algo"] = info.get("algo", "dqn")
    return record


def read_run_json(run_dir: Path) -> dict[str, Any] | None:
    """``run_dir/run.json`` as a dict, or ``None`` when absent or unreadable."""
    path = Path(run_dir) / RUN_JSON
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    needed = ("scenario", "agent", "net", "seed")
    return data if isinstance(data, dict) and all(k in data for k in needed) else None


def read_run_info(run_dir: Path) -> RunInfo:
    """Which run a run directory holds: from ``run.json``, else synthesized.

    Args:
        run_dir: A folder holding ``evaluations.csv``.

    Returns:
        The run's identity; ``record`` holds the whole ``run.json`` (read or synthesized).
        Readers must tolerate missing optional keys (``replay``, ``safety`` ...).

    Raises:
        ValueError: If the run has no ``run.json`` and env, agent, net or seed cannot be
            found in any other source.
    """
    run_dir = Path(run_dir)
    record = read_run_json(run_dir)
    synthesized = record is None
    if record is None:
        record = synthesize_run_json(run_dir)
    experiment = record.get("experiment_name")
    replay = record.get("replay")
    algo = record.get("algo")
    if not synthesized and (experiment is None or replay is None or algo is None):
        from_config = {**_from_dir_names(run_dir), **_from_config_yaml(run_dir)}
        experiment = experiment if experiment is not None else from_config.get("experiment")
        replay = replay if replay is not None else from_config.get("replay")
        algo = algo if algo is not None else from_config.get("algo")
    return RunInfo(
        path=run_dir,
        env=_normalise_env(str(record["scenario"])),
        agent=str(record["agent"]).lower(),
        net=str(record["net"]).lower(),
        seed=int(record["seed"]),
        experiment=experiment,
        record=record,
        synthesized=synthesized,
        replay=str(replay) if replay is not None else "uniform",
        algo=str(algo) if algo is not None else "dqn",
    )
