"""The checkpoint protocol: write, find and load a consistent checkpoint (docs/runs.md).

A checkpoint after N env steps writes, in order:

1. the row for step N, appended to ``evaluations.csv`` (flushed) when it is an evaluation;
2. ``model_N.zip`` (and ``best_model.zip`` when it is the best so far), each written to a
   temporary name and renamed;
3. ``replay_buffer.pkl``, likewise (unless the run saves no buffer);
4. ``checkpoint.json``, the small record ``{"timesteps": N, "model": ..., "replay_buffer":
   ...}`` that names the newest consistent state, and then ``run.json``.

The record is written last, so whatever a kill interrupts, the record names files that are
complete: resume loads them and drops every csv row after N. Reading it needs no unpickling.
A run made before the record existed resumes from its newest ``model_<N>.zip``, with the
replay buffer only if that buffer was saved at step N. The files and records of the run
directory are :mod:`truck_lanes.agents.run_dir`.
"""

from __future__ import annotations

import json
import re
import shutil
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from truck_lanes.agents.run_dir import (
    BEST_MODEL_FILE,
    CHECKPOINT_FILE,
    REPLAY_BUFFER_FILE,
    RUN_FORMAT,
    RunRefused,
    atomic_target,
    save_model_atomic,
    save_pickle_atomic,
    utc_now,
    write_json_atomic,
)

__all__ = [
    "LoadedCheckpoint",
    "ResumePoint",
    "RunRefused",
    "checkpoint_name",
    "find_resume_point",
    "load_checkpoint",
    "model_checkpoints",
    "save_checkpoint",
    "write_checkpoint_record",
]

_MODEL_STEPS = re.compile(r"^model_(\d+)\.zip$")


def checkpoint_name(timesteps: int) -> str:
    """File name of the checkpoint after ``timesteps`` env steps."""
    return f"model_{timesteps}.zip"


@dataclass(frozen=True)
class ResumePoint:
    """A consistent checkpoint to continue from."""

    timesteps: int
    """Env steps done at the checkpoint."""
    model_path: Path
    """The ``model_<timesteps>.zip``."""
    replay_buffer_path: Path | None
    """The ``replay_buffer.pkl`` saved with it; None when the run saved none."""


def write_checkpoint_record(run_dir: Path, point: ResumePoint) -> None:
    """Write ``checkpoint.json``, the last step of a checkpoint."""
    write_json_atomic(
        run_dir / CHECKPOINT_FILE,
        {
            "format": RUN_FORMAT,
            "timesteps": point.timesteps,
            "model": point.model_path.name,
            "replay_buffer": point.replay_buffer_path.name if point.replay_buffer_path else None,
            "written": utc_now(),
        },
    )


def save_checkpoint(
    run_dir: Path,
    model: Any,
    *,
    is_best: bool = False,
    save_replay_buffer: bool = True,
) -> ResumePoint:
    """Steps 2-4 of the protocol for ``model`` at its ``num_timesteps``.

    Raises:
        RunWriteFailed: a file could not be written (it names the file); the previous
            checkpoint stays the valid one.
    """
    steps = int(model.num_timesteps)
    path = run_dir / checkpoint_name(steps)
    save_model_atomic(model, path)
    if is_best:
        with atomic_target(run_dir / BEST_MODEL_FILE) as tmp:
            shutil.copyfile(path, tmp)
    buffer_path: Path | None = None
    buffer = getattr(model, "replay_buffer", None)
    if save_replay_buffer and buffer is not None:
        buffer.saved_at_timesteps = steps
        buffer_path = run_dir / REPLAY_BUFFER_FILE
        save_pickle_atomic(buffer, buffer_path)
    point = ResumePoint(steps, path, buffer_path)
    write_checkpoint_record(run_dir, point)
    return point


def model_checkpoints(run_dir: Path) -> list[tuple[int, Path]]:
    """``(steps, path)`` of every ``model_<steps>.zip``, newest first."""
    found = [
        (int(m.group(1)), p)
        for p in run_dir.glob("model_*.zip")
        if (m := _MODEL_STEPS.match(p.name)) and p.is_file()
    ]
    return sorted(found, reverse=True)


