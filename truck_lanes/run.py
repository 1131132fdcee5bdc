"""Train one of the paper's agents: ``python -m truck_lanes.run agent=agent1 net=fcnn seed=3``.

A bare ``python -m truck_lanes.run`` trains Agent2-CNN on the highway with the paper's
hyperparameters (docs/training.md). The config groups are the folders of ``conf/``
(``agent``, ``net``, ``env``, ``replay``, ``algo``, ``experiment``, ...); ``--help`` lists them
with their options.
The schema is :class:`truck_lanes.agents.config.RunConfig`, registered here in Hydra's
ConfigStore, so a typo or a wrongly typed override fails at start and names the key.

Outputs go to Hydra's run directory, ``outputs/<env>/<agent>-<net>/seed<k>/`` (multirun:
``multirun/<experiment_name>/<env>/<agent>-<net>/seed<k>/``): ``tb/`` (TensorBoard),
``evaluations.csv``, ``model_<steps>.zip``, ``best_model.zip``, ``final_model.zip`` and
``replay_buffer.pkl``, ``checkpoint.json`` and ``run.json`` (docs/runs.md).
``resume=true`` continues a killed or interrupted run from its last checkpoint; Ctrl-C or
SIGTERM saves one and prints the command. A user error prints one line and exits with status 2
(``--debug`` shows the trace).
"""

from __future__ import annotations

import importlib.util
import logging
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from omegaconf import DictConfig, OmegaConf

from truck_lanes.agents.config import RunConfig
from truck_lanes.agents.training import TrainSummary, train_run
from truck_lanes.cli_common import (
    announce_compile,
    check_known_keys,
    cli_main,
    describe_fields,
    report_user_errors,
    store_schema,
)

log = logging.getLogger("truck_lanes.run")


def _config_path() -> str:
    """``pkg://truck_lanes.conf`` when installed (``pip install .`` or ``-e .``).

    In a source checkout that is not installed, ``truck_lanes.conf`` does not exist (the
    folder is the top-level ``conf/``, mapped by pyproject.toml), so use that folder.
    """
    try:
        if importlib.util.find_spec("truck_lanes.conf") is not None:
            return "pkg://truck_lanes.conf"
    except ModuleNotFoundError:
        pass
    return str(Path(__file__).resolve().parent.parent / "conf")


CONFIG_PATH = _config_path()

store_schema("run_schema", RunConfig)


def _write_hydra_files(cfg: DictConfig, out_dir: Path) -> None:
    """``.hydra/{config,hydra,overrides}.yaml``, as Hydra writes them.

    ``conf/config.yaml`` turns Hydra's own writing off (``hydra.output_subdir: null``), so
    that a refused resume leaves the run directory as it was; this writes them once the run
    is accepted.
    """
    hc = HydraConfig.get()
    folder = out_dir / ".hydra"
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "config.yaml").write_text(OmegaConf.to_yaml(cfg), encoding="utf-8")
    hydra_node = OmegaConf.create({"hydra": OmegaConf.to_container(hc, resolve=False)})
    (folder / "hydra.yaml").write_text(OmegaConf.to_yaml(hydra_node), encoding="utf-8")
    overrides = OmegaConf.create(list(hc.overrides.task))
    (folder / "overrides.yaml").write_text(OmegaConf.to_yaml(overrides), encoding="utf-8")


def _resume_command(out_dir: Path) -> str:
    """The command that continues this run in ``out_dir``."""
    task = [o for o in HydraConfig.get().overrides.task if not o.startswith("resume=")]
    words = ["python", "-m", "truck_lanes.run", *task, f"hydra.run.dir={out_dir}", "resume=true"]
    return " ".join(shlex.quote(w) for w in words)


def train(cfg: DictConfig | RunConfig, run_dir: str | Path | None = None) -> TrainSummary:
    """Train one run from a composed config.

    Args:
        cfg: the composed Hydra config (or a :class:`RunConfig`).
        run_dir: output folder; default Hydra's ``runtime.output_dir``.

    Returns:
        The run's summary.
    """
    hydra_cfg = cfg if isinstance(cfg, DictConfig) else None
    if hydra_cfg is not None:
        check_known_keys(hydra_cfg)
    run_cfg = cfg if isinstance(cfg, RunConfig) else OmegaConf.to_object(cfg)
    assert isinstance(run_cfg, RunConfig)
    out_dir = Path(run_dir) if run_dir is not None else Path(HydraConfig.get().runtime.output_dir)
    on_accept = None
    command = None
    if hydra_cfg is not None and HydraConfig.initialized():
        command = _resume_command(out_dir)
        # .hydra/config.yaml records the env id in use, as config_tree does for a resume.
        OmegaConf.update(hydra_cfg, "env.id", run_cfg.env.env_id)

        def on_accept() -> None:
            assert hydra_cfg is not None
            _write_hydra_files(hydra_cfg, out_dir)
            announce_compile(log.info)

    return train_run(
        run_cfg, out_dir, printer=log.info, on_accept=on_accept, resume_command=command
    )


