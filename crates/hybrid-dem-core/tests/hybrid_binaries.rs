//! Isolated collisions with the hybrid scheme (spec V1, V2, issue 3).
//!
//! A binary is solved analytically: the normal relative velocity after it is exactly -e times the
//! one before (E18), so the restitution holds to round-off (1e-12 relative) for any contact phase;
//! the impulse is antisymmetric, so momentum holds to round-off; for e = 1 the kinetic energy
//! too. After the contact ends, positions follow E24, which for a head-on collision is the exact
//! LSD motion: a fine soft-sphere integration must agree to 1e-9 m. The reference runs at
//! dt = t_coll/50000 rather than the t_coll/5000: its dashpot sees the half-step velocity,
//! an O(h) error that at t_coll/5000 and e = 0.5 alone moves the rebound by 2e-9 m (measured). Oblique binaries use a fixed normal; the soft contact's
//! normal turns by O(w_t t_coll / sigma), so the deflection agrees to 1e-3 (spec V2) at the
//! paper's speeds (relative speed 0.15 m/s here; measured error about 0.56 w_t t_coll / sigma).

use hybrid_dem_core::*;

const D: f64 = 3e-3;
const RHO: f64 = 2500.0;
/// Soft-sphere steps per contact of the reference integration.
const FINE: f64 = 50000.0;

fn sim(
    x: Vec<[f64; 3]>,
    v: Vec<[f64; 3]>,
    r: Vec<f64>,
    e: f64,
    scheme: Scheme,
    dt_factor: f64,
    domain: Domain,
) -> Simulation {
    let n = x.len();
    let p = Particles::new(x, v, r, vec![RHO; n]).unwrap();
    let params = SimulationParams {
        restitution: e,
        scheme,
        dt_factor,
        threads: Some(1),
        ..Default::default()
    };
    Simulation::new(p, domain, &params).unwrap()
}

fn gn(s: &Simulation, n: [f64; 3]) -> f64 {
    let v = &s.particles().velocities;
    vec3::dot(vec3::sub(v[0], v[1]), n)
}

/// Runs the hybrid and a fine soft-sphere integration of the same pair to `t_end` [s].
fn pair_runs(
    x: Vec<[f64; 3]>,
    v: Vec<[f64; 3]>,
    r: Vec<f64>,
    e: f64,
    t_end: f64,
) -> (Simulation, Simulation) {
    let mut h = sim(
        x.clone(),
        v.clone(),
        r.clone(),
        e,
        Scheme::Hybrid,
        1.0,
        Domain::unbounded(),
    );
    let mut s = sim(x, v, r, e, Scheme::Soft, FINE, Domain::unbounded());
    h.run_until(t_end, None).unwrap();
    s.run_until(t_end, None).unwrap();
    (h, s)
}

#[test]
fn head_on_binaries_are_exact_at_any_phase() {
    for &e in &[1.0, 0.9, 0.5] {
        for k in 0..10 {
            let phase = k as f64 / 10.0;
            let u = 0.15;
            let probe = sim(
                vec![[0.0; 3], [2.0 * D, 0.0, 0.0]],
                vec![[0.0; 3]; 2],
                vec![D / 2.0; 2],
                e,
                Scheme::Hybrid,
                1.0,
                Domain::unbounded(),
            );
            let dt = probe.dt();
            let gap = (2.0 + phase) * dt * 2.0 * u;
            let x = vec![[0.0; 3], [D + gap, 0.0, 0.0]];
            let v = vec![[u, 0.0, 0.0], [-u, 0.0, 0.0]];
            // The contact starts at (2 + phase) dt and lasts dt: compare at the first step after it,
            // before the reference's own O(h) dashpot error (e < 1) accumulates in the free flight.
            let t_end = 4.0 * dt;
            let (h, s) = pair_runs(x, v.clone(), vec![D / 2.0; 2], e, t_end);
            let g0 = 2.0 * u;
            let ratio = gn(&h, [1.0, 0.0, 0.0]) / g0;
            assert!(
                (ratio + e).abs() <= 1e-12 * e,
                "e={e} phase={phase}: g+/g- = {ratio}"
            );
            let p = h.particles().momentum();
            assert!(vec3::norm(p) <= 1e-18, "momentum {p:?}");
            if e == 1.0 {
                let k0 = 2.0 * 0.5 * h.particles().masses[0] * u * u;
                let k1 = h.sample().kinetic();
                assert!(
                    (k1 / k0 - 1.0).abs() <= 1e-14,
                    "kinetic energy {k1} vs {k0}"
                );
            }
            for i in 0..2 {
                let dx = vec3::norm(vec3::sub(
                    h.particles().positions[i],
                    s.particles().positions[i],
                ));
                assert!(
                    dx <= 1e-9,
                    "e={e} phase={phase}: particle {i} differs from the fine soft run by {dx:e} m"
                );
            }
            assert_eq!(h.collision_statistics().analytic_binaries, 1);
        }
    }
}

