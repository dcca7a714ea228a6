//! Runs from a stored initial state, so that binaries can be alternated at 10⁶ particles without
//! generating the box (minutes) for every run:
//! `staterun gen FILE N` stores the paper's box (phi 0.4, e 1, seed 1) with N particles;
//! `staterun run FILE STEPS THREADS SCHEME [SORT_EVERY [SKIN]]` builds a simulation from it
//! (arrays sized exactly, as the Python layer passes them; SORT_EVERY in list builds, `-` or the
//! default when left out; SKIN in mean diameters) and prints the wall time of STEPS steps, the
//! list builds, re-sorts and finer list checks, the list's entries per particle and its skin, and
//! the time by phase. `staterun resume FILE STEPS THREADS` does the same from a checkpoint (as
//! `settle` writes of a settled bed). The fourteenth session's alternated figures were taken with glibc's mmap
//! threshold at 1 MiB, as the CLI sets it (`MALLOC_MMAP_THRESHOLD_=1048576` in the environment
//! does the same).
use hybrid_dem_core::*;

/// As the Python extension: large arrays on transparent huge pages (`HYBRID_DEM_HUGE_PAGES=0`
/// turns the advice off, for comparisons).
#[global_allocator]
static ALLOCATOR: alloc::HugePageAlloc = alloc::HugePageAlloc;

/// Positions [m], velocities [m/s], radii [m], densities [kg/m^3] and the box.
type Stored = (Vec<vec3::Vec3>, Vec<vec3::Vec3>, Vec<f64>, Vec<f64>, Domain);

fn main() {
    if let Err(e) = alloc::huge_pages_from_environment() {
        eprintln!("staterun: {e}");
    }
    let a: Vec<String> = std::env::args().collect();
    let usage = "usage: staterun gen FILE N | staterun run FILE STEPS THREADS SCHEME [SORT_EVERY [SKIN]] | staterun resume FILE STEPS THREADS";
    let arg = |k: usize| a.get(k).map(String::as_str).expect(usage);
    let path = std::path::Path::new(arg(2));
    match arg(1) {
        "gen" => {
            let box_ = setup::BoundingBox {
                n: arg(3).parse().expect("N: a particle count"),
                solids_fraction: 0.4,
                restitution: 1.0,
                seed: 1,
                ..Default::default()
            };
            let c = box_.generate().expect("a valid box");
            let stored: Stored = (c.positions, c.velocities, c.radii, c.densities, c.domain);
            std::fs::write(path, postcard::to_allocvec(&stored).expect("encodable"))
                .expect("a writable FILE");
        }
        "run" => {
            let steps: u64 = arg(3).parse().expect("STEPS: a step count");
            let threads: usize = arg(4).parse().expect("THREADS: a thread count");
            let scheme = Scheme::parse(arg(5)).expect("SCHEME: soft or hybrid");
            let sort_every = a
                .get(6)
                .filter(|s| s.as_str() != "-")
                .map(|s| s.parse().expect("SORT_EVERY: a build count"));
            // SKIN in mean diameters (the default when left out).
            let skin_d: Option<f64> = a.get(7).map(|s| s.parse().expect("SKIN: diameters"));
            let bytes = std::fs::read(path).expect("a readable FILE");
            let (x, v, r, rho, domain): Stored =
                postcard::from_bytes(&bytes).expect("a FILE written by `staterun gen`");
            drop(bytes);
            // Copies sized exactly (decoding grows its vectors step by step).
            let p = Particles::new(x.to_vec(), v.to_vec(), r.to_vec(), rho.to_vec())
                .expect("valid particles");
            let mean_d = 2.0 * p.radii.iter().sum::<f64>() / p.len() as f64;
            drop((x, v, r, rho));
            let params = SimulationParams {
                threads: Some(threads),
                scheme,
                restitution: 1.0,
                sort_every,
                skin: skin_d.map(|k| k * mean_d),
                ..Default::default()
            };
            let mut sim = Simulation::new(p, domain, &params).expect("a valid simulation");
            let t = std::time::Instant::now();
            sim.run_steps(steps, u64::MAX).expect("a healthy run");
            println!(
                "{steps} steps {:.3}s, {} list builds, {} sorts, {} near checks, {:.2} entries a particle, skin {:.3} d",
                t.elapsed().as_secs_f64(),
                sim.neighbor_builds(),
                sim.sorts(),
                sim.near_checks(),
                sim.neighbor_entries() as f64 / sim.particles().len() as f64,
                sim.skin() / mean_d
            );
            println!("{:?}", sim.timings());
        }
        "resume" => {
            let steps: u64 = arg(3).parse().expect("STEPS: a step count");
            let threads: usize = arg(4).parse().expect("THREADS: a thread count");
            let (mut sim, _) = checkpoint::load(path, Some(threads)).expect("a checkpoint");
            let t = std::time::Instant::now();
            sim.run_steps(steps, u64::MAX).expect("a healthy run");
            println!(
                "{steps} steps {:.3}s, {} list builds, {:.2} entries a particle, {} contacts",
                t.elapsed().as_secs_f64(),
                sim.neighbor_builds(),
                sim.neighbor_entries() as f64 / sim.particles().len() as f64,
                sim.sample().contacts(),
            );
            println!("{:?}", sim.timings());
        }
        _ => panic!("{usage}"),
    }
}
