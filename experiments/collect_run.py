"""Copy the results of finished runs into ``results/runs/<env>/<agent>-<net>/seed<k>/``.

Usage (from the repository root)::

    python experiments/collect_run.py SRC [SRC ...] DEST [--force]

Each ``SRC`` is a run directory (a folder with an ``evaluations.csv``) or a folder searched for
run directories, e.g. a whole sweep ``multirun/paper_highway``. ``DEST`` is the collection
root, normally ``results/runs``. Per run it copies

- ``evaluations.csv``,
- ``run.json`` (docs/runs.md); a run without one (made before truck_lanes 0.3) gets one
  synthesized from its ``.hydra/`` files and ``run.log``, marked ``"synthesized": true``,
- ``run.log`` (the progress lines and the closing summary with the run's wall time),
- ``.hydra/config.yaml`` and ``.hydra/overrides.yaml``,
- for CNN agents, the final model: ``final_model.zip``, else the ``model_<steps>.zip`` with the
  most steps (the FCNN models are about 70x larger and are left out),

and writes ``COMMAND.txt`` with the command that reproduces the run, rebuilt from
``.hydra/overrides.yaml`` and ``.hydra/hydra.yaml``. TensorBoard events, replay buffers
and every other file stay behind.
"""

from __future__ import annotations

import argparse
import json
import re
import shlex
import shutil
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml

from experiments.run_dirs import (
    EVALUATIONS_CSV,
    RUN_JSON,
    RunInfo,
    check_roots,
    find_run_dirs,
    read_run_info,
)

RUN_MODULE = "truck_lanes.run"
"""The training entry point (``python -m truck_lanes.run``)."""

_MODEL_STEPS = re.compile(r"^model_(\d+)\.zip$")
_COPIED_HYDRA_FILES = ("config.yaml", "overrides.yaml")
# Hydra overrides that only describe how a run was launched and where it wrote, not what it
# computes; a run directory given on the command line is a path on the machine that ran it.
_LAUNCH_ONLY = ("hydra/launcher=", "hydra.launcher.", "hydra.sweep.", "hydra.run.dir=")
# A restart from a checkpoint: the run it continues is the one the command without it makes.
_RESUME = ("resume=true", "resume=True", "+resume=true")


def final_model(run_dir: Path) -> Path | None:
    """The run's final model: ``final_model.zip``, else the ``model_<steps>.zip`` with most steps.

    Args:
        run_dir: A run directory.

    Returns:
        The model's path, or ``None`` when the run saved none.
    """
    final = run_dir / "final_model.zip"
    if final.is_file():
        return final
    checkpoints = [
        (int(m.group(1)), p)
        for p in run_dir.glob("model_*.zip")
        if p.is_file() and (m := _MODEL_STEPS.match(p.name))
    ]
    return max(checkpoints)[1] if checkpoints else None


def _load_yaml(path: Path) -> Any:
    if not path.is_file():
        return None
    with path.open(encoding="utf-8") as f:
        return yaml.safe_load(f)


def reproduce_command(run_dir: Path) -> str:
    """The text of ``COMMAND.txt``: the command that reruns this run, from its Hydra records.

    The task overrides come from ``.hydra/overrides.yaml`` (else ``hydra.overrides.task`` of
    ``.hydra/hydra.yaml``). Hydra overrides that change what runs are added; the launch-only
    ones (the launcher, the sweep or run directory) are listed as a comment, and so is a
    ``resume=true`` of the last start, since the run it continued is what the command makes.

    Args:
        run_dir: A run directory.

    Returns:
        The file's text: comment lines and one command line.
    """
    hydra_cfg = (_load_yaml(run_dir / ".hydra" / "hydra.yaml") or {}).get("hydra", {}) or {}
    recorded = hydra_cfg.get("overrides", {}) or {}
    task = _load_yaml(run_dir / ".hydra" / "overrides.yaml")
    if task is None:
        task = recorded.get("task") or []
    # Hydra records its own hydra.mode=RUN/MULTIRUN; it is no user choice.
    hydra_overrides = [
        str(o) for o in recorded.get("hydra") or [] if not str(o).startswith("hydra.mode=")
    ]
    kept = [o for o in hydra_overrides if not o.startswith(_LAUNCH_ONLY)]
    launch = [o for o in hydra_overrides if o.startswith(_LAUNCH_ONLY)]
    resumed = any(str(o) in _RESUME for o in task)
    task = [str(o) for o in task if str(o) not in _RESUME]
    words = ["python", "-m", RUN_MODULE, *task, *kept]
    lines = [
        "# The command that made this run (from .hydra/overrides.yaml and .hydra/hydra.yaml),",
        "# to run from the repository root. Add resume=true to continue a run in place (the",
        "# paper_* experiments set it).",
    ]
    num = (hydra_cfg.get("job", {}) or {}).get("num")
    if hydra_cfg.get("mode") == "MULTIRUN":
        where = f"job #{num}" if isinstance(num, int) else "a job"
        lines.append(
            f"# It was {where} of a multirun sweep; the command reruns just this job "
            "(with -m, into the sweep's folder)."
        )
    if resumed:
        lines.append(
            "# Its last start continued it from a checkpoint with resume=true (run.log names "
            "the step of each restart)."
        )
    if launch:
        lines.append("# Launched with: " + " ".join(shlex.quote(o) for o in launch))
    lines.append(" ".join(shlex.quote(w) for w in words))
    return "\n".join(lines) + "\n"


