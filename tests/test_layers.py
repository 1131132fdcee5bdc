"""The layers import one way: sim <- envs <- agents <- CLIs (the only Hydra importers)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

FORBIDDEN = {
    # The package root imports gymnasium to register the envs, nothing else.
    "truck_lanes.sim": ["torch", "stable_baselines3", "hydra", "truck_lanes.envs", "PIL"],
    "truck_lanes.envs": [
        "torch",
        "stable_baselines3",
        "hydra",
        "truck_lanes.agents",
        "matplotlib",
        "PIL",
    ],
    "truck_lanes": ["torch", "stable_baselines3", "hydra", "matplotlib"],
    "truck_lanes.agents": ["hydra", "truck_lanes.run", "matplotlib"],
}


@pytest.mark.parametrize("module", sorted(FORBIDDEN))
def test_layer_imports_nothing_above_it(module: str) -> None:
    code = (
        f"import sys, {module}; bad = [m for m in {FORBIDDEN[module]!r} "
        "if m in sys.modules]; print(','.join(bad))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout.strip()
    assert out == "", f"{module} imports {out}"


def test_sim_sources_import_only_numpy_numba_and_the_standard_library() -> None:
    import ast
    from pathlib import Path

    import truck_lanes.sim

    allowed = {
        "numpy",
        "numba",
        "math",
        "dataclasses",
        "typing",
        "collections",
        "__future__",
        "functools",
        "hashlib",
        "logging",
        "pathlib",
        "truck_lanes",
    }
    for path in Path(truck_lanes.sim.__file__).parent.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module]
            for name in names:
                assert name.split(".")[0] in allowed, f"{path.name} imports {name}"
                if name.startswith("truck_lanes"):
                    assert name.startswith("truck_lanes.sim"), f"{path.name} imports {name}"


def test_every_config_folder_ships_with_the_package() -> None:
    # A plain `pip install .` installs only the packages pyproject.toml lists: a conf/ folder
    # missing there is a config group that an installed truck_lanes cannot compose.
    tomllib = pytest.importorskip("tomllib")  # Python 3.11+

    listed = set(
        tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]
    )
    conf = REPO / "conf"
    folders = {p.parent for p in conf.rglob("*.yaml")} | {conf}
    for folder in folders:
        name = ".".join(["truck_lanes", "conf", *folder.relative_to(conf).parts])
        assert name in listed, name
        assert (folder / "__init__.py").is_file(), folder
