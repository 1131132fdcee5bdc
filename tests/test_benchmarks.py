"""The summary of a CPU-time before/after (``benchmarks/cpu_time.py --summarize``)."""

from __future__ import annotations

import importlib.util
import json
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
    assert "| x | 2.500 | 5.000 | 2.000 |" in table


def test_summary_names_the_trees_when_the_checkout_is_not_among_them(tmp_path):
    rows = [{"tree": "/a", "commit": "a", "x": [1.0]}, {"tree": "/b", "commit": "b", "x": [1.0]}]
    path = _write(tmp_path / "ab.jsonl", rows)
    with pytest.raises(SystemExit, match=r"expected rows of .*/elsewhere and one other tree"):
        _cpu_time().summarize(path, tmp_path / "elsewhere")