def help_text() -> str:
    """``--help``: the config groups with their options, then every field with its meaning."""
    conf = _conf_dir()
    lines = [
        "python -m truck_lanes.run [group=option ...] [key=value ...] [--debug]",
        "",
        "Train one of the paper's agents with Double DQN (docs/training.md); outputs go to",
        "outputs/<env>/<agent>-<net>/seed<k>/ (docs/runs.md). Examples:",
        "  python -m truck_lanes.run experiment=smoke          # a tiny run, well under a minute",
        "  python -m truck_lanes.run agent=agent1 net=fcnn env=overtake seed=3",
        "  python -m truck_lanes.run -m experiment=paper_highway hydra/launcher=local",
        "",
        "Config groups (group=option):",
    ]
    for group, options in config_groups(conf).items():
        what = GROUP_HELP.get(group)
        lines.append(f"  {group}: {', '.join(options)}" + (f"  ({what})" if what else ""))
    lines += ["", "Fields (key=default  meaning):"]
    lines += describe_fields(RunConfig)
    lines += [
        "",
        "resume=true continues the run in its folder; a changed config is refused (docs/runs.md).",
        "--debug (or HYDRA_FULL_ERROR=1) shows the full trace of an error; --hydra-help shows",
        "Hydra's own options.",
    ]
    return "\n".join(lines)


GROUP_HELP = {
    "agent": "the agent, i.e. its action space",
    "net": "the Q-network",
    "env": "the scenario",
    "replay": "the replay memory: uniform, the paper's, or prioritized; docs/training.md",
    "algo": "the algorithm: Double DQN, or an ensemble of them; docs/ensemble.md",
    "experiment": "a preset: the paper's sweeps, or smoke, a tiny run",
    "hydra/launcher": "how a -m sweep runs its jobs; docs/sweeps.md",
}
"""What ``--help`` says of each config group; the groups themselves come from ``conf/``."""


def config_groups(conf: Path | None) -> dict[str, list[str]]:
    """The config groups a user chooses from, with their options, read from ``conf``.

    Every folder below ``conf`` that holds YAML files is a group, except those that the
    primary config selects by interpolation (``agent_net: ${agent}_${net}``): they follow
    from the other groups.
    """
    if conf is None or not conf.is_dir():
        return {}
    primary = OmegaConf.load(conf / "config.yaml")
    defaults = primary.get("defaults", []) if isinstance(primary, DictConfig) else []
    derived = set()
    for entry in defaults:
        if isinstance(entry, DictConfig):
            for key, value in entry.items_ex(resolve=False):
                if "${" in str(value):
                    derived.add(str(key).removeprefix("optional "))
    groups = {}
    for folder in sorted(p.parent for p in conf.rglob("*.yaml") if p.parent != conf):
        group = folder.relative_to(conf).as_posix()
        if group not in derived and group not in groups:
            groups[group] = sorted(p.stem for p in folder.glob("*.yaml"))
    # The groups a run needs first, in the order of the primary config's defaults.
    order = [*GROUP_HELP, *groups]
    return {g: groups[g] for g in sorted(groups, key=order.index)}


def _conf_dir() -> Path | None:
    if CONFIG_PATH.startswith("pkg://"):
        spec = importlib.util.find_spec(CONFIG_PATH[len("pkg://") :])
        locations = list(spec.submodule_search_locations or []) if spec else []
        return Path(locations[0]) if locations else None
    return Path(CONFIG_PATH)


_BEFORE: dict[str, Any] = {"ns": time.time_ns(), "existing": None}
"""When :func:`main` started, and which of an explicit ``hydra.run.dir`` and its parents
existed then (None: no such argument)."""
_CLOCK_SLACK_NS = 50_000_000
"""File times come from the kernel's coarse clock, a few ms behind ``time.time_ns``."""


def _note_start(argv: list[str]) -> None:
    _BEFORE["ns"], _BEFORE["existing"] = time.time_ns(), None
    for arg in argv:
        if arg.startswith("hydra.run.dir=") and "${" not in arg:
            path = Path(arg.split("=", 1)[1]).expanduser().resolve()
            _BEFORE["existing"] = {p for p in (path, *path.parents) if p.exists()}


def remove_new_empty_dirs(folder: Path) -> None:
    """Remove ``folder`` and its parents while each is empty and new since :func:`main`.

    Hydra creates the run directory before the config is checked, so a run refused at start
    would leave an empty folder. New means: not there at start (an explicit
    ``hydra.run.dir``), else below the current folder and changed since the start.
    """
    cwd, existing = Path.cwd().resolve(), _BEFORE["existing"]
    folder = folder.resolve()
    while folder != cwd and folder.parent != folder and folder.is_dir():
        try:
            if existing is not None:
                old = folder in existing
            else:
                changed = folder.stat().st_ctime_ns
                old = cwd not in folder.parents or changed < _BEFORE["ns"] - _CLOCK_SLACK_NS
            if old or any(folder.iterdir()):
                return
            folder.rmdir()
        except OSError:
            return
        folder = folder.parent


@hydra.main(version_base="1.3", config_path=CONFIG_PATH, config_name="config")
def _hydra_main(cfg: DictConfig) -> float | None:
    if HydraConfig.get().mode == RunMode.MULTIRUN:
        return train(cfg).last_performance_index  # Hydra reports a failed job itself
    try:
        result: TrainSummary = report_user_errors(lambda: train(cfg))
    except BaseException:
        remove_new_empty_dirs(Path(HydraConfig.get().runtime.output_dir))
        raise
    return result.last_performance_index


def main() -> None:
    """Entry point (``truck-lanes-run``); returns through Hydra (see the module docstring)."""
    _note_start(sys.argv[1:])
    cli_main(_hydra_main, help_text)


if __name__ == "__main__":
    main()
