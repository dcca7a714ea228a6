//! A bed settling under gravity in a closed box, hybrid against soft sphere (issue 7).
//!
//! 1000 particles start as a gas at phi = 0.2 (the box case generator) with e = 0.3 and fall
//! for 0.45 s, then the contacts are averaged over 0.15 s (the frictionless bed keeps creeping
//! and rearranging in bursts). As the bed forms, the hybrid's clusters grow past the fallback
//! threshold and it integrates the whole bed with the soft-sphere scheme (dt / n_sub =
//! t_coll / 10, the soft scheme's step); it must leave the same bed.
//!
//! Tolerances, from measurements: the bed's mean height agrees within 2 % (measured: 0.005 %
//! to 1.2 %); the time-averaged contact count of the frictionless bed, averaged over three
//! seeds, within 10 %, because soft-sphere realisations of different seeds differ by up to
//! 10 % (2436 to 2842 contacts over 12 seeds; see the test); `benchmarks/settling_bed.py`
//! compares the averages of 12 seeds.
//! Energy: kinetic + elastic + potential + dissipated stays within 3e-2 of M g L through every
//! hand-over between the hybrid and its fallback. That is the soft integrator's own error in
//! enduring dissipative contacts at t_coll/10 (its booking of the dashpot's and the tangential
//! spring's work is second order per step), measured 8.2e-3 (mu = 0; 8.9e-3 with the plain
//! dashpot) and 1.6e-2 (mu = 0.3) for the soft scheme, 8.1e-3 and 1.5e-2 for the hybrid: the
//! hand-overs add nothing visible. With friction (mu = 0.3) the bed comes to rest and single
//! realisations compare more closely (see the second test).

use hybrid_dem_core::*;

const G: f64 = 9.81;

fn bed(scheme: Scheme, seed: u64, friction: f64) -> Simulation {
    let b = setup::BoundingBox {
        n: 1000,
        solids_fraction: 0.2,
        restitution: 0.3,
        friction,
        seed,
        ..Default::default()
    };
    let c = b.generate().unwrap();
    let p = Particles::new(c.positions, c.velocities, c.radii, c.densities).unwrap();
    let params = SimulationParams {
        restitution: 0.3,
        friction,
        scheme,
        gravity: [0.0, 0.0, -G],
        threads: Some(2),
        ..Default::default()
    };
    Simulation::new(p, c.domain, &params).unwrap()
}

fn mean_height(sim: &Simulation) -> f64 {
    let z = &sim.particles().positions;
    z.iter().map(|x| x[2]).sum::<f64>() / z.len() as f64
}

/// Contacts averaged over the samples after `from` [s].
fn mean_contacts(sim: &Simulation, from: f64) -> f64 {
    let tail: Vec<_> = sim.samples().iter().filter(|s| s.time > from).collect();
    tail.iter()
        .map(|s| (s.particle_contacts + s.wall_contacts) as f64)
        .sum::<f64>()
        / tail.len() as f64
}

/// Settles the bed with both schemes from the same initial states, one per seed; returns
/// (height, contacts) of soft and hybrid, each averaged over the seeds.
fn settle_both(friction: f64, seeds: &[u64]) -> [(f64, f64); 2] {
    let (settle, hold) = (0.45, 0.15);
    let mut runs = Vec::new();
    for (scheme, &seed) in [Scheme::Soft, Scheme::Hybrid]
        .iter()
        .flat_map(|&s| seeds.iter().map(move |seed| (s, seed)))
    {
        let mut sim = bed(scheme, seed, friction);
        let l = sim.domain.lengths.unwrap()[2];
        let scale = sim.particles().masses.iter().sum::<f64>() * G * l;
        let e0 = sim.sample().total();
        sim.run_until(settle, Some(0.01)).unwrap();
        sim.run_until(settle + hold, Some(0.005)).unwrap();
        let drift = sim
            .samples()
            .iter()
            .map(|s| (s.total() + s.dissipated() - e0).abs())
            .fold(0.0, f64::max)
            / scale;
        let (z, c) = (mean_height(&sim), mean_contacts(&sim, settle + 1e-9));
        let st = sim.collision_statistics();
        println!(
            "mu = {friction} seed {seed} {scheme:?}: mean height {z:.5e} m, contacts {c:.1}, max |E + D - E0| / (M g L) {drift:.2e}, fallback entries {}, steps {}",
            st.fallback_entries, st.fallback_steps
        );
        assert!(drift < 3e-2, "{scheme:?}: energy drift {drift:e}");
        if scheme == Scheme::Hybrid {
            assert!(st.fallback_entries > 0, "the bed must use the fallback");
        }
        runs.push((z, c));
    }
    let k = seeds.len() as f64;
    let mean = |rs: &[(f64, f64)]| {
        let (z, c) = rs.iter().fold((0.0, 0.0), |a, r| (a.0 + r.0, a.1 + r.1));
        (z / k, c / k)
    };
    let (soft, hybrid) = runs.split_at(seeds.len());
    [mean(soft), mean(hybrid)]
}

