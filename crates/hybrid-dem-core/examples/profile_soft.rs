//! Profiling driver: the paper's box, soft sphere, one thread, `STEPS` steps (default 2000).
use hybrid_dem_core::*;

/// As the Python extension: large arrays on transparent huge pages (`HYBRID_DEM_HUGE_PAGES=0`
/// turns the advice off, for comparisons).
#[global_allocator]
static ALLOCATOR: alloc::HugePageAlloc = alloc::HugePageAlloc;
fn main() {
    if let Err(e) = alloc::huge_pages_from_environment() {
        eprintln!("profile_soft: {e}");
    }
    let steps: u64 = std::env::args().nth(1).map_or(2000, |s| s.parse().unwrap());
    let c = setup::BoundingBox {
        equilibration_sweeps: 50,
        ..Default::default()
    }
    .generate()
    .unwrap();
    let p = Particles::new(c.positions, c.velocities, c.radii, c.densities).unwrap();
    let skin: Option<f64> = std::env::args()
        .nth(2)
        .map(|s| s.parse::<f64>().unwrap() * 3e-3);
    let params = SimulationParams {
        threads: Some(1),
        skin,
        ..Default::default()
    };
    let mut sim = Simulation::new(p, c.domain, &params).unwrap();
    let t = std::time::Instant::now();
    sim.run_steps(steps, u64::MAX).unwrap();
    let wall = t.elapsed().as_secs_f64();
    println!(
        "{:.3e} particle-steps/s, {:.2} list entries per particle, {} builds",
        4000.0 * steps as f64 / wall,
        sim.neighbor_entries() as f64 / 4000.0,
        sim.neighbor_builds()
    );
}
