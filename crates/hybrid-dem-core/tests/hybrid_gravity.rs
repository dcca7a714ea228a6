//! The hybrid scheme under uniform gravity (issue 7).
//!
//! * A ball bouncing on a floor: the binary wall model carries the normal part of gravity during
//!   the contact (`binary_pw`), so after each bounce the ball rises to e^2 times its previous
//!   apex height above the touching position, to round-off; the soft sphere at dt = t_coll/100
//!   restitutes e only up to O(g t_w / u0) (arXiv:2204.10917): here within 1 %.
//! * Two particles colliding while they fall: gravity moves only the centre of mass, so the
//!   outcome is the gravity-free one plus g t and g t^2 / 2 (the equivalence principle), to
//!   round-off.
//! * Energy: kinetic + potential + dissipated stays constant to round-off for binaries.

use hybrid_dem_core::*;

const D: f64 = 3e-3;
const RHO: f64 = 2500.0;
const G: f64 = 9.81;

fn ball(e: f64, scheme: Scheme, dt_factor: f64, drop: f64) -> Simulation {
    let l = 20.0 * D;
    let p = Particles::new(
        vec![[l / 2.0, l / 2.0, D / 2.0 + drop]],
        vec![[0.01, 0.0, 0.0]],
        vec![D / 2.0],
        vec![RHO],
    )
    .unwrap();
    let params = SimulationParams {
        restitution: e,
        scheme,
        dt_factor,
        gravity: [0.0, 0.0, -G],
        threads: Some(1),
        ..Default::default()
    };
    Simulation::new(p, Domain::new(Some([l; 3]), [false; 3]).unwrap(), &params).unwrap()
}

/// Apex heights above the touching position [m], from the state while rising in free flight
/// (z + v_z^2 / 2g is constant on a parabola), one per bounce.
fn apexes(sim: &mut Simulation, bounces: usize) -> Vec<f64> {
    let mut out = Vec::new();
    let mut was_rising = false;
    for _ in 0..2_000_000 {
        sim.run_steps(1, u64::MAX).unwrap();
        let s = sim.sample();
        let rising = sim.particles().velocities[0][2] > 0.0 && s.contacts() == 0;
        if rising && !was_rising {
            // Let any dashpot band or window finish: read the apex from a later free state.
            sim.run_steps(3, u64::MAX).unwrap();
            let (z, vz) = (
                sim.particles().positions[0][2],
                sim.particles().velocities[0][2],
            );
            out.push(z - D / 2.0 + vz * vz / (2.0 * G));
            if out.len() == bounces {
                return out;
            }
        }
        was_rising = rising;
    }
    panic!("only {} bounces", out.len());
}

#[test]
fn bouncing_ball_apex_heights_follow_e_squared() {
    let drop = 5e-3;
    for &e in &[1.0, 0.9, 0.7] {
        let mut h = ball(e, Scheme::Hybrid, 1.0, drop);
        let a = apexes(&mut h, 4);
        let mut prev = drop;
        for (k, &ak) in a.iter().enumerate() {
            let ratio = ak / prev;
            println!(
                "hybrid e={e} bounce {k}: apex {ak:.9e} m, ratio/e^2 - 1 = {:.2e}",
                ratio / (e * e) - 1.0
            );
            assert!(
                (ratio / (e * e) - 1.0).abs() < 1e-9,
                "hybrid e={e} bounce {k}: apex ratio {ratio} vs e^2 {}",
                e * e
            );
            prev = ak;
        }
        let mut s = ball(e, Scheme::Soft, 100.0, drop);
        let a = apexes(&mut s, 2);
        let ratio = a[0] / drop;
        println!(
            "soft t_coll/100 e={e}: apex ratio/e^2 - 1 = {:.2e}",
            ratio / (e * e) - 1.0
        );
        assert!((ratio / (e * e) - 1.0).abs() < 0.01, "soft e={e}: {ratio}");
    }
}

fn energy(sim: &Simulation) -> f64 {
    let s = sim.sample();
    s.total() + s.dissipated()
}

