//! Isolated collisions with the classic soft-sphere scheme against the exact linear
//! spring-dashpot solution (spec section 2.2 and section 8).
//!
//! The rebound speed of an exact LSD contact is e u0 (E10) and it lasts t_coll (E6). Velocity
//! Verlet at dt = t_coll / 10 samples the contact with about ten points, so the restitution it
//! produces depends on the phase at which the contact starts within a step. With the plain
//! half-step dashpot (the LAMMPS `nve/sphere` convention) the spread at e = 0.5 was 0.455..0.540
//! and the phase average 0.490 (-2.0 %); the dashpot's end-of-contact weighting and its match
//! to the discrete map (contact.rs: `dashpot_weight`, `DashpotCorrection`) bring it to
//! 0.4962..0.5074, phase average 0.5021 (+0.4 %), and e = 0.9 to 0.8962..0.9040 (measured here
//! over 40 phases).
//!
//! Tolerances: the foundation issue asks for 3 % (e >= 0.9) and 10 % (e = 0.5) per phase at
//! t_coll/10, 1 % at t_coll/100 and 1 % for the phase average. We hold the per-phase values at
//! t_coll/10 to 1 % (e >= 0.9) and 2.5 % (e = 0.5), about twice the measured spread, so that a
//! regression to the plain dashpot (8-9 % at e = 0.5, 2.4 % at e = 0.9) fails; the duration is
//! resolved only to one step by construction.

use hybrid_dem_core::*;

const D: f64 = 3e-3;
const RHO: f64 = 2500.0;
const K: f64 = 2e4;

fn params(e: f64, mu: f64, dt_factor: f64) -> SimulationParams {
    SimulationParams {
        stiffness: K,
        restitution: e,
        friction: mu,
        dt_factor,
        threads: Some(1),
        scheme: Scheme::Soft,
        ..Default::default()
    }
}

/// Runs until no contact is open any more after one has opened; returns the simulation and
/// the number of steps during which a contact was open.
fn collide(sim: &mut Simulation) -> u64 {
    let mut in_contact = 0;
    let mut started = false;
    for _ in 0..100_000 {
        sim.run_steps(1, u64::MAX).unwrap();
        let s = sim.sample();
        if s.contacts() > 0 {
            started = true;
            in_contact += 1;
        } else if started {
            // The dashpot of the opening gap still acts within the kick interval of the first
            // step without overlap (contact::dashpot_weight): let it finish.
            sim.run_steps(2, u64::MAX).unwrap();
            return in_contact;
        }
    }
    panic!("no collision happened");
}

/// Head-on particle-particle collision whose contact starts at `phase` of a step.
fn head_on(e: f64, dt_factor: f64, phase: f64) -> (f64, u64, f64) {
    let u = 0.1; // each particle [m/s]
    let probe = Simulation::new(
        Particles::new(
            vec![[0.0; 3], [2.0 * D, 0.0, 0.0]],
            vec![[0.0; 3]; 2],
            vec![D / 2.0; 2],
            vec![RHO; 2],
        )
        .unwrap(),
        Domain::unbounded(),
        &params(e, 0.0, dt_factor),
    )
    .unwrap();
    let dt = probe.dt();
    let gap = (3.0 + phase) * dt * 2.0 * u;
    let p = Particles::new(
        vec![[0.0; 3], [D + gap, 0.0, 0.0]],
        vec![[u, 0.0, 0.0], [-u, 0.0, 0.0]],
        vec![D / 2.0; 2],
        vec![RHO; 2],
    )
    .unwrap();
    let mut sim = Simulation::new(p, Domain::unbounded(), &params(e, 0.0, dt_factor)).unwrap();
    let steps = collide(&mut sim);
    let v = &sim.particles().velocities;
    let rebound = (v[1][0] - v[0][0]) / (2.0 * u);
    (rebound, steps, sim.collision_time() / dt)
}

