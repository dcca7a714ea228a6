//! The paper's box with either scheme: `boxrun N THREADS SCHEME [PHI E END N_SUB SEED]`.
use hybrid_dem_core::*;
fn main() {
    let a: Vec<String> = std::env::args().collect();
    let get = |k: usize, d: &str| a.get(k).cloned().unwrap_or(d.to_string());
    let n: usize = get(1, "4000").parse().unwrap();
    let threads: usize = get(2, "1").parse().unwrap();
    let scheme = Scheme::parse(&get(3, "hybrid")).unwrap();
    let phi: f64 = get(4, "0.4").parse().unwrap();
    let e: f64 = get(5, "1.0").parse().unwrap();
    let end: f64 = get(6, "0.1").parse().unwrap();
    let n_sub: usize = get(7, "10").parse().unwrap();
    let seed: u64 = get(8, "1").parse().unwrap();
    let skin: Option<f64> = a.get(9).map(|s| s.parse::<f64>().unwrap() * 3e-3);
    let b = setup::BoundingBox {
        n,
        solids_fraction: phi,
        restitution: e,
        seed,
        ..Default::default()
    };
    let c = b.generate().unwrap();
    let p = Particles::new(c.positions, c.velocities, c.radii, c.densities).unwrap();
    let params = SimulationParams {
        threads: Some(threads),
        scheme,
        restitution: e,
        skin,
        n_sub,
        ..Default::default()
    };
    let mut sim = Simulation::new(p, c.domain, &params).unwrap();
    let t = std::time::Instant::now();
    sim.run_until(end, Some(end / 100.0)).unwrap();
    let wall = t.elapsed().as_secs_f64();
    let s = sim.samples();
    let e0 = s[0].total();
    let maxdev = s
        .iter()
        .map(|x| (x.total() / e0 - 1.0).abs())
        .fold(0.0, f64::max);
    let kmin = s
        .iter()
        .map(|x| x.kinetic() / s[0].kinetic())
        .fold(9.0, f64::min);
    let last = s.last().unwrap();
    println!(
        "{} steps {} wall {:.3}s ps/s {:.3e} builds {} max|dE|/E {:.2e} KEmin {:.4} E_end/E0 {:.5} (E+D)/E0 {:.5}",
        scheme.name(), sim.steps(), wall, (n as f64 * sim.steps() as f64) / wall, sim.neighbor_builds(), maxdev, kmin,
        last.total() / e0, (last.total() + last.dissipated()) / e0
    );
    println!("{:?}", sim.collision_statistics());
    println!("{:?}", sim.timings());
}