#[test]
fn oblique_and_unequal_binaries() {
    for &(r_b, offset, e) in &[(D / 2.0, 0.3, 0.9), (D, 0.3, 1.0), (D / 4.0, 0.2, 0.5)] {
        let r = vec![D / 2.0, r_b];
        let sigma = D / 2.0 + r_b;
        let x = vec![[0.0; 3], [1.05 * sigma, offset * sigma, 0.0]];
        let v = vec![[0.1, 0.0, 0.0], [-0.05, 0.0, 0.0]];
        // Contact starts after 2.9 ms for the largest sigma; both runs end well after it ends.
        let t_end = 6e-3;
        let (h, s) = pair_runs(x.clone(), v.clone(), r, e, t_end);
        // Deflection: the velocity change of each particle, hybrid vs fine soft.
        for i in 0..2 {
            let dv_h = vec3::sub(h.particles().velocities[i], v[i]);
            let dv_s = vec3::sub(s.particles().velocities[i], v[i]);
            let rel = vec3::norm(vec3::sub(dv_h, dv_s)) / vec3::norm(dv_s);
            assert!(
                rel <= 1e-3,
                "r_b={r_b} offset={offset}: deflection differs by {rel:e}"
            );
        }
        // Restitution of the normal relative velocity at the contact normal, to round-off.
        let t_c = {
            let (rr, w) = (vec3::sub(x[0], x[1]), vec3::sub(v[0], v[1]));
            let (a, b, c) = (
                vec3::dot(w, w),
                vec3::dot(rr, w),
                vec3::dot(rr, rr) - sigma * sigma,
            );
            c / (-b + (b * b - a * c).sqrt())
        };
        let n = vec3::sub(vec3::axpy(x[1], t_c, v[1]), vec3::axpy(x[0], t_c, v[0]));
        let n = vec3::scale(n, 1.0 / vec3::norm(n));
        let g0 = vec3::dot(vec3::sub(v[0], v[1]), n);
        assert!(
            (gn(&h, n) / g0 + e).abs() <= 1e-12,
            "restitution {}",
            gn(&h, n) / g0
        );
        let p0 = vec3::add(
            vec3::scale(v[0], h.particles().masses[0]),
            vec3::scale(v[1], h.particles().masses[1]),
        );
        let dp = vec3::norm(vec3::sub(h.particles().momentum(), p0));
        assert!(dp <= 1e-15 * vec3::norm(p0), "momentum changed by {dp:e}");
    }
}

#[test]
fn wall_binaries_are_exact_and_span_steps() {
    let l = 20.0 * D;
    for &e in &[1.0, 0.9, 0.5] {
        for k in 0..10 {
            let phase = k as f64 / 10.0;
            let u = 0.15;
            let mk = |scheme, f, gap: f64| {
                sim(
                    vec![[D / 2.0 + gap, l / 2.0, l / 2.0]],
                    vec![[-u, 0.02, 0.0]],
                    vec![D / 2.0],
                    e,
                    scheme,
                    f,
                    Domain::new(Some([l; 3]), [false; 3]).unwrap(),
                )
            };
            // For a single particle the reference collision time is the wall's (sqrt(2) t_coll,pp);
            // use a pair-sized particle count-free reference: dt of the hybrid is that t_coll.
            let dt = mk(Scheme::Hybrid, 1.0, D).dt();
            let gap = (2.0 + phase) * dt * u;
            let mut h = mk(Scheme::Hybrid, 1.0, gap);
            let mut s = mk(Scheme::Soft, FINE, gap);
            let t_end = 4.0 * dt;
            h.run_until(t_end, None).unwrap();
            s.run_until(t_end, None).unwrap();
            let v = h.particles().velocities[0];
            assert!(
                (v[0] / u - e).abs() <= 1e-12,
                "e={e}: wall restitution {}",
                v[0] / u
            );
            assert_eq!(v[1], 0.02, "tangential velocity unchanged");
            let dx = vec3::norm(vec3::sub(
                h.particles().positions[0],
                s.particles().positions[0],
            ));
            assert!(
                dx <= 1e-9,
                "e={e} phase={phase}: position differs by {dx:e} m"
            );
        }
    }
}

