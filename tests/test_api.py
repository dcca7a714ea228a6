"""The public Python API: names, shapes, units and the trace contract of the foundation issue."""

from __future__ import annotations

import math

import numpy as np
import pytest

import hybrid_dem as hd


def test_bounding_box_is_the_papers_case() -> None:
    box = hd.BoundingBox(n=500, equilibration_sweeps=20)
    d, phi = 3e-3, 0.4
    edge = (500 * math.pi * d**3 / (6 * phi)) ** (1 / 3)
    assert box.box == pytest.approx((edge, edge, edge), rel=1e-12)
    assert box.positions.shape == (500, 3) and box.positions.dtype == np.float64
    assert box.velocities.shape == (500, 3)
    # Spec 9.1: components capped at v_max before the mean is removed, mean zero after.
    assert np.abs(box.velocities).max() < 0.15 + 0.01
    assert np.allclose(box.velocities.mean(axis=0), 0.0, atol=1e-15)
    r = box.radii[0]
    assert np.all(box.positions >= r) and np.all(box.positions <= edge - r)
    assert box.packing["min_gap_over_diameter"] > 0


def test_same_seed_same_state_other_seed_other_state() -> None:
    a = hd.BoundingBox(n=200, seed=5, equilibration_sweeps=10)
    b = hd.BoundingBox(n=200, seed=5, equilibration_sweeps=10)
    c = hd.BoundingBox(n=200, seed=6, equilibration_sweeps=10)
    v = hd.BoundingBox(n=200, seed=5, velocity_seed=9, equilibration_sweeps=10)
    assert np.array_equal(a.positions, b.positions) and np.array_equal(a.velocities, b.velocities)
    assert not np.array_equal(a.positions, c.positions)
    assert np.array_equal(a.positions, v.positions) and not np.array_equal(
        a.velocities, v.velocities
    )


@pytest.mark.parametrize("scheme", ["hybrid", "soft"])
def test_simulation_from_case_and_trace(small_box: hd.BoundingBox, scheme: str) -> None:
    sim = hd.Simulation.from_case(small_box, scheme=scheme, threads=1)
    m_eff = 2500.0 * math.pi * (3e-3) ** 3 / 6 / 2
    assert sim.collision_time == pytest.approx(math.pi / math.sqrt(2e4 / m_eff), rel=1e-12)
    # The soft scheme steps t_coll / dt_factor, the hybrid one contact duration (spec A10).
    expected_dt = sim.collision_time / 10 if scheme == "soft" else sim.collision_time
    assert sim.dt == pytest.approx(expected_dt, rel=1e-12)
    assert sim.scheme == scheme
    trace = sim.run(0.005, sample_every=1e-3)
    assert sim.time == pytest.approx(0.005, abs=sim.dt)
    for name in (
        "time",
        "kinetic_energy",
        "elastic_energy",
        "total_energy",
        "dissipated_energy",
        "contacts",
    ):
        arr = getattr(trace, name)
        assert isinstance(arr, np.ndarray) and len(arr) == len(trace)
    assert trace.time[0] == 0.0 and trace.time[-1] == pytest.approx(sim.time)
    assert np.all(np.diff(trace.time) > 0)
    np.testing.assert_allclose(
        trace.total_energy, trace.kinetic_energy + trace.elastic_energy + trace.potential_energy
    )
    assert sim.kinetic_energy() == pytest.approx(trace.kinetic_energy[-1])
    assert sim.total_energy() == pytest.approx(trace.total_energy[-1])
    for name in ("positions", "velocities", "angular_velocities"):
        arr = getattr(sim, name)
        assert arr.shape == (300, 3) and arr.dtype == np.float64
    stats = sim.collision_statistics()
    for key in ("binary", "multibody", "order_histogram", "collisions_per_particle"):
        assert key in stats
    assert stats["binary"] > 0
    assert sum(stats["order_histogram"][2:]) == stats["binary"] + stats["multibody"]


