"""A run directory's checkpoints, its self-description ``run.json``, and its lock.

One module owns the protocol (docs/runs.md). A checkpoint after N env steps writes, in order:

1. the row for step N, appended to ``evaluations.csv`` (flushed) when it is an evaluation;
2. ``model_N.zip`` (and ``best_model.zip`` when it is the best so far), each written to a
   temporary name and renamed;
3. ``replay_buffer.pkl``, likewise (unless the run saves no buffer);
4. ``checkpoint.json``, the small record ``{"timesteps": N, "model": ..., "replay_buffer":
   ...}`` that names the newest consistent state, and then ``run.json``.

The record is written last, so whatever a kill interrupts, the record names files that are
complete: resume loads them and drops every csv row after N. Reading it needs no unpickling.
Runs made before the record existed are resumed from the step that their replay buffer
records in ``saved_at_timesteps``.
"""

from __future__ import annotations

import csv
import dataclasses
import datetime as _dt
import difflib
import json
import os
import pickle
import re
import shutil
import socket
import zipfile
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

EVAL_CSV = "evaluations.csv"
REPLAY_BUFFER_FILE = "replay_buffer.pkl"
BEST_MODEL_FILE = "best_model.zip"
FINAL_MODEL_FILE = "final_model.zip"
CHECKPOINT_FILE = "checkpoint.json"
RUN_JSON = "run.json"
LOCK_FILE = "run.lock"
RUN_FORMAT = 1
"""Version of the ``run.json`` and ``checkpoint.json`` formats."""

ENV_SPEC_ATTR = "truck_lanes_env"
"""Attribute of a saved model (a JSON entry of the zip's ``data``) that holds the env spec:
``{"env_id", "scenario", "env_kwargs": {"agent", "sim", "reward"}}``. It survives a plain
``stable_baselines3.DQN.load``."""

_MODEL_STEPS = re.compile(r"^model_(\d+)\.zip$")


class RunRefused(Exception):
    """A run directory cannot be used as asked; the message names the problem and the fix."""


def checkpoint_name(timesteps: int) -> str:
    """File name of the checkpoint after ``timesteps`` env steps."""
    return f"model_{timesteps}.zip"


def utc_now() -> str:
    """The current time, ISO-8601 in UTC, to the second."""
    return _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat()


# --------------------------------------------------------------------------- atomic files


def write_json_atomic(path: Path, obj: Any) -> None:
    """Write ``obj`` as JSON to a temporary name, flush it to disk, and rename it."""
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w", encoding="utf-8") as f:
        json.dump(obj, f, indent=1, sort_keys=False)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def save_pickle_atomic(obj: Any, path: Path) -> None:
    """Pickle ``obj`` to a temporary name, flush it to disk, and rename it."""
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("wb") as f:
        pickle.dump(obj, f, protocol=pickle.HIGHEST_PROTOCOL)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def save_model_atomic(model: Any, path: Path) -> None:
    """``model.save`` to a temporary ``.zip`` next to ``path``, then rename it."""
    tmp = path.with_name(path.stem + ".tmp.zip")
    model.save(tmp)
    os.replace(tmp, path)


# --------------------------------------------------------------------------- evaluations.csv


