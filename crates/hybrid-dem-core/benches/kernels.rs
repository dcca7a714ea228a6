//! criterion benchmarks of the kernels, throughput in particle-steps (elements) per second:
//! `cargo bench -p hybrid-dem-core`. The paper's box (phi = 0.4, e = 1) at N = 4000 and 32000,
//! one thread: the neighbour build, one soft-sphere step (dt = t_coll/10) and one hybrid step
//! (dt = t_coll). Speed goals are judged by `hybrid-dem bench` (side by side in one run); these
//! track the kernels between commits.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use hybrid_dem_core::neighbor::NeighborList;
use hybrid_dem_core::*;

fn case(n: usize) -> setup::Case {
    setup::BoundingBox {
        n,
        equilibration_sweeps: 200,
        ..Default::default()
    }
    .generate()
    .expect("the paper's box")
}

fn sim(c: &setup::Case, scheme: Scheme) -> Simulation {
    let p = Particles::new(
        c.positions.clone(),
        c.velocities.clone(),
        c.radii.clone(),
        c.densities.clone(),
    )
    .unwrap();
    let params = SimulationParams {
        scheme,
        threads: Some(1),
        ..Default::default()
    };
    let mut s = Simulation::new(p, c.domain.clone(), &params).unwrap();
    // Past the start-up, into the steady gas.
    s.run_steps(if scheme == Scheme::Soft { 200 } else { 20 }, u64::MAX)
        .unwrap();
    s
}

fn kernels(cr: &mut Criterion) {
    let mut g = cr.benchmark_group("kernels");
    g.sample_size(20);
    for &n in &[4000usize, 32000] {
        let c = case(n);
        g.throughput(Throughput::Elements(n as u64));
        let shifts = c.domain.image_shifts();
        g.bench_with_input(BenchmarkId::new("neighbor_build", n), &c, |b, c| {
            let mut nl = NeighborList::new(0.2 * 3e-3);
            b.iter(|| nl.build(&c.positions, &c.radii, &c.domain, &shifts, false));
        });
        for scheme in [Scheme::Soft, Scheme::Hybrid] {
            let mut s = sim(&c, scheme);
            g.bench_function(
                BenchmarkId::new(format!("{}_step", scheme.name()), n),
                |b| b.iter(|| s.run_steps(1, u64::MAX).unwrap()),
            );
        }
    }
    g.finish();
}

criterion_group!(benches, kernels);
criterion_main!(benches);
