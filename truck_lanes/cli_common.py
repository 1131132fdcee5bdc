"""Shared pieces of the command lines (``run``, ``evaluate``, ``render``).

Errors (docs/runs.md, "Errors"): a user error (a config typo, a bad value, a missing file, a
run directory that refuses) prints one line ``error: ...`` naming the problem and the fix and
exits with status 2. What counts is decided by type (:func:`is_user_error`): a
:class:`~truck_lanes.sim.validation.UserError`, a run directory's ``RunRefused``, and Hydra's
and OmegaConf's composition errors. ``--debug`` or ``HYDRA_FULL_ERROR=1`` shows the full trace
instead. Anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import ast
import dataclasses
import difflib
import inspect
import itertools
import os
import sys
import textwrap
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from truck_lanes.envs import SCENARIOS
from truck_lanes.envs.policies import SCRIPTED, Policy, make_policy
from truck_lanes.envs.safety import MODES
from truck_lanes.envs.truck_env import VARIANTS
from truck_lanes.sim.validation import MissingFileError, ParamError, UserError, check_choice

__all__ = ["MissingFileError", "UserError"]  # re-exported for the CLIs

EXIT_USER_ERROR = 2
"""Exit status of a user error (as argparse uses)."""
EXIT_INTERRUPTED = 130
"""Exit status after Ctrl-C (128 + SIGINT)."""


def build_policy(
    spec: str,
    scenario: str,
    agent: str | None = None,
    seed: int = 0,
    uncertainty: str | None = None,
    threshold: float = 0.02,
) -> Policy:
    """``reference``, ``stay``, ``random``, ``scripted``, or a path to a model ``.zip``.

    ``uncertainty`` (``mean`` or ``cv``, with ``threshold``) chooses an ensemble model's
    rule (docs/ensemble.md); it is refused for anything else.

    Raises:
        MissingFileError: A model path that does not exist.
        UserError: An unknown policy name, naming the allowed ones; an empty one, a folder,
            or a damaged model file.
    """
    check_policy(spec)
    if is_model_path(spec):
        from truck_lanes.agents.policy import load_policy  # lazy: torch, SB3

        return load_policy(spec, uncertainty=uncertainty, threshold=threshold)
    if uncertainty is not None:
        raise ParamError(
            f"uncertainty={uncertainty!r} needs an ensemble model (policy=<ensemble .zip>), "
            f"not policy={spec}"
        )
    return make_policy(spec, scenario, agent, seed=seed)


def check_variant(scenario: str, variant: str) -> None:
    """Refuse a variant that the scenario lacks.

    Raises:
        ParamError: naming the variant and the scenario's allowed ones.
    """
    if variant not in VARIANTS[scenario]:
        raise ParamError(
            f"variant={variant!r} is not allowed for env={scenario}: choose one of "
            f"{', '.join(VARIANTS[scenario])}"
        )


def check_safety(scenario: str, safety: str) -> None:
    """Refuse a ``safety=`` value that is unknown, or that the scenario has no layer for.

    Raises:
        ParamError: an unknown value, naming the allowed ones.
        UserError: a layer at the crossing.
    """
    check_choice("safety", safety, MODES)
    if safety != "off" and scenario == "crossing":
        raise UserError(
            f"safety={safety} is not available for env=crossing: the safety layer's checks are "
            "the highway's and the overtaking case's (docs/safety.md); use safety=off"
        )


def is_model_path(spec: str) -> bool:
    """Whether ``policy=spec`` names a model file rather than a scripted policy."""
    return bool(spec) and spec not in SCRIPTED and (spec.endswith(".zip") or Path(spec).exists())


def check_policy(spec: str) -> None:
    """Fail now on a ``policy=`` that is empty, a folder, missing or a damaged model file.

    Raises:
        UserError: naming what was given and what to give instead.
        MissingFileError: a ``.zip`` path that does not exist.
    """
    allowed = f"{', '.join(SCRIPTED)} or a path to a trained model (.zip)"
    if not spec.strip():
        raise UserError(f"policy={spec!r} is empty: choose one of {allowed}")
    path = Path(spec)
    if spec in SCRIPTED:
        return
    if path.is_dir():
        models = sorted(p.name for p in path.glob("*.zip"))
        held = f"it holds {', '.join(models)}" if models else "it holds no model .zip file"
        raise UserError(f"policy={spec!r} is a folder ({held}); name a model file in it")
    if not is_model_path(spec):
        return  # a name: make_policy names the allowed ones
    if not path.is_file():
        raise MissingFileError(f"policy checkpoint not found: {spec}")
    problem = damaged_zip(path)
    if problem:
        raise UserError(f"{spec} is damaged ({problem}); use another checkpoint of the run")


def damaged_zip(path: Path) -> str | None:
    """What is wrong with the model zip ``path``, or None when it reads whole.

    Reads every member (CRC-checked) without loading the network, so that a truncated or
    corrupted file is named once, before any note about what it records.
    """
    import zipfile

    try:
        with zipfile.ZipFile(path) as zf:
            bad = zf.testzip()
            names = set(zf.namelist())
    except (zipfile.BadZipFile, OSError, EOFError) as exc:
        return f"not a readable zip file: {exc}"
    if bad is not None:
        return f"its member {bad} fails its checksum"
    missing = [n for n in ("data", "policy.pth") if n not in names]
    if missing:
        return f"{' and '.join(missing)} missing: truncated, or not an SB3 model"
    return None


def check_env_name(env: str | None) -> None:
    """``env=`` of evaluate and render: None (the model's, else highway) or a scenario.

    Raises:
        ParamError: another name, naming the scenarios.
    """
    if env is not None:
        check_choice("env", env, SCENARIOS)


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


# --------------------------------------------------------------------------- appended keys


def unknown_keys(cfg: DictConfig) -> Iterator[tuple[str, list[str]]]:
    """``(dotted key, valid keys beside it)`` for each key that the schema lacks.

    Hydra's ``+key=value`` appends a key even to a structured config; this walks every node
    whose type is a dataclass and reports the keys that are no field of it.
    """

    def walk(node: DictConfig, prefix: str) -> Iterator[tuple[str, list[str]]]:
        typ = OmegaConf.get_type(node)
        if typ is None or not dataclasses.is_dataclass(typ):
            return
        fields = [f.name for f in dataclasses.fields(typ)]
        for key in node.keys():
            key = str(key)
            if key not in fields:
                yield _leaf(node, key, prefix), [prefix + f for f in fields]
                continue
            child = node._get_node(key)
            if isinstance(child, DictConfig) and not child._is_none():
                yield from walk(child, f"{prefix}{key}.")

    yield from walk(cfg, "")


def _leaf(node: DictConfig, key: str, prefix: str) -> str:
    """The dotted key that ``+a.b=1`` appended: ``a.b``, not its first part ``a``."""
    path, child = prefix + key, node._get_node(key)
    while isinstance(child, DictConfig) and not child._is_none() and len(child) == 1:
        sub = str(next(iter(child.keys())))
        path, child = f"{path}.{sub}", child._get_node(sub)
    return path


def check_known_keys(cfg: DictConfig) -> None:
    """Fail on the first appended key that the schema lacks, naming the nearest valid one.

    Raises:
        UserError: naming the key and its nearest valid neighbour.
    """
    for key, valid in unknown_keys(cfg):
        head = ".".join(key.split(".")[: len(valid[0].split("."))]) if valid else key
        close = difflib.get_close_matches(head, valid, n=1, cutoff=0.5)
        hint = f"did you mean {close[0]}?" if close else "valid keys here: " + ", ".join(valid)
        raise UserError(f"unknown key {key} (appended with +{key}=...): {hint}")


# --------------------------------------------------------------------------- schemas


def open_mappings(node: DictConfig) -> DictConfig:
    """``node`` with every ``dict[str, Any]`` field open to new keys; returns ``node``.

    Hydra sets the struct flag on the whole composed config, which also closes a free-form
    mapping such as ``env.sim``: ``env.sim={idm: {T: 1.2}}`` would fail with "Key 'idm' is
    not in struct". A flag set on the node itself wins over the inherited one, so these
    mappings take any key while the dataclass fields around them still reject typos; the
    keys inside are checked by the parameter dataclasses (``make_sim_params``).
    """
    import typing

    for key in node.keys():
        child = node._get_node(str(key))
        if not isinstance(child, DictConfig):
            continue
        if typing.get_origin(child._metadata.ref_type) is dict:
            child._set_flag("struct", False)
        elif dataclasses.is_dataclass(OmegaConf.get_type(child)):
            open_mappings(child)
    return node


def store_schema(name: str, schema: type) -> None:
    """Register ``schema`` in Hydra's ConfigStore as ``name``, its mappings open (above)."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name=name, node=open_mappings(OmegaConf.structured(schema)))


# --------------------------------------------------------------------------- help


def field_docs(cls: type) -> dict[str, str]:
    """The attribute docstrings of a dataclass (the string literal under each field)."""
    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    except (OSError, TypeError, SyntaxError):
        return {}
    body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
    docs: dict[str, str] = {}
    for a, b in itertools.pairwise(body):
        if (
            isinstance(a, ast.AnnAssign)
            and isinstance(a.target, ast.Name)
            and isinstance(b, ast.Expr)
            and isinstance(b.value, ast.Constant)
            and isinstance(b.value.value, str)
        ):
            docs[a.target.id] = " ".join(b.value.value.split())
    return docs


def _default_of(f: dataclasses.Field[Any]) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return "???"


def describe_fields(cls: type, prefix: str = "", skip: tuple[str, ...] = ()) -> list[str]:
    """One help line per field of ``cls`` (recursing into nested dataclasses)."""
    docs = field_docs(cls)
    lines = []
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        value = _default_of(f)
        if dataclasses.is_dataclass(value):
            lines.append(
                f"  {prefix}{f.name}.*: {(inspect.getdoc(type(value)) or '').splitlines()[0]}"
            )
            lines.extend(describe_fields(type(value), f"{prefix}{f.name}.", skip))
            continue
        doc = docs.get(f.name, "")
        lines.append(f"    {prefix}{f.name}={value!r}" + (f"  {doc}" if doc else ""))
    return lines


def fields_help(doc: str | None, schema: type) -> str:
    """``--help`` of a one-config CLI: its module docstring, then every field with its meaning."""
    return (
        (doc or "").strip()
        + "\n\nFields (key=default  meaning):\n"
        + "\n".join(describe_fields(schema, skip=("defaults", "hydra")))
        + "\n\n--debug (or HYDRA_FULL_ERROR=1) shows the full trace of an error."
    )


def quiet_cli(
    config_name: str, schema: type, body: Callable[[Any], object], doc: str | None
) -> Callable[[], None]:
    """The entry point of a CLI made of one schema and no run folder (evaluate, render).

    Registers ``schema`` as ``config_name``; the returned ``main()`` parses the command line
    with Hydra, rejects appended keys, calls ``body(cfg)`` and reports user errors on one
    line; ``--help`` prints :func:`fields_help` of ``doc``.
    """
    import hydra

    store_schema(config_name, schema)

    @hydra.main(version_base="1.3", config_path=None, config_name=config_name)
    def _hydra_main(cfg: DictConfig) -> None:
        def task() -> None:
            check_known_keys(cfg)
            body(cfg)

        report_user_errors(task)

    def main() -> None:
        cli_main(_hydra_main, lambda: fields_help(doc, schema))

    return main


# --------------------------------------------------------------------------- errors


def is_user_error(exc: BaseException) -> bool:
    """Whether ``exc`` is an input the user can fix (one line), not a bug (a traceback).

    By type only: a :class:`UserError` (every bad value, missing or damaged file the code
    checks), a run directory's ``RunRefused``, or an error of Hydra's or OmegaConf's
    composition (a typo, a wrong type). A plain ``ValueError`` or ``OSError`` is a bug.
    """
    from hydra.errors import HydraException

    return isinstance(exc, UserError | OmegaConfBaseException | HydraException)


def one_line(exc: BaseException) -> str:
    """The message of ``exc`` (and of its cause, for Hydra's wrappers) on one line."""
    parts: list[str] = []
    seen: set[int] = set()
    e: BaseException | None = exc
    while e is not None and id(e) not in seen and len(parts) < 3:
        seen.add(id(e))
        text = str(e).strip()
        first = text.splitlines()[0].strip() if text else type(e).__name__
        # A cause that a message already quotes is said once.
        if first and not any(first in p for p in parts):
            parts.append(first)
        e = e.__cause__
    msg = ": ".join(parts)
    if isinstance(exc, OmegaConfBaseException) or isinstance(exc.__cause__, OmegaConfBaseException):
        msg += " (see --help)"
    return msg


def debug_requested() -> bool:
    """``--debug`` on the command line or ``HYDRA_FULL_ERROR=1`` in the environment."""
    return "--debug" in sys.argv[1:] or os.environ.get("HYDRA_FULL_ERROR", "") == "1"


def report_user_errors(fn: Callable[[], Any]) -> Any:
    """Call ``fn``; a user error becomes one line on stderr and exit status 2.

    Used inside a Hydra task (where Hydra would add lines of its own) and around the whole
    command line (composition errors).
    """
    if _DEBUG[0]:
        return fn()
    try:
        return fn()
    except Exception as exc:
        if not is_user_error(exc):
            raise
        print(f"error: {one_line(exc)}", file=sys.stderr, flush=True)
        raise SystemExit(EXIT_USER_ERROR) from None


_DEBUG = [False]


def cli_main(app: Callable[[], Any], help_text: Callable[[], str] | None = None) -> None:
    """Run a ``@hydra.main`` app with one-line user errors (see the module docstring).

    Args:
        app: the decorated Hydra entry point.
        help_text: prints this for ``--help``/``-h`` instead of Hydra's generic page.
    """
    _DEBUG[0] = debug_requested()
    sys.argv = [a for a in sys.argv if a != "--debug"]
    if help_text is not None and any(a in ("--help", "-h") for a in sys.argv[1:]):
        print(help_text())
        return
    # Hydra then re-raises instead of printing its own, longer report; this decides.
    previous = os.environ.get("HYDRA_FULL_ERROR")
    os.environ["HYDRA_FULL_ERROR"] = "1"
    try:
        report_user_errors(app)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        raise SystemExit(EXIT_INTERRUPTED) from None
    finally:
        if previous is None:
            os.environ.pop("HYDRA_FULL_ERROR", None)
        else:
            os.environ["HYDRA_FULL_ERROR"] = previous


# --------------------------------------------------------------------------- the model's env


def plain(value: Any) -> Any:
    """A DictConfig/ListConfig as plain Python containers; anything else unchanged."""
    if OmegaConf.is_config(value):
        return OmegaConf.to_container(value, resolve=True)
    return value


def deep_merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """``base`` with ``over``'s entries, nested mappings merged key by key."""
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = value
    return out


VIEW_FIELDS = ("obs_range", "obs_lane_flags", "obs_speed", "scenario.ego_max_speed")
"""What a trained network's input depends on besides the agent: Δs_max, the lane whose
neighbours s2/s3 report, and the two speeds that normalise Δv and the ego speed."""


def _view(scenario: str, sim: dict[str, Any]) -> dict[str, Any]:
    from truck_lanes.envs.truck_env import make_sim_params

    p = make_sim_params(scenario, sim)
    return {
        "obs_range": p.obs_range,
        "obs_lane_flags": p.obs_lane_flags,
        "obs_speed": p.obs_speed,
        "scenario.ego_max_speed": p.scenario.ego_max_speed,
    }


def resolve_env(
    policy: str,
    env: str | None,
    agent: str | None,
    sim: Any,
    force: bool,
    printer: Callable[[str], None] = print,
) -> tuple[str, dict[str, Any]]:
    """The scenario and sim overrides to run ``policy`` on, by default its training env.

    For a model, the env it was trained on comes from the model zip, else ``run.json`` or
    ``.hydra/config.yaml`` beside it; ``env=`` and ``sim=`` apply on top. A model that
    records none of them needs ``env=``. A change to what
    the network sees (:data:`VIEW_FIELDS`) is refused, with the difference named, unless
    ``force``; another ``agent`` is always refused (the network has its action count).

    Raises:
        UserError: such a change without ``force``, another agent, or a model without a
            recorded env and no ``env=``.
    """
    over = plain(sim) or {}
    if not isinstance(over, dict):
        raise UserError(f"sim={over!r} must be a mapping of SimParams fields, e.g. {{dt: 0.05}}")
    check_policy(policy)
    if not is_model_path(policy):
        return env or "highway", over
    from truck_lanes.agents.run_dir import model_env_spec  # lazy: torch, SB3

    found = model_env_spec(Path(policy))
    if found is None:
        if not Path(policy).is_file():
            raise MissingFileError(f"policy checkpoint not found: {policy}")
        if env is None:
            # Guessing the highway would evaluate an overtaking model on the wrong road.
            raise UserError(
                f"{policy} does not record its training env (no spec in the zip, no run.json "
                f"or .hydra/config.yaml beside it): name it with env= (one of "
                f"{', '.join(SCENARIOS)})"
            )
        printer(f"note: {policy} does not record its training env; using env={env}")
        return env, over
    spec, source = found
    if agent is not None and agent != spec.agent:
        raise UserError(
            f"agent={agent!r} but {policy} was trained as {spec.agent} (from {source}); "
            "leave agent unset for a model"
        )
    scenario = env or spec.scenario
    merged = deep_merge(spec.sim, over)
    trained, now = _view(spec.scenario, spec.sim), _view(scenario, merged)
    changes = [f"{k} {trained[k]!r} -> {now[k]!r}" for k in VIEW_FIELDS if trained[k] != now[k]]
    described = f"{spec.scenario} ({spec.env_id}), {spec.agent}, sim {spec.sim or '{}'}"
    if changes and not force:
        raise UserError(
            f"{policy} was trained on {described} (from {source}); this run changes what "
            f"it sees: {', '.join(changes)}. Pass force=true to run it anyway"
        )
    printer(f"env of {Path(policy).name}: {described}, from {source}")
    if changes:
        printer(f"warning: force=true: the model sees {', '.join(changes)}")
    if scenario != spec.scenario or over:
        printer(f"running on {scenario} with sim {merged or '{}'}")
    return scenario, merged


# --------------------------------------------------------------------------- output files


def check_writable_file(path: Path, what: str) -> None:
    """Fail now, not after the work, if ``path`` cannot be written; creates no folder.

    Raises:
        UserError: the folder is missing or not writable, naming it.
    """
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise UserError(
            f"{what}={str(path)!r}: the folder {parent} does not exist; create it first"
        )
    import tempfile

    try:
        with tempfile.NamedTemporaryFile(dir=parent, prefix=".probe-", delete=True):
            pass
    except OSError as exc:
        raise UserError(
            f"{what}={str(path)!r}: cannot write in {parent} ({exc.strerror or exc})"
        ) from None
    if path.is_dir():
        raise UserError(f"{what}={str(path)!r} is a folder; name a file")


def numba_cache_is_cold() -> bool:
    """Whether the simulator's kernels are not yet in numba's on-disk cache."""
    from truck_lanes import sim

    env_dir = os.environ.get("NUMBA_CACHE_DIR")
    where = Path(env_dir) if env_dir else Path(sim.__file__).parent / "__pycache__"
    return not any(where.rglob("core.advance*.nbi")) if where.is_dir() else True


def announce_compile(printer: Callable[[str], None] = print) -> None:
    """Say that numba compiles the simulator before the silent first-use stall."""
    if numba_cache_is_cold():
        printer(
            "compiling the simulator, once (numba caches it for later runs; how long it"
            ' takes: docs/simulator.md, "Speed")'
        )