/// Particle against the lower x wall, contact starting at `phase` of a step.
fn wall(e: f64, dt_factor: f64, phase: f64) -> (f64, u64, f64) {
    let u = 0.2;
    let l = 20.0 * D;
    let mk = |gap: f64| {
        let p = Particles::new(
            vec![[D / 2.0 + gap, l / 2.0, l / 2.0]],
            vec![[-u, 0.0, 0.0]],
            vec![D / 2.0],
            vec![RHO],
        )
        .unwrap();
        Simulation::new(
            p,
            Domain::new(Some([l; 3]), [false; 3]).unwrap(),
            &params(e, 0.0, dt_factor),
        )
        .unwrap()
    };
    let dt = mk(D).dt();
    let mut sim = mk((3.0 + phase) * dt * u);
    let steps = collide(&mut sim);
    let rebound = sim.particles().velocities[0][0] / u;
    (rebound, steps, sim.collision_time() / dt)
}

fn check_restitution(kind: &str, f: fn(f64, f64, f64) -> (f64, u64, f64)) {
    let phases: Vec<f64> = (0..40).map(|k| k as f64 / 40.0).collect();
    for &(e, tol10) in &[(1.0, 0.01), (0.9, 0.01), (0.5, 0.025)] {
        for &(factor, tol) in &[(10.0, tol10), (100.0, 0.01)] {
            let mut sum = 0.0;
            let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
            for &ph in &phases {
                let (rebound, steps, t_coll_steps) = f(e, factor, ph);
                assert!(
                    (rebound / e - 1.0).abs() <= tol,
                    "{kind} e={e} dt=t/{factor} phase={ph}: restitution {rebound}"
                );
                // For a wall the contact lasts sqrt(2) t_coll,pp; t_coll_steps is in pp units
                // for the pair and in wall units for the single-particle case (its own t_coll).
                assert!(
                    (steps as f64 - t_coll_steps).abs() <= 1.0 + 1e-9,
                    "{kind} e={e} dt=t/{factor}: contact {steps} steps vs t_coll {t_coll_steps} steps"
                );
                sum += rebound;
                lo = lo.min(rebound);
                hi = hi.max(rebound);
            }
            let mean = sum / phases.len() as f64;
            println!(
                "{kind} e={e} dt=t_coll/{factor}: restitution {lo:.4}..{hi:.4}, phase average {mean:.4}"
            );
            assert!(
                (mean / e - 1.0).abs() <= 0.01,
                "{kind} e={e} dt=t_coll/{factor}: phase average {mean}"
            );
        }
    }
}

#[test]
fn head_on_restitution_and_duration() {
    check_restitution("pp", head_on);
}

#[test]
fn wall_restitution_and_duration() {
    check_restitution("wall", wall);
}

#[test]
fn oblique_frictionless_leaves_tangential_velocity_unchanged() {
    let u = 0.1;
    let x0 = vec![[0.0; 3], [D * 1.01, 0.6 * D, 0.1 * D]];
    let v0 = vec![[u, 0.03, -0.02], [-u, -0.05, 0.01]];
    let p = Particles::new(x0.clone(), v0.clone(), vec![D / 2.0; 2], vec![RHO; 2]).unwrap();
    let mut sim = Simulation::new(p, Domain::unbounded(), &params(0.8, 0.0, 100.0)).unwrap();
    // Contact normal at first touch, from the free-flight time to contact (spec E14-E15).
    let r = vec3::sub(x0[0], x0[1]);
    let w = vec3::sub(v0[0], v0[1]);
    let (a, b, c) = (vec3::dot(w, w), vec3::dot(r, w), vec3::dot(r, r) - D * D);
    let t_c = c / (-b + (b * b - a * c).sqrt());
    let n = vec3::sub(vec3::axpy(x0[1], t_c, v0[1]), vec3::axpy(x0[0], t_c, v0[0]));
    let n = vec3::scale(n, 1.0 / vec3::norm(n));
    collide(&mut sim);
    let s = sim.particles();
    for i in 0..2 {
        assert_eq!(
            s.angular_velocities[i], [0.0; 3],
            "no torque without friction"
        );
        let t_before = vec3::axpy(v0[i], -vec3::dot(v0[i], n), n);
        let t_after = vec3::axpy(s.velocities[i], -vec3::dot(s.velocities[i], n), n);
        let dv = vec3::norm(vec3::sub(s.velocities[i], v0[i]));
        // The normal turns by O(w_t t_coll / sigma) during the contact (spec V2): 1e-3 of the
        // velocity change leaks into the tangential plane of the first-touch normal.
        let leak = vec3::norm(vec3::sub(t_after, t_before));
        assert!(
            leak <= 2e-3 * dv,
            "particle {i}: tangential change {leak:e} vs |dv| {dv:e}"
        );
    }
}

