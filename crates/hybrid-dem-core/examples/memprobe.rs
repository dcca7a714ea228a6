//! Resident memory at each stage of a run, in bytes per particle above what was resident
//! before the simulation was built (as `hybrid-dem bench` counts it, the input arrays
//! included), the allocations per step, and the cost of a spatial re-sort: `memprobe N SCHEME STEPS [SORT_EVERY or -]` (Linux, glibc).
use hybrid_dem_core::*;
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering::Relaxed};

/// The system allocator, counting the bytes live (to tell the engine's data from the heap's
/// overhead and fragmentation).
struct Counting;
static LIVE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);
/// Calls to `alloc` and `realloc` (growths) so far.
static CALLS: AtomicUsize = AtomicUsize::new(0);
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        CALLS.fetch_add(1, Relaxed);
        let now = LIVE.fetch_add(l.size(), Relaxed) + l.size();
        PEAK.fetch_max(now, Relaxed);
        // SAFETY: forwarded unchanged.
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        LIVE.fetch_sub(l.size(), Relaxed);
        // SAFETY: forwarded unchanged.
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        CALLS.fetch_add(1, Relaxed);
        let now = LIVE.fetch_add(n, Relaxed) + n;
        PEAK.fetch_max(now, Relaxed);
        LIVE.fetch_sub(l.size(), Relaxed);
        // SAFETY: forwarded unchanged.
        unsafe { System.realloc(p, l, n) }
    }
}
#[global_allocator]
static GLOBAL: Counting = Counting;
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
/// Hands freed heap back to the OS (as `hybrid-dem bench` does), then resets the peak counter.
fn reset() {
    unsafe extern "C" {
        fn malloc_trim(pad: usize) -> i32;
    }
    // SAFETY: glibc's malloc_trim only walks its own free lists.
    unsafe {
        malloc_trim(0);
    }
    std::fs::write("/proc/self/clear_refs", "5").unwrap();
}
fn main() {
    let a: Vec<String> = std::env::args().collect();
    let n: usize = a[1].parse().unwrap();
    let scheme = Scheme::parse(&a[2]).unwrap();
    let steps: u64 = a[3].parse().unwrap();
    let sort_every: Option<u64> = a
        .get(4)
        .filter(|s| s.as_str() != "-")
        .map(|s| s.parse().unwrap());
    let b = setup::BoundingBox {
        n,
        ..Default::default()
    };
    let c = b.generate().unwrap();
    reset();
    // As if the input were copied (from Python's arrays).
    let base = status("VmRSS") - (n * (24 + 24 + 8 + 8)) as f64;
    let live0 = LIVE.load(Relaxed) as f64 - (n * (24 + 24 + 8 + 8)) as f64;
    PEAK.store(0, Relaxed);
    let p = Particles::new(c.positions, c.velocities, c.radii, c.densities).unwrap();
    let params = SimulationParams {
        threads: Some(2),
        scheme,
        sort_every,
        ..Default::default()
    };
    let mut sim = Simulation::new(p, c.domain, &params).unwrap();
    let pr = |what: &str, base: f64| {
        println!(
            "{what:<24} rss {:>5.0} B/p  hwm {:>5.0} B/p  live {:>5.0} B/p  peak live {:>5.0} B/p",
            (status("VmRSS") - base) / n as f64,
            (status("VmHWM") - base) / n as f64,
            (LIVE.load(Relaxed) as f64 - live0) / n as f64,
            (PEAK.load(Relaxed) as f64 - live0) / n as f64,
        )
    };
    pr("after new", base);
    sim.run_steps(1, 1000).unwrap();
    pr("after 1 step", base);
    let calls = CALLS.load(Relaxed);
    sim.run_steps(steps, 1000).unwrap();
    pr(&format!("after {steps} steps"), base);
    println!(
        "allocations per step   {:.1} (alloc and realloc calls over the {steps} steps)",
        (CALLS.load(Relaxed) - calls) as f64 / steps as f64
    );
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
