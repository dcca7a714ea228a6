//! The paper's bounding box (Buist et al. 2017, Table 2; spec section 9): N = 4000, phi = 0.4,
//! e = 1, six walls, 0.1 s with the soft-sphere scheme at dt = t_coll / 10.
//!
//! Checks: total energy (kinetic + elastic) within 0.5 % of its initial value at every sample
//! (the spec measured a maximum deviation of 4e-4 with this scheme, and VV's energy error is
//! bounded, not drifting); the kinetic energy dips because energy is parked in the springs
//! (the paper's Figure 2); collisions per particle near the paper's "about 50" (the spec's
//! reference: 46.7 particle + 2.3 wall contacts per particle) and a binary share near 93.5 %.
//! Run it in release mode (the CI does): about 3 s.

use hybrid_dem_core::*;

#[test]
fn paper_box_conserves_energy() {
    let case = setup::BoundingBox::default().generate().unwrap();
    assert!(case.packing.min_gap_over_diameter > 0.0);
    let p = Particles::new(case.positions, case.velocities, case.radii, case.densities).unwrap();
    let params = SimulationParams {
        scheme: Scheme::Soft,
        ..Default::default()
    };
    let mut sim = Simulation::new(p, case.domain, &params).unwrap();
    assert_eq!(sim.steps_until(0.1).unwrap(), 10709);
    sim.run_until(0.1, Some(1e-3)).unwrap();
    let s = sim.samples();
    let e0 = s[0].total();
    for x in s {
        assert!(
            (x.total() / e0 - 1.0).abs() < 5e-3,
            "t = {}: E/E0 = {}",
            x.time,
            x.total() / e0
        );
    }
    let kmin = s
        .iter()
        .map(|x| x.kinetic() / e0)
        .fold(f64::INFINITY, f64::min);
    assert!(
        kmin < 0.999,
        "kinetic energy should dip while springs are loaded: {kmin}"
    );
    let stats = sim.collision_statistics();
    println!("{stats:?}");
    assert!(
        (45.0..53.0).contains(&stats.collisions_per_particle),
        "collisions per particle {}",
        stats.collisions_per_particle
    );
    assert!(
        (0.92..0.95).contains(&stats.binary_share),
        "binary share {}",
        stats.binary_share
    );
}