@pytest.mark.parametrize("scheme", ["hybrid", "soft"])
def test_run_continues_and_chunking_does_not_change_results(
    small_box: hd.BoundingBox, scheme: str
) -> None:
    a = hd.Simulation.from_case(small_box, scheme=scheme, threads=1)
    a.run(0.004)
    b = hd.Simulation.from_case(small_box, scheme=scheme, threads=2)
    b.run(0.001)
    b.run(0.004)
    assert np.array_equal(a.positions, b.positions)
    assert np.array_equal(a.velocities, b.velocities)


@pytest.mark.parametrize("scheme", ["hybrid", "soft"])
def test_resorted_storage_is_invisible_in_id_order(small_box: hd.BoundingBox, scheme: str) -> None:
    """Particles given in a scrambled order and re-sorted at every list build: every array
    comes back in the input's order (ids 0..N-1, radii and masses as given), and the motion is
    that of a run that never re-sorts up to round-off in the summation order (1e-9 m: a
    mislabelled particle is off by a diameter, 2e-3 m; the core's tests/sorting.rs bounds the
    physics more closely)."""
    order = np.random.default_rng(3).permutation(small_box.positions.shape[0])
    radii = small_box.radii[order] * np.linspace(0.8, 1.0, order.size)
    kw = dict(
        positions=small_box.positions[order],
        velocities=small_box.velocities[order],
        radius=radii,
        density=small_box.densities[order],
        stiffness=small_box.config["stiffness"],
        restitution=0.9,
        box=small_box.box,
        scheme=scheme,
        threads=1,
    )
    plain = hd.Simulation(**kw, sort_every=0)
    sorted_ = hd.Simulation(**kw, sort_every=1)
    for sim in (plain, sorted_):
        sim.run(0.003)
    assert plain.sorts == 0 and sorted_.sorts >= 2
    assert np.array_equal(sorted_.ids, np.arange(order.size))
    assert np.array_equal(sorted_.radii, radii)
    np.testing.assert_allclose(sorted_.positions, plain.positions, rtol=0, atol=1e-9)
    np.testing.assert_allclose(sorted_.velocities, plain.velocities, rtol=0, atol=1e-6)
    assert sorted_.collision_statistics() == plain.collision_statistics()


def test_sort_every_must_not_be_negative(small_box: hd.BoundingBox) -> None:
    with pytest.raises(hd.ConfigError, match="sort_every") as info:
        hd.Simulation.from_case(small_box, sort_every=-1)
    assert info.value.parameter == "sort_every"


@pytest.mark.parametrize(("scheme", "tolerance"), [("hybrid", 1e-12), ("soft", 0.01)])
def test_explicit_particles_head_on_collision(scheme: str, tolerance: float) -> None:
    """Two spheres from the API: restitution (exact for the hybrid's analytic binary, 1 % for
    the soft scheme at t_coll/100) and momentum. The core tests sample the contact phase."""
    d = 2e-3
    sim = hd.Simulation(
        positions=[[0.01, 0.01, 0.01], [0.01 + 1.2 * d, 0.01, 0.01]],
        velocities=[[0.1, 0, 0], [-0.1, 0, 0]],
        radius=d / 2,
        density=2000.0,
        stiffness=1e4,
        restitution=0.8,
        box=(0.02, 0.02, 0.02),
        dt_factor=100,
        scheme=scheme,
    )
    p0 = sim.momentum()
    sim.run(0.005)  # contact at 2 ms, over by 2.1 ms
    v = sim.velocities
    assert (v[1, 0] - v[0, 0]) / 0.2 == pytest.approx(0.8, rel=tolerance)
    np.testing.assert_allclose(sim.momentum(), p0, atol=1e-18)
    assert sim.trace.dissipated_energy[-1] > 0


