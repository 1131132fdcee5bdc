"""Train one of the paper's agents: ``python -m truck_lanes.run agent=agent1 net=fcnn seed=3``.

A bare ``python -m truck_lanes.run`` trains Agent2-CNN on the highway with the paper's
hyperparameters (SPEC §7). Config groups (``conf/``): ``agent`` (agent1, agent2), ``net``
(fcnn, cnn), ``env`` (highway, overtake), ``replay`` (uniform, per; docs/training.md) and
``experiment`` (e.g. ``smoke``, a tiny run).
The schema is :class:`truck_lanes.agents.config.RunConfig`, registered here in Hydra's
ConfigStore, so a typo or a wrongly typed override fails at start and names the key.

Outputs go to Hydra's run directory, ``outputs/<env>/<agent>-<net>/seed<k>/`` (multirun:
``multirun/<experiment_name>/<env>/<agent>-<net>/seed<k>/``): ``tb/`` (TensorBoard),
``evaluations.csv``, ``model_<steps>.zip``, ``best_model.zip``, ``final_model.zip`` and
``replay_buffer.pkl``. ``resume=true`` continues a killed run from its last checkpoint.
"""

from __future__ import annotations

import importlib.util
import logging
from pathlib import Path

import hydra
from hydra.core.config_store import ConfigStore
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from truck_lanes.agents.config import RunConfig
from truck_lanes.agents.training import TrainSummary, train_run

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

cs = ConfigStore.instance()
cs.store(name="run_schema", node=RunConfig)


def train(cfg: DictConfig | RunConfig, run_dir: str | Path | None = None) -> TrainSummary:
    """Train one run from a composed config.

    Args:
        cfg: the composed Hydra config (or a :class:`RunConfig`).
        run_dir: output folder; default Hydra's ``runtime.output_dir``.

    Returns:
        The run's summary.
    """
    run_cfg = cfg if isinstance(cfg, RunConfig) else OmegaConf.to_object(cfg)
    assert isinstance(run_cfg, RunConfig)
    out_dir = Path(run_dir) if run_dir is not None else Path(HydraConfig.get().runtime.output_dir)
    return train_run(run_cfg, out_dir, printer=log.info)


@hydra.main(version_base="1.3", config_path=CONFIG_PATH, config_name="config")
def main(cfg: DictConfig) -> float | None:
    """Hydra entry point; returns the last evaluation's p̃ (for sweepers)."""
    return train(cfg).last_performance_index


if __name__ == "__main__":
    main()