def collect_run(run_dir: Path, dest_root: Path, *, force: bool = False) -> Path:
    """Copy one run's results into ``dest_root/<env>/<agent>-<net>/seed<k>/``.

    Args:
        run_dir: The run directory to collect.
        dest_root: The collection root (``results/runs``).
        force: Replace an existing destination folder instead of failing.

    Returns:
        The destination folder.

    Raises:
        FileNotFoundError: If ``run_dir`` has no evaluations.csv.
        FileExistsError: If the destination exists and ``force`` is false.
        ValueError: If the run's variant cannot be determined.
    """
    run_dir = Path(run_dir)
    if not (run_dir / EVALUATIONS_CSV).is_file():
        raise FileNotFoundError(f"{run_dir} holds no {EVALUATIONS_CSV}; is it a run directory?")
    info: RunInfo = read_run_info(run_dir)
    dest = Path(dest_root) / info.relative_dir()
    if dest.resolve() == run_dir.resolve():
        raise ValueError(f"{run_dir} is already the collected copy")
    if dest.exists():
        if not force:
            raise FileExistsError(f"{dest} exists; pass --force to replace it")
        shutil.rmtree(dest)
    dest.mkdir(parents=True)
    shutil.copy2(run_dir / EVALUATIONS_CSV, dest / EVALUATIONS_CSV)
    if (run_dir / RUN_JSON).is_file() and not info.synthesized:
        shutil.copy2(run_dir / RUN_JSON, dest / RUN_JSON)
    else:
        (dest / RUN_JSON).write_text(json.dumps(info.record, indent=1) + "\n", encoding="utf-8")
    if (run_dir / "run.log").is_file():
        shutil.copy2(run_dir / "run.log", dest / "run.log")
    for name in _COPIED_HYDRA_FILES:
        src = run_dir / ".hydra" / name
        if src.is_file():
            (dest / ".hydra").mkdir(exist_ok=True)
            shutil.copy2(src, dest / ".hydra" / name)
    if info.net == "cnn":
        model = final_model(run_dir)
        if model is None:
            print(f"warning: {run_dir} has no final or checkpoint model", file=sys.stderr)
        else:
            shutil.copy2(model, dest / model.name)
    (dest / "COMMAND.txt").write_text(reproduce_command(run_dir), encoding="utf-8")
    return dest


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point; returns the exit status."""
    parser = argparse.ArgumentParser(
        description="Copy finished runs' results (no TensorBoard, no replay buffer) into "
        "DEST/<env>/<agent>-<net>/seed<k>/."
    )
    parser.add_argument(
        "src", nargs="+", type=Path, help="run directories, or folders holding run directories"
    )
    parser.add_argument("dest", type=Path, help="collection root, normally results/runs")
    parser.add_argument("--force", action="store_true", help="replace existing copies")
    args = parser.parse_args(argv)
    try:
        check_roots(args.src)
    except OSError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    run_dirs = find_run_dirs(args.src)
    if not run_dirs:
        where = ", ".join(str(s) for s in args.src)
        print(f"error: no {EVALUATIONS_CSV} found under {where}", file=sys.stderr)
        return 2
    dest_root = args.dest.resolve()
    status = 0
    for run_dir in run_dirs:
        if run_dir.is_relative_to(dest_root):
            continue  # already a collected copy
        try:
            dest = collect_run(run_dir, dest_root, force=args.force)
        except (FileExistsError, ValueError) as err:
            print(f"error: {err}", file=sys.stderr)
            status = 1
            continue
        print(f"{run_dir} -> {dest}")
    return status


if __name__ == "__main__":
    sys.exit(main())
