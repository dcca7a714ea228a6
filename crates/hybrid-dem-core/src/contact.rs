//! Linear spring-dashpot (LSD) contact law with a Coulomb-limited tangential spring.
//!
//! Normal law (spec `hybrid-scheme.md` section 2, eqs. E1-E6; Tsuji et al. 1993):
//!
//! ```text
//! m_eff  = m_a m_b / (m_a + m_b)       (particle-particle)      m_eff = m_a (particle-wall)   E1
//! omega0 = sqrt(k_n / m_eff)                                                                  E2
//! zeta   = -ln e / sqrt(pi^2 + ln^2 e)                                                        E3
//! eta_n  = 2 zeta sqrt(m_eff k_n)                  [N s/m]                                     E4
//! omega_d = omega0 sqrt(1 - zeta^2)                                                            E5
//! t_coll = pi / omega_d                            [s]                                         E6
//! F_n on a = -(k_n delta + eta_n g_n) n            (n from a to b, g_n > 0 approaching)       E29
//! ```
//!
//! The contact ends when the overlap `delta` returns to zero, and the force is *not* clipped when
//! it turns slightly attractive at the very end: this is the convention under which E3 and E6
//! hold exactly (spec A13; LIGGGHTS `limitForce off`).
//!
//! Tangential law (E30-E31, Cundall & Strack 1979): a spring `xi` integrated from the tangential
//! relative velocity of the contact points, rotated into the current tangent plane each step with
//! its length kept (as LAMMPS `gran/hooke/history`), a dashpot, and a Coulomb cap `mu |F_n|` that
//! resets the spring to the slip length. `k_t = (2/7) k_n` makes the tangential oscillation period
//! of solid spheres equal to the normal one (LIGGGHTS `ktToKnUser`), and `eta_t = (2/7) eta_n`
//! gives it the same damping ratio, so a sticking contact has tangential restitution close to e.

use crate::error::{check, Result};
use crate::vec3::{self, Vec3};
use std::f64::consts::PI;

/// Ratio k_t / k_n of tangential to normal stiffness (solid spheres: equal periods).
pub const TANGENTIAL_STIFFNESS_RATIO: f64 = 2.0 / 7.0;

/// Material parameters of the contact law, shared by particle-particle and particle-wall contacts.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ContactLaw {
    /// Normal spring stiffness k_n [N/m].
    pub stiffness: f64,
    /// Normal coefficient of restitution e [-], in (0, 1].
    pub restitution: f64,
    /// Coulomb friction coefficient mu [-]; 0 disables the tangential spring.
    pub friction: f64,
    /// Damping ratio zeta [-] derived from e (E3).
    pub zeta: f64,
}

impl ContactLaw {
    pub fn new(stiffness: f64, restitution: f64, friction: f64) -> Result<Self> {
        check("stiffness", stiffness).positive("N/m")?;
        check("restitution", restitution).in_half_open(0.0, 1.0)?;
        check("friction", friction).non_negative("(dimensionless)")?;
        Ok(ContactLaw {
            stiffness,
            restitution,
            friction,
            zeta: damping_ratio(restitution),
        })
    }

    /// Tangential stiffness k_t [N/m].
    #[inline]
    pub fn tangential_stiffness(&self) -> f64 {
        TANGENTIAL_STIFFNESS_RATIO * self.stiffness
    }

    /// Normal dashpot coefficient eta_n [N s/m] for effective mass `m_eff` [kg] (E4).
    #[inline]
    pub fn damping(&self, m_eff: f64) -> f64 {
        2.0 * self.zeta * (m_eff * self.stiffness).sqrt()
    }

    /// Undamped angular frequency omega0 [1/s] (E2).
    #[inline]
    pub fn omega0(&self, m_eff: f64) -> f64 {
        (self.stiffness / m_eff).sqrt()
    }

    /// Damped angular frequency omega_d [1/s] (E5).
    #[inline]
    pub fn omega_d(&self, m_eff: f64) -> f64 {
        self.omega0(m_eff) * (1.0 - self.zeta * self.zeta).sqrt()
    }

