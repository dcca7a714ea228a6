"""Size distributions: the box holds its solids fraction, and a bidisperse elastic gas conserves
momentum and energy in the hybrid scheme, whose contacts of large pairs (2.8 steps long at
size ratio 2) are carried across steps."""

from __future__ import annotations

import numpy as np
import pytest

import hybrid_dem as hd


@pytest.mark.parametrize("dist", ["uniform", "bidisperse"])
def test_box_holds_the_distribution(dist: str) -> None:
    b = hd.BoundingBox(n=500, solids_fraction=0.3, size_ratio=2.0, size_distribution=dist)
    d = 2 * b.radii
    assert d.min() == pytest.approx(3e-3) and d.max() == pytest.approx(6e-3)
    if dist == "bidisperse":
        assert np.sum(np.isclose(d, 3e-3)) == 250
    else:
        assert np.median(d) == pytest.approx(4.5e-3, rel=0.01)
    phi = np.sum(np.pi * d**3 / 6) / np.prod(b.box)
    assert phi == pytest.approx(0.3, rel=1e-12)
    # The packing is overlap-free with polydisperse radii: the soft scheme's first force
    # evaluation, at construction, finds no contact (particles or walls).
    assert hd.Simulation.from_case(b, scheme="soft").energies()["contacts"] == 0


def test_bidisperse_elastic_hybrid_conserves_momentum_and_energy() -> None:
    b = hd.BoundingBox(
        n=1500,
        solids_fraction=0.3,
        size_ratio=2.0,
        size_distribution="bidisperse",
        periodic=(True, True, True),
        seed=3,
    )
    soft = hd.Simulation.from_case(b, scheme="soft")
    sim = hd.Simulation.from_case(b, scheme="hybrid")
    # The step is the shortest pair's contact time: two small particles.
    assert sim.dt == pytest.approx(soft.dt * 10, rel=1e-12)
    p0, e0 = sim.momentum(), sim.total_energy()
    tr = sim.run(0.05)
    scale = float(np.sum(sim.masses * np.linalg.norm(sim.velocities, axis=1)))
    assert np.max(np.abs(sim.momentum() - p0)) < 1e-13 * scale
    # Binaries are exact; the clusters' velocity Verlet (n_sub = 10) drifts by about 1e-4 here
    # (3e-3 per 0.1 s in the denser paper box), so 2e-3 bounds it with margin.
    assert np.max(np.abs(tr.total_energy / e0 - 1)) < 2e-3
    soft.run(0.05)
    # Same collision statistics as the classic scheme within a point of binary share.
    a, c = sim.collision_statistics(), soft.collision_statistics()
    assert abs(a["binary_share"] - c["binary_share"]) < 0.01
    assert a["collisions_per_particle"] == pytest.approx(c["collisions_per_particle"], rel=0.05)


def test_bad_size_ratio() -> None:
    with pytest.raises(hd.ConfigError, match="size_ratio"):
        hd.BoundingBox(n=10, size_ratio=0.5)
    with pytest.raises(hd.ConfigError, match="size_distribution"):
        hd.BoundingBox(n=10, size_ratio=2.0, size_distribution="lognormal")