/// Final velocities of hybrid and soft (dt = t_coll/100) runs of a small configuration.
fn three_body(
    x: Vec<[f64; 3]>,
    v: Vec<[f64; 3]>,
    e: f64,
    domain: Domain,
    t_end: f64,
) -> (Vec<[f64; 3]>, Vec<[f64; 3]>, Simulation) {
    let n = x.len();
    let mut h = sim(
        x.clone(),
        v.clone(),
        vec![D / 2.0; n],
        e,
        Scheme::Hybrid,
        1.0,
        domain.clone(),
    );
    let mut s = sim(x, v, vec![D / 2.0; n], e, Scheme::Soft, 100.0, domain);
    h.run_until(t_end, None).unwrap();
    s.run_until(t_end, None).unwrap();
    (
        h.particles().velocities.clone(),
        s.particles().velocities.clone(),
        h,
    )
}

fn assert_close(h: &[[f64; 3]], s: &[[f64; 3]], what: &str) {
    // 1 % of the largest speed: the soft reference at t_coll/100 is itself accurate to ~0.3 %.
    let scale = s.iter().map(|v| vec3::norm(*v)).fold(0.0, f64::max);
    for (i, (a, b)) in h.iter().zip(s).enumerate() {
        let d = vec3::norm(vec3::sub(*a, *b));
        assert!(
            d <= 0.01 * scale,
            "{what}: particle {i}: hybrid {a:?} vs soft {b:?}"
        );
    }
}

#[test]
fn three_body_collisions_match_fine_soft_sphere() {
    let tiny = 1e-9 * D;
    // A sphere striking a touching pair (Newton's cradle).
    let (h, s, sim_h) = three_body(
        vec![[0.0; 3], [1.2 * D, 0.0, 0.0], [2.2 * D + tiny, 0.0, 0.0]],
        vec![[0.2, 0.0, 0.0], [0.0; 3], [0.0; 3]],
        0.9,
        Domain::unbounded(),
        4e-3,
    );
    assert_close(&h, &s, "touching pair");
    assert!(
        sim_h.collision_statistics().multibody >= 1,
        "a cradle is a multi-body collision"
    );
    // A particle hitting two others at once (symmetric V).
    let y = 0.5 * D * 1.0001;
    let (h, s, _) = three_body(
        vec![[0.0; 3], [1.1 * D, y, 0.0], [1.1 * D, -y, 0.0]],
        vec![[0.2, 0.0, 0.0], [0.0; 3], [0.0; 3]],
        0.8,
        Domain::unbounded(),
        3e-3,
    );
    assert_close(&h, &s, "two at once");
    // A sphere against a wall while touching another sphere.
    let l = 20.0 * D;
    let (h, s, _) = three_body(
        vec![
            [0.5 * D + 0.3 * D, l / 2.0, l / 2.0],
            [1.5 * D + 0.3 * D + tiny, l / 2.0, l / 2.0],
        ],
        vec![[-0.2, 0.0, 0.0], [-0.2, 0.0, 0.0]],
        0.9,
        Domain::new(Some([l; 3]), [false; 3]).unwrap(),
        4e-3,
    );
    assert_close(&h, &s, "wall and neighbour");
}

#[test]
fn momentum_is_conserved_in_a_periodic_box() {
    // Spec V4: binaries have antisymmetric impulses and clusters pairwise forces, so total
    // momentum changes only by summation round-off; periodic images and wrapping included.
    let b = setup::BoundingBox {
        n: 600,
        solids_fraction: 0.35,
        restitution: 0.8,
        periodic: [true; 3],
        equilibration_sweeps: 50,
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
    let params = SimulationParams {
        restitution: 0.8,
        threads: Some(1),
        ..Default::default()
    };
    let mut sim = Simulation::new(p, c.domain, &params).unwrap();
    sim.run_steps(400, 100).unwrap();
    let stats = sim.collision_statistics();
    assert!(
        stats.analytic_binaries > 100 && stats.clusters > 10,
        "{stats:?}"
    );
    let p1 = sim.particles().momentum();
    for k in 0..3 {
        assert!(
            (p1[k] - p0[k]).abs() <= 1e-13 * scale,
            "P[{k}] {} -> {}",
            p0[k],
            p1[k]
        );
    }
}
