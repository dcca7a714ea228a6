//! Dense steps of the hybrid (issue 3): a step whose clusters hold more than half the particles
//! is handed, untouched, to the soft-sphere fallback, which integrates it in their place.
//!
//! The case is a fast dense gas: the paper's box at phi = 0.4 with speeds up to 10 m/s (about
//! 1.5 collisions a particle-step, overlaps up to 58 % of the radius: outside the linear law's
//! range, which is why the stiffness warning stands). There the hybrid's first step found
//! clusters spanning the box and grew them by closure restarts (93 in the first step of 2000
//! particles), each restart integrating the merged cluster again: 3.4 s for that step, where a
//! fallback step takes about 2 ms.
//!
//! What the hand-over must keep: the fallback is the soft scheme at dt_factor = n_sub with the
//! same law and the same list (the soft scheme's skin), so from the same state the hybrid's
//! first stretch (16 steps) is the soft scheme's first 16 n_sub steps bit for bit; a step that
//! left any trace of its clusters (a committed binary, a moved particle, a window) would show.

use hybrid_dem_core::*;

const N: usize = 600;

fn fast_gas(scheme: Scheme, dt_factor: f64, threads: usize) -> Simulation {
    let b = setup::BoundingBox {
        n: N,
        solids_fraction: 0.4,
        max_velocity: 10.0,
        ..Default::default()
    };
    let c = b.generate().unwrap();
    let p = Particles::new(c.positions, c.velocities, c.radii, c.densities).unwrap();
    let params = SimulationParams {
        scheme,
        dt_factor,
        threads: Some(threads),
        ..Default::default()
    };
    Simulation::new(p, c.domain, &params).unwrap()
}

#[test]
fn a_dense_step_goes_to_the_fallback_from_the_state_it_found() {
    let n_sub = SimulationParams::default().n_sub;
    let stretch = simulation::FALLBACK_MIN_STRETCH;
    let mut hybrid = fast_gas(Scheme::Hybrid, 10.0, 2);
    hybrid.run_steps(stretch, 1).unwrap();
    let stats = hybrid.collision_statistics();
    assert_eq!(
        (stats.fallback_dense_entries, stats.fallback_steps),
        (1, stretch),
        "the first step must be dense and the stretch all fallback"
    );
    assert_eq!(
        stats.closure_restarts, 0,
        "no cluster of a dense step integrated"
    );
    // The same state, the soft scheme at dt_factor = n_sub.
    let mut soft = fast_gas(Scheme::Soft, n_sub as f64, 2);
    assert_eq!(soft.dt(), hybrid.dt() / n_sub as f64);
    soft.run_steps(stretch * n_sub as u64, 1).unwrap();
    // Bit for bit: the same sub-steps on the same list.
    let (a, b) = (hybrid.particles(), soft.particles());
    assert!(
        a.positions == b.positions,
        "positions differ from the soft scheme's"
    );
    assert!(
        a.velocities == b.velocities,
        "velocities differ from the soft scheme's"
    );
    // And on one thread the same (the decision counts particles, whatever the split).
    let mut one = fast_gas(Scheme::Hybrid, 10.0, 1);
    one.run_steps(stretch, 1).unwrap();
    assert!(
        one.particles().positions == a.positions,
        "one thread differs from two"
    );
    assert_eq!(one.collision_statistics(), stats);
}

#[test]
fn a_fast_dense_gas_commits_no_dense_step() {
    // 0.005 s: the first stretch, the probe steps after it and the longer stretches they open.
    let mut sim = fast_gas(Scheme::Hybrid, 10.0, 2);
    sim.run_until(0.005, Some(0.0005)).unwrap();
    let stats = sim.collision_statistics();
    let steps = sim.steps();
    eprintln!(
        "{steps} steps, {} in the fallback, {} entries, {} dense",
        stats.fallback_steps, stats.fallback_entries, stats.fallback_dense_entries
    );
    // Every probe finds the gas dense again: each entry is at a dense step, and each such
    // step is integrated by the fallback (none is committed with its clusters).
    assert!(
        stats.fallback_entries >= 3,
        "the first step and at least two probes"
    );
    assert_eq!(stats.fallback_dense_entries, stats.fallback_entries);
    assert_eq!(stats.fallback_steps, steps);
    assert_eq!(stats.closure_restarts, 0);
    // e = 1: the total energy as in the soft scheme at these overlaps (measured 3.7e-3 for 2000
    // particles over 0.005 s; the integrator's error at 58 % overlaps).
    let s = sim.samples();
    let e0 = s[0].total();
    let dev = s
        .iter()
        .map(|x| (x.total() / e0 - 1.0).abs())
        .fold(0.0, f64::max);
    eprintln!("total energy within {dev:.2e} of the initial");
    assert!(dev < 1e-2, "total energy off by {dev:e}");
}
