"""`hybrid-dem paper --quick`: every figure and table is there, and the report's numbers are the
ones computed (re-derived here from the raw CSV files)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from hybrid_dem import cli
from hybrid_dem.paper import haff_time, read_csv, render_report

FIGURES = [
    "fig2_energy.png",
    "fig2_speedup.png",
    "fig3_decay.png",
    "fig3_order.png",
    "pareto.png",
    "haff.png",
]


@pytest.fixture(scope="module")
def report(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("paper")
    assert cli.main(["paper", "--quick", "--out", str(out)]) == 0
    return out


def test_every_figure_and_table_is_there(report: Path) -> None:
    text = (report / "REPORT.md").read_text()
    for fig in FIGURES:
        data = (report / fig).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000, fig
        assert f"({fig})" in text, fig
    for n in range(1, 8):
        assert re.search(rf"^## {n}\. ", text, re.M), f"section {n}"
    # One table per study section 1, 2, 4, 5, 6, 7 (3 is the figure the table of 5 describes).
    assert text.count("|---|") >= 6
    for img in re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text):
        assert (report / img).is_file(), img
    results = json.loads((report / "results.json").read_text())
    for f in results["files"]:
        assert (report / f).is_file(), f


def test_report_is_rendered_from_the_results(report: Path) -> None:
    results = json.loads((report / "results.json").read_text())
    assert (report / "REPORT.md").read_text() == render_report(results)


def test_results_match_the_raw_numbers(report: Path) -> None:
    r = json.loads((report / "results.json").read_text())
    # Study 1: the energy deviations from the CSV traces.
    for scheme in ("soft", "hybrid"):
        c = read_csv(report / f"fig2_energy_{scheme}.csv")
        dev = np.max(np.abs(c["total/E0 [-]"] - 1.0))
        assert dev == pytest.approx(
            r["energy"]["schemes"][scheme]["total_energy_max_deviation"], rel=1e-8
        )
        # e = 1: total energy within 0.5 % (the foundation issue's bound for the paper's box).
        assert dev < 5e-3
    # Study 2: speed-ups are the ratio of the wall times in the same CSV.
    c = read_csv(report / "fig2_speedup.csv")
    ratio = c["soft_wall_time [s]"] / c["hybrid_wall_time [s]"]
    assert np.allclose(ratio, [row["speedup"] for row in r["speedup"]["rows"]], rtol=1e-8)
    # Study 4: order probabilities sum to one per scheme.
    c = read_csv(report / "fig3_order.csv")
    for name in ("classic", "hybrid", "relaxed"):
        assert np.sum(c[f"{name} probability [-]"]) == pytest.approx(1.0, abs=1e-8)
    # Study 7: the Haff fit redone from the temperatures.
    h = r["haff"]
    assert h["tau_enskog"] == pytest.approx(
        haff_time(h["solids_fraction"], h["restitution"], 3e-3, h["theta0"]), rel=1e-12
    )
    for scheme in ("soft", "hybrid"):
        c = read_csv(report / f"haff_{scheme}.csv")
        t, th = c["time [s]"], c["theta/theta0 [-]"]
        tau = np.sum(t * t) / np.sum(t * (np.sqrt(1.0 / th) - 1.0))
        assert tau == pytest.approx(h["schemes"][scheme]["tau_fit"], rel=1e-6)
        # Quick mode: N = 1000 over one Haff time; its sampling noise is a few percent, so the
        # fitted tau_H must lie within 15 % of Enskog's (full mode: 10 %, docs/validation.md).
        assert 0.85 < tau / h["tau_enskog"] < 1.15
        assert 0.85 < h["schemes"][scheme]["slope_ratio"] < 1.15
