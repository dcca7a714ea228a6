use hybrid_dem_core::*;
fn main() {
    let args: Vec<String> = std::env::args().collect();
    let n: usize = args[1].parse().unwrap();
    let threads: usize = args[2].parse().unwrap();
    let b = setup::BoundingBox {
        n,
        ..Default::default()
    };
    let c = b.generate().unwrap();
    let p = Particles::new(c.positions, c.velocities, c.radii, c.densities).unwrap();
    let params = SimulationParams {
        threads: Some(threads),
        ..Default::default()
    };
    let mut sim = Simulation::new(p, c.domain, &params).unwrap();
    let t = std::time::Instant::now();
    sim.run_until(0.1, Some(0.005)).unwrap();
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
    println!(
        "steps {} wall {:.3}s ps/s {:.3e} builds {} max|dE|/E {:.2e} KEmin {:.4}",
        sim.steps(),
        wall,
        (n as f64 * sim.steps() as f64) / wall,
        sim.neighbor_builds(),
        maxdev,
        kmin
    );
    println!("{:?}", sim.collision_statistics());
}