def read_evaluations(path: Path) -> list[dict[str, str]]:
    """Rows of an ``evaluations.csv`` (empty if the file does not exist)."""
    if not path.is_file():
        return []
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def append_evaluation(path: Path, row: Mapping[str, float]) -> None:
    """Append one row, writing the header first for a new file; flushed to disk."""
    new = not path.is_file() or path.stat().st_size == 0
    with path.open("a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(row))
        if new:
            writer.writeheader()
        writer.writerow(row)
        f.flush()
        os.fsync(f.fileno())


def truncate_evaluations(path: Path, max_timesteps: int) -> int:
    """Drop the rows after ``max_timesteps``; returns how many were dropped."""
    rows = read_evaluations(path)
    keep = [r for r in rows if int(float(r["timesteps"])) <= max_timesteps]
    if len(keep) == len(rows):
        return 0
    tmp = path.with_suffix(".csv.tmp")
    with tmp.open("w", newline="") as f:
        if rows:
            writer = csv.DictWriter(f, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(keep)
    os.replace(tmp, path)
    return len(rows) - len(keep)


# --------------------------------------------------------------------------- env spec


@dataclass(frozen=True)
class EnvSpec:
    """The env a model was trained on: id, scenario and the kwargs of ``gymnasium.make``."""

    env_id: str
    scenario: str
    agent: str
    sim: dict[str, Any] = field(default_factory=dict)
    """Nested SimParams overrides."""
    reward: dict[str, Any] = field(default_factory=dict)
    """RewardParams overrides."""

    def env_kwargs(self) -> dict[str, Any]:
        """``{"agent", "sim", "reward"}`` as recorded in ``run.json``."""
        return {"agent": self.agent, "sim": self.sim, "reward": self.reward}

    def to_json(self) -> dict[str, Any]:
        """The JSON form stored in the model zip."""
        return {
            "format": RUN_FORMAT,
            "env_id": self.env_id,
            "scenario": self.scenario,
            "env_kwargs": self.env_kwargs(),
        }

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> EnvSpec:
        """Inverse of :meth:`to_json` (also reads a ``run.json``)."""
        kwargs = dict(data.get("env_kwargs") or {})
        return cls(
            env_id=str(data["env_id"]),
            scenario=str(data["scenario"]),
            agent=str(kwargs.get("agent") or data.get("agent") or "agent2"),
            sim=dict(kwargs.get("sim") or {}),
            reward=dict(kwargs.get("reward") or {}),
        )


def read_model_env_spec(path: Path) -> EnvSpec | None:
    """The env spec stored in a model zip, without loading the network; None if absent."""
    try:
        with zipfile.ZipFile(path) as zf:
            data = json.loads(zf.read("data"))
    except (OSError, KeyError, ValueError, zipfile.BadZipFile):
        return None
    spec = data.get(ENV_SPEC_ATTR)
    if not isinstance(spec, Mapping):
        return None
    try:
        return EnvSpec.from_json(spec)
    except (KeyError, TypeError, ValueError):
        return None


# --------------------------------------------------------------------------- run.json


@dataclass
class RunRecord:
    """``run.json``: what a run directory holds (docs/runs.md, "run.json")."""

    env: EnvSpec
    net: str
    seed: int
    total_timesteps: int
    done_timesteps: int = 0
    status: str = "running"
    """``"running"``, ``"finished"`` or ``"interrupted"``."""
    last_checkpoint: str | None = None
    truck_lanes_version: str = ""
    git_commit: str | None = None
    started: str = field(default_factory=utc_now)
    updated: str = field(default_factory=utc_now)
    wall_time_s: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)
    """Optional keys added by other features (e.g. ``replay``, ``safety``), kept as read."""

    def to_json(self) -> dict[str, Any]:
        """The file's content, in the documented key order."""
        return {
            "format": RUN_FORMAT,
            "env_id": self.env.env_id,
            "scenario": self.env.scenario,
            "env_kwargs": self.env.env_kwargs(),
            "agent": self.env.agent,
            "net": self.net,
            "seed": self.seed,
            **self.extra,
            "total_timesteps": self.total_timesteps,
            "done_timesteps": self.done_timesteps,
            "status": self.status,
            "last_checkpoint": self.last_checkpoint,
            "truck_lanes_version": self.truck_lanes_version,
            "git_commit": self.git_commit,
            "started": self.started,
            "updated": self.updated,
            "wall_time_s": round(self.wall_time_s, 1),
        }

    def write(self, run_dir: Path) -> None:
        """Write ``run_dir/run.json`` atomically, stamping ``updated``."""
        self.updated = utc_now()
        write_json_atomic(run_dir / RUN_JSON, self.to_json())

    @classmethod
    def read(cls, run_dir: Path) -> RunRecord | None:
        """``run_dir/run.json``, or None if there is none (or it cannot be read)."""
        path = run_dir / RUN_JSON
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
            known = {f.name for f in dataclasses.fields(cls)} | {
                "format",
                "env_id",
                "scenario",
                "env_kwargs",
                "agent",
            }
            return cls(
                env=EnvSpec.from_json(data),
                net=str(data["net"]),
                seed=int(data["seed"]),
                total_timesteps=int(data["total_timesteps"]),
                done_timesteps=int(data.get("done_timesteps", 0)),
                status=str(data.get("status", "running")),
                last_checkpoint=data.get("last_checkpoint"),
                truck_lanes_version=str(data.get("truck_lanes_version", "")),
                git_commit=data.get("git_commit"),
                started=str(data.get("started", "")),
                updated=str(data.get("updated", "")),
                wall_time_s=float(data.get("wall_time_s", 0.0)),
                extra={k: v for k, v in data.items() if k not in known},
            )
        except (OSError, KeyError, TypeError, ValueError):
            return None


# --------------------------------------------------------------------------- resume point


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
    """Steps 2-4 of the protocol for ``model`` at its ``num_timesteps``."""
    steps = int(model.num_timesteps)
    path = run_dir / checkpoint_name(steps)
    save_model_atomic(model, path)
    if is_best:
        tmp = run_dir / (BEST_MODEL_FILE + ".tmp")
        shutil.copyfile(path, tmp)
        os.replace(tmp, run_dir / BEST_MODEL_FILE)
    buffer_path: Path | None = None
    buffer = getattr(model, "replay_buffer", None)
    if save_replay_buffer and buffer is not None:
        buffer.saved_at_timesteps = steps
        buffer_path = run_dir / REPLAY_BUFFER_FILE
        save_pickle_atomic(buffer, buffer_path)
    point = ResumePoint(steps, path, buffer_path)
    write_checkpoint_record(run_dir, point)
    return point


def _legacy_resume_point(run_dir: Path) -> ResumePoint | None:
    """A run from before ``checkpoint.json``: the buffer names its step."""
    buf = run_dir / REPLAY_BUFFER_FILE
    if not buf.is_file():
        return None
    try:
        with buf.open("rb") as f:
            steps = int(getattr(pickle.load(f), "saved_at_timesteps", -1))
    except Exception:  # a damaged pickle raises anything; the caller falls back
        steps = -1
    if steps < 0:
        return None
    return ResumePoint(steps, run_dir / checkpoint_name(steps), buf)


def model_checkpoints(run_dir: Path) -> list[tuple[int, Path]]:
    """``(steps, path)`` of every ``model_<steps>.zip``, newest first."""
    found = [
        (int(m.group(1)), p)
        for p in run_dir.glob("model_*.zip")
        if (m := _MODEL_STEPS.match(p.name)) and p.is_file()
    ]
    return sorted(found, reverse=True)


def find_resume_point(run_dir: Path) -> ResumePoint | None:
    """The newest checkpoint that the record (or, for old runs, the buffer) names.

    Falls back to the newest ``model_<N>.zip`` without a buffer when neither names one
    (a run with ``eval.save_replay_buffer=false`` from before the record). None when the
    run has no checkpoint at all.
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
    legacy = _legacy_resume_point(run_dir)
    if legacy is not None:
        return legacy
    models = model_checkpoints(run_dir)
    if models:
        return ResumePoint(models[0][0], models[0][1], None)
    return None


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
            + ("" if buf is not None else " (the run saved none: eval.save_replay_buffer=false)")
        )
    return LoadedCheckpoint(model, used, buffer_loaded, notes)


# --------------------------------------------------------------------------- config diff


def flatten(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}``; lists and scalars are leaves."""
    out: dict[str, Any] = {}
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping) and value:
            out.update(flatten(value, name + "."))
        else:
            out[name] = dict(value) if isinstance(value, Mapping) else value
    return out


