"""Write each committed model's env spec into its zip, from the run record beside it.

Usage (from the repository root)::

    python -m experiments.stamp_env_spec [ROOT ...] [--check]

Every ``*.zip`` below each ``ROOT`` (default ``results``) gets the entry
``truck_lanes_env`` of SB3's ``data`` (docs/runs.md, "run.json"), taken from the
``run.json`` beside it, else its ``.hydra/config.yaml``. Only the ``data`` member is
rewritten: every other member (the weights, the optimizer state) is copied byte for byte,
which the script checks before it replaces a file. A zip that already carries the same spec
is left as it is; one that carries another spec than its record, or that has no record, is
an error. ``--check`` changes nothing and exits with status 1 if any zip lacks its spec.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

from truck_lanes.agents import (
    ENV_SPEC_ATTR,
    EnvSpec,
    read_model_env_spec,
    recorded_env_spec,
)

DATA = "data"
"""The zip member in which SB3 keeps a model's attributes as JSON."""


def rewrite_data(path: Path, change: Callable[[dict[str, Any]], dict[str, Any]]) -> None:
    """Replace ``path``'s ``data`` JSON by ``change(data)``; the other members stay as they are.

    Each member keeps its name, order, date and compression; SB3's ``indent=4`` layout is
    kept for ``data``.

    Raises:
        RuntimeError: a member other than ``data`` would change (the file is left alone).
    """
    tmp = path.with_name(path.name + ".tmp")
    with zipfile.ZipFile(path) as src:
        members = [(info, src.read(info)) for info in src.infolist()]
    try:
        with zipfile.ZipFile(tmp, "w") as dst:
            for info, content in members:
                if info.filename == DATA:
                    content = json.dumps(change(json.loads(content)), indent=4).encode()
                dst.writestr(info, content, compress_type=info.compress_type)
        with zipfile.ZipFile(tmp) as new:
            for info, content in members:
                if info.filename != DATA and new.read(info.filename) != content:
                    raise RuntimeError(f"{path}: member {info.filename} would change")
            if [i.filename for i in new.infolist()] != [i.filename for i, _ in members]:
                raise RuntimeError(f"{path}: the members would change")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def stamp(path: Path, spec: EnvSpec) -> None:
    """Write ``spec`` into the model zip ``path`` (only its ``data`` member changes)."""
    rewrite_data(path, lambda data: {**data, ENV_SPEC_ATTR: spec.to_json()})


def stamp_all(roots: list[Path], check: bool = False) -> list[str]:
    """Stamp (or, with ``check``, inspect) every model zip below ``roots``.

    Returns:
        One line per zip: ``ok``, ``stamped``, or what is wrong (``MISSING``, ``DIFFERS``,
        ``NO RECORD``).
    """
    lines = []
    for path in sorted(p for root in roots for p in root.rglob("*.zip")):
        recorded = recorded_env_spec(path.parent)
        stored = read_model_env_spec(path)
        if recorded is None:
            lines.append(f"NO RECORD {path}: no run.json or .hydra/config.yaml beside it")
        elif stored == recorded[0]:
            lines.append(f"ok        {path}")
        elif stored is not None:
            lines.append(f"DIFFERS   {path}: the zip says {stored}, {recorded[1]} {recorded[0]}")
        elif check:
            lines.append(f"MISSING   {path}")
        else:
            stamp(path, recorded[0])
            lines.append(f"stamped   {path} from {recorded[1]}")
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("roots", nargs="*", type=Path, default=[Path("results")])
    ap.add_argument("--check", action="store_true", help="change nothing; fail if a spec lacks")
    args = ap.parse_args()
    lines = stamp_all(args.roots, check=args.check)
    print("\n".join(lines))
    bad = [ln for ln in lines if not ln.startswith(("ok", "stamped"))]
    print(f"{len(lines) - len(bad)} of {len(lines)} model zips carry their env spec")
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()
