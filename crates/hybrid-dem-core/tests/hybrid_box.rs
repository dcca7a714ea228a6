//! The hybrid scheme on the paper's box (Buist et al. 2017, Figures 2 and 3; spec V5, V7).
//!
//! * phi = 0.4, e = 1, N = 4000, 0.1 s: total energy within 0.5 % of its initial value at every
//!   sample with n_sub = 10 and within 0.05 % with n_sub = 40 (the spec's prototype measured
//!   +0.26 % and +0.01 %: velocity Verlet in the clusters leaves an O((omega0 h)^2) error); the
//!   kinetic energy stays flat (stored velocities are post-collision, Figure 2) and the collision
//!   count is near the paper's "about 50 per particle".
//! * phi = 0.5, e = 0.9, same initial states for both schemes, 4 velocity seeds: E(t)/E(0) of the
//!   hybrid within 2 % (mean over seeds) and 5 % (each seed) of the soft-sphere scheme at
//!   dt = t_coll/50 at every sample; binary share within 1 percentage point (spec V7: the
//!   seed-to-seed spread is about 2 % at 0.1 s).
//!
//! Release mode (CI runs it so): about 1 minute on 2 cores, mostly the soft reference.

use hybrid_dem_core::*;

fn run(b: &setup::BoundingBox, scheme: Scheme, dt_factor: f64, n_sub: usize) -> Simulation {
    run_sampled(b, scheme, dt_factor, n_sub, 2e-3)
}

fn run_sampled(
    b: &setup::BoundingBox,
    scheme: Scheme,
    dt_factor: f64,
    n_sub: usize,
    every: f64,
) -> Simulation {
    let c = b.generate().unwrap();
    let p = Particles::new(c.positions, c.velocities, c.radii, c.densities).unwrap();
    let params = SimulationParams {
        restitution: b.restitution,
        scheme,
        dt_factor,
        n_sub,
        ..Default::default()
    };
    let mut sim = Simulation::new(p, c.domain, &params).unwrap();
    sim.run_until(0.1, Some(every)).unwrap();
    sim
}

/// E(t)/E(0) at time t [s], linearly interpolated between samples (the schemes sample on their
/// own step grids; samples 0.5 ms apart keep the interpolation error below 1e-3).
fn energy_at(sim: &Simulation, t: f64) -> f64 {
    let s = sim.samples();
    let e0 = s[0].total();
    let k = s.partition_point(|x| x.time < t).clamp(1, s.len() - 1);
    let (a, b) = (&s[k - 1], &s[k]);
    let f = ((t - a.time) / (b.time - a.time)).clamp(0.0, 1.0);
    (a.total() + f * (b.total() - a.total())) / e0
}

#[test]
fn elastic_box_conserves_energy_and_keeps_kinetic_energy_flat() {
    let b = setup::BoundingBox::default();
    for &(n_sub, tol) in &[(10, 5e-3), (40, 5e-4)] {
        let sim = run(&b, Scheme::Hybrid, 1.0, n_sub);
        assert_eq!(sim.steps(), 1071);
        let s = sim.samples();
        let e0 = s[0].total();
        let worst = s
            .iter()
            .map(|x| (x.total() / e0 - 1.0).abs())
            .fold(0.0, f64::max);
        let k_min = s
            .iter()
            .map(|x| x.kinetic() / e0)
            .fold(f64::INFINITY, f64::min);
        let stats = sim.collision_statistics();
        println!("n_sub {n_sub}: max |E/E0 - 1| = {worst:.2e}, min KE/E0 = {k_min:.5}, {stats:?}");
        assert!(
            worst < tol,
            "n_sub {n_sub}: total energy deviates by {worst:e}"
        );
        // Flat: only the energy parked in the springs of the few soft clusters is missing.
        assert!(k_min > 0.995, "kinetic energy dips to {k_min}");
        assert!((45.0..53.0).contains(&stats.collisions_per_particle));
        assert!(stats.analytic_binaries > 80_000 && stats.cluster_particle_step_share < 0.05);
    }
}

#[test]
fn dissipative_box_matches_the_fine_soft_sphere_scheme() {
    let mut mean_h = Vec::new();
    let mut mean_s = Vec::new();
    let mut shares = (0.0, 0.0);
    let seeds = [1u64, 2, 3, 4];
    for &seed in &seeds {
        let b = setup::BoundingBox {
            solids_fraction: 0.5,
            restitution: 0.9,
            seed: 7,
            velocity_seed: Some(seed),
            ..Default::default()
        };
        let h = run_sampled(&b, Scheme::Hybrid, 1.0, 10, 5e-4);
        let s = run_sampled(&b, Scheme::Soft, 50.0, 10, 5e-4);
        let times: Vec<f64> = (0..=50).map(|k| k as f64 * 2e-3).collect();
        let eh: Vec<f64> = times.iter().map(|&t| energy_at(&h, t)).collect();
        let es: Vec<f64> = times.iter().map(|&t| energy_at(&s, t)).collect();
        for (k, (a, b)) in eh.iter().zip(&es).enumerate() {
            assert!(
                (a / b - 1.0).abs() < 0.05,
                "seed {seed}, t = {}: hybrid {a} vs soft {b}",
                times[k]
            );
        }
        mean_h.push(eh);
        mean_s.push(es);
        let (sh, ss) = (
            h.collision_statistics().binary_share,
            s.collision_statistics().binary_share,
        );
        println!(
            "seed {seed}: E(0.1)/E0 hybrid {:.5} soft {:.5}; binary share {sh:.4} vs {ss:.4}",
            mean_h.last().unwrap()[50],
            mean_s.last().unwrap()[50]
        );
        shares.0 += sh / seeds.len() as f64;
        shares.1 += ss / seeds.len() as f64;
    }
    let mut worst: f64 = 0.0;
    for k in 0..=50 {
        let h: f64 = mean_h.iter().map(|c| c[k]).sum::<f64>() / seeds.len() as f64;
        let s: f64 = mean_s.iter().map(|c| c[k]).sum::<f64>() / seeds.len() as f64;
        worst = worst.max((h / s - 1.0).abs());
        if k % 5 == 0 {
            println!(
                "t = {:.3} s: E/E0 hybrid {h:.5} soft {s:.5} ratio {:.4}",
                k as f64 * 2e-3,
                h / s
            );
        }
    }
    println!(
        "mean over seeds: worst |E_h/E_s - 1| = {worst:.4}; binary share {:.4} vs {:.4}",
        shares.0, shares.1
    );
    assert!(
        worst < 0.02,
        "seed-averaged energy decay differs by {worst}"
    );
    assert!(
        (shares.0 - shares.1).abs() < 0.01,
        "binary share {} vs {}",
        shares.0,
        shares.1
    );
}
