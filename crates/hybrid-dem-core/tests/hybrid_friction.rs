//! Frictional binary collisions of the hybrid scheme (issue 7; spec E18-E22, A12).
//!
//! The hybrid solves a frictional binary with the 3-parameter impulse model (e, mu, beta = e);
//! the soft sphere integrates the Cundall-Strack tangential spring (k_t = 2/7 k_n, eta_t = 2/7
//! eta_n) with a Coulomb cap. Against the soft sphere at dt = t_coll/100: rebound angle and spin
//! within 2 % (the tolerance), for sliding and sticking impacts, particle-particle and
//! particle-wall. The hybrid's energy bookkeeping is exact for a binary: kinetic (both kinds) +
//! dissipated stays constant to round-off; in a frictional box both schemes close their energy
//! balance as well as without friction.

use hybrid_dem_core::*;

const D: f64 = 3e-3;
const RHO: f64 = 2500.0;

fn params(scheme: Scheme, mu: f64, e: f64, dt_factor: f64) -> SimulationParams {
    SimulationParams {
        restitution: e,
        friction: mu,
        scheme,
        dt_factor,
        threads: Some(1),
        ..Default::default()
    }
}

/// Runs a pair until 30 contact durations have passed.
fn pair(scheme: Scheme, mu: f64, e: f64, u: f64, ut: f64, spin: f64) -> Simulation {
    let gap = 5e-5;
    let mut p = Particles::new(
        vec![[0.0; 3], [D + gap, 0.0, 0.0]],
        vec![[u, ut, 0.0], [-u, -ut, 0.0]],
        vec![D / 2.0; 2],
        vec![RHO; 2],
    )
    .unwrap();
    p.angular_velocities = vec![[0.0, 0.0, spin], [0.0; 3]];
    let dt_factor = if scheme == Scheme::Soft { 100.0 } else { 1.0 };
    let mut sim =
        Simulation::new(p, Domain::unbounded(), &params(scheme, mu, e, dt_factor)).unwrap();
    let t = sim.collision_time() * 30.0 + gap / (2.0 * u);
    sim.run_until(t, None).unwrap();
    sim
}

fn wall(scheme: Scheme, mu: f64, e: f64, u: f64, ut: f64, spin: f64) -> Simulation {
    let l = 20.0 * D;
    let mut p = Particles::new(
        vec![[D / 2.0 + 5e-5, l / 2.0, l / 2.0]],
        vec![[-u, ut, 0.0]],
        vec![D / 2.0],
        vec![RHO],
    )
    .unwrap();
    p.angular_velocities = vec![[0.0, 0.0, spin]];
    let dt_factor = if scheme == Scheme::Soft { 100.0 } else { 1.0 };
    let domain = Domain::new(Some([l; 3]), [false; 3]).unwrap();
    let mut sim = Simulation::new(p, domain, &params(scheme, mu, e, dt_factor)).unwrap();
    let t = sim.collision_time() * 30.0 + 5e-5 / u;
    sim.run_until(t, None).unwrap();
    sim
}

/// (rebound angle of particle 0's velocity from the x axis [rad], its spin about z [rad/s]).
fn outcome(s: &Simulation) -> (f64, f64) {
    let v = s.particles().velocities[0];
    (
        v[1].atan2(v[0].abs()),
        s.particles().angular_velocities[0][2],
    )
}

#[test]
fn frictional_binaries_match_the_soft_sphere() {
    // (mu, e, normal speed, tangential speed [m/s], spin of particle 0 [rad/s]): sliding
    // impacts (large slip) and sticking ones (small slip, large mu).
    let cases = [
        (0.1, 0.9, 0.1, 0.1, 0.0),
        (0.3, 0.7, 0.1, 0.05, 0.0),
        (0.5, 0.9, 0.1, 0.01, 0.0),
        (0.5, 0.8, 0.1, 0.0, 20.0),
    ];
    for (kind, run) in [
        (
            "pair",
            pair as fn(Scheme, f64, f64, f64, f64, f64) -> Simulation,
        ),
        ("wall", wall),
    ] {
        for &(mu, e, u, ut, spin) in &cases {
            let h = run(Scheme::Hybrid, mu, e, u, ut, spin);
            let s = run(Scheme::Soft, mu, e, u, ut, spin);
            assert!(
                h.collision_statistics().analytic_binaries == 1,
                "{kind}: one binary"
            );
            let (ah, wh) = outcome(&h);
            let (as_, ws) = outcome(&s);
            println!(
                "{kind} mu={mu} e={e} ut={ut} spin={spin}: angle {ah:.5} vs {as_:.5} ({:+.2e}), spin {wh:.3} vs {ws:.3} ({:+.2e})",
                ah / as_ - 1.0,
                wh / ws - 1.0
            );
            assert!(
                (ah / as_ - 1.0).abs() < 0.02 || (ah - as_).abs() < 1e-4,
                "{kind} angle"
            );
            assert!((wh / ws - 1.0).abs() < 0.02, "{kind} spin");
        }
    }
}

