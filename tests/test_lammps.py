"""LAMMPS data and dump files: a hand-written LAMMPS-style data file is read, a state survives a
write/read round trip exactly, and the CLI starts from a data file and writes dump frames."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import hybrid_dem as hd
from hybrid_dem import lammps
from hybrid_dem.cli import main

# What LAMMPS's write_data produces for atom_style sphere (comments, an offset box, image
# flags, unsorted ids, the Velocities section with angular velocities).
DATA = """LAMMPS data file via write_data, version 2Aug2023, timestep = 0, units = si

3 atoms
1 atom types

-0.005 0.005 xlo xhi
0 0.01 ylo yhi
0.0 1.0e-2 zlo zhi

Atoms # sphere

2 1 0.003 2500 0.001 0.005 0.005 0 0 0
1 1 0.002 2000 -0.003 0.005 0.005 0 0 0
3 1 0.003 2500 0.003 0.002 0.006 1 0 0

Velocities

1 0.1 0 0 0 0 5
3 0 0 -0.05 0 0 0
2 -0.1 0 0 1 0 0
"""


def test_reads_a_lammps_data_file(tmp_path: Path) -> None:
    f = tmp_path / "in.data"
    f.write_text(DATA)
    d = lammps.read_data(f)
    assert list(d["ids"]) == [1, 2, 3]
    assert d["box"] == pytest.approx((0.01, 0.01, 0.01))
    assert d["origin"] == (-0.005, 0.0, 0.0)
    assert np.allclose(d["positions"][0], [0.002, 0.005, 0.005])
    assert np.allclose(d["radii"], [0.001, 0.0015, 0.0015])
    assert np.allclose(d["densities"], [2000, 2500, 2500])
    assert np.allclose(d["velocities"][1], [-0.1, 0, 0])
    assert np.allclose(d["angular_velocities"][0], [0, 0, 5])
    sim = hd.Simulation.from_lammps_data(f, stiffness=2e4, restitution=0.9)
    assert sim.n == 3 and sim.box == pytest.approx((0.01, 0.01, 0.01))
    assert np.allclose(sim.angular_velocities[0], [0, 0, 5])
    assert sim.lammps_origin == (-0.005, 0.0, 0.0)


def test_round_trip_is_exact(tmp_path: Path) -> None:
    case = hd.BoundingBox(n=300, solids_fraction=0.3, periodic=(True, False, False), seed=3)
    sim = hd.Simulation.from_case(case, scheme="soft")
    sim.run(0.01)
    lammps.write_data(tmp_path / "a.data", sim, origin=(1.0, -2.0, 0.5))
    d = lammps.read_data(tmp_path / "a.data")
    assert d["origin"] == (1.0, -2.0, 0.5)
    # Shifting by the origin and back costs round-off only.
    assert np.allclose(d["positions"], sim.positions, rtol=0, atol=1e-15)
    assert np.array_equal(d["velocities"], sim.velocities)
    assert np.array_equal(d["angular_velocities"], sim.angular_velocities)
    assert np.array_equal(d["radii"], sim.radii)
    assert np.allclose(d["densities"], 2500.0, rtol=1e-14)
    unwrapped = d["positions"] + d["images"] * np.asarray(sim.box)
    assert np.allclose(unwrapped, sim.unwrapped_positions, rtol=0, atol=1e-12)
    # The initial state seeds a new run with either scheme.
    fresh = hd.Simulation.from_case(case, scheme="soft")
    lammps.write_data(tmp_path / "b.data", fresh)
    again = hd.Simulation.from_lammps_data(
        tmp_path / "b.data", 2e4, 1.0, periodic=(True, False, False)
    )
    assert np.array_equal(again.positions, fresh.positions)
    assert np.array_equal(again.velocities, fresh.velocities)

    lammps.write_dump(tmp_path / "a.lammpstrj", sim)
    dump = lammps.read_dump(tmp_path / "a.lammpstrj")
    assert dump["timestep"] == sim.steps
    assert np.array_equal(dump["x"], sim.positions[:, 0])
    assert np.array_equal(dump["vz"], sim.velocities[:, 2])
    assert np.array_equal(dump["radius"], sim.radii)
    assert np.allclose(dump["bounds"][:, 1] - dump["bounds"][:, 0], sim.box)


def test_a_state_with_contacts_seeds_a_new_run(tmp_path: Path) -> None:
    # A bed settled under gravity has contacts (overlaps) between particles and with the floor:
    # the soft scheme continues it from a data file with the same contacts and the same elastic
    # energy (the file keeps 17 digits: the same positions, so the same overlaps to round-off);
    # the hybrid starts it in its soft-sphere fallback, with the same contacts too.
    case = hd.BoundingBox(n=300, solids_fraction=0.2, restitution=0.3, seed=2)
    g = (0.0, 0.0, -9.81)
    bed = hd.Simulation.from_case(case, scheme="soft", gravity=g, threads=1)
    bed.run(0.15)
    before = bed.energies()
    assert before["contacts"] > 100
    lammps.write_data(tmp_path / "bed.data", bed)
    again = hd.Simulation.from_lammps_data(
        tmp_path / "bed.data", 2e4, 0.3, scheme="soft", gravity=g, threads=1
    )
    after = again.energies()
    assert after["contacts"] == before["contacts"]
    assert after["elastic_energy"] == pytest.approx(before["elastic_energy"], rel=1e-9)
    assert after["potential_energy"] == pytest.approx(before["potential_energy"], rel=1e-12)
    assert after["elastic_energy"] > 0.0
    hybrid = hd.Simulation.from_lammps_data(tmp_path / "bed.data", 2e4, 0.3, gravity=g, threads=1)
    assert hybrid.energies()["contacts"] == before["contacts"]
    hybrid.run(0.005)
    assert hybrid.collision_statistics()["fallback_entries"] >= 1


def test_bad_data_files_get_clear_errors(tmp_path: Path) -> None:
    f = tmp_path / "bad.data"
    f.write_text(DATA.replace("3 atoms", "4 atoms"))
    with pytest.raises(hd.ConfigError, match="3 Atoms rows for 4 atoms"):
        lammps.read_data(f)
    f.write_text(DATA.replace("2 1 0.003 2500", "2 1 0 2500"))
    with pytest.raises(hd.ConfigError, match="diameter must be > 0"):
        lammps.read_data(f)
    f.write_text(DATA.replace("Atoms # sphere", "Atoms # atomic"))
    with pytest.raises(hd.ConfigError, match="atom_style sphere"):
        lammps.read_data(f)
    # A row short of a column, a word for a number: the section, what is wrong, what a row
    # holds, and nothing of the parser's own arguments.
    for row, broken, said in [
        (
            "3 1 0.003 2500 0.003 0.002 0.006 1 0 0",
            "3 1 0.003 2500 0.003 0.002 0.006 1 0",
            "columns",
        ),
        ("2 1 0.003 2500 0.001 0.005 0.005 0 0 0", "2 1 0.003 2500 0.001 0.005 0.005 0 0 x", "'x'"),
    ]:
        f.write_text(DATA.replace(row, broken))
        with pytest.raises(hd.ConfigError, match=said) as err:
            lammps.read_data(f)
        assert "section Atoms" in str(err.value) and "7 or 10 numbers" in str(err.value)
        assert "usecols" not in str(err.value)
    f.write_text("title\n\n5 atoms\n")
    with pytest.raises(hd.ConfigError, match="not a LAMMPS data file"):
        lammps.read_data(f)
    with pytest.raises(hd.ConfigError, match="missing.data"):
        lammps.read_data(tmp_path / "missing.data")


def test_cli_runs_from_a_data_file_and_dumps(tmp_path: Path) -> None:
    case = hd.BoundingBox(n=200, solids_fraction=0.3, seed=2)
    sim = hd.Simulation.from_case(case)
    lammps.write_data(tmp_path / "start.data", sim)
    out = tmp_path / "o"
    code = main(
        [
            "run",
            "--lammps-data",
            str(tmp_path / "start.data"),
            "--end-time",
            "0.002",
            "--dump-every",
            "0.001",
            "--write-data",
            "--quiet",
            "--out",
            str(out),
        ]
    )
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n"] == 200
    assert summary["solids_fraction"] == pytest.approx(0.3, rel=1e-9)
    assert summary["source"].startswith("lammps data file")
    frames = sorted((out / "dump").glob("particles.*.lammpstrj"))
    assert len(frames) == 3
    assert lammps.read_dump(frames[-1])["timestep"] == summary["steps"]
    final = lammps.read_data(out / "final.data")
    assert len(final["ids"]) == 200
