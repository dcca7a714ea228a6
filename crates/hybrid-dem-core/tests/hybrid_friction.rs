//! Frictional binary collisions of the hybrid scheme (issue 7; spec E18-E22, A12).
//!
//! The hybrid solves a frictional binary with the 3-parameter impulse model (e, mu, beta = e);
//! the soft sphere integrates the Cundall-Strack tangential spring (k_t = 2/7 k_n, eta_t = 2/7
//! eta_n) with a Coulomb cap. Against the soft sphere at dt = t_coll/100: rebound angle and spin
//! within 2 % (the tolerance), for sliding and sticking impacts, particle-particle and
//! particle-wall. The hybrid's energy bookkeeping is exact for a binary: kinetic (both kinds) +
//! dissipated stays constant to round-off; in a frictional box both schemes close their energy
//! balance as well as without friction.
//!
//! The soft-sphere contact law's tangential bookkeeping (`contact::soft_contact`, used by the
//! soft sphere and the hybrid's clusters, soft contacts and fallback) takes the work of a force
//! at the velocities the integrator actually gives: the dashpot's at the mean of the two
//! half-step velocities around its evaluation, the spring's by the midpoint rule, half at the
//! evaluation that sets it and half at the next one (or when its contact ends). An isolated
//! impact books exactly the kinetic energy that friction took; a sphere rolling down an
//! incline, its contact held by gravity, dissipates nothing; a bed settling under gravity never
//! dissipates a negative amount.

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
    let dt_factor = if scheme == Scheme::Soft { 100.0 } else { 1.0 };
    wall_at(scheme, mu, e, u, ut, spin, dt_factor)
}

