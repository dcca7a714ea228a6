//! Spatial re-sorting of the particle storage relabels particles and nothing else: a run that
//! re-sorts at every neighbour-list build follows the same trajectories, particle by particle
//! (matched by id), as one that never re-sorts. The two are not bit-identical, since sums over
//! particles and pairs run in another order; their round-off differences (1e-16 relative)
//! grow through the chaotic collisions, so the comparison is made over a short run, with a
//! bound (1e-9 m on positions, about 3e-7 of a diameter) far below any wrong relabelling
//! (a swapped particle is off by a diameter, a lost contact or spring by at least the
//! displacement it would have caused over the run, >> 1e-6 m), and the collision statistics
//! must match exactly (every contact starts and ends in the same step in both runs).

use hybrid_dem_core::vec3::Vec3;
use hybrid_dem_core::*;

struct Run {
    x: Vec<Vec3>,
    v: Vec<Vec3>,
    w: Vec<Vec3>,
    stats: CollisionStatistics,
    total: f64,
    sorts: u64,
}

fn run(scheme: Scheme, b: &setup::BoundingBox, gravity: Vec3, steps: u64, sort: u64) -> Run {
    let c = b.generate().unwrap();
    let p = Particles::new(c.positions, c.velocities, c.radii, c.densities).unwrap();
    let params = SimulationParams {
        restitution: b.restitution,
        friction: b.friction,
        gravity,
        scheme,
        threads: Some(2),
        sort_every: Some(sort),
        ..Default::default()
    };
    let mut sim = Simulation::new(p, c.domain, &params).unwrap();
    sim.run_steps(steps, 10).unwrap();
    let q = sim.particles();
    let s = sim.sample();
    Run {
        x: q.by_id(&q.positions),
        v: q.by_id(&q.velocities),
        w: q.by_id(&q.angular_velocities),
        stats: sim.collision_statistics(),
        total: s.total() + s.dissipated(),
        sorts: sim.sorts(),
    }
}

fn max_diff(a: &[Vec3], b: &[Vec3]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(p, q)| vec3::norm(vec3::sub(*p, *q)))
        .fold(0.0, f64::max)
}

fn assert_same_physics(name: &str, scheme: Scheme, b: setup::BoundingBox, g: Vec3, steps: u64) {
    let plain = run(scheme, &b, g, steps, 0);
    let sorted = run(scheme, &b, g, steps, 1);
    assert_eq!(plain.sorts, 0);
    assert!(sorted.sorts >= 3, "{name}: only {} re-sorts", sorted.sorts);
    let (dx, dv, dw) = (
        max_diff(&plain.x, &sorted.x),
        max_diff(&plain.v, &sorted.v),
        max_diff(&plain.w, &sorted.w),
    );
    println!(
        "{name}: {} re-sorts, max |dx| {dx:.2e} m, |dv| {dv:.2e} m/s, |dw| {dw:.2e} rad/s",
        sorted.sorts
    );
    assert!(dx < 1e-9, "{name}: positions differ by {dx} m");
    // Velocities change by about 1 m/s in a collision, so 1e-6 m/s is as strict, relatively.
    assert!(dv < 1e-6, "{name}: velocities differ by {dv} m/s");
    assert!(dw < 1e-3, "{name}: angular velocities differ by {dw} rad/s");
    assert_eq!(plain.stats, sorted.stats, "{name}: statistics differ");
    let de = (plain.total - sorted.total).abs() / plain.total;
    assert!(de < 1e-12, "{name}: energy bookkeeping differs by {de}");
}

fn gas(periodic: [bool; 3], restitution: f64, friction: f64) -> setup::BoundingBox {
    setup::BoundingBox {
        n: 2000,
        solids_fraction: 0.4,
        restitution,
        friction,
        periodic,
        equilibration_sweeps: 50,
        ..Default::default()
    }
}

#[test]
fn hybrid_resorted_follows_the_same_trajectories() {
    assert_same_physics(
        "hybrid, walls, e = 0.9",
        Scheme::Hybrid,
        gas([false; 3], 0.9, 0.0),
        [0.0; 3],
        60,
    );
}

#[test]
fn hybrid_frictional_periodic_resorted_follows_the_same_trajectories() {
    assert_same_physics(
        "hybrid, periodic x, mu = 0.3, gravity",
        Scheme::Hybrid,
        gas([true, false, false], 0.8, 0.3),
        [0.0, -9.81, 0.0],
        60,
    );
}

#[test]
fn soft_frictional_resorted_follows_the_same_trajectories() {
    assert_same_physics(
        "soft, periodic z, mu = 0.3, gravity",
        Scheme::Soft,
        gas([false, false, true], 0.8, 0.3),
        [0.0, -9.81, 0.0],
        600,
    );
}
