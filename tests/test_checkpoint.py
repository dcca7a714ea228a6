"""Checkpoint and restart from Python and the CLI: bit-identical continuation for both schemes,
clear refusals of bad files, and a Ctrl-C that leaves valid files and a final checkpoint."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import hybrid_dem as hd
from hybrid_dem.cli import main


def _case() -> hd.BoundingBox:
    return hd.BoundingBox(n=600, solids_fraction=0.5, restitution=0.8, seed=4)


@pytest.mark.parametrize("scheme", ["soft", "hybrid"])
def test_restart_continues_bit_identically(scheme: str, tmp_path: Path) -> None:
    case = _case()
    straight = hd.Simulation.from_case(case, scheme=scheme, threads=2)
    straight.run(0.006, sample_every=3e-5)

    first = hd.Simulation.from_case(case, scheme=scheme, threads=2)
    first.run(0.003, sample_every=3e-5)
    first.save(tmp_path / "a.hdem", metadata={"tag": "half way"})
    again = hd.Simulation.load(tmp_path / "a.hdem", threads=1)
    assert again.metadata == {"tag": "half way"}
    assert again.steps == first.steps and again.scheme == scheme
    again.run(0.006, sample_every=3e-5)
    assert np.array_equal(again.positions, straight.positions)
    assert np.array_equal(again.velocities, straight.velocities)
    assert np.array_equal(again.angular_velocities, straight.angular_velocities)
    assert again.collision_statistics() == straight.collision_statistics()
    for name in ("time", "kinetic_energy", "total_energy", "dissipated_energy", "contacts"):
        assert np.array_equal(getattr(again.trace, name), getattr(straight.trace, name)), name


def test_bad_checkpoints_are_refused(tmp_path: Path) -> None:
    sim = hd.Simulation.from_case(hd.BoundingBox(n=50), threads=1)
    sim.run(0.001)
    good = tmp_path / "good.hdem"
    sim.save(good)
    data = good.read_bytes()
    cut = tmp_path / "cut.hdem"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(hd.CheckpointError, match="truncated"):
        hd.Simulation.load(cut)
    junk = tmp_path / "junk.hdem"
    junk.write_text("hello")
    with pytest.raises(hd.CheckpointError, match="header"):
        hd.Simulation.load(junk)
    with pytest.raises(hd.HybridDemError, match="missing.hdem"):
        hd.Simulation.load(tmp_path / "missing.hdem")
    assert hd.Simulation.load(good).steps == sim.steps


def test_cli_checkpoint_and_restart_match_a_straight_run(tmp_path: Path) -> None:
    common = ["--n", "500", "--solids-fraction", "0.45", "--restitution", "0.9", "--quiet"]
    straight, first, second = tmp_path / "straight", tmp_path / "first", tmp_path / "second"
    assert main(["run", *common, "--end-time", "0.006", "--out", str(straight)]) == 0
    assert (
        main(
            [
                "run",
                *common,
                "--end-time",
                "0.004",
                "--checkpoint-every",
                "0.002",
                "--out",
                str(first),
            ]
        )
        == 0
    )
    ckpt = first / "checkpoint.hdem"
    assert ckpt.is_file()
    assert not [p for p in first.iterdir() if p.name.startswith(".")], "temporary files left"
    code = main(
        ["run", "--restart", str(ckpt), "--end-time", "0.006", "--quiet", "--out", str(second)]
    )
    assert code == 0
    a = json.loads((straight / "summary.json").read_text())
    b = json.loads((second / "summary.json").read_text())
    for key in ("steps", "kinetic_energy_final", "total_energy_final", "collisions"):
        assert a[key] == b[key], key
    assert b["restarted_from"] == str(ckpt)
    assert (straight / "trace.csv").read_text() == (second / "trace.csv").read_text()


def test_cli_restart_refuses_case_options(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "o"
    assert (
        main(
            [
                "run",
                "--n",
                "60",
                "--end-time",
                "0.001",
                "--quiet",
                "--checkpoint-every",
                "0.001",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    code = main(["run", "--restart", str(out / "checkpoint.hdem"), "--n", "100"])
    assert code == 2
    assert "--n" in capsys.readouterr().err


@pytest.mark.skipif(sys.platform == "win32", reason="SIGINT semantics")
def test_ctrl_c_leaves_valid_files_and_a_checkpoint(tmp_path: Path) -> None:
    exe = Path(sys.executable).with_name("hybrid-dem")

    def default_sigint() -> None:
        # A shell that starts jobs in the background (CI runners do) hands them SIGINT ignored;
        # give the child the default, as a terminal would.
        signal.signal(signal.SIGINT, signal.SIG_DFL)

    proc = subprocess.Popen(
        [str(exe), "run", "--n", "3000", "--end-time", "10", "--quiet", "--out", "o"],
        cwd=tmp_path,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
        preexec_fn=default_sigint,
    )
    try:
        time.sleep(4.0)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, err
    out = tmp_path / "o"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "interrupted"
    assert 0 < summary["simulated_time"] < 10
    sim = hd.Simulation.load(out / "checkpoint.hdem")
    assert sim.steps == summary["steps"]
    lines = (out / "trace.csv").read_text().splitlines()
    assert len(lines) >= 2 and all(len(r.split(",")) == len(lines[0].split(",")) for r in lines)
