//! Checkpoint and restart: a run restarted from a checkpoint continues bit-identically to an
//! uninterrupted one, for both schemes (contact history, open hybrid windows and soft clusters
//! included); damaged, truncated and foreign files are refused before anything is decoded.

use std::path::Path;

use hybrid_dem_core::*;

/// A box of 800 particles under gravity; `dense`: phi = 0.55 and e = 0.3, where the hybrid
/// falls back to the global soft-sphere integration, else phi = 0.5 and e = 0.8.
fn sim_in(scheme: Scheme, friction: f64, threads: usize, dense: bool) -> Simulation {
    let (phi, e) = if dense { (0.55, 0.3) } else { (0.5, 0.8) };
    let b = setup::BoundingBox {
        n: 800,
        solids_fraction: phi,
        restitution: e,
        friction,
        periodic: [false, true, false],
        equilibration_sweeps: 50,
        ..Default::default()
    };
    let c = b.generate().unwrap();
    let p = Particles::new(c.positions, c.velocities, c.radii, c.densities).unwrap();
    let params = SimulationParams {
        restitution: e,
        friction,
        gravity: [0.0, 0.0, -9.81],
        threads: Some(threads),
        scheme,
        ..Default::default()
    };
    Simulation::new(p, c.domain, &params).unwrap()
}

fn sim(scheme: Scheme, friction: f64, threads: usize) -> Simulation {
    sim_in(scheme, friction, threads, false)
}

/// Everything a user can observe of a state, bit for bit, with the step count, the list
/// builds, re-sorts and finer list checks (the same object continues the same way).
fn fingerprint(s: &Simulation) -> (Vec<u64>, String, [u64; 4]) {
    let sample = s.sample();
    let p = s.particles();
    let bits = p
        .positions
        .iter()
        .chain(&p.velocities)
        .chain(&p.angular_velocities)
        .flatten()
        .map(|x| x.to_bits())
        .collect();
    let stats = serde_json::to_string(&s.collision_statistics()).unwrap();
    let counts = [s.steps(), s.neighbor_builds(), s.sorts(), s.near_checks()];
    (bits, format!("{sample:?} {stats}"), counts)
}

fn restart_is_bit_identical(scheme: Scheme, friction: f64, first: u64, second: u64, dense: bool) {
    let mut straight = sim_in(scheme, friction, 2, dense);
    straight.run_steps(first + second, 7).unwrap();

    let mut a = sim_in(scheme, friction, 2, dense);
    a.run_steps(first, 7).unwrap();
    let bytes = checkpoint::encode(&a, "{\"note\": 1}").unwrap();
    drop(a);
    // Another thread count on restart: results must not depend on it.
    let (mut b, meta) = checkpoint::decode(&bytes, Path::new("mem"), Some(1)).unwrap();
    assert_eq!(meta, "{\"note\": 1}");
    b.run_steps(second, 7).unwrap();
    let (x, y) = (fingerprint(&straight), fingerprint(&b));
    assert!(x.0 == y.0, "{scheme:?}: state differs after restart");
    assert_eq!(x.1, y.1, "{scheme:?}: diagnostics differ after restart");
    assert_eq!(x.2, y.2);
    let samples = |s: &Simulation| format!("{:?}", s.samples());
    assert_eq!(samples(&straight), samples(&b), "sample history differs");
}

#[test]
fn soft_restart_with_friction_and_gravity() {
    restart_is_bit_identical(Scheme::Soft, 0.3, 333, 400, false);
}

#[test]
fn hybrid_restart_mid_run() {
    // The checkpoint falls in the middle of open binary collisions and of clusters: after 60
    // steps of a phi = 0.5 box, windows and soft contacts are open across the step boundary
    // (the box's initial transient went through the soft fallback before).
    let mut probe = sim(Scheme::Hybrid, 0.0, 1);
    probe.run_steps(60, 7).unwrap();
    let (windows, soft) = probe.hybrid_open_records().unwrap();
    assert!(
        windows > 0 && soft > 0,
        "open windows {windows}, soft contacts {soft}"
    );
    restart_is_bit_identical(Scheme::Hybrid, 0.0, 60, 120, false);
}

#[test]
fn hybrid_restart_after_finer_list_checks() {
    // The checkpoint falls after the hybrid has checked its list pair by pair among near
    // particles (past the box's initial fallback): the restarted run must go on with the same
    // list, the same margin of its last check and the same counts.
    let first = 150;
    let mut probe = sim(Scheme::Hybrid, 0.0, 1);
    probe.run_steps(first, 7).unwrap();
    assert!(
        probe.near_checks() > 0,
        "no finer list check in {first} steps"
    );
    restart_is_bit_identical(Scheme::Hybrid, 0.0, first, 60, false);
}