#[test]
fn frictional_binary_books_its_energy_exactly() {
    for run in [
        pair as fn(Scheme, f64, f64, f64, f64, f64) -> Simulation,
        wall,
    ] {
        for &(mu, e, ut, spin) in &[(0.1, 0.9, 0.1, 0.0), (0.5, 0.8, 0.01, 30.0)] {
            let mut sim = run(Scheme::Hybrid, mu, e, 0.1, ut, spin);
            let s0 = sim.samples()[0];
            sim.sample_now();
            let s1 = *sim.samples().last().unwrap();
            let e0 = s0.kinetic();
            let e1 = s1.kinetic() + s1.dissipated();
            assert!(s1.dissipated_tangential > 0.0);
            assert!((e1 / e0 - 1.0).abs() < 1e-12, "{e1} vs {e0}");
        }
    }
}

/// Largest |(E + D)/E0 - 1| over the samples of a box of 2000 particles (phi = 0.4, e = 0.5,
/// friction `mu`) run for 0.01 s [-].
fn box_balance(scheme: Scheme, mu: f64, dt_factor: f64, n_sub: usize) -> f64 {
    let b = setup::BoundingBox {
        n: 2000,
        solids_fraction: 0.4,
        restitution: 0.5,
        seed: 2,
        ..Default::default()
    };
    let c = b.generate().unwrap();
    let p = Particles::new(c.positions, c.velocities, c.radii, c.densities).unwrap();
    let params = SimulationParams {
        n_sub,
        threads: Some(2),
        ..params(scheme, mu, 0.5, dt_factor)
    };
    let mut sim = Simulation::new(p, c.domain, &params).unwrap();
    sim.run_until(0.01, Some(1e-3)).unwrap();
    let s = sim.samples();
    let e0 = s[0].total();
    s.iter()
        .map(|x| ((x.total() + x.dissipated()) / e0 - 1.0).abs())
        .fold(0.0, f64::max)
}

/// Kinetic + elastic (normal and tangential springs) + dissipated is conserved in a frictional
/// box as well as in a frictionless one: what remains is the integrator's own error, which
/// shrinks with the step (over 0.01 s, soft sphere at dt = t_coll/40 and hybrid clusters at
/// n_sub = 40: 4.5e-4 - 7.6e-4 of E0 for mu = 0, 0.02 and 0.5; 4.2e-4 - 6.1e-4 before the
/// spring's work was booked by the midpoint rule, see `friction_energy.rs`, which moved the
/// hybrid's mu = 0.02 from 4.7e-4 to 7.6e-4 and the rest by less). Tolerance 1.5e-3, about
/// twice that. Before the tangential work was taken at the mean of the half-step
/// velocities and a spring's energy booked as dissipated when its contact ends, the same runs
/// were off by 3.6e-2 (soft) and 7.0e-3 (hybrid) at mu = 0.02, 1.1e-2 and 1.9e-3 at mu = 0.5.
#[test]
fn frictional_box_books_its_energy() {
    for mu in [0.0, 0.02, 0.5] {
        let soft = box_balance(Scheme::Soft, mu, 40.0, 10);
        let hybrid = box_balance(Scheme::Hybrid, mu, 10.0, 40);
        println!("mu = {mu}: soft {soft:.2e}, hybrid {hybrid:.2e}");
        assert!(soft < 1.5e-3, "soft sphere, mu = {mu}: {soft}");
        assert!(hybrid < 1.5e-3, "hybrid, mu = {mu}: {hybrid}");
    }
}

/// Without friction no torque acts, so the angular velocities stay exactly zero in both
/// schemes (binaries, walls, clusters, the hybrid's soft-sphere fallback, gravity). Exact, not
/// within a tolerance: a binary's spin jump (E21) is taken from the tangential impulse only;
/// from the whole impulse, n x (j_n n) left spins of about 1e-16 rad/s on frictionless
/// particles, which then fed back into the relative velocities at round-off.
#[test]
fn frictionless_particles_never_spin() {
    for (scheme, phi) in [
        (Scheme::Soft, 0.45),
        (Scheme::Hybrid, 0.45),
        (Scheme::Hybrid, 0.55),
    ] {
        let b = setup::BoundingBox {
            n: 1000,
            solids_fraction: phi,
            restitution: 0.3,
            seed: 3,
            ..Default::default()
        };
        let c = b.generate().unwrap();
        let p = Particles::new(c.positions, c.velocities, c.radii, c.densities).unwrap();
        let params = SimulationParams {
            gravity: [0.0, 0.0, -9.81],
            ..params(scheme, 0.0, 0.3, 10.0)
        };
        let mut sim = Simulation::new(p, c.domain, &params).unwrap();
        sim.run_until(0.01, None).unwrap();
        let stats = sim.collision_statistics();
        assert!(
            stats.binary > 1000 && stats.multibody > 10,
            "{scheme:?}, phi {phi}: binaries and clusters both ran ({stats:?})"
        );
        if phi > 0.5 {
            assert!(
                stats.fallback_entries >= 1,
                "phi {phi}: no fallback ({stats:?})"
            );
        }
        let spinning = sim
            .particles()
            .angular_velocities
            .iter()
            .filter(|w| **w != [0.0; 3])
            .count();
        assert_eq!(spinning, 0, "{scheme:?}, phi {phi}: particles spinning");
    }
}