#[test]
fn bouncing_ball_conserves_energy_with_dissipation() {
    let mut h = ball(0.8, Scheme::Hybrid, 1.0, 5e-3);
    let e0 = energy(&h);
    let mut worst: f64 = 0.0;
    for _ in 0..400 {
        h.run_steps(10, u64::MAX).unwrap();
        worst = worst.max((energy(&h) - e0).abs());
    }
    let scale = h.particles().masses[0] * G * 5e-3;
    println!("max |E + D - E0| / (m g h0) = {:.2e}", worst / scale);
    assert!(h.collision_statistics().wall_contacts >= 3);
    // Between windows the stored state is exact; while one is open the stored (asymptotic)
    // position differs from the physical one by < u0 t_w, which weighs m g u0 t_w in the
    // potential energy: 3e-4 of m g h0 here.
    assert!(worst <= 1e-3 * scale, "{}", worst / scale);
}

#[test]
fn falling_pair_collides_as_without_gravity() {
    let u = 0.1;
    let x = vec![[0.02, 0.02, 0.05], [0.02 + D + 1e-4, 0.0201, 0.05]];
    let v = vec![[u, 0.0, 0.0], [-u, 0.0, 0.0]];
    let run = |g: f64| {
        let p = Particles::new(x.clone(), v.clone(), vec![D / 2.0; 2], vec![RHO; 2]).unwrap();
        let params = SimulationParams {
            restitution: 0.8,
            gravity: [0.0, 0.0, -g],
            threads: Some(1),
            ..Default::default()
        };
        let mut sim = Simulation::new(p, Domain::unbounded(), &params).unwrap();
        sim.run_steps(40, u64::MAX).unwrap();
        let t = sim.time();
        let s = sim.collision_statistics();
        assert_eq!(s.binary, 1, "one binary collision");
        (
            sim.particles().positions.clone(),
            sim.particles().velocities.clone(),
            t,
        )
    };
    let (x0, v0, t) = run(0.0);
    let (x1, v1, _) = run(G);
    for i in 0..2 {
        for k in 0..3 {
            let (dx, dv) = if k == 2 {
                (-0.5 * G * t * t, -G * t)
            } else {
                (0.0, 0.0)
            };
            assert!((x1[i][k] - x0[i][k] - dx).abs() < 1e-12, "x[{i}][{k}]");
            assert!((v1[i][k] - v0[i][k] - dv).abs() < 1e-12, "v[{i}][{k}]");
        }
    }
}

/// Gravity along a periodic axis (a chute's flow direction): the potential energy is taken at
/// the unwrapped position, so a particle falling through the box's periodic ends keeps
/// kinetic + potential constant. One sphere falling along z in a box periodic on every axis,
/// 2 cm long, for 0.1 s (4.9 cm: two or more wraps), both schemes (free flight is exact in
/// either: velocity Verlet under a constant force and the hybrid's parabola). Tolerance 1e-9
/// of the kinetic energy gained (measured 5.6e-13 soft over its 10 641 steps, 3.1e-15 hybrid:
/// round-off). With the wrapped position each wrap made the total jump by m g L, 0.41 of the
/// energy gained over the run.
#[test]
fn gravity_along_a_periodic_axis_keeps_the_energy() {
    let l = 2e-2;
    for (scheme, dt_factor) in [(Scheme::Soft, 10.0), (Scheme::Hybrid, 10.0)] {
        let p = Particles::new(
            vec![[l / 2.0, l / 2.0, l / 2.0]],
            vec![[0.0; 3]],
            vec![D / 2.0],
            vec![RHO],
        )
        .unwrap();
        let params = SimulationParams {
            scheme,
            dt_factor,
            gravity: [0.0, 0.0, -G],
            threads: Some(1),
            ..Default::default()
        };
        let domain = Domain::new(Some([l; 3]), [true; 3]).unwrap();
        let mut sim = Simulation::new(p, domain, &params).unwrap();
        sim.run_until(0.1, Some(0.01)).unwrap();
        let s = sim.samples();
        let gained = s.last().unwrap().kinetic() - s[0].kinetic();
        let drift = s
            .iter()
            .map(|x| (x.total() - s[0].total()).abs())
            .fold(0.0, f64::max);
        let wraps = -sim.particles().images[0][2];
        println!(
            "{scheme:?}: {wraps} wraps, drift {:.2e} of the kinetic energy gained",
            drift / gained
        );
        assert!(wraps >= 2, "{scheme:?}: {wraps} wraps");
        assert!(drift < 1e-9 * gained, "{scheme:?}: drift {drift} J");
    }
}