/// A sphere striking the wall x = 0 at `u` [m/s] with tangential speed `ut` [m/s] and spin
/// `spin` [rad/s], run until 30 contact durations have passed.
fn wall_at(
    scheme: Scheme,
    mu: f64,
    e: f64,
    u: f64,
    ut: f64,
    spin: f64,
    dt_factor: f64,
) -> Simulation {
    let l = 20.0 * D;
    let mut p = Particles::new(
        vec![[D / 2.0 + 5e-5, l / 2.0, l / 2.0]],
        vec![[-u, ut, 0.0]],
        vec![D / 2.0],
        vec![RHO],
    )
    .unwrap();
    p.angular_velocities = vec![[0.0, 0.0, spin]];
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

/// A simulation of the generated box `b` with `params`.
fn in_box(b: &setup::BoundingBox, params: &SimulationParams) -> Simulation {
    let c = b.generate().unwrap();
    let p = Particles::new(c.positions, c.velocities, c.radii, c.densities).unwrap();
    Simulation::new(p, c.domain, params).unwrap()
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
    let params = SimulationParams {
        n_sub,
        threads: Some(2),
        ..params(scheme, mu, 0.5, dt_factor)
    };
    let mut sim = in_box(&b, &params);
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
/// spring's work was booked by the midpoint rule, see the tests below, which moved the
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
        let params = SimulationParams {
            gravity: [0.0, 0.0, -9.81],
            ..params(scheme, 0.0, 0.3, 10.0)
        };
        let mut sim = in_box(&b, &params);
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

/// A sphere striking the wall x = 0 at 0.1 m/s with tangential speed `ut` [m/s] and spin
/// `spin` [rad/s], soft sphere at `dt_factor`: (kinetic energy lost less the normal dashpot's
/// booked loss, the booked tangential loss) [J], after the contact.
fn wall_impact(mu: f64, e: f64, ut: f64, spin: f64, dt_factor: f64) -> (f64, f64) {
    let mut sim = wall_at(Scheme::Soft, mu, e, 0.1, ut, spin, dt_factor);
    sim.sample_now();
    let (s0, s1) = (sim.samples()[0], *sim.samples().last().unwrap());
    (
        s0.kinetic() - s1.kinetic() - s1.dissipated_normal,
        s1.dissipated_tangential,
    )
}

/// At a wall the normal never turns and the normal force does not depend on the tangential
/// motion, so the normal motion with friction is the same as without: what friction took is
/// the difference of the two runs' kinetic losses (less their normal dashpots'), and it must
/// equal the booked tangential loss. Sliding (mu = 0.02, 0.1), sticking (0.5 with a small
/// slip) and spin-driven impacts, at dt = t_coll/10 and /40. Measured: within 4.4e-13
/// (relative); the smallest loss, 1e-10 J, is a difference of kinetic energies of 2e-7 J, so
/// round-off alone is about 1e-13 of it. Tolerance 1e-9. Without the spring's last half kick
/// (booked when the contact ends, `contact::spring_release`) the same impacts were off by
/// 3.8e-4 to 0.51.
#[test]
fn an_isolated_impact_books_what_friction_took() {
    let cases = [
        (0.1, 0.9, 0.1, 0.0),
        (0.3, 0.7, 0.05, 0.0),
        (0.5, 0.9, 0.01, 0.0),
        (0.5, 0.8, 0.0, 20.0),
        (0.02, 0.5, 0.1, 0.0),
    ];
    for &(mu, e, ut, spin) in &cases {
        for dt_factor in [10.0, 40.0] {
            let (frictionless, _) = wall_impact(0.0, e, ut, spin, dt_factor);
            let (with_friction, booked) = wall_impact(mu, e, ut, spin, dt_factor);
            let taken = with_friction - frictionless;
            assert!(taken > 0.0);
            let rel = booked / taken - 1.0;
            println!("mu {mu} e {e} ut {ut} spin {spin} dt_factor {dt_factor}: {rel:+.2e}");
            assert!(
                rel.abs() < 1e-9,
                "mu {mu}, e {e}, dt_factor {dt_factor}: {rel}"
            );
        }
    }
}

/// A sphere resting on the wall z = 0 (at its equilibrium overlap) under gravity tilted by 30
/// degrees, mu = 0.5 (above the rolling limit 2/7 tan 30 = 0.165): it rolls without slipping,
/// its contact held by gravity, with F_t = 2/7 m g sin 30. Rolling dissipates nothing: after
/// the first 0.01 s (the tangential spring's start-up, 1.9e-13 J) the booked tangential loss
/// may not move by more than 1e-3 of the spring's energy at rolling, F_t^2 / (2 k_t) (measured:
/// 1e-13 of it, round-off). Taking the spring's work at the velocity that its force alone would
/// give at the full step (exact for an isolated contact only) booked -1.6e-11 J in the start-up
/// and -1.5e-10 J (680 times the spring's energy) in the next 0.09 s: energy gained from nothing,
/// at a steady rate in a contact at rest. The speed follows 5/7 g sin 30 t to 1e-9 (relative;
/// measured 1.4e-13).
#[test]
fn a_rolling_sphere_dissipates_nothing() {
    let l = 200.0 * D;
    let (g_s, g_c) = (9.81 * 0.5, 9.81 * 0.75f64.sqrt());
    let m = RHO * std::f64::consts::PI / 6.0 * D * D * D;
    let defaults = SimulationParams::default();
    let delta = m * g_c / defaults.stiffness;
    let f_t = 2.0 / 7.0 * m * g_s;
    let k_t = 2.0 / 7.0 * defaults.stiffness;
    let spring = f_t * f_t / (2.0 * k_t);
    for scheme in [Scheme::Soft, Scheme::Hybrid] {
        let p = Particles::new(
            vec![[l / 2.0, l / 2.0, D / 2.0 - delta]],
            vec![[0.0; 3]],
            vec![D / 2.0],
            vec![RHO],
        )
        .unwrap();
        let domain = Domain::new(Some([l; 3]), [true, true, false]).unwrap();
        let params = SimulationParams {
            gravity: [g_s, 0.0, -g_c],
            ..params(scheme, 0.5, 0.7, 10.0)
        };
        let mut sim = Simulation::new(p, domain, &params).unwrap();
        sim.run_until(0.01, None).unwrap();
        sim.sample_now();
        let d0 = sim.samples().last().unwrap().dissipated_tangential;
        sim.run_until(0.1, None).unwrap();
        sim.sample_now();
        let s = *sim.samples().last().unwrap();
        let moved = s.dissipated_tangential - d0;
        let v = sim.particles().velocities[0][0];
        let v_exact = 5.0 / 7.0 * g_s * s.time;
        println!(
            "{scheme:?}: start-up {d0:.3e} J, then {moved:+.3e} J ({:+.2e} of the spring's), v {:+.2e}",
            moved / spring,
            v / v_exact - 1.0
        );
        assert!(d0 >= 0.0 && d0 < 10.0 * spring, "{scheme:?}: start-up {d0}");
        assert!(moved.abs() < 1e-3 * spring, "{scheme:?}: {moved} J");
        assert!((v / v_exact - 1.0).abs() < 1e-9, "{scheme:?}: v = {v}");
    }
}

/// 400 particles (phi = 0.4, e = 0.7, mu = 0.3) fall and settle onto the floor for 0.3 s,
/// both schemes at their defaults (soft at dt = t_coll/10). Once the bed rests its contacts
/// are held by gravity and the neighbours. The booked tangential loss may never fall from one
/// sample to the next by more than 1e-6 of its final value (measured: 1.8e-10 soft, 5.6e-10
/// hybrid; with the spring's work at the velocity of its force alone the loss fell steadily,
/// up to 5.1e-4 of it a sample). Total + dissipated stays within 1e-2 of the initial energy
/// (measured 3.6e-3 soft, 3.2e-3 hybrid; 1.8e-2 and growing with the old form; a frictionless
/// bed's own integration error is of the same size: 5.4e-3 for 2000 particles over 0.15 s at
/// dt = t_coll/10).
#[test]
fn a_settling_bed_never_dissipates_a_negative_amount() {
    for scheme in [Scheme::Soft, Scheme::Hybrid] {
        let b = setup::BoundingBox {
            n: 400,
            solids_fraction: 0.4,
            restitution: 0.7,
            seed: 1,
            ..Default::default()
        };
        let params = SimulationParams {
            gravity: [0.0, 0.0, -9.81],
            ..params(scheme, 0.3, 0.7, 10.0)
        };
        let mut sim = in_box(&b, &params);
        sim.run_until(0.3, Some(2e-3)).unwrap();
        let s = sim.samples();
        let last = s.last().unwrap();
        let fall = s
            .windows(2)
            .map(|w| w[0].dissipated_tangential - w[1].dissipated_tangential)
            .fold(f64::MIN, f64::max);
        let e0 = s[0].total();
        let balance = s
            .iter()
            .map(|x| ((x.total() + x.dissipated()) / e0 - 1.0).abs())
            .fold(0.0, f64::max);
        println!(
            "{scheme:?}: largest fall {:+.2e} of the final loss, balance {balance:.2e}, kinetic at the end {:.2e} J",
            fall / last.dissipated_tangential,
            last.kinetic()
        );
        assert!(
            last.kinetic() < 1e-3 * e0,
            "{scheme:?}: the bed has not settled"
        );
        assert!(
            fall < 1e-6 * last.dissipated_tangential,
            "{scheme:?}: the tangential loss fell by {fall} J"
        );
        assert!(balance < 1e-2, "{scheme:?}: balance {balance}");
    }
}