    /// Duration of one contact t_coll = pi / omega_d [s] (E6).
    #[inline]
    pub fn collision_time(&self, m_eff: f64) -> f64 {
        PI / self.omega_d(m_eff)
    }

    /// Exact head-on overlap delta(tau) [m] of a contact that started at tau = 0 with normal
    /// approach speed `u0` [m/s] (E8).
    pub fn overlap_at(&self, m_eff: f64, u0: f64, tau: f64) -> f64 {
        let w0 = self.omega0(m_eff);
        let wd = self.omega_d(m_eff);
        u0 / wd * (-self.zeta * w0 * tau).exp() * (wd * tau).sin()
    }

    /// Exact overlap rate d(delta)/dt [m/s] of the same contact (E9).
    pub fn overlap_rate_at(&self, m_eff: f64, u0: f64, tau: f64) -> f64 {
        let w0 = self.omega0(m_eff);
        let wd = self.omega_d(m_eff);
        let z = self.zeta;
        u0 * (-z * w0 * tau).exp()
            * ((wd * tau).cos() - z / (1.0 - z * z).sqrt() * (wd * tau).sin())
    }
}

/// Damping ratio zeta [-] that gives restitution e for the LSD law (E3).
pub fn damping_ratio(restitution: f64) -> f64 {
    let ln_e = restitution.ln();
    -ln_e / (PI * PI + ln_e * ln_e).sqrt()
}

/// Effective mass of a pair [kg] (E1a).
#[inline]
pub fn effective_mass(m_a: f64, m_b: f64) -> f64 {
    m_a * m_b / (m_a + m_b)
}

/// Result of evaluating one soft contact over one (sub-)step.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ContactForce {
    /// Total contact force on body a [N].
    pub force: Vec3,
    /// Tangential part of the force on a [N] (for the torque, E31).
    pub tangential: Vec3,
    /// Energy dissipated by the normal dashpot over the step [J].
    pub dissipated_normal: f64,
    /// Energy dissipated by the tangential dashpot and by Coulomb slip over the step [J].
    pub dissipated_tangential: f64,
}

/// Share [-] of the kick interval `[t - h/2, t + h/2]` of a force evaluated at `t` during which
/// the overlap is positive, with the overlap `delta` [m] (negative: a gap) extrapolated linearly
/// at the normal speed `g_n` [m/s].
///
/// The LSD dashpot force jumps to `eta_n u0` at first touch and from `-eta_n e u0` to zero at
/// separation. Velocity Verlet samples it once per step and applies the sample over the whole
/// kick interval, so its impulse at either end of a contact is off by up to half a step's worth,
/// depending on where in the step the contact starts: the restitution then scatters by -9 % ..
/// +8 % around e = 0.5 at dt = t_coll/10. Weighting the dashpot by this share (and applying it
/// to a gap that closes, or opened, within the interval) integrates the jump exactly to first
/// order: the scatter drops to about 1 % (measured in `tests/soft_collisions.rs`). Symmetric in
/// a and b; 1 in the bulk of a contact, where the step is short against `delta / g_n`.
#[inline]
pub fn dashpot_weight(delta: f64, g_n: f64, h: f64) -> f64 {
    let s = 0.5 * h * g_n.abs();
    if delta >= s {
        1.0
    } else if delta <= -s {
        0.0
    } else {
        0.5 + 0.5 * delta / s
    }
}

/// Correction factor of the normal dashpot for velocity Verlet with a half-step dashpot.
///
/// The one-step map of that integrator for the LSD oscillator, on (delta_n, g_{n-1/2}), has
/// eigenvalues of modulus sqrt(1 - c) and phase theta per step, with c = eta_n h / m_eff and x =
/// omega0 h. The amplitude ratio over one discrete half period, (1 - c)^(pi / (2 theta)), should
/// be e; with E4's eta_n it is below e by 1.8 % (e = 0.5, dt = t_coll/10): the dashpot acts on a
/// velocity half a step old. This factor phi(x) scales eta_n so that
/// `0.5 ln(1 - c) / theta(c) = ln(e) / pi` holds exactly for the discrete map; phi -> 1 as
/// h -> 0 (phi = 0.9695 for e = 0.5 at dt = t_coll/10, 0.9989 for e = 0.9), so the contact law
/// itself (E1-E6) is unchanged. Tabulated once over x in [0, x_max] (zeta and the step are fixed
/// for a run) and interpolated linearly: the table error is below 1e-7.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct DashpotCorrection {
    inv_dx: f64,
    values: Vec<f64>,
    /// Equal masses (the common case): (m_eff of a pair [kg], its factor, m_eff of a wall
    /// contact [kg], its factor), so that most contacts skip the square root and the lookup.
    uniform: Option<(f64, f64, f64, f64)>,
}

