//! What a time step does to one contact: the stability limit of the explicit integration of the
//! LSD law, and a probe of the restitution that the integration actually gives.
//!
//! Both schemes integrate soft contacts with velocity Verlet: the soft sphere every step at
//! `h = t_coll / dt_factor`, the hybrid in its multi-body clusters (and its soft fallback) at
//! `h = t_coll / n_sub`. The one-step map of that integrator for the LSD oscillator, on
//! `(delta_n, g_{n-1/2})` with the dashpot on the half-step velocity, is (see
//! [`contact::DashpotCorrection`])
//!
//! ```text
//! lambda^2 - (2 - x^2 - c) lambda + (1 - c) = 0,     x = omega0 h,  c = eta_n h / m_eff = 2 zeta x
//! ```
//!
//! Its roots stay inside the unit circle only while `x^2 + 2 c < 4` (Jury's conditions; the other
//! two, `x^2 > 0` and `c < 2`, then hold), that is `x < 2 (sqrt(1 + zeta^2) - zeta)`: 2 for an
//! elastic contact, 0.84 for e = 10^-6 (zeta = 0.975). For the lightest pair, which sets
//! `t_coll = pi / (omega0 sqrt(1 - zeta^2))` (E6), `x = pi / (f sqrt(1 - zeta^2))` with `f` steps
//! per collision time, so the stable steps per collision time depend on e alone: more than
//! pi / 2 = 1.57 at e = 1, 2.0 at e = 0.5, 8.6 at e = 10^-3, 16.8 at e = 10^-6. (The soft sphere's
//! correction of the dashpot only weakens it, so the limit holds with it too.)
//!
//! Inside that limit a coarse step still misses the restitution: strongly damped contacts last
//! few steps and their dashpot jumps at both ends. [`head_on_restitution`] integrates one
//! head-on contact with the same operations as the schemes (the soft sphere's force pass and
//! the hybrid's clusters weight and correct the dashpot alike; scale-free: only `zeta` and `x`
//! matter for the linear law) at several phases of the contact's start within a step, so that
//! the construction of a simulation can say what restitution its steps give. At 10 steps per
//! collision time it is within 1.5 % of e from e = 0.5 to 1, 3.8 % at e = 0.3, 12 % at e = 0.1
//! and 97 % at e = 0.01.

use crate::contact::{self, dashpot_weight};
use std::f64::consts::PI;

/// Largest `omega0 h` [-] for which velocity Verlet with the half-step dashpot of damping
/// ratio `zeta` [-] is stable: `2 (sqrt(1 + zeta^2) - zeta)` (module docs).
pub fn stable_step_limit(zeta: f64) -> f64 {
    2.0 * ((1.0 + zeta * zeta).sqrt() - zeta)
}

/// Steps per collision time [-] at and below which that integration is unstable for the contact
/// that sets `t_coll` (module docs): `pi / (sqrt(1 - zeta^2) x_max)`.
pub fn min_steps_per_collision(zeta: f64) -> f64 {
    step_at(zeta, stable_step_limit(zeta))
}

/// `omega0 h` [-] of the contact that sets `t_coll` at `f` steps per collision time [-] (E6).
pub fn step_at(zeta: f64, f: f64) -> f64 {
    PI / ((1.0 - zeta * zeta).sqrt() * f)
}

/// Phases of the contact's start within a step that [`restitution_range`] tries.
pub const PHASES: usize = 8;

/// Restitution [-] that velocity Verlet gives one head-on contact of damping ratio `zeta` [-]
/// at `x = omega0 h` [-], the first touch a fraction `phase` in [0, 1) of a step after a force
/// evaluation: the normal separation speed over the approach speed, once the contact and its
/// dashpot have ended. `None` when it does not end within 64 collision times (the step is
/// unstable or the result not finite).
pub fn head_on_restitution(zeta: f64, x: f64, phase: f64) -> Option<f64> {
    // Scale-free units: m_eff = 1, omega0 = 1, approach speed 1, sigma = 1; so h = x, k = 1,
    // eta = 2 zeta. `r` is the centre distance, `u` its rate, `f` the repulsive force of the
    // last evaluation (du/dt = f / m_eff).
    let h = x;
    let eta = 2.0 * zeta;
    let phi = contact::discrete_dashpot_factor(zeta, x);
    // (x = step_at(zeta, f) for f steps per collision time, so f = step_at(zeta, x).)
    let max_steps = (64.0 * step_at(zeta, x)) as usize + 64;
    let mut r = 1.0 + (2.0 + phase) * h;
    let mut u = -1.0;
    let mut f = 0.0;
    let mut touched = false;
    for _ in 0..max_steps {
        // Both half kicks with the last evaluation's force, then the drift (the schemes' order).
        u += 0.5 * h * f;
        u += 0.5 * h * f;
        r += u * h;
        let delta = 1.0 - r;
        let g_n = -u;
        // The spring on an overlap; the dashpot weighted by the share of the kick interval in
        // contact (also on a gap within it) and corrected to the discrete map.
        let spring = if delta > 0.0 { delta } else { 0.0 };
        f = spring + eta * phi * dashpot_weight(delta, g_n, h) * g_n;
        touched |= delta > 0.0;
        if !u.is_finite() || !r.is_finite() {
            return None;
        }
        if touched && f == 0.0 && delta <= 0.0 {
            return Some(u);
        }
    }
    None
}