def config_differences(
    old: Mapping[str, Any],
    new: Mapping[str, Any],
    defaults: Mapping[str, Any],
    ignore: tuple[str, ...] = (),
) -> list[str]:
    """``key: old -> new`` for each flattened key whose value differs.

    A key missing on one side takes its value from ``defaults`` (so a config written before a
    field existed matches one that leaves the field at its default). Keys equal to an entry
    of ``ignore``, or below one, are not compared.
    """
    a, b, d = flatten(old), flatten(new), flatten(defaults)
    out = []
    for key in sorted(set(a) | set(b)):
        if any(key == i or key.startswith(i + ".") for i in ignore):
            continue
        va, vb = a.get(key, d.get(key)), b.get(key, d.get(key))
        if isinstance(va, int | float) and isinstance(vb, int | float):
            if float(va) == float(vb):
                continue
        elif va == vb:
            continue
        out.append(f"{key}: {va!r} -> {vb!r}")
    return out


def nearest(name: str, choices: list[str]) -> str | None:
    """The closest of ``choices`` to ``name``, or None if none is close."""
    close = difflib.get_close_matches(name, choices, n=1, cutoff=0.5)
    return close[0] if close else None


# --------------------------------------------------------------------------- lock


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class RunLock:
    """``run.lock``: one process per run directory; a lock of a dead process is stale.

    The file holds the owner's host and pid. On the same host, a pid that no longer runs
    means the owner was killed: the lock is taken over, and :attr:`stale_owner` says whose
    it was. On another host the owner cannot be checked, so the lock is refused with the
    file to delete.
    """

    def __init__(self, run_dir: Path) -> None:
        self.path = run_dir / LOCK_FILE
        self.stale_owner: str | None = None
        self._held = False

    def _owner(self) -> dict[str, Any]:
        try:
            data = json.loads(self.path.read_text(encoding="utf-8"))
            return data if isinstance(data, dict) else {}
        except (OSError, ValueError):
            return {}

    def acquire(self) -> RunLock:
        """Take the lock.

        Raises:
            RunRefused: another live process (or a process on another host) holds it.
        """
        me = {"host": socket.gethostname(), "pid": os.getpid(), "since": utc_now()}
        for _ in range(3):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                owner = self._owner()
                host, pid = owner.get("host"), owner.get("pid")
                if host == me["host"] and isinstance(pid, int) and pid != me["pid"]:
                    if _pid_alive(pid):
                        raise RunRefused(
                            f"{self.path.parent} is in use by process {pid} (since "
                            f"{owner.get('since', '?')}): wait for it to end, or stop it, "
                            "or choose another seed or hydra.run.dir"
                        ) from None
                    self.stale_owner = f"process {pid} on {host}, which no longer runs"
                    self.path.unlink(missing_ok=True)
                    continue
                if not owner:
                    # Empty or half-written: its writer died between create and write.
                    self.stale_owner = "an unreadable lock file"
                    self.path.unlink(missing_ok=True)
                    continue
                raise RunRefused(
                    f"{self.path.parent} is locked by process {pid} on host {host}: if no "
                    f"such process runs any more, delete {self.path} and retry"
                ) from None
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                json.dump(me, f)
            self._held = True
            return self
        raise RunRefused(f"could not take the lock {self.path}")

    def release(self) -> None:
        """Remove the lock file if this process holds it."""
        if self._held:
            owner = self._owner()
            if owner.get("pid") == os.getpid():
                self.path.unlink(missing_ok=True)
            self._held = False

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()