def test_polydisperse_radius_array_and_gravity() -> None:
    radii = np.array([1e-3, 2e-3])
    sim = hd.Simulation(
        positions=[[0.01, 0.01, 0.002], [0.01, 0.01, 0.01]],
        velocities=np.zeros((2, 3)),
        radius=radii,
        density=[2500.0, 1000.0],
        stiffness=1e4,
        restitution=0.5,
        box=(0.02, 0.02, 0.03),
        gravity=(0, 0, -9.81),
        scheme="soft",
    )
    np.testing.assert_array_equal(sim.radii, radii)
    sim.run(0.01)
    # Free fall of the upper sphere for 0.01 s: v = -g t.
    assert sim.velocities[1, 2] == pytest.approx(-9.81 * sim.time, rel=1e-9)
    e = sim.trace.total_energy
    assert e[-1] == pytest.approx(e[0], rel=1e-6)


def test_hybrid_statistics_and_limits(small_box: hd.BoundingBox) -> None:
    sim = hd.Simulation.from_case(small_box, scheme="hybrid", n_sub=20)
    sim.run(0.01)
    stats = sim.collision_statistics()
    assert stats["analytic_binaries"] > 0
    assert 0 <= stats["cluster_particle_step_share"] < 0.2
    assert stats["sub_steps"] == 20 * round(
        stats["cluster_particle_step_share"] * sim.n * sim.steps
    )
    # Elastic box: the hybrid's total energy is conserved to the cluster integration error.
    e = sim.trace.total_energy
    assert abs(e[-1] / e[0] - 1) < 5e-3
    with pytest.raises(hd.ConfigError, match=r"n_sub = 0"):
        hd.Simulation.from_case(small_box, n_sub=0)


def test_hybrid_under_gravity_falls_freely_and_bounces() -> None:
    # One ball dropped 5 mm onto the floor of a closed box: free fall until the wall binary,
    # then it rises to e^2 times the drop height above the touching position (exactly, for the
    # hybrid's wall model; see docs/schemes.md).
    d, e, g = 3e-3, 0.8, 9.81
    sim = hd.Simulation(
        positions=np.array([[0.03, 0.03, d / 2 + 5e-3]]),
        velocities=np.zeros((1, 3)),
        radius=d / 2,
        density=2500.0,
        stiffness=2e4,
        restitution=e,
        box=(0.06, 0.06, 0.06),
        gravity=(0.0, 0.0, -g),
        scheme="hybrid",
    )
    t = 0.02
    sim.run(t)
    z = sim.positions[0, 2] - d / 2
    assert z == pytest.approx(5e-3 - 0.5 * g * sim.time**2, rel=1e-10)
    sim.run(0.045)  # bounce at 0.032 s, apex at 0.058 s
    vz = sim.velocities[0, 2]
    assert vz > 0
    apex = sim.positions[0, 2] - d / 2 + vz**2 / (2 * g)
    assert apex == pytest.approx(e**2 * 5e-3, rel=1e-9)
    assert sim.collision_statistics()["wall_contacts"] == 1


def test_frictional_hybrid_gas_conserves_momentum_and_books_its_energy() -> None:
    # A frictional, dissipative gas in a periodic box with the hybrid: binaries with the
    # 3-parameter model (spin), clusters with tangential springs. Momentum is conserved to
    # round-off; kinetic (both kinds) + dissipated stays within the clusters' integration error.
    case = hd.BoundingBox(
        n=400, solids_fraction=0.3, restitution=0.8, friction=0.3, periodic=(True, True, True)
    )
    sim = hd.Simulation.from_case(case, scheme="hybrid")
    p0 = (sim.velocities * sim.masses[:, None]).sum(axis=0)
    scale = (np.linalg.norm(sim.velocities, axis=1) * sim.masses).sum()
    trace = sim.run(0.03, sample_every=0.003)
    p1 = (sim.velocities * sim.masses[:, None]).sum(axis=0)
    assert np.all(np.abs(p1 - p0) <= 1e-12 * scale)
    stats = sim.collision_statistics()
    assert stats["analytic_binaries"] > 100
    assert np.abs(sim.angular_velocities).max() > 0, "friction spins the particles"
    balance = trace.total_energy + trace.dissipated_energy
    assert np.abs(balance / balance[0] - 1).max() < 5e-3
    assert trace.dissipated_energy[-1] > 0.1 * trace.total_energy[0]