impl DashpotCorrection {
    const INTERVALS: usize = 512;

    /// Table for damping ratio `zeta` [-] over `x = omega0 h` in `[0, x_max]` [-].
    pub fn new(zeta: f64, x_max: f64) -> Self {
        if zeta <= 0.0 || x_max.is_nan() || x_max <= 0.0 || x_max.is_infinite() {
            return DashpotCorrection::default();
        }
        let dx = x_max / Self::INTERVALS as f64;
        let values = (0..=Self::INTERVALS)
            .map(|k| discrete_dashpot_factor(zeta, k as f64 * dx))
            .collect();
        DashpotCorrection {
            inv_dx: 1.0 / dx,
            values,
            uniform: None,
        }
    }

    /// The same table with the factors of one particle mass `m` [kg] precomputed for step `h`
    /// [s] and stiffness `k` [N/m].
    pub fn with_uniform_mass(mut self, m: f64, h: f64, k: f64) -> Self {
        if !self.values.is_empty() {
            let (pp, pw) = (effective_mass(m, m), m);
            let f = |m_eff: f64| self.factor(h * (k / m_eff).sqrt());
            self.uniform = Some((pp, f(pp), pw, f(pw)));
        }
        self
    }

    /// phi for a contact of effective mass `m_eff` [kg] at step `h` [s], stiffness `k` [N/m].
    #[inline]
    pub fn factor_for(&self, m_eff: f64, h: f64, k: f64) -> f64 {
        if let Some((pp, f_pp, pw, f_pw)) = self.uniform {
            if m_eff == pp {
                return f_pp;
            }
            if m_eff == pw {
                return f_pw;
            }
        }
        self.factor(h * (k / m_eff).sqrt())
    }

    /// phi(x) [-]; 1 without damping, and beyond the table (a step too long for the contact,
    /// which the time-step checks refuse).
    #[inline]
    pub fn factor(&self, x: f64) -> f64 {
        let u = x * self.inv_dx;
        let k = u as usize;
        if k + 1 >= self.values.len() {
            return 1.0;
        }
        let f = u - k as f64;
        self.values[k] + f * (self.values[k + 1] - self.values[k])
    }
}

/// phi(x) of [`DashpotCorrection`] by bisection on c; 1 where the discrete map is not an
/// oscillation (omega0 h near its stability limit 2).
pub fn discrete_dashpot_factor(zeta: f64, x: f64) -> f64 {
    if zeta <= 0.0 || x <= 0.0 {
        return 1.0;
    }
    // ln(e) / pi (E3); ratio(c) = 0.5 ln(1 - c) / theta(c), None where the map stops
    // oscillating.
    let target = -zeta / (1.0 - zeta * zeta).sqrt();
    let ratio = |c: f64| {
        let cos_theta = (2.0 - x * x - c) / (2.0 * (1.0 - c).sqrt());
        (c < 1.0 && cos_theta.abs() < 1.0).then(|| 0.5 * (1.0 - c).ln() / cos_theta.acos())
    };
    let c0 = 2.0 * zeta * x;
    let (mut lo, mut hi) = (0.0, 4.0 * c0);
    for _ in 0..100 {
        let c = 0.5 * (lo + hi);
        match ratio(c) {
            Some(r) if r > target => lo = c,
            _ => hi = c,
        }
    }
    let c = 0.5 * (lo + hi);
    match ratio(c) {
        Some(r) if (r - target).abs() <= 1e-9 * target.abs() => c / c0,
        _ => 1.0,
    }
}

