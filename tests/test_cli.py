"""The command line: the paper's default case end to end, the result files and their contract,
case files, and errors (one line on stderr, exit code 2)."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import pytest

import hybrid_dem as hd
from hybrid_dem import lammps
from hybrid_dem.cli import main

SUMMARY_KEYS = {
    "scheme",
    "n",
    "solids_fraction",
    "restitution",
    "stiffness",
    "dt",
    "collision_time",
    "steps",
    "simulated_time",
    "wall_time",
    "particle_steps_per_second",
    "kinetic_energy_initial",
    "kinetic_energy_final",
    "total_energy_initial",
    "total_energy_final",
    "collisions",
    "collision_order_histogram",
}


def run_cli(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    exe = Path(sys.executable).with_name("hybrid-dem")
    return subprocess.run([str(exe), *args], cwd=cwd, capture_output=True, text=True, check=False)


def test_default_run_is_the_papers_case(tmp_path: Path) -> None:
    """`hybrid-dem run` with no arguments: N = 4000, phi = 0.4, e = 1, 0.1 s (about 5 s)."""
    res = run_cli("run", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    out = tmp_path / "hybrid-dem-out"
    summary = json.loads((out / "summary.json").read_text())
    assert SUMMARY_KEYS <= summary.keys()
    assert summary["status"] == "completed"
    assert summary["machine"]["build_target"] == hd.BUILD_TARGET
    assert summary["n"] == 4000 and summary["solids_fraction"] == 0.4
    assert summary["restitution"] == 1.0 and summary["stiffness"] == 2e4
    assert summary["scheme"] == "hybrid" and summary["n_sub"] == 10
    # dt = t_coll = 9.3384e-5 s: 1071 steps (the soft scheme at t_coll/10 takes 10709).
    assert summary["steps"] == 1071 and summary["simulated_time"] == pytest.approx(0.1, abs=1e-4)
    # The list is rebuilt every 15 steps or so (68 builds): from the step at which the two
    # largest displacements first ask for a rebuild the hybrid checks it exactly, pair by pair
    # for the particles at risk, at every step until a pair outside it comes close (465 checks;
    # with the bounds of the near check alone, 103 builds after 102 checks).
    assert 1 < summary["neighbor_builds"] < summary["steps"] / 12
    assert summary["neighbor_builds"] < summary["near_checks"] < summary["steps"] / 2
    assert abs(summary["total_energy_final"] / summary["total_energy_initial"] - 1) < 5e-3
    assert {"binary", "multibody", "per_particle"} <= summary["collisions"].keys()
    assert 40 < summary["collisions"]["per_particle"] < 60
    assert summary["collisions"]["analytic_binaries"] > 80_000
    assert summary["collisions"]["cluster_particle_step_share"] < 0.05
    hist = summary["collision_order_histogram"]
    assert (
        sum(hist.values()) == summary["collisions"]["binary"] + summary["collisions"]["multibody"]
    )
    # The phase breakdown covers the run: the hybrid's phases took time, the soft scheme's none
    # (no fallback in this dilute gas), and the phases plus `other` add up to the wall time.
    t = summary["timings"]
    assert t["contact_graph"] > 0 and t["neighbor"] > 0 and t["soft"] == 0
    assert sum(t.values()) == pytest.approx(summary["wall_time"], rel=1e-6)
    assert "time by phase" in res.stdout
    assert "soft-sphere fallback 0 of 1071 steps (0 entries, 0 at dense steps)" in res.stdout
    with open(out / "trace.csv") as f:
        rows = list(csv.DictReader(f))
    assert "time [s]" in rows[0] and "total_energy [J]" in rows[0]
    assert float(rows[-1]["time [s]"]) == pytest.approx(summary["simulated_time"])
    assert (out / "energy.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "particle-steps/s" in res.stdout


def test_case_file_options_and_vtk(tmp_path: Path) -> None:
    case = tmp_path / "small.toml"
    case.write_text(
        "[bounding_box]\nn = 300\nrestitution = 0.9\nequilibration_sweeps = 20\n"
        "[run]\nend_time = 0.004\n"
    )
    out = tmp_path / "out"
    code = main(
        [
            "run",
            str(case),
            "--solids-fraction",
            "0.3",
            "--vtk-every",
            "0.002",
            "--out",
            str(out),
            "--quiet",
        ]
    )
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n"] == 300 and summary["solids_fraction"] == 0.3
    assert summary["restitution"] == 0.9
    # e = 0.9 dissipates about 13 % of the energy over the run; total + dissipated stays
    # within the integrator's own error (measured 7.2e-4 for this hybrid run, 1.9e-3 for the
    # soft sphere's): 5e-3, against a balance that would miss the dissipated 0.13 entirely.
    assert summary["total_energy_max_relative_deviation"] > 0.1
    assert summary["energy_balance_max_relative_deviation"] < 5e-3
    pvd = ET.parse(out / "vtk" / "particles.pvd").getroot()
    files = [d.get("file") for d in pvd.iter("DataSet")]
    assert len(files) == 3  # t = 0, 0.002, 0.004
    for f in files:
        vtu = (out / "vtk" / f).read_bytes()
        assert vtu.startswith(b"<?xml") and b"UnstructuredGrid" in vtu
        assert b'NumberOfPoints="300"' in vtu
    assert not [p for p in out.rglob(".*") if p.is_file()], "no temporary files left"
    assert oct(os.stat(out / "summary.json").st_mode & 0o777) != "0o600"


def test_validate_and_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    good = tmp_path / "good.toml"
    good.write_text("[bounding_box]\nn = 100\n")
    assert main(["validate", str(good)]) == 0
    bad = tmp_path / "bad.toml"
    bad.write_text("[run]\nend_tme = 1.0\n")
    assert main(["validate", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "end_tme" in err
    assert main(["run", "--restitution", "1.5", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "restitution = 1.5" in err and "(0, 1]" in err
    assert not (tmp_path / "x").exists(), "no work, no files before the input is checked"
    assert main(["run", "--end-time", "nan", "--n", "10"]) == 2
    assert "end_time" in capsys.readouterr().err
    # A whole-number setting given a negative value: named, in plain words, and without the
    # lines of the TOML that the command line was turned into.
    assert main(["run", "--n", "-5", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "invalid n = -5: " in err and "expected a whole number >= 0 (command line)" in err
    assert "line" not in err.replace("command line", "") and "usize" not in err


def test_run_refuses_an_output_it_cannot_write_and_periods_below_the_step(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    a_file = tmp_path / "a_file"
    a_file.write_text("")
    base = ["run", "--n", "30", "--end-time", "0.002", "--quiet"]
    assert main([*base, "--out", str(a_file)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--out" in err and "cannot write" in err
    assert main([*base, "--out", str(a_file / "below")]) == 2
    assert "--out" in capsys.readouterr().err
    # A VTK, dump or checkpoint period below the step (9.3e-5 s here) cannot be honoured.
    for opt in ("--vtk-every", "--dump-every", "--checkpoint-every"):
        assert main([*base, opt, "1e-7", "--out", str(tmp_path / "o")]) == 2
        err = capsys.readouterr().err
        assert "1e-07: shorter than the time step" in err and opt.strip("-")[:3] in err
    assert main([*base, "--seed", "-1", "--out", str(tmp_path / "o")]) == 2
    assert "--seed = -1" in capsys.readouterr().err


def test_validate_shows_the_restitution_caution_of_the_cases_steps(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    damped = tmp_path / "damped.toml"
    damped.write_text('[bounding_box]\nrestitution = 0.01\n[run]\nscheme = "soft"\n')
    assert main(["validate", str(damped)]) == 0
    err = capsys.readouterr().err
    assert "hybrid-dem: warning: dt_factor = 10 integrates head-on collisions" in err
    assert "dt_factor >= 35" in err
    paper = tmp_path / "paper.toml"
    paper.write_text("[bounding_box]\nn = 100\n")
    assert main(["validate", str(paper)]) == 0
    assert "warning" not in capsys.readouterr().err


def test_load_case_round_trips_defaults(tmp_path: Path) -> None:
    p = tmp_path / "c.toml"
    p.write_text("")
    case = hd.load_case(p)
    assert case["bounding_box"]["n"] == 4000 and case["run"]["scheme"] == "hybrid"
    assert hd.validate_case(case) == case


def test_soft_scheme_from_the_cli(tmp_path: Path) -> None:
    out = tmp_path / "soft"
    code = main(
        [
            "run",
            "--scheme",
            "soft",
            "--n",
            "300",
            "--end-time",
            "0.003",
            "--out",
            str(out),
            "--quiet",
        ]
    )
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["scheme"] == "soft" and summary["collisions"]["analytic_binaries"] == 0
    assert summary["dt"] == pytest.approx(summary["collision_time"] / 10)


def test_a_fast_dense_gas_runs_in_the_fallback_and_says_so(tmp_path: Path) -> None:
    # 600 particles at phi = 0.4 and up to 10 m/s (1.5 collisions a particle-step): every
    # hybrid step finds clusters holding most particles and hands itself to the soft-sphere
    # fallback before integrating them (once they took seconds each); the summary counts
    # those entries, and the stiffness warning is there (overlaps far above 10 %).
    out = tmp_path / "fast"
    args = ["run", "--n", "600", "--max-velocity", "10", "--end-time", "0.002", "--quiet"]
    assert main([*args, "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    collisions = summary["collisions"]
    assert collisions["fallback_dense_entries"] >= 1
    assert collisions["fallback_dense_entries"] == collisions["fallback_entries"]
    assert collisions["fallback_steps"] == summary["steps"]
    assert any("stiffness" in w for w in summary["warnings"])
    # e = 1: the energy the soft sphere keeps at these overlaps (measured 2.5e-3 over 0.005 s).
    assert summary["total_energy_max_relative_deviation"] < 1e-2


def test_a_settled_bed_from_a_data_file_continues_with_gravity(tmp_path: Path) -> None:
    # A bed with contacts, written as a LAMMPS data file, continues with --gravity in either
    # scheme (the hybrid from its soft-sphere fallback); the summary has the gravity.
    case = hd.BoundingBox(n=200, solids_fraction=0.2, restitution=0.3, seed=4)
    bed = hd.Simulation.from_case(case, scheme="soft", gravity=(0.0, 0.0, -9.81), threads=1)
    bed.run(0.1)
    assert bed.energies()["contacts"] > 50
    data = tmp_path / "bed.data"
    lammps.write_data(data, bed)
    common = ["--lammps-data", str(data), "--restitution", "0.3", "--end-time", "0.002"]
    common += ["--gravity", "0", "0", "-9.81", "--quiet"]
    for scheme in ("soft", "hybrid"):
        out = tmp_path / scheme
        assert main(["run", *common, "--scheme", scheme, "--out", str(out)]) == 0
        summary = json.loads((out / "summary.json").read_text())
        assert summary["gravity"] == [0.0, 0.0, -9.81]
        assert summary["energy_balance_max_relative_deviation"] < 1e-3
    assert summary["collisions"]["fallback_entries"] >= 1
    # The same from a case file whose `lammps_data` is relative to the case's folder.
    (tmp_path / "cases").mkdir()
    case_file = tmp_path / "cases" / "bed.toml"
    case_file.write_text(
        '[bounding_box]\nrestitution = 0.3\n\n[run]\nlammps_data = "../bed.data"\n'
        "gravity = [0.0, 0.0, -9.81]\nend_time = 0.002\n"
    )
    out = tmp_path / "from-case"
    assert main(["run", str(case_file), "--quiet", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["source"] == f"lammps data file {data.resolve()}"
    assert summary["n"] == 200 and summary["gravity"] == [0.0, 0.0, -9.81]
    # `validate` reads the file (the particles come from it), and refuses a missing one.
    assert main(["validate", str(case_file)]) == 0
    case_file.write_text('[run]\nlammps_data = "missing.data"\n')
    assert main(["validate", str(case_file)]) == 2


def test_warnings_reach_stderr_and_the_summary(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "o"
    code = main(
        [
            "run",
            "--n",
            "200",
            "--stiffness",
            "20",
            "--end-time",
            "0.002",
            "--quiet",
            "--out",
            str(out),
        ]
    )
    assert code == 0
    assert "hybrid-dem: warning: stiffness = 20" in capsys.readouterr().err
    summary = json.loads((out / "summary.json").read_text())
    assert any("overlaps up to" in w for w in summary["warnings"])


def test_bench_repeats_and_keeps_the_fastest_round(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "bench.json"
    args = ["bench", "--n", "200", "--threads", "1", "--end-time", "0.002", "--repeat", "2"]
    assert main([*args, "--warm-up", "0.01", "--json", str(out)]) == 0
    bench = json.loads(out.read_text())
    assert bench["build_target"] == hd.BUILD_TARGET and bench["version"] == hd.__version__
    assert bench["warm_up"] == 0.01
    rows = bench["rows"]
    assert {(r["scheme"], r["threads"]) for r in rows} == {("soft", 1), ("hybrid", 1)}
    for r in rows:
        assert len(r["wall_times"]) == 2
        assert r["wall_time"] == min(r["wall_times"])
        assert r["particle_steps_per_second"] == pytest.approx(200 * r["steps"] / r["wall_time"])
    hybrid = next(r for r in rows if r["scheme"] == "hybrid")
    soft = next(r for r in rows if r["scheme"] == "soft")
    per_round = [s / h for s, h in zip(soft["wall_times"], hybrid["wall_times"], strict=True)]
    assert hybrid["speedup_over_soft_per_round"] == pytest.approx(per_round)
    assert hybrid["speedup_over_soft_median"] == pytest.approx(sum(per_round) / 2)
    text = capsys.readouterr().out
    assert f"core compiled for {hd.BUILD_TARGET}" in text.splitlines()[0]
    assert "0.01 s of busy waiting before each timed run" in text.splitlines()[0]
    assert "hybrid/soft speed-up" in text and "median" in text
    # The second round runs in the reverse order.
    order = [line.split()[1] for line in text.splitlines() if "(round" in line]
    assert order == ["soft", "hybrid", "hybrid", "soft"]
    assert main(["bench", "--n", "200", "--repeat", "0"]) == 2
    assert "--repeat = 0" in capsys.readouterr().err


def test_bench_gives_the_cost_growth_over_the_smallest_n(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "bench.json"
    args = ["bench", "--n", "100,300", "--threads", "1", "--end-time", "0.002", "--warm-up", "0"]
    assert main([*args, "--scheme", "hybrid", "--json", str(out)]) == 0
    small, large = json.loads(out.read_text())["rows"]
    assert (small["n"], large["n"]) == (100, 300)
    assert "cost_growth_over_smallest_n" not in small
    # The ratio of the costs per particle-step, i.e. of the speeds, of the fastest rounds.
    expected = small["particle_steps_per_second"] / large["particle_steps_per_second"]
    assert large["cost_growth_over_smallest_n"] == pytest.approx(expected, rel=1e-12)
    assert large["smallest_n"] == 100
    line = f"cost per particle-step {expected:.2f}x that at N=100"
    assert line in capsys.readouterr().out


def test_bench_on_a_terminal_shows_each_run_s_progress_and_clears_it(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    # A terminal: the runs of a large N take minutes, and the table's line comes at the end.
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True)
    args = ["bench", "--n", "200", "--threads", "1", "--end-time", "0.002", "--warm-up", "0"]
    assert main([*args, "--scheme", "hybrid"]) == 0
    captured = capsys.readouterr()
    # The bar counts the run's steps (t_coll = 9.34e-5 s at the default stiffness: 22 steps),
    # and is cleared at the run's end (blanked, the cursor back at the line's start).
    assert "hybrid N=200 threads=1" in captured.err
    assert "/22 [" in captured.err
    assert captured.err.rstrip("\r").endswith(" ")
    # The table (stdout) holds no trace of it.
    rows = [line for line in captured.out.splitlines() if line.split()[:2] == ["200", "hybrid"]]
    assert len(rows) == 1 and rows[0].split()[3] == "22"
    assert "step/s" not in captured.out


def test_warm_up_keeps_the_core_busy_for_at_least_its_seconds() -> None:
    from hybrid_dem.cli import warm_up

    t0 = time.perf_counter()
    warm_up(0.03)
    assert time.perf_counter() - t0 >= 0.03


@pytest.mark.parametrize(
    ("flag", "value", "named"),
    [
        ("--n", "200,0", "n = 0"),
        ("--threads", "1,0", "threads = 0"),
        ("--warm-up", "-1", "--warm-up = -1.0: expected 0 to 60 [s]"),
    ],
)
def test_bench_refuses_a_bad_value_late_in_a_list_before_any_run(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], flag: str, value: str, named: str
) -> None:
    out = tmp_path / "bench.json"
    args = ["bench", "--n", "200", "--end-time", "0.002", flag, value, "--json", str(out)]
    assert main(args) == 2
    captured = capsys.readouterr()
    assert named in captured.err
    # Refused before the first run: no table row and no file.
    assert "particle-steps/s" not in captured.out and not out.exists()


def test_bench_interrupted_keeps_the_particle_counts_it_finished(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import hybrid_dem.cli as cli

    measure = cli._bench_run

    def interrupted_at_150(box: Any, n: int, *rest: Any) -> dict[str, Any]:
        if n == 150:
            raise KeyboardInterrupt
        return measure(box, n, *rest)

    monkeypatch.setattr(cli, "_bench_run", interrupted_at_150)
    out = tmp_path / "bench.json"
    args = ["bench", "--n", "100,150", "--end-time", "0.002", "--json", str(out)]
    assert main(args) == 130
    assert f"finished particle counts are in {out}" in capsys.readouterr().err
    rows = json.loads(out.read_text())["rows"]
    assert {(r["n"], r["scheme"]) for r in rows} == {(100, "soft"), (100, "hybrid")}
    assert next(r for r in rows if r["scheme"] == "hybrid")["speedup_over_soft"] > 0
