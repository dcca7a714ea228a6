//! Resident memory at each stage of a run: `memprobe N SCHEME STEPS`.
use hybrid_dem_core::*;
fn status(key: &str) -> f64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap();
    for l in s.lines() {
        if let Some(r) = l.strip_prefix(key) {
            let kb: f64 = r
                .trim_start_matches(':')
                .trim()
                .trim_end_matches(" kB")
                .trim()
                .parse()
                .unwrap();
            return kb * 1024.0;
        }
    }
    0.0
}
fn reset() {
    std::fs::write("/proc/self/clear_refs", "5").unwrap();
}
fn main() {
    let a: Vec<String> = std::env::args().collect();
    let n: usize = a[1].parse().unwrap();
    let scheme = Scheme::parse(&a[2]).unwrap();
    let steps: u64 = a[3].parse().unwrap();
    let b = setup::BoundingBox {
        n,
        ..Default::default()
    };
    let c = b.generate().unwrap();
    let base = status("VmRSS") + (n * (24 + 24 + 8 + 8)) as f64; // as if the input were copied (Python)
    reset();
    let p = Particles::new(c.positions, c.velocities, c.radii, c.densities).unwrap();
    let params = SimulationParams {
        threads: Some(2),
        scheme,
        ..Default::default()
    };
    let mut sim = Simulation::new(p, c.domain, &params).unwrap();
    let pr = |what: &str, base: f64| {
        println!(
            "{what:<24} rss {:>7.0} B/p  hwm {:>7.0} B/p",
            (status("VmRSS") - base) / n as f64,
            (status("VmHWM") - base) / n as f64
        )
    };
    pr("after new", base);
    sim.run_steps(1, 1000).unwrap();
    pr("after 1 step", base);
    sim.run_steps(steps, 1000).unwrap();
    pr(&format!("after {steps} steps"), base);
    let t = std::time::Instant::now();
    sim.sort_particles();
    println!(
        "sort {:.3} s (sorts {})",
        t.elapsed().as_secs_f64(),
        sim.sorts()
    );
    let t = std::time::Instant::now();
    sim.run_steps(1, 1000).unwrap();
    println!("step after sort {:.3} s", t.elapsed().as_secs_f64());
    let t = std::time::Instant::now();
    sim.run_steps(1, 1000).unwrap();
    println!("next step {:.3} s", t.elapsed().as_secs_f64());
    pr("end", base);
}