def snapshot(run_dir: Path) -> Iterator[tuple[str, bytes]]:
    """``(relative path, content)`` of every file below ``run_dir`` (for tests and checks)."""
    for p in sorted(run_dir.rglob("*")):
        if p.is_file():
            yield str(p.relative_to(run_dir)), p.read_bytes()


# --------------------------------------------------------------------------- a model's env


def _spec_from_hydra_config(run_dir: Path) -> EnvSpec | None:
    import yaml

    path = run_dir / ".hydra" / "config.yaml"
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError):
        return None
    if not isinstance(data, Mapping):
        return None
    env, agent = data.get("env") or {}, data.get("agent") or {}
    try:
        return EnvSpec(
            env_id=str(env["id"]),
            scenario=str(env["name"]),
            agent=str(agent["name"]),
            sim=dict(env.get("sim") or {}),
            reward=dict(env.get("reward") or {}),
        )
    except (KeyError, TypeError):
        return None


def model_env_spec(model_path: Path) -> tuple[EnvSpec, str] | None:
    """The env a model was trained on, and where that was read.

    In this order: the spec inside the zip (:data:`ENV_SPEC_ATTR`), ``run.json`` beside it,
    ``.hydra/config.yaml`` beside it (runs from before 0.3). None when none of them says.
    """
    spec = read_model_env_spec(model_path)
    if spec is not None:
        return spec, f"the model zip {model_path.name}"
    record = RunRecord.read(model_path.parent)
    if record is not None:
        return record.env, f"{model_path.parent / RUN_JSON}"
    spec = _spec_from_hydra_config(model_path.parent)
    if spec is not None:
        return spec, f"{model_path.parent / '.hydra' / 'config.yaml'}"
    return None