/// The smallest and largest restitution [-] of [`head_on_restitution`] over [`PHASES`] start
/// phases; `None` when any of them does not end.
pub fn restitution_range(zeta: f64, x: f64) -> Option<(f64, f64)> {
    (0..PHASES).try_fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), k| {
        let e = head_on_restitution(zeta, x, k as f64 / PHASES as f64)?;
        Some((lo.min(e), hi.max(e)))
    })
}

/// Worst relative deviation [-] of the integrated restitution from `e` over the start phases,
/// at `f` steps per collision time [-] of the contact that sets `t_coll`; infinite where a
/// contact does not end.
pub fn restitution_error(e: f64, f: f64) -> f64 {
    let zeta = contact::damping_ratio(e);
    range_error(e, restitution_range(zeta, step_at(zeta, f)))
}

/// Worst relative deviation [-] of a [`restitution_range`] from `e` (infinite for `None`).
pub fn range_error(e: f64, range: Option<(f64, f64)>) -> f64 {
    match range {
        Some((lo, hi)) => ((lo - e).abs().max((hi - e).abs())) / e,
        None => f64::INFINITY,
    }
}

/// Relative restitution error [-] above which a simulation warns (see [`steps_for_error`]).
pub const RESTITUTION_TOLERANCE: f64 = 0.05;

/// The smallest whole number of steps per collision time, from `f` [-] up in steps of about
/// 25 %, that keeps [`restitution_error`] within `tolerance` [-] (`None` above 10^5).
pub fn steps_for_error(e: f64, f: f64, tolerance: f64) -> Option<u64> {
    let mut n = f.ceil().max(2.0);
    while n <= 1e5 {
        if restitution_error(e, n) <= tolerance {
            return Some(n as u64);
        }
        n = (n * 1.25).ceil();
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stability_limit_of_the_elastic_contact_is_two() {
        assert_eq!(stable_step_limit(0.0), 2.0);
        assert!((min_steps_per_collision(0.0) - PI / 2.0).abs() < 1e-15);
        // The limit falls with damping: e = 1e-6 needs 16.8 steps per collision time.
        let z = contact::damping_ratio(1e-6);
        assert!((min_steps_per_collision(z) - 16.80).abs() < 0.01);
    }

    #[test]
    fn the_probe_diverges_beyond_the_limit_and_converges_to_e() {
        // The limit is that of the integrator's map: a spring-dashpot that never lets go,
        // stepped as the schemes do (both half kicks with the last force, drift, force on the
        // half-step velocity), decays just inside it and grows just beyond it.
        for e in [1.0, 0.9, 0.5, 1e-3, 1e-6] {
            let zeta = contact::damping_ratio(e);
            let amplitude_after = |x: f64| {
                let (mut delta, mut u, mut f) = (1.0f64, 0.0f64, 1.0f64);
                for _ in 0..2000 {
                    u += x * f;
                    delta -= u * x;
                    f = delta - 2.0 * zeta * u;
                }
                delta.abs().max(u.abs())
            };
            let limit = stable_step_limit(zeta);
            // (Bounded within, with no damping; beyond, it grows, possibly without bound.)
            assert!(amplitude_after(0.98 * limit) < 10.0, "e = {e}");
            let grown = amplitude_after(1.02 * limit);
            assert!(grown.is_nan() || grown > 10.0, "e = {e}: {grown}");
        }
        // An elastic contact just beyond it gains energy or does not end.
        let beyond = restitution_range(0.0, 1.05 * stable_step_limit(0.0));
        assert!(beyond.is_none_or(|(_, hi)| hi > 1.0), "{beyond:?}");
        for e in [1.0, 0.5, 1e-3] {
            // Well inside it the integrated restitution tends to e as the step shrinks (the
            // weighted, corrected dashpot: within 1 % at 200 steps per collision time).
            let fine = restitution_error(e, 200.0);
            assert!(fine < 0.01, "e = {e}: {fine}");
        }
        // At the default 10 steps per collision time: within 1.5 % for e = 0.5 and 1, and a
        // factor of 2 off at e = 0.01 (why the simulations warn).
        assert!(restitution_error(1.0, 10.0) < 0.005);
        assert!(restitution_error(0.5, 10.0) < 0.015);
        assert!(restitution_error(0.01, 10.0) > 0.5);
        assert_eq!(steps_for_error(0.5, 10.0, RESTITUTION_TOLERANCE), Some(10));
        let n = steps_for_error(0.01, 10.0, RESTITUTION_TOLERANCE).expect("reachable");
        assert!(restitution_error(0.01, n as f64) <= RESTITUTION_TOLERANCE);
    }
}
