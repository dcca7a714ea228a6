//! The paper's box with either scheme:
//! `boxrun N THREADS SCHEME [PHI E END N_SUB SEED SKIN_D SORT_EVERY SHUFFLE SAMPLES MU DT_FACTOR PERIODIC VMAX]` (SKIN_D
//! in diameters, `-` for the default; SORT_EVERY in builds, `-` for the default; SHUFFLE = 1
//! starts from a randomly ordered storage; SAMPLES energy samples over the run, default 100,
//! 1 as `hybrid-dem bench`; MU the friction coefficient, default 0; DT_FACTOR the soft sphere's
//! t_coll / dt, `-` for the default; PERIODIC the periodic axes, as `xy`, walls on the others, `-`
//! for none; VMAX the velocity cap [m/s], `-` for the default).
use hybrid_dem_core::*;

/// As the Python extension: large arrays on transparent huge pages (`HYBRID_DEM_HUGE_PAGES=0`
/// turns the advice off, for comparisons).
#[global_allocator]
static ALLOCATOR: alloc::HugePageAlloc = alloc::HugePageAlloc;
fn main() {
    if let Err(e) = alloc::huge_pages_from_environment() {
        eprintln!("boxrun: {e}");
    }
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
    let opt = |k: usize| a.get(k).filter(|s| s.as_str() != "-");
    let skin: Option<f64> = opt(9).map(|s| s.parse::<f64>().unwrap() * 3e-3);
    let sort_every: Option<u64> = opt(10).map(|s| s.parse().unwrap());
    let shuffle = get(11, "0") == "1";
    let samples: f64 = get(12, "100").parse().unwrap();
    let friction: f64 = get(13, "0").parse().unwrap();
    let dt_factor: Option<f64> = opt(14).map(|s| s.parse().unwrap());
    let periodic = opt(15).map_or([false; 3], |s| ['x', 'y', 'z'].map(|c| s.contains(c)));
    let max_velocity: Option<f64> = opt(16).map(|s| s.parse().unwrap());
    let b = setup::BoundingBox {
        n,
        max_velocity: max_velocity.unwrap_or(setup::BoundingBox::default().max_velocity),
        solids_fraction: phi,
        restitution: e,
        seed,
        periodic,
        ..Default::default()
    };
    let mut c = b.generate().unwrap();
    if shuffle {
        // A fixed pseudo-random order (an LCG's), so runs compare.
        let mut key: Vec<(u64, usize)> = (0..n)
            .map(|i| {
                (
                    (i as u64).wrapping_mul(6364136223846793005).rotate_left(17),
                    i,
                )
            })
            .collect();
        key.sort_unstable();
        let order: Vec<usize> = key.into_iter().map(|k| k.1).collect();
        c.positions = order.iter().map(|&i| c.positions[i]).collect();
        c.velocities = order.iter().map(|&i| c.velocities[i]).collect();
    }
    let p = Particles::new(c.positions, c.velocities, c.radii, c.densities).unwrap();
    let params = SimulationParams {
        threads: Some(threads),
        scheme,
        restitution: e,
        friction,
        dt_factor: dt_factor.unwrap_or(SimulationParams::default().dt_factor),
        skin,
        n_sub,
        sort_every,
        ..Default::default()
    };
    let mut sim = Simulation::new(p, c.domain, &params).unwrap();
    let t = std::time::Instant::now();
    sim.run_until(end, Some(end / samples)).unwrap();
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
    println!("sorts {}", sim.sorts());
    println!("{:?}", sim.collision_statistics());
    println!("{:?}", sim.timings());
}