/// Evaluates the LSD contact between body a and body b.
///
/// * `n` - unit normal from a to b [-]; `delta` - overlap [m], > 0;
/// * `g` - relative velocity of the contact points, `v_a - v_b + (R_a w_a + R_b w_b) x n` [m/s];
/// * `m_eff` [kg]; `xi` - tangential spring [m], updated in place (unused when mu = 0);
/// * `h` - the step over which `xi` grows and dissipation is accrued [s];
/// * `eta_scale` - factor on the normal dashpot [-]: 1 for the plain law, or the soft scheme's
///   [`dashpot_weight`] times [`DashpotCorrection::factor`].
///
/// Written so that swapping a and b (n -> -n, g -> -g, xi -> -xi) negates every vector output
/// exactly, so the result does not depend on which particle of a pair evaluates it (both
/// schemes evaluate each pair once and give the partner the negated force).
#[allow(clippy::too_many_arguments)]
#[inline(always)]
pub fn soft_contact(
    law: &ContactLaw,
    n: Vec3,
    delta: f64,
    g: Vec3,
    m_eff: f64,
    xi: &mut Vec3,
    h: f64,
    eta_scale: f64,
) -> ContactForce {
    let g_n = vec3::dot(g, n);
    let eta_law = law.damping(m_eff);
    let eta_n = eta_law * eta_scale;
    let f_n_mag = law.stiffness * delta + eta_n * g_n;
    // The dashpot force, evaluated with the half-step velocity, acts in the two half kicks around
    // the full step, where the relative normal speed is g_full (the mean of the two half-step
    // speeds; for an isolated pair exactly this prediction): its work is eta g_n g_full h.
    // Booking eta g_n^2 h instead overstates the loss by 2 % (e = 0.9) to 8 % (e = 0.5) per
    // collision at dt = t_coll/10. What remains of total + dissipated - E0 is then the
    // integrator's own error (the discrete spring work of damped contacts).
    let g_full = g_n - 0.5 * h * f_n_mag / m_eff;
    let mut out = ContactForce {
        force: vec3::scale(n, -f_n_mag),
        tangential: vec3::ZERO,
        dissipated_normal: eta_n * g_n * g_full * h,
        dissipated_tangential: 0.0,
    };
    if law.friction > 0.0 {
        let k_t = law.tangential_stiffness();
        let eta_t = TANGENTIAL_STIFFNESS_RATIO * eta_law;
        let g_t = vec3::axpy(g, -g_n, n);
        // Rotate the stored spring into the current tangent plane, keeping its length.
        let old_len2 = vec3::norm2(*xi);
        let mut xi_p = vec3::axpy(*xi, -vec3::dot(*xi, n), n);
        let p_len2 = vec3::norm2(xi_p);
        if p_len2 > 0.0 {
            xi_p = vec3::scale(xi_p, (old_len2 / p_len2).sqrt());
        }
        let mut xi_new = vec3::axpy(xi_p, h, g_t);
        let mut f_t = vec3::add(vec3::scale(xi_new, -k_t), vec3::scale(g_t, -eta_t));
        let f_t_mag = vec3::norm(f_t);
        let limit = law.friction * f_n_mag.abs();
        if f_t_mag > limit {
            f_t = vec3::scale(f_t, limit / f_t_mag);
            xi_new = vec3::scale(vec3::axpy(f_t, eta_t, g_t), -1.0 / k_t);
        }
        // Dissipated: the work of F_t taken from the particles, less what the spring stored.
        // F_t = -k_t xi_new - eta_t g_t also when capped (by the choice of xi_new above), and
        // the work of a force evaluated at step n is F.(g(n - 1/2) + g(n + 1/2))/2 h, at the
        // two half-step velocities around it (velocity Verlet: its two half kicks).
        // * The dashpot's half-step velocity after this one is estimated as F_t alone would
        //   move it, by h F_t (7/2) / m_eff (translation, and for solid spheres spin:
        //   R^2 / I = 5 / (2 m)), as the normal dashpot's; the error vanishes with g_t.
        // * The spring's work is booked by the midpoint rule, half of each force at each
        //   velocity: here 0.5 k_t h g_t.(xi_p + xi_new), the second half of the last
        //   evaluation's spring (xi_p, the stored one turned into this tangent plane) and the
        //   first half of this one's. A sticking spring (xi_new = xi_p + h g_t) thus stores
        //   exactly the work done on it; what a slipping one dissipates is its midpoint force
        //   times the slip. The half left when the contact ends: `spring_release`.
        // Two other forms were wrong. The whole F_t at the half-step velocity booked
        // 0.5 k_t h^2 |g_t|^2 a step that a sticking spring never lost (a box at phi = 0.4,
        // e = 0.5, mu = 0.5, dt = t_coll/10: total + dissipated over 0.02 s 1.060 E0). The
        // whole F_t at the velocity that F_t alone would give at the full step is exact for an
        // isolated contact, but a contact held by other forces (a bed at rest, a rolling
        // sphere) keeps its velocity, and that form booked about -(7/4) h^2 |F_t|^2 / m_eff a
        // step: energy from nothing, a settled bed's tangential loss falling steadily
        // (`tests/hybrid_friction.rs`).
        let g_t_mean = vec3::axpy(g_t, 0.5 * h / (TANGENTIAL_STIFFNESS_RATIO * m_eff), f_t);
        let stored = 0.5 * k_t * (vec3::norm2(xi_new) - old_len2);
        let spring_work = 0.5 * k_t * h * vec3::dot(g_t, vec3::add(xi_new, xi_p));
        out.dissipated_tangential = eta_t * vec3::dot(g_t, g_t_mean) * h + spring_work - stored;
        out.force = vec3::add(out.force, f_t);
        out.tangential = f_t;
        *xi = xi_new;
    }
    out
}