#[test]
fn frictional_collision_respects_coulomb_and_angular_momentum() {
    let mu = 0.1;
    let u = 0.1;
    // Head-on in x; the slip at the contact point, R w x n = 0.3 m/s along y, comes from spin
    // so that the normal stays on x. Sliding throughout, since the impulse needed to stop the
    // slip, (2/7) m_eff |g_t|, exceeds mu (1 + e) m_eff g_n (spec E20).
    let mut p = Particles::new(
        vec![[0.0; 3], [D * 1.02, 0.0, 0.0]],
        vec![[u, 0.0, 0.0], [-u, 0.0, 0.0]],
        vec![D / 2.0; 2],
        vec![RHO; 2],
    )
    .unwrap();
    p.angular_velocities = vec![[0.0, 0.0, 200.0], [0.0, 0.0, 0.0]];
    let angular = |s: &Particles| {
        let mut l = [0.0; 3];
        for i in 0..s.len() {
            l = vec3::add(
                l,
                vec3::scale(vec3::cross(s.positions[i], s.velocities[i]), s.masses[i]),
            );
            l = vec3::add(l, vec3::scale(s.angular_velocities[i], s.inertia(i)));
        }
        l
    };
    let l0 = angular(&p);
    let v0 = p.velocities[0];
    let mut sim = Simulation::new(p, Domain::unbounded(), &params(0.9, mu, 100.0)).unwrap();
    collide(&mut sim);
    let s = sim.particles();
    // Impulse on particle 0, split along the (mean) contact normal.
    let j = vec3::scale(vec3::sub(s.velocities[0], v0), s.masses[0]);
    let n = [1.0, 0.0, 0.0];
    let j_n = vec3::dot(j, n).abs();
    let j_t = vec3::norm(vec3::axpy(j, -vec3::dot(j, n), n));
    // Sliding throughout: |J_t| = mu |J_n| up to the rotation of the normal during contact.
    assert!(
        j_t <= mu * j_n * 1.01,
        "Coulomb limit broken: |J_t| = {j_t}, mu |J_n| = {}",
        mu * j_n
    );
    assert!(
        j_t >= mu * j_n * 0.95,
        "expected sliding: |J_t| = {j_t}, mu |J_n| = {}",
        mu * j_n
    );
    // Torques act with lever arm R while the contact points are delta apart, so angular
    // momentum is conserved to O(delta/sigma) (about 0.3 % here) of the exchanged amount.
    let l1 = angular(s);
    let exchanged = j_t * D;
    let dl = vec3::norm(vec3::sub(l1, l0));
    assert!(
        dl <= 0.01 * exchanged,
        "angular momentum changed by {dl:e} (exchanged {exchanged:e})"
    );
    assert!(
        s.angular_velocities[0][2] < 200.0,
        "friction must slow the spin"
    );
}

#[test]
fn momentum_is_conserved_in_a_periodic_box() {
    let b = setup::BoundingBox {
        n: 400,
        solids_fraction: 0.3,
        restitution: 0.8,
        friction: 0.3,
        periodic: [true; 3],
        equilibration_sweeps: 20,
        ..Default::default()
    };
    let c = b.generate().unwrap();
    let p = Particles::new(c.positions, c.velocities, c.radii, c.densities).unwrap();
    let scale: f64 = p
        .masses
        .iter()
        .zip(&p.velocities)
        .map(|(m, v)| m * vec3::norm(*v))
        .sum();
    let p0 = p.momentum();
    let mut sim = Simulation::new(p, c.domain, &params(0.8, 0.3, 10.0)).unwrap();
    sim.run_steps(3000, 1000).unwrap();
    assert!(
        sim.collision_statistics().particle_contacts > 50,
        "the test needs collisions"
    );
    let p1 = sim.particles().momentum();
    for k in 0..3 {
        // Pair forces are exact opposites; only the summation order rounds.
        assert!(
            (p1[k] - p0[k]).abs() <= 1e-13 * scale,
            "P[{k}] {} -> {}",
            p0[k],
            p1[k]
        );
    }
}

