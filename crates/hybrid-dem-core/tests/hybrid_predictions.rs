//! The hybrid's line predictions (a plain pair is skipped until its two unchanged lines can
//! meet) never skip a pair that the exact swept test would accept. With the audit on, every
//! skipped pair is tested exactly as well; the count of such pairs must be zero, and a good
//! share of all pairs must have been skipped (or the test would check nothing). Likewise the
//! neighbours that pass 2 (the check of each tentative binary's virtual paths against its
//! neighbours) skips on their start positions: none may be one that its exact test would hit.
//!
//! The cases cover what changes lines or images: binaries and clusters (the paper's box, and a
//! dissipative dense box), periodic wraps at list rebuilds (a periodic frictional gas), and the
//! hand-overs to and from the soft-sphere fallback under gravity (a settling bed); the last two
//! also re-sort the particle storage every other list build (relabelling drops predictions).

use hybrid_dem_core::vec3::Vec3;
use hybrid_dem_core::*;

fn audited(
    b: setup::BoundingBox,
    gravity: Vec3,
    end: f64,
    sort_every: Option<u64>,
) -> (u64, u64, u64, u64, (u64, u64)) {
    let c = b.generate().unwrap();
    let p = Particles::new(c.positions, c.velocities, c.radii, c.densities).unwrap();
    let params = SimulationParams {
        restitution: b.restitution,
        friction: b.friction,
        scheme: Scheme::Hybrid,
        gravity,
        threads: Some(2),
        sort_every,
        ..Default::default()
    };
    let mut sim = Simulation::new(p, c.domain, &params).unwrap();
    sim.audit_predictions(true);
    sim.run_until(end, None).unwrap();
    let (skipped, violations) = sim.prediction_violations().expect("audit on");
    let stats = sim.collision_statistics();
    let pass2 = sim.pass2_violations().expect("audit on");
    (
        skipped,
        violations,
        sim.steps(),
        stats.fallback_entries,
        pass2,
    )
}

fn check(name: &str, r: (u64, u64, u64, u64, (u64, u64)), n: u64, min_skipped_per_step: f64) {
    let (skipped, violations, steps, _, (skipped2, violations2)) = r;
    println!(
        "{name}: skipped {skipped} pairs over {steps} steps, violations {violations}; pass 2 \
         skipped {skipped2} neighbours, violations {violations2}"
    );
    assert_eq!(violations, 0, "{name}: skipped pairs that touch");
    assert_eq!(
        violations2, 0,
        "{name}: pass 2 skipped neighbours that touch"
    );
    // Pass 2 visits the neighbours of the tentative binaries only; most are skipped.
    assert!(skipped2 > 0, "{name}: pass 2 skipped no neighbour");
    assert!(
        skipped as f64 > min_skipped_per_step * (n * steps) as f64,
        "{name}: only {skipped} pairs skipped"
    );
}

#[test]
fn papers_box_and_a_dense_dissipative_box() {
    let b = setup::BoundingBox {
        n: 4000,
        ..Default::default()
    };
    // About 2.2 of the 2.8 pairs per particle are skipped per step (measured).
    check("paper box", audited(b, [0.0; 3], 0.03, None), 4000, 1.0);
    let b = setup::BoundingBox {
        n: 2000,
        solids_fraction: 0.5,
        restitution: 0.7,
        seed: 3,
        ..Default::default()
    };
    check("dense box", audited(b, [0.0; 3], 0.03, None), 2000, 0.5);
}

#[test]
fn periodic_gas_and_settling_bed_with_fallback() {
    let b = setup::BoundingBox {
        n: 1500,
        solids_fraction: 0.3,
        restitution: 0.9,
        friction: 0.3,
        periodic: [true, true, true],
        max_velocity: 1.0,
        seed: 5,
        ..Default::default()
    };
    check(
        "periodic gas",
        audited(b, [0.0; 3], 0.02, Some(2)),
        1500,
        0.5,
    );
    let b = setup::BoundingBox {
        n: 1000,
        solids_fraction: 0.2,
        restitution: 0.3,
        seed: 1,
        ..Default::default()
    };
    let r = audited(b, [0.0, 0.0, -9.81], 0.15, Some(2));
    assert!(r.3 > 0, "the bed must enter the fallback");
    check("settling bed", r, 1000, 0.2);
}
