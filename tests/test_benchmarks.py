"""The summary of a CPU-time before/after (``benchmarks/cpu_time.py --summarize``)."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _cpu_time():
    spec = importlib.util.spec_from_file_location("cpu_time", ROOT / "benchmarks/cpu_time.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _write(path: Path, rows: list[dict]) -> Path:
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return path


def test_summary_takes_the_median_of_every_repeat_of_each_tree(tmp_path):
    after, before = tmp_path / "after", tmp_path / "before"
    rows = [
        {"tree": str(before), "commit": "aaa", "x": [1.0, 2.0, 9.0]},
        {"tree": str(after), "commit": "bbb+changes", "x": [4.0, 5.0]},
        {"tree": str(after), "commit": "bbb+changes", "x": [6.0]},
        {"tree": str(before), "commit": "aaa", "x": [3.0]},
    ]
    table = _cpu_time().summarize(_write(tmp_path / "ab.jsonl", rows), after)
    assert "before aaa, after bbb+changes (2 and 2 processes)" in table
    # before: median of 1, 2, 3, 9 = 2.5; after: median of 4, 5, 6 = 5
    assert "| x | 2.500 | 5.000 | 2.000 | 0.75 |" in table  # 4, 5, 6 beat all but the 9


def test_summary_names_the_trees_when_the_checkout_is_not_among_them(tmp_path):
    rows = [{"tree": "/a", "commit": "a", "x": [1.0]}, {"tree": "/b", "commit": "b", "x": [1.0]}]
    path = _write(tmp_path / "ab.jsonl", rows)
    with pytest.raises(SystemExit, match=r"expected rows of .*/elsewhere and one other tree"):
        _cpu_time().summarize(path, tmp_path / "elsewhere")


def test_summary_names_a_tree_by_its_path_when_its_records_carry_no_commit(tmp_path):
    after, before = tmp_path / "after", tmp_path / "before"
    rows = [{"tree": str(before), "x": [2.0]}, {"tree": str(after), "x": [1.0]}]
    table = _cpu_time().summarize(_write(tmp_path / "ab.jsonl", rows), after)
    assert f"before {before}, after {after} (1 and 1 processes)" in table
    assert "| x | 2.000 | 1.000 | 0.500 |" in table


def test_summary_keeps_figures_of_different_settings_apart(tmp_path):
    after, before = tmp_path / "after", tmp_path / "before"
    rows = [
        {"tree": str(before), "net": "cnn", "sps": [100.0]},
        {"tree": str(before), "net": "fcnn", "sps": [10.0]},
        {"tree": str(after), "net": "fcnn", "sps": [20.0]},
        {"tree": str(after), "net": "cnn", "sps": [50.0], "eval_s": [1.0]},
    ]
    table = _cpu_time().summarize(_write(tmp_path / "ab.jsonl", rows), after)
    assert "| sps, net cnn | 100.000 | 50.000 | 0.500 | 0.00 |" in table
    assert "| sps, net fcnn | 10.000 | 20.000 | 2.000 | 1.00 |" in table
    assert "| eval_s, net cnn | – | 1.000 | – | – |" in table


def test_summary_says_how_far_the_repeats_of_the_two_trees_overlap(tmp_path):
    after, before = tmp_path / "after", tmp_path / "before"
    rows = [{"tree": str(before), "x": [1.0, 3.0]}, {"tree": str(after), "x": [2.0, 3.0]}]
    table = _cpu_time().summarize(_write(tmp_path / "ab.jsonl", rows), after)
    # pairs (after, before): (2, 1) yes, (2, 3) no, (3, 1) yes, (3, 3) a tie: 2.5 of 4
    assert table.splitlines()[-1].endswith("| 0.62 |")


def _fake_tree(root: Path) -> Path:
    """A tree with a stand-in ``truck_lanes`` and a bench that records which one it imported."""
    (root / "truck_lanes").mkdir(parents=True)
    (root / "truck_lanes/__init__.py").write_text("")
    (root / "benchmarks").mkdir()
    (root / "benchmarks/bench_env.py").write_text(
        "import truck_lanes\nWHERE = truck_lanes.__file__\n"
    )
    return root


def test_a_bench_of_another_tree_imports_that_trees_package_over_the_installed_one(tmp_path):
    # A fresh interpreter, where the installed (possibly editable) truck_lanes is importable
    # but not yet imported: the other tree's copy must be the one the bench sees.
    tree = _fake_tree(tmp_path / "before")
    script = str(ROOT / "benchmarks/cpu_time.py")
    code = (
        "import importlib.util; from pathlib import Path\n"
        f"spec = importlib.util.spec_from_file_location('c', {script!r})\n"
        "mod = importlib.util.module_from_spec(spec); spec.loader.exec_module(mod)\n"
        f"print(mod.load_bench(Path({str(tree)!r}), 'bench_env').WHERE)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == str(tree / "truck_lanes/__init__.py")


def test_a_bench_refuses_to_time_a_package_already_imported_from_elsewhere(tmp_path):
    import truck_lanes  # this checkout's, imported before the other tree is put on the path

    assert not Path(truck_lanes.__file__).resolve().is_relative_to(tmp_path.resolve())
    tree = _fake_tree(tmp_path / "before")
    saved = list(sys.path)
    try:
        with pytest.raises(SystemExit, match=r"--tree .*before: truck_lanes was imported from"):
            _cpu_time().load_bench(tree, "bench_env")
    finally:
        sys.path[:] = saved