/// Contacts present at the start (a packing or a settled bed from another code): overlaps below
/// the smaller radius are accepted, their springs booked in the initial energy and released. A
/// pair and a particle pressed into the floor, both by `delta`, at rest, e = 1: the initial
/// elastic energy is 0.5 k delta^2 each (to round-off in the positions: the overlaps are
/// differences of coordinates near 1e-2 m, 1e-18 m of rounding in 1e-5 m, so 1e-9 relative is
/// safe), and once both have separated their kinetic energy is that energy. Velocity Verlet at
/// h = t_coll/100 keeps the energy of a linear spring within (omega0 h)^2 / 8 = 1.2e-4 of its
/// true value (the shadow energy's deviation; measured: -1.3e-4), so the release holds it to
/// 1e-3. The soft scheme at dt_factor 100, and the hybrid at n_sub 100, which starts such a
/// state in its soft-sphere fallback (h = dt / n_sub) and returns to analytic steps after it.
#[test]
fn contacts_at_the_start_are_accepted_and_released() {
    let (r, l, delta) = (D / 2.0, 0.02, 1e-5);
    let x = vec![
        [0.01 - r + delta / 2.0, 0.01, 0.01],
        [0.01 + r - delta / 2.0, 0.01, 0.01],
        [0.004, 0.004, r - delta],
    ];
    let p = Particles::new(x, vec![[0.0; 3]; 3], vec![r; 3], vec![RHO; 3]).unwrap();
    let domain = Domain::new(Some([l; 3]), [false; 3]).unwrap();
    let want = 2.0 * 0.5 * K * delta * delta;
    let hybrid = SimulationParams {
        scheme: Scheme::Hybrid,
        n_sub: 100,
        ..params(1.0, 0.0, 100.0)
    };
    for params in [params(1.0, 0.0, 100.0), hybrid] {
        let scheme = params.scheme;
        let mut sim = Simulation::new(p.clone(), domain.clone(), &params).unwrap();
        let s0 = sim.sample();
        assert!(
            (s0.elastic - want).abs() <= 1e-9 * want,
            "{scheme:?}: initial elastic energy {} J, expected {want} J",
            s0.elastic
        );
        assert_eq!(
            (s0.particle_contacts, s0.wall_contacts),
            (1, 1),
            "{scheme:?}"
        );
        // Two collision times: past the release (half a contact; the wall's lasts sqrt 2
        // longer) and, for the hybrid (dt = t_coll), its fallback stretch (16 steps).
        let steps = if scheme == Scheme::Soft { 200 } else { 40 };
        sim.run_steps(steps, u64::MAX).unwrap();
        let s = sim.sample();
        assert_eq!(s.contacts(), 0, "{scheme:?}: the contacts did not release");
        assert!(
            (s.kinetic() - want).abs() <= 1e-3 * want,
            "{scheme:?}: kinetic energy after the release {} J, the springs held {want} J",
            s.kinetic()
        );
        let stats = sim.collision_statistics();
        assert_eq!((stats.particle_contacts, stats.wall_contacts), (1, 1));
        if scheme == Scheme::Hybrid {
            assert_eq!(
                stats.fallback_entries, 1,
                "the hybrid starts in its fallback"
            );
            assert!(stats.fallback_steps < 40, "and leaves it");
        }
    }

    // An overlap as deep as the smaller radius is refused.
    let mut deep = p;
    deep.positions[1][0] = deep.positions[0][0] + r;
    let err = Simulation::new(deep, domain, &params(1.0, 0.0, 100.0)).unwrap_err();
    assert!(
        err.to_string().contains("below the smaller radius"),
        "{err}"
    );
}
