//! Same seed and inputs give bit-identical results whatever the thread count: the packing (its
//! Monte-Carlo cells draw from per-cell streams) and a frictional, dissipative soft-sphere run
//! with walls on two axes and one periodic axis; and a dissipative hybrid run.

use hybrid_dem_core::*;

type Vectors = Vec<[f64; 3]>;

fn run(threads: usize) -> (Vectors, Vectors, Vectors, Sample) {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    pool.install(|| {
        let b = setup::BoundingBox {
            n: 3000,
            solids_fraction: 0.45,
            restitution: 0.8,
            friction: 0.3,
            periodic: [false, false, true],
            equilibration_sweeps: 100,
            ..Default::default()
        };
        let c = b.generate().unwrap();
        let p = Particles::new(c.positions, c.velocities, c.radii, c.densities).unwrap();
        let params = SimulationParams {
            restitution: 0.8,
            friction: 0.3,
            gravity: [0.0, -9.81, 0.0],
            threads: Some(threads),
            scheme: Scheme::Soft,
            ..Default::default()
        };
        let mut sim = Simulation::new(p, c.domain, &params).unwrap();
        sim.run_steps(600, 100).unwrap();
        let s = sim.sample();
        (
            sim.particles.positions.clone(),
            sim.particles.velocities.clone(),
            sim.particles.angular_velocities.clone(),
            s,
        )
    })
}

#[test]
fn one_and_two_threads_are_bit_identical() {
    let a = run(1);
    let b = run(2);
    assert!(a.0 == b.0, "positions differ");
    assert!(a.1 == b.1, "velocities differ");
    assert!(a.2 == b.2, "angular velocities differ");
    assert_eq!(a.3, b.3);
}

/// The hybrid scheme: its parallel contact-graph pass replays its findings in particle order.
fn run_hybrid(threads: usize) -> (Vectors, Vectors, String) {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    pool.install(|| {
        let b = setup::BoundingBox {
            n: 3000,
            solids_fraction: 0.5,
            restitution: 0.8,
            periodic: [true, false, false],
            equilibration_sweeps: 100,
            ..Default::default()
        };
        let c = b.generate().unwrap();
        let p = Particles::new(c.positions, c.velocities, c.radii, c.densities).unwrap();
        let params = SimulationParams {
            restitution: 0.8,
            threads: Some(threads),
            scheme: Scheme::Hybrid,
            ..Default::default()
        };
        let mut sim = Simulation::new(p, c.domain, &params).unwrap();
        sim.run_steps(150, 10).unwrap();
        let stats = format!("{:?} {:?}", sim.collision_statistics(), sim.sample());
        (
            sim.particles.positions.clone(),
            sim.particles.velocities.clone(),
            stats,
        )
    })
}

#[test]
fn hybrid_one_and_two_threads_are_bit_identical() {
    let a = run_hybrid(1);
    let b = run_hybrid(2);
    assert!(a.0 == b.0, "positions differ");
    assert!(a.1 == b.1, "velocities differ");
    assert_eq!(a.2, b.2);
}