/// Energy [J] that a tangential spring `xi` [m] takes with it when its contact ends at this
/// force evaluation, with the contact points' relative velocity `g` [m/s] (as in
/// [`soft_contact`]) and the step `h` [s]: its stored energy, and the work of its last force
/// over the half kick after the evaluation that set it (the half that [`soft_contact`]'s
/// midpoint rule books at the next evaluation, which a contact that ended no longer has).
#[inline]
pub fn spring_release(law: &ContactLaw, xi: Vec3, g: Vec3, h: f64) -> f64 {
    let k_t = law.tangential_stiffness();
    k_t * (0.5 * vec3::norm2(xi) + 0.5 * h * vec3::dot(xi, g))
}

/// The dashpot alone, for a gap `-delta` that closes (or opened) within the kick interval of
/// this force evaluation: `eta_scale` is the [`dashpot_weight`] share (times the correction);
/// no spring and no tangential force act on a gap. Same arguments as [`soft_contact`].
#[inline]
pub fn gap_dashpot(
    law: &ContactLaw,
    n: Vec3,
    g_n: f64,
    m_eff: f64,
    h: f64,
    eta_scale: f64,
) -> ContactForce {
    let eta_n = law.damping(m_eff) * eta_scale;
    let f_n_mag = eta_n * g_n;
    let g_full = g_n - 0.5 * h * f_n_mag / m_eff;
    ContactForce {
        force: vec3::scale(n, -f_n_mag),
        tangential: vec3::ZERO,
        dissipated_normal: eta_n * g_n * g_full * h,
        dissipated_tangential: 0.0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn damping_ratio_limits() {
        assert_eq!(damping_ratio(1.0), 0.0);
        // e = 0.9 -> zeta = 0.03352 (spec table 2.3).
        assert!((damping_ratio(0.9) - 0.03352).abs() < 1e-5);
    }

    #[test]
    fn analytic_solution_returns_to_zero_with_speed_e_u0() {
        for &e in &[1.0, 0.9, 0.7, 0.5] {
            let law = ContactLaw::new(2e4, e, 0.0).unwrap();
            let m_eff = 1.7671e-5;
            let t = law.collision_time(m_eff);
            let u0 = 0.3;
            assert!(law.overlap_at(m_eff, u0, t).abs() < 1e-15);
            let rebound = -law.overlap_rate_at(m_eff, u0, t);
            assert!((rebound / u0 - e).abs() < 1e-12, "e={e}: {}", rebound / u0);
        }
    }

    #[test]
    fn paper_collision_time() {
        // Spec table 2.3: d = 3 mm, rho = 2500, k = 2e4 -> t_coll,pp = 9.3384e-5 s.
        let m = 2500.0 * PI * 0.003f64.powi(3) / 6.0;
        let law = ContactLaw::new(2e4, 1.0, 0.0).unwrap();
        let t = law.collision_time(effective_mass(m, m));
        assert!((t - 9.3384e-5).abs() < 1e-9, "{t}");
        let tw = law.collision_time(m);
        assert!((tw / t - 2f64.sqrt()).abs() < 1e-12);
    }

    #[test]
    fn dashpot_correction_matches_the_discrete_map() {
        // omega0 h at dt = t_coll/10 is pi / (10 sqrt(1 - zeta^2)).
        let x10 = |e: f64| PI / (10.0 * (1.0 - damping_ratio(e).powi(2)).sqrt());
        assert_eq!(discrete_dashpot_factor(0.0, 0.3), 1.0);
        // Values of the independent 1-D model of the integrator used to design it.
        let phi = discrete_dashpot_factor(damping_ratio(0.5), x10(0.5));
        assert!((phi - 0.9695).abs() < 1e-4, "{phi}");
        let phi = discrete_dashpot_factor(damping_ratio(0.9), x10(0.9));
        assert!((phi - 0.9989).abs() < 1e-4, "{phi}");
        // First order in h: phi -> 1 as h -> 0.
        let z = damping_ratio(0.5);
        let (a, b) = (
            discrete_dashpot_factor(z, 1e-3),
            discrete_dashpot_factor(z, 2e-3),
        );
        assert!((1.0 - b) / (1.0 - a) > 1.9 && (1.0 - b) / (1.0 - a) < 2.1);
        // The table reproduces the direct solve.
        let table = DashpotCorrection::new(z, 0.5);
        for k in 1..50 {
            let x = 0.01 * k as f64;
            let (t, d) = (table.factor(x), discrete_dashpot_factor(z, x));
            assert!((t - d).abs() < 1e-7, "x={x}: {t} vs {d}");
        }
        assert_eq!(table.factor(0.6), 1.0, "beyond the table");
    }

    #[test]
    fn dashpot_weight_is_the_share_of_the_interval_in_contact() {
        let h = 1e-5;
        assert_eq!(dashpot_weight(1e-6, 0.1, h), 1.0); // deep: 0.5 h g = 5e-7
        assert_eq!(dashpot_weight(-1e-6, 0.1, h), 0.0); // gap closes after the interval
        assert_eq!(dashpot_weight(0.0, 0.1, h), 0.5); // touches at the evaluation
        assert!((dashpot_weight(2.5e-7, -0.1, h) - 0.75).abs() < 1e-12);
        assert_eq!(dashpot_weight(1e-9, 0.0, h), 1.0);
    }

    #[test]
    fn swapping_bodies_negates_force_exactly() {
        let law = ContactLaw::new(2e4, 0.8, 0.4).unwrap();
        let n = {
            let v = [0.3, -0.2, 0.9];
            vec3::scale(v, 1.0 / vec3::norm(v))
        };
        let g = [0.11, 0.05, -0.2];
        let mut xi_a = [1e-6, 2e-6, -1e-6];
        let mut xi_b = vec3::neg(xi_a);
        let fa = soft_contact(&law, n, 1e-5, g, 1e-5, &mut xi_a, 1e-6, 0.9);
        let fb = soft_contact(
            &law,
            vec3::neg(n),
            1e-5,
            vec3::neg(g),
            1e-5,
            &mut xi_b,
            1e-6,
            0.9,
        );
        assert_eq!(fa.force, vec3::neg(fb.force));
        assert_eq!(xi_a, vec3::neg(xi_b));
        assert_eq!(fa.dissipated_tangential, fb.dissipated_tangential);
    }
}
