//! Same seed and inputs give bit-identical results whatever the thread count: the packing (its
//! Monte-Carlo cells draw from per-cell streams), a frictional, dissipative soft-sphere run with
//! gravity, walls on two axes and one periodic axis, and a dissipative hybrid run (its parallel
//! contact-graph pass replays its findings in particle order, its clusters are integrated in
//! parallel rounds), which also re-sorts its particle storage every other neighbour-list build;
//! a soft-sphere run large enough for the force pass to prefetch (re-sorted at every build); and
//! a dense, frictional soft-sphere bed, whose partner shares are added in parallel; and the
//! hybrid started from that bed's state, contacts and all (in its soft-sphere fallback).

use hybrid_dem_core::vec3::Vec3;
use hybrid_dem_core::*;

/// Positions, velocities and angular velocities as bits, the statistics and the last sample, the
/// number of cluster closure restarts and of storage re-sorts, and the particle contacts open
/// at the end.
type Outcome = (Vec<u64>, String, u64, u64, u64);

/// Positions, velocities and angular velocities as bits.
fn state_bits(sim: &Simulation) -> Vec<u64> {
    let q = sim.particles();
    q.positions
        .iter()
        .chain(&q.velocities)
        .chain(&q.angular_velocities)
        .flatten()
        .map(|x| x.to_bits())
        .collect()
}

fn run(
    threads: usize,
    scheme: Scheme,
    box_: setup::BoundingBox,
    gravity: Vec3,
    steps: u64,
    sort_every: Option<u64>,
) -> Outcome {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    pool.install(|| {
        let c = box_.generate().unwrap();
        let p = Particles::new(c.positions, c.velocities, c.radii, c.densities).unwrap();
        let params = SimulationParams {
            restitution: box_.restitution,
            friction: box_.friction,
            gravity,
            threads: Some(threads),
            scheme,
            sort_every,
            ..Default::default()
        };
        let mut sim = Simulation::new(p, c.domain, &params).unwrap();
        sim.run_steps(steps, 100).unwrap();
        let stats = sim.collision_statistics();
        (
            state_bits(&sim),
            format!("{:?} {:?}", stats, sim.sample()),
            stats.closure_restarts,
            sim.sorts(),
            sim.sample().particle_contacts,
        )
    })
}

fn assert_thread_independent(
    scheme: Scheme,
    box_: setup::BoundingBox,
    gravity: Vec3,
    steps: u64,
    sort_every: Option<u64>,
) -> Outcome {
    let a = run(1, scheme, box_.clone(), gravity, steps, sort_every);
    let b = run(2, scheme, box_, gravity, steps, sort_every);
    assert!(
        a.0 == b.0,
        "{scheme:?}: the state differs between 1 and 2 threads"
    );
    assert_eq!(
        a.1, b.1,
        "{scheme:?}: statistics differ between 1 and 2 threads"
    );
    a
}

#[test]
fn one_and_two_threads_are_bit_identical() {
    let b = setup::BoundingBox {
        n: 3000,
        solids_fraction: 0.45,
        restitution: 0.8,
        friction: 0.3,
        periodic: [false, false, true],
        equilibration_sweeps: 100,
        ..Default::default()
    };
    assert_thread_independent(Scheme::Soft, b, [0.0, -9.81, 0.0], 600, None);
}

/// A dense frictional, dissipative box, to settle under gravity into a bed.
fn dense_bed_box() -> setup::BoundingBox {
    setup::BoundingBox {
        n: 2000,
        solids_fraction: 0.57,
        restitution: 0.3,
        friction: 0.4,
        equilibration_sweeps: 20,
        ..Default::default()
    }
}

#[test]
fn dense_soft_bed_is_bit_identical() {
    // With many reactions (more than one particle in eight touching) the force pass's partner
    // shares are added in parallel, over pieces of the particles: the order of every
    // particle's sum must stay that of one thread.
    let b = dense_bed_box();
    let a = assert_thread_independent(Scheme::Soft, b, [0.0, 0.0, -9.81], 300, None);
    assert!(
        a.4 > 2000 / 8,
        "only {} contacts: the dense path did not run",
        a.4
    );
}

#[test]
fn hybrid_one_and_two_threads_are_bit_identical() {
    let b = setup::BoundingBox {
        n: 3000,
        solids_fraction: 0.5,
        restitution: 0.8,
        periodic: [true, false, false],
        equilibration_sweeps: 100,
        ..Default::default()
    };
    let a = assert_thread_independent(Scheme::Hybrid, b, [0.0; 3], 150, Some(2));
    // The clusters are integrated in parallel rounds and merged on closure hits: the run must
    // have some, or the comparison says nothing about them.
    assert!(a.2 > 0, "no closure restart in the dense run");
}

#[test]
fn soft_run_with_prefetching_and_sorting_is_bit_identical() {
    // From SOFT_PREFETCH_MIN particles on the soft force pass prefetches partners ahead, and
    // the storage is re-sorted (here at every list build): neither may change a bit, on any
    // thread count. (Sized from the threshold, so that the test follows it if it moves.)
    let b = setup::BoundingBox {
        n: simulation::SOFT_PREFETCH_MIN + 1000,
        solids_fraction: 0.4,
        restitution: 0.9,
        equilibration_sweeps: 10,
        ..Default::default()
    };
    let a = assert_thread_independent(Scheme::Soft, b, [0.0; 3], 300, Some(1));
    // The re-sorts in the run (beyond the one at the start) move the records: the comparison
    // must include some.
    assert!(a.3 > 1, "{} re-sorts", a.3);
}

#[test]
fn hybrid_from_a_state_with_contacts_is_bit_identical() {
    // A bed with contacts (300 soft steps of a dense box under gravity), then the hybrid from
    // its positions and velocities: it starts in its fallback, which finds the contacts, and
    // hands those still open back as persistent soft contacts of its clusters.
    let b = dense_bed_box();
    let c = b.generate().unwrap();
    let params = |scheme, threads| SimulationParams {
        restitution: b.restitution,
        friction: b.friction,
        gravity: [0.0, 0.0, -9.81],
        threads: Some(threads),
        scheme,
        ..Default::default()
    };
    let p = Particles::new(c.positions, c.velocities, c.radii, c.densities).unwrap();
    let mut bed = Simulation::new(p, c.domain.clone(), &params(Scheme::Soft, 1)).unwrap();
    bed.run_steps(300, 100).unwrap();
    let state = bed.particles().clone();
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let mut sim = Simulation::new(
                state.clone(),
                c.domain.clone(),
                &params(Scheme::Hybrid, threads),
            )
            .unwrap();
            let at_start = sim.sample().contacts();
            sim.run_steps(60, 20).unwrap();
            let stats = sim.collision_statistics();
            (
                state_bits(&sim),
                format!("{stats:?} {:?}", sim.sample()),
                at_start,
                stats,
            )
        })
    };
    let (a, b2) = (run(1), run(2));
    assert!(a.0 == b2.0, "the state differs between 1 and 2 threads");
    assert_eq!(a.1, b2.1, "statistics differ between 1 and 2 threads");
    assert!(a.2 > 2000 / 8, "only {} contacts at the start", a.2);
    assert!(
        a.3.fallback_entries >= 1,
        "the hybrid did not start in its fallback"
    );
}
