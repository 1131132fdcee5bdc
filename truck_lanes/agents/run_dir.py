"""A run directory: its files, its records, its models' env spec and its lock (docs/runs.md).

The file names; ``run.json`` (:class:`RunRecord`) and ``evaluations.csv``; the env spec that
each model carries (:class:`EnvSpec`); ``run.lock`` (:class:`RunLock`); and the atomic writes
they all use, which name the file that failed. The checkpoint protocol built on these is
:mod:`truck_lanes.agents.checkpoints`.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import datetime as _dt
import errno
import json
import os
import pickle
import socket
import zipfile
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from truck_lanes.sim.validation import UserError

EVAL_CSV = "evaluations.csv"
REPLAY_BUFFER_FILE = "replay_buffer.pkl"
BEST_MODEL_FILE = "best_model.zip"
FINAL_MODEL_FILE = "final_model.zip"
CHECKPOINT_FILE = "checkpoint.json"
RUN_JSON = "run.json"
LOCK_FILE = "run.lock"
HYDRA_CONFIG = Path(".hydra") / "config.yaml"
"""The run's config, as Hydra writes it (``train_run`` writes it too, without Hydra)."""
RUN_FORMAT = 1
"""Version of the ``run.json`` and ``checkpoint.json`` formats."""

ENV_SPEC_ATTR = "truck_lanes_env"
"""Attribute of a saved model (a JSON entry of the zip's ``data``) that holds the env spec:
``{"env_id", "scenario", "env_kwargs": {"agent", "sim", "reward"}}``. It survives a plain
``stable_baselines3.DQN.load``."""


class RunRefused(UserError):
    """A run directory cannot be used as asked; the message names the problem and the fix."""


class RunWriteFailed(RunRefused):
    """A file of the run could not be written (a full disk, an unwritable folder).

    The message names the file and what to do; nothing half-written is left behind. It is
    raised with the ``OSError`` as its context, not its cause, so that the one-line error
    does not repeat the reason, while ``--debug`` still shows both traces.
    """

    def __init__(self, path: Path, exc: OSError) -> None:
        self.path = path
        reason = exc.strerror or str(exc) or type(exc).__name__
        if exc.errno in (errno.ENOSPC, errno.EDQUOT):
            fix = f"free space on the disk that holds {path.parent}"
        elif exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
            fix = f"make {path.parent} writable"
        else:
            fix = f"check that {path.parent} can be written"
        super().__init__(f"cannot write {path} ({reason}): {fix}, then resume the run")


def utc_now() -> str:
    """The current time, ISO-8601 in UTC, to the second."""
    return _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat()


# --------------------------------------------------------------------------- atomic files


@contextlib.contextmanager
def atomic_target(path: Path, tmp_name: str | None = None) -> Iterator[Path]:
    """A temporary name beside ``path`` to write to; renamed to ``path`` when the block ends.

    If the block fails, the temporary file is removed, so a full disk or a kill leaves
    ``path`` as it was and no partial file. An ``OSError`` becomes :class:`RunWriteFailed`
    naming ``path``.

    Args:
        path: the file to write.
        tmp_name: the temporary file's name (default ``<name>.tmp``).
    """
    tmp = path.with_name(tmp_name or path.name + ".tmp")
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
        if isinstance(exc, OSError):
            raise RunWriteFailed(path, exc)  # noqa: B904  (see RunWriteFailed)
        raise


def write_json_atomic(path: Path, obj: Any) -> None:
    """Write ``obj`` as JSON to a temporary name, flush it to disk, and rename it."""
    with atomic_target(path) as tmp, tmp.open("w", encoding="utf-8") as f:
        json.dump(obj, f, indent=1, sort_keys=False)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())


def save_pickle_atomic(obj: Any, path: Path) -> None:
    """Pickle ``obj`` to a temporary name, flush it to disk, and rename it."""
    with atomic_target(path) as tmp, tmp.open("wb") as f:
        pickle.dump(obj, f, protocol=pickle.HIGHEST_PROTOCOL)
        f.flush()
        os.fsync(f.fileno())


def save_model_atomic(model: Any, path: Path) -> None:
    """``model.save`` to a temporary ``.zip`` next to ``path``, then rename it."""
    # SB3 appends ".zip" to a name without it, so the temporary name keeps the suffix.
    with atomic_target(path, path.stem + ".tmp.zip") as tmp:
        model.save(tmp)


# --------------------------------------------------------------------------- evaluations.csv


def read_evaluations(path: Path) -> list[dict[str, str]]:
    """Rows of an ``evaluations.csv`` (empty if the file does not exist)."""
    if not path.is_file():
        return []
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def append_evaluation(path: Path, row: Mapping[str, float]) -> None:
    """Append one row, writing the header first for a new file; flushed to disk.

    Raises:
        RunWriteFailed: the row could not be written; the file is cut back to its rows
            before, so no partial row is left.
    """
    new = not path.is_file() or path.stat().st_size == 0
    size = 0 if new else path.stat().st_size
    try:
        with path.open("a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(row))
            if new:
                writer.writeheader()
            writer.writerow(row)
            f.flush()
            os.fsync(f.fileno())
    except OSError as exc:
        with contextlib.suppress(OSError):
            if path.is_file():
                os.truncate(path, size)
        raise RunWriteFailed(path, exc)  # noqa: B904  (see RunWriteFailed)


def truncate_evaluations(path: Path, max_timesteps: int) -> int:
    """Drop the rows after ``max_timesteps``; returns how many were dropped."""
    rows = read_evaluations(path)
    keep = [r for r in rows if int(float(r["timesteps"])) <= max_timesteps]
    if len(keep) == len(rows):
        return 0
    with atomic_target(path) as tmp, tmp.open("w", newline="") as f:
        if rows:
            writer = csv.DictWriter(f, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(keep)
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
                # In a folder made unwritable meanwhile, the lock stays; it is stale once
                # this process ends, and the error that ends it is the one to report.
                with contextlib.suppress(OSError):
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

    path = run_dir / HYDRA_CONFIG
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


def recorded_env_spec(run_dir: Path) -> tuple[EnvSpec, str] | None:
    """The env of the run in ``run_dir`` and the file it was read from.

    ``run.json``, else ``.hydra/config.yaml`` (runs from before 0.3). None when neither says.
    """
    record = RunRecord.read(run_dir)
    if record is not None:
        return record.env, str(run_dir / RUN_JSON)
    spec = _spec_from_hydra_config(run_dir)
    if spec is not None:
        return spec, str(run_dir / HYDRA_CONFIG)
    return None


def model_env_spec(model_path: Path) -> tuple[EnvSpec, str] | None:
    """The env a model was trained on, and where that was read.

    The spec inside the zip (:data:`ENV_SPEC_ATTR`), else the run record beside it
    (:func:`recorded_env_spec`). None when none of them says.
    """
    spec = read_model_env_spec(model_path)
    if spec is not None:
        return spec, f"the model zip {model_path.name}"
    return recorded_env_spec(model_path.parent)