#[test]
fn hybrid_restarts_between_exact_list_checks() {
    // In a box walled on every axis the hybrid checks its list pair by pair at the present
    // positions, from the particles that the last step's scan found to have moved far (not
    // saved) and the build's cells (not saved): a run restarted every 9 steps, which makes
    // both anew from the saved positions, takes the same decisions (builds, checks) and the
    // same states as one that goes straight on.
    let walled = || {
        let b = setup::BoundingBox {
            n: 1500,
            solids_fraction: 0.4,
            restitution: 1.0,
            equilibration_sweeps: 50,
            ..Default::default()
        };
        let c = b.generate().unwrap();
        let p = Particles::new(c.positions, c.velocities, c.radii, c.densities).unwrap();
        let params = SimulationParams {
            threads: Some(2),
            scheme: Scheme::Hybrid,
            ..Default::default()
        };
        Simulation::new(p, c.domain, &params).unwrap()
    };
    let (pieces, every) = (12, 9);
    let mut straight = walled();
    straight.run_steps(pieces * every, 7).unwrap();
    assert!(
        straight.near_checks() > 2 * straight.neighbor_builds(),
        "{} checks, {} builds: too few checks to compare",
        straight.near_checks(),
        straight.neighbor_builds()
    );
    let mut s = walled();
    for _ in 0..pieces {
        s.run_steps(every, 7).unwrap();
        let bytes = checkpoint::encode(&s, "{}").unwrap();
        s = checkpoint::decode(&bytes, Path::new("mem"), Some(2))
            .unwrap()
            .0;
    }
    let (x, y) = (fingerprint(&straight), fingerprint(&s));
    assert_eq!(x.2, y.2, "steps, builds, sorts, checks");
    assert!(x.0 == y.0, "state differs after the restarts");
    assert_eq!(x.1, y.1, "diagnostics differ after the restarts");
}

#[test]
fn hybrid_restart_in_and_out_of_the_soft_fallback() {
    // The dense box falls back to the global soft-sphere integration; the checkpoint falls
    // inside a fallback stretch, and the run returns to the hybrid and falls back again after it;
    // with friction, so that tangential springs cross the hand-overs.
    let first = 40;
    let mut probe = sim_in(Scheme::Hybrid, 0.3, 1, true);
    probe.run_steps(first, 7).unwrap();
    let at = probe.collision_statistics();
    probe.run_steps(1, 7).unwrap();
    let next = probe.collision_statistics();
    assert!(
        at.fallback_entries > 0 && next.fallback_steps > at.fallback_steps,
        "fallback at the checkpoint: {at:?}"
    );
    probe.run_steps(160, 7).unwrap();
    assert!(probe.collision_statistics().fallback_entries >= 2);
    restart_is_bit_identical(Scheme::Hybrid, 0.3, first, 160, true);
}

#[test]
fn damaged_files_are_refused() {
    let mut a = sim(Scheme::Hybrid, 0.0, 1);
    a.run_steps(10, 5).unwrap();
    let good = checkpoint::encode(&a, "meta").unwrap();
    let p = Path::new("ck.bin");
    let msg = |b: &[u8]| match checkpoint::decode(b, p, None) {
        Err(Error::Checkpoint { message, .. }) => message,
        Err(e) => panic!("wrong error {e}"),
        Ok(_) => panic!("accepted a bad file"),
    };
    assert!(msg(&good[..good.len() - 1]).contains("truncated"));
    assert!(msg(&good[..20]).contains("truncated") || msg(&good[..20]).contains("header"));
    assert!(msg(b"not a checkpoint at all, just text").contains("header"));
    let mut flipped = good.clone();
    let k = flipped.len() / 2;
    flipped[k] ^= 0x10;
    assert!(msg(&flipped).contains("checksum"));
    let mut other = good.clone();
    other[8..12].copy_from_slice(&(checkpoint::FORMAT_VERSION + 1).to_le_bytes());
    assert!(msg(&other).contains("format version"));
    assert!(checkpoint::decode(&good, p, None).is_ok());
}

#[test]
fn save_is_atomic_and_load_reads_it_back() {
    let dir = std::env::temp_dir().join(format!("hdem-ck-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("run.ckpt");
    let mut a = sim(Scheme::Soft, 0.0, 1);
    a.run_steps(20, 5).unwrap();
    checkpoint::save(&a, "first", &path).unwrap();
    a.run_steps(20, 5).unwrap();
    checkpoint::save(&a, "second", &path).unwrap();
    let (b, meta) = checkpoint::load(&path, None).unwrap();
    assert_eq!(meta, "second");
    assert_eq!(b.steps(), 40);
    // Only the checkpoint itself is left: no temporary files.
    let names: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names.len(), 1, "{names:?}");
    std::fs::remove_dir_all(&dir).unwrap();
}