def find_resume_point(run_dir: Path) -> ResumePoint | None:
    """The checkpoint that ``checkpoint.json`` names; without one, the newest model.

    A run from before the record (or with a damaged record) resumes from its newest
    ``model_<N>.zip``, whose name gives the step, with ``replay_buffer.pkl`` if there is one:
    :func:`load_checkpoint` refuses a buffer saved at another step. None when the run has
    no checkpoint at all.
    """
    record = run_dir / CHECKPOINT_FILE
    if record.is_file():
        try:
            data = json.loads(record.read_text(encoding="utf-8"))
            buf = data.get("replay_buffer")
            return ResumePoint(
                int(data["timesteps"]),
                run_dir / str(data["model"]),
                run_dir / str(buf) if buf else None,
            )
        except (OSError, KeyError, TypeError, ValueError):
            pass  # a damaged record: read the files themselves
    models = model_checkpoints(run_dir)
    if not models:
        return None
    buf_path = run_dir / REPLAY_BUFFER_FILE
    return ResumePoint(models[0][0], models[0][1], buf_path if buf_path.is_file() else None)


def _model_loads(path: Path) -> str | None:
    """Why ``path`` is no loadable model zip, or None if it looks whole."""
    if not path.is_file():
        return "it is missing"
    if not zipfile.is_zipfile(path):
        return "it is not a complete zip file"
    try:
        with zipfile.ZipFile(path) as zf:
            names = set(zf.namelist())
            if "data" not in names or "policy.pth" not in names:
                return "it lacks SB3's data or policy.pth"
            if zf.testzip() is not None:
                return "a member fails its CRC check"
    except (OSError, zipfile.BadZipFile) as exc:
        return f"it cannot be read ({exc})"
    return None


@dataclass
class LoadedCheckpoint:
    """What :func:`load_checkpoint` restored."""

    model: Any
    point: ResumePoint
    """The checkpoint actually used (an earlier one after a fallback)."""
    buffer_loaded: bool
    notes: list[str]
    """Lines to print: fallbacks, an empty replay buffer."""


def load_checkpoint(
    point: ResumePoint,
    load_model: Callable[[Path], Any],
) -> LoadedCheckpoint:
    """Load the model of ``point`` (falling back to earlier ones) and its replay buffer.

    A model zip that is damaged is named and skipped for the newest earlier
    ``model_<M>.zip`` that loads; its replay buffer belongs to step N, not M, so training then
    goes on with an empty buffer. A damaged or missing buffer likewise means an empty one.

    Raises:
        RunRefused: no checkpoint of the run loads.
    """
    run_dir = point.model_path.parent
    notes: list[str] = []
    candidates = [(point.timesteps, point.model_path)] + [
        (s, p) for s, p in model_checkpoints(run_dir) if s < point.timesteps
    ]
    model = None
    used = point
    for steps, path in candidates:
        problem = _model_loads(path)
        if problem is None:
            try:
                model = load_model(path)
            except Exception as exc:  # SB3 raises many kinds for a damaged file
                problem = f"loading fails ({str(exc).splitlines()[0] if str(exc) else exc!r})"
        if problem is None:
            if steps != point.timesteps:
                used = ResumePoint(steps, path, None)
                notes.append(f"falling back to {path.name} (step {steps:,})")
            break
        notes.append(f"checkpoint {path} is damaged: {problem}")
    if model is None:
        raise RunRefused(
            f"no checkpoint in {run_dir} can be loaded ({'; '.join(notes)}); "
            "start the run afresh in another folder"
        )
    buffer_loaded = False
    buf = used.replay_buffer_path
    if buf is not None:
        # The model's own, empty buffer: what training continues with if this one is refused.
        empty = getattr(model, "replay_buffer", None)
        try:
            model.load_replay_buffer(buf)
            saved_at = int(getattr(model.replay_buffer, "saved_at_timesteps", used.timesteps))
            if saved_at != used.timesteps:
                # A kill between the buffer and checkpoint.json of a later checkpoint: its
                # transitions run past this model's step, and training on from here would
                # store those steps a second time.
                raise ValueError(f"it belongs to step {saved_at:,}, not {used.timesteps:,}")
            buffer_loaded = True
        except Exception as exc:  # a truncated pickle raises EOFError, UnpicklingError, ...
            model.replay_buffer = empty
            notes.append(f"replay buffer {buf} is damaged ({type(exc).__name__}: {exc})")
    if not buffer_loaded:
        notes.append(
            f"continuing from step {used.timesteps:,} with an EMPTY replay buffer"
            + _why_no_buffer(point, used)
        )
    return LoadedCheckpoint(model, used, buffer_loaded, notes)


def _why_no_buffer(asked: ResumePoint, used: ResumePoint) -> str:
    """Why no buffer was loaded when none was tried: a fallback, or a run that saves none."""
    if used.replay_buffer_path is not None:
        return ""  # it was tried, and the note before says what was wrong with it
    if used is not asked and asked.replay_buffer_path is not None:
        return (
            f" ({asked.replay_buffer_path.name} belongs to step {asked.timesteps:,}, "
            "whose model is damaged)"
        )
    return " (the run saved none: eval.save_replay_buffer=false)"