#[test]
fn settling_bed_matches_the_soft_sphere() {
    // Averaged over three seeds: single frictionless realisations scatter by 5.5 % in their
    // contact count (standard deviations of 149 and 143 contacts over seeds 1 - 12, soft and
    // hybrid), so the mean of three by 3.2 % per scheme and the ratio of two such means by
    // 4.5 %: the 10 % tolerance is 2.2 standard deviations. (With seed 1 alone the two
    // schemes' realisations were 11 % apart, with seed 2 13 % the other way.)
    let [(zs, cs), (zh, ch)] = settle_both(0.0, &[1, 2, 3]);
    assert!((zh / zs - 1.0).abs() < 0.02, "height {zh} vs {zs}");
    assert!((ch / cs - 1.0).abs() < 0.10, "contacts {ch} vs {cs}");
}

#[test]
fn frictional_settling_bed_matches_the_soft_sphere() {
    // A frictional bed (mu = 0.3) comes to rest: four seeds gave height ratios 0.998..1.003 and
    // contact ratios 0.977..0.999 (benchmarks/settling_bed.py --friction 0.3); held to 2 % and
    // 3 % (the seeds' own spread).
    let [(zs, cs), (zh, ch)] = settle_both(0.3, &[1]);
    assert!((zh / zs - 1.0).abs() < 0.02, "height {zh} vs {zs}");
    assert!((ch / cs - 1.0).abs() < 0.03, "contacts {ch} vs {cs}");
}

/// The fallback is the soft scheme at dt_factor = n_sub and integrates on the soft scheme's list
/// (skin 0.1 mean diameter at these speeds; the hybrid's 0.2 gave it a fifth more entries a
/// particle in a settled bed), and the hybrid gets its own skin back when it returns. A dense,
/// strongly damped gas (phi = 0.55, e = 0.3) goes in and out of the fallback within 0.01 s.
#[test]
fn the_fallback_builds_on_the_soft_schemes_skin() {
    let b = setup::BoundingBox {
        n: 1000,
        solids_fraction: 0.55,
        restitution: 0.3,
        seed: 4,
        ..Default::default()
    };
    let c = b.generate().unwrap();
    let p = Particles::new(c.positions, c.velocities, c.radii, c.densities).unwrap();
    let d = 2.0 * p.radii.iter().sum::<f64>() / p.len() as f64;
    let params = SimulationParams {
        restitution: 0.3,
        scheme: Scheme::Hybrid,
        threads: Some(1),
        ..Default::default()
    };
    let mut sim = Simulation::new(p, c.domain, &params).unwrap();
    let (mut soft_steps, mut hybrid_steps_after) = (0, 0);
    for _ in 0..400 {
        sim.run_steps(1, u64::MAX).unwrap();
        let skin = sim.skin() / d;
        if sim.in_fallback() {
            soft_steps += 1;
            assert!((0.1..0.15).contains(&skin), "skin {skin} d in the fallback");
        } else {
            if soft_steps > 0 {
                hybrid_steps_after += 1;
            }
            assert!(skin >= 0.2, "skin {skin} d in the hybrid's steps");
        }
    }
    assert!(
        soft_steps > 0 && hybrid_steps_after > 0,
        "in the fallback for {soft_steps} steps, {hybrid_steps_after} hybrid steps after"
    );
}
