//! A bed settling under gravity in a closed box: `settle N SCHEME E END SEED [THREADS [SAVE [MU]]]`.
//! SAVE: a checkpoint of the settled bed at the end, for `staterun resume` (`-`: none); MU: the
//! friction coefficient of particles and walls, default 0.
//! Prints the wall time, the bed's mean and top heights and the contacts at the end.
use hybrid_dem_core::*;

/// As the Python extension: large arrays on transparent huge pages (`HYBRID_DEM_HUGE_PAGES=0`
/// turns the advice off, for comparisons).
#[global_allocator]
static ALLOCATOR: alloc::HugePageAlloc = alloc::HugePageAlloc;
fn main() {
    if let Err(e) = alloc::huge_pages_from_environment() {
        eprintln!("settle: {e}");
    }
    let a: Vec<String> = std::env::args().collect();
    let get = |k: usize, d: &str| a.get(k).cloned().unwrap_or(d.to_string());
    let n: usize = get(1, "1000").parse().unwrap();
    let scheme = Scheme::parse(&get(2, "hybrid")).unwrap();
    let e: f64 = get(3, "0.5").parse().unwrap();
    let end: f64 = get(4, "0.5").parse().unwrap();
    let seed: u64 = get(5, "1").parse().unwrap();
    let threads: usize = get(6, "1").parse().unwrap();
    let friction: f64 = get(8, "0").parse().unwrap();
    let b = setup::BoundingBox {
        n,
        solids_fraction: 0.2,
        restitution: e,
        friction,
        seed,
        ..Default::default()
    };
    let c = b.generate().unwrap();
    let p = Particles::new(c.positions, c.velocities, c.radii, c.densities).unwrap();
    let params = SimulationParams {
        threads: Some(threads),
        scheme,
        restitution: e,
        friction,
        gravity: [0.0, 0.0, -9.81],
        ..Default::default()
    };
    let mut sim = Simulation::new(p, c.domain, &params).unwrap();
    let t = std::time::Instant::now();
    let mut next = 0.0;
    while sim.time() < end {
        sim.run_until((next + 0.05f64).min(end), None).unwrap();
        next += 0.05;
        let s = sim.sample();
        let z = &sim.particles().positions;
        let mean = z.iter().map(|x| x[2]).sum::<f64>() / n as f64;
        println!(
            "t {:.3} KE {:.3e} mean z {:.5e} contacts pp {} pw {} wall {:.2}s",
            sim.time(),
            s.kinetic(),
            mean,
            s.particle_contacts,
            s.wall_contacts,
            t.elapsed().as_secs_f64()
        );
    }
    // Contacts averaged over the last 0.15 s (the frictionless bed keeps rearranging).
    sim.run_until(end + 0.15, Some(0.005)).unwrap();
    let tail: Vec<_> = sim
        .samples()
        .iter()
        .filter(|s| s.time > end + 1e-9)
        .collect();
    let avg = tail
        .iter()
        .map(|s| (s.particle_contacts + s.wall_contacts) as f64)
        .sum::<f64>()
        / tail.len() as f64;
    let z = &sim.particles().positions;
    let mean = z.iter().map(|x| x[2]).sum::<f64>() / n as f64;
    println!(
        "end: mean z {mean:.5e} m, contacts averaged over {} samples {avg:.1}, wall {:.2}s",
        tail.len(),
        t.elapsed().as_secs_f64()
    );
    let s = sim.collision_statistics();
    println!(
        "cluster share {:.3} fallback steps {} entries {}",
        s.cluster_particle_step_share, s.fallback_steps, s.fallback_entries
    );
    if let Some(path) = a.get(7).filter(|p| p.as_str() != "-") {
        checkpoint::save(&sim, "settled bed", std::path::Path::new(path)).unwrap();
    }
}
