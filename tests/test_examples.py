"""Every example runs (small): the case files validate and run shortened, the scripts run."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

import hybrid_dem as hd
from hybrid_dem.cli import main

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


@pytest.mark.parametrize("case", sorted(EXAMPLES.glob("*.toml")), ids=lambda p: p.name)
def test_case_file_example(case: Path, tmp_path: Path) -> None:
    assert main(["validate", str(case)]) == 0
    out = tmp_path / "out"
    assert (
        main(["run", str(case), "--n", "300", "--end-time", "0.002", "--out", str(out), "--quiet"])
        == 0
    )
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["n"] == 300
    assert summary["restitution"] == hd.load_case(case)["bounding_box"]["restitution"]


def test_python_example() -> None:
    spec = importlib.util.spec_from_file_location("ex", EXAMPLES / "energy_of_the_paper_box.py")
    assert spec and spec.loader
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    result = mod.main(n=400, end_time=0.005)
    assert result["total_max_deviation"] < 5e-3
