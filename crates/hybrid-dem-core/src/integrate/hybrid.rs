//! The hybrid soft-sphere / hard-sphere collision integration scheme of Buist, Seelen, Deen,
//! Padding & Kuipers (CFD2017; Chem. Eng. Sci. 153 (2016) 363), as worked out in the spec
//! `hybrid-scheme.md` sections 3-7.
//!
//! The global step is `dt = t_coll` of the lightest particle pair, the duration of one linear
//! spring-dashpot contact. A binary collision is then solved once, analytically; every contact that
//! overlaps in time with another contact of the same body (a multi-body collision, MBC) is
//! integrated with the soft-sphere law in `n_sub` velocity-Verlet sub-steps, for the particles of
//! that cluster only.
//!
//! ```text
//! step(t_n):                                              (spec section 7)
//!   one pass over the Verlet list (rebuilt when the margin below is used up):
//!     FREE-FREE pairs: swept contact on the stored lines, t_c in [0, dt)        E14-E15
//!       (a pair already overlapping at t_n, other than window partners -> cluster)
//!     pairs with an open window: swept test with sigma + lambda_a + lambda_b
//!       before the window ends -> conflict                                        E28, 5.2-2
//!     pairs with a SOFT particle: overlap or swept contact -> cluster             5.2-4
//!     walls: E16 for FREE particles, inflated by lambda for open windows
//!   union-find over particles; window partners of cluster particles join         5.2-5
//!   classify: 2 FREE particles + 1 predicted contact -> binary pp;
//!             1 FREE particle + 1 wall contact -> binary pw; anything else -> cluster  5.3
//!   tentative outcome of every binary: impulse (E18-E21), virtual path (E25)
//!   pass 2: re-test the neighbours of each tentative binary against its virtual path
//!           (and walls); a hit demotes the binary and the hit body into a cluster    5.2-3
//!   dense step (clusters hold more than half the particles, at least 64): return with
//!           nothing written; the caller's soft-sphere fallback integrates the step
//!   clusters: start from the exact state (E27 for open windows), velocity Verlet with
//!           h = dt / n_sub (KDK), closure against the paths of the other particles at
//!           every sub-step; on a hit absorb that body and restart from t_n          section 6
//!           (in rounds: all clusters from the same state, then the merges in cluster order)
//!           end: particles still overlapping become SOFT (contacts persist), the rest FREE
//!   commit binaries: v+, w+, x(t_n+1) from E25, window record (section 4.4)
//!   free flight x += v dt for everyone else
//! ```
//!
//! Energy: stored velocities of a binary are post-collision at once (so the kinetic energy of an
//! elastic gas stays flat, as the paper's Figure 2); the loss of E22 is booked when the binary is
//! committed. When an open binary is absorbed into a cluster, its state is reconstructed (E27) and
//! the part of the loss that the exact contact has not yet dissipated is taken back, so
//! kinetic + elastic + dissipated stays continuous.
//!
//! Gravity: every free flight is a parabola `x + v t + g t^2 / 2` with the same g, so relative
//! motion stays linear and pair binaries are unchanged (gravity moves the centre of mass only);
//! wall contact times solve a quadratic; a wall binary is the gravity-free LSD contact, the wall
//! carrying the normal part of gravity for its duration (see `binary_pw`); slower wall impacts
//! than `REST_SPEEDS` g_n t_w are enduring contacts and go to clusters.
//!
//! Dense states: when most particles are in clusters, `Simulation` hands the whole system to
//! the soft-sphere integrator for a while (`release_to_soft` / `adopt_from_soft`): after the
//! step, when the running share of particles in clusters is high, or at once, before its
//! clusters are integrated, when one step's clusters hold most particles (`dense_step`).
//!
//! Friction: binaries use the 3-parameter impulse (E18-E22) with the tangential restitution
//! beta = e, matched to the soft tangential spring (`binary_impulse`, spec A12); open windows
//! absorbed into clusters are reconstructed with the impulse fraction f(tau); clusters keep
//! Cundall-Strack springs and torques across steps.

use crate::collisions::{Body, ContactChange};
use crate::contact::{
    dashpot_weight, effective_mass, gap_dashpot, soft_contact, spring_release, ContactLaw,
    DashpotCorrection,
};
use crate::domain::{Domain, Wall};
use crate::neighbor::NeighborList;
use crate::par;
use crate::simulation::StepScan;
use crate::state::{permute_in_place, Particles};
use crate::timing::{lap, Timings};
use crate::vec3::{self, Vec3};
use std::collections::BTreeMap;
use std::time::Instant;

/// Constant of the window deviation bound lambda = c_lambda u0 t_coll (E28); the measured maximum
/// of |delta - delta_virtual| / (u0 t_coll) is 0.182 at e = 1.
pub const C_LAMBDA: f64 = 0.2;
/// Default number of soft-sphere sub-steps per step in a cluster.
pub const DEFAULT_N_SUB: usize = 10;

const NONE: u32 = u32::MAX;
const NO_WALL: u8 = u8::MAX;

/// The record of an open binary collision of one particle (spec 4.4).
///
/// One cache line holds what the passes over many records read (partner, wall, times, margin;
/// the records are scattered over the pool): the fields are laid out in this order, each
/// record starting a line.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[repr(C, align(64))]
pub struct Window {
    /// Partner particle (storage index), or `NONE` for a wall.
    pub partner: u32,
    /// Wall index, or `NO_WALL` for a particle partner.
    pub wall: u8,
    /// Contact start and end [s] (absolute simulated time).
    pub tau_c: f64,
    pub tau_e: f64,
    /// Bound on the deviation of the stored line from the true position [m] (E28).
    pub lambda: f64,
    /// Normal approach speed at contact [m/s].
    pub u0: f64,
    /// Contact normal from this particle to the partner [-].
    pub normal: Vec3,
    /// Position of this particle at the contact start [m].
    pub x_c: Vec3,
    /// Pre-collision velocity of this particle [m/s].
    pub v_minus: Vec3,
    /// Pre-collision angular velocity [rad/s], and the jumps of this particle's tangential
    /// velocity [m/s] and angular velocity [rad/s] by the binary's tangential impulse (zero
    /// without friction), for the reconstruction of the mid-collision state (spec A12).
    pub w_minus: Vec3,
    pub dv_t: Vec3,
    pub dw: Vec3,
}

impl Window {
    const CLOSED: Window = Window {
        partner: NONE,
        wall: NO_WALL,
        tau_c: 0.0,
        tau_e: f64::NEG_INFINITY,
        normal: [0.0; 3],
        x_c: [0.0; 3],
        v_minus: [0.0; 3],
        w_minus: [0.0; 3],
        dv_t: [0.0; 3],
        dw: [0.0; 3],
        u0: 0.0,
        lambda: 0.0,
    };
    #[inline]
    fn open_at(&self, t: f64) -> bool {
        self.tau_e > t
    }
    /// The end of this record's contact as particle `i`'s event, or `None` when it has no
    /// contact or the partner reports it (a pair's lower index does).
    fn end_event(&self, i: usize) -> Option<(f64, ContactChange)> {
        let other = match (self.partner, self.wall) {
            (NONE, NO_WALL) => return None,
            (NONE, wall) => Body::Wall(wall),
            (q, _) if (i as u32) < q => Body::Particle(q),
            _ => return None,
        };
        Some((
            self.tau_e,
            ContactChange {
                particle: i as u32,
                other,
                started: false,
            },
        ))
    }
}

/// Particle status entering a step (spec 5.1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
enum Status {
    Free,
    Soft,
}

/// Counters of the hybrid's work (spec V9).
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct HybridCounters {
    /// Binary collisions solved analytically, particle-particle and particle-wall.
    pub binaries_pp: u64,
    pub binaries_pw: u64,
    /// Clusters integrated (one per cluster per step).
    pub clusters: u64,
    /// Particle-steps spent in clusters.
    pub cluster_particle_steps: u64,
    /// Particle sub-steps integrated in clusters.
    pub sub_steps: u64,
    /// Cluster restarts caused by the closure test.
    pub closure_restarts: u64,
    /// Binaries demoted to clusters by the same-step re-check (pass 2).
    pub demotions: u64,
    /// Open binaries absorbed into clusters (reconstructed with E27).
    pub absorbed_windows: u64,
}

/// A persistent soft contact (across steps) and its tangential spring [m].
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
struct SoftContact {
    xi: Vec3,
}

/// The path of a particle over the current step, relative to t_n: free flight, or the virtual
/// path of a binary (pre-collision flight until `t_break`, then the post-collision flight).
///
/// Each piece is `x + v t + g t^2 / 2` with the same uniform gravity `g` for every particle, so
/// the motion of one particle relative to another stays linear on each piece (E14 unchanged,
/// spec section 7): `x0, v1` are the pre-collision piece, `x2, v2` the post-collision piece
/// extrapolated to t = 0 (for a pair binary the two meet at `t_break`; for a wall binary under
/// gravity they are apart by at most g t_w^2 / 2, which its margin covers).
#[derive(Debug, Clone, Copy)]
struct Path {
    x0: Vec3,
    v1: Vec3,
    t_break: f64,
    x2: Vec3,
    v2: Vec3,
    g: Vec3,
}

impl Path {
    fn line(x0: Vec3, v: Vec3, g: Vec3) -> Path {
        Path {
            x0,
            v1: v,
            t_break: f64::INFINITY,
            x2: x0,
            v2: v,
            g,
        }
    }
    #[inline]
    fn at(&self, t: f64) -> Vec3 {
        let (x, v) = if t <= self.t_break {
            (self.x0, self.v1)
        } else {
            (self.x2, self.v2)
        };
        fall(x, v, self.g, t)
    }
    #[inline]
    fn velocity(&self, t: f64) -> Vec3 {
        let v = if t < self.t_break { self.v1 } else { self.v2 };
        vec3::axpy(v, t, self.g)
    }
    /// Bounds over `[t0, t1]`: the largest speed of its pieces without gravity [m/s], and the
    /// jump of the position at a break inside the interval [m] (zero for a pair binary, up to
    /// g t_w^2 / 2 for a wall binary under gravity). Between t0 and t1 the path moves by at most
    /// speed (t1 - t0) + jump plus gravity's g (t1^2 - t0^2) / 2, which cancels between paths.
    #[inline]
    fn reach_bounds(&self, t0: f64, t1: f64) -> (f64, f64) {
        let jump = if self.t_break > t0 && self.t_break < t1 {
            let d = vec3::axpy(
                vec3::sub(self.x2, self.x0),
                self.t_break,
                vec3::sub(self.v2, self.v1),
            );
            vec3::norm(d)
        } else {
            0.0
        };
        (vec3::norm(self.v1).max(vec3::norm(self.v2)), jump)
    }
    /// The post-collision piece at `t`, also before `t_break` (the stored "asymptotic" state of
    /// spec 4.3): position [m] and velocity [m/s].
    #[inline]
    fn post(&self, t: f64) -> (Vec3, Vec3) {
        (
            fall(self.x2, self.v2, self.g, t),
            vec3::axpy(self.v2, t, self.g),
        )
    }
}

/// Free flight under uniform gravity: `x + v t + g t^2 / 2` [m].
#[inline]
fn fall(x: Vec3, v: Vec3, g: Vec3, t: f64) -> Vec3 {
    let x = vec3::axpy(x, t, v);
    if g == [0.0; 3] {
        x
    } else {
        vec3::axpy(x, 0.5 * t * t, g)
    }
}

/// First time `t >= 0` [s] at which a wall gap `gap >= 0` [m] closes, for a normal approach
/// speed `vn` [m/s] and a normal acceleration towards the wall `a` [m/s^2]:
/// `gap - vn t - a t^2 / 2 = 0` (E16, quadratic under gravity), in the cancellation-free form.
#[inline]
fn wall_time(gap: f64, vn: f64, a: f64) -> Option<f64> {
    if a == 0.0 {
        return (vn > 0.0).then(|| gap / vn);
    }
    let disc = vn * vn + 2.0 * a * gap;
    if disc < 0.0 {
        return None;
    }
    let den = vn + disc.sqrt();
    (den > 0.0).then(|| 2.0 * gap / den)
}

/// Relative tolerance on |r|^2 - sigma^2 below which a pair counts as touching rather than
/// overlapping: a binary ends with the pair at exactly sigma (E23), up to round-off.
const TOUCH: f64 = 1e-12;

/// First time in `[t0, t1)` at which `|r + w t| = sigma` while approaching (E14-E15, in the
/// cancellation-free form); `t0` if the pair already overlaps at `t0`, or touches and approaches.
#[inline]
fn contact_time(r: Vec3, w: Vec3, sigma: f64, t0: f64, t1: f64) -> Option<f64> {
    let r0 = vec3::axpy(r, t0, w);
    let c = vec3::norm2(r0) - sigma * sigma;
    let b = vec3::dot(r0, w);
    if c < -TOUCH * sigma * sigma {
        return Some(t0);
    }
    if b >= 0.0 {
        return None;
    }
    if c <= TOUCH * sigma * sigma {
        return Some(t0);
    }
    let a = vec3::norm2(w);
    let disc = b * b - a * c;
    if disc < 0.0 {
        return None;
    }
    let t = t0 + c / (-b + disc.sqrt());
    (t < t1).then_some(t)
}

/// Whether `contact_time(r, w, sigma, 0, dt)` can be `Some`: a conservative, branch-free
/// prefilter. With f(t) = |r + w t|^2 - sigma^2, a contact within [0, dt] needs an overlap
/// (or touch) at 0, or approach with f(dt) <= 0, or approach with the closest point inside the
/// step (-b < a dt) and a real root (b^2 >= a c, the same expression as `contact_time`). The
/// f(dt) test carries a relative tolerance of 1e-9 of the terms' scale, far above their
/// round-off, so no pair that the exact test accepts is dropped.
#[inline(always)]
fn may_touch(r: Vec3, w: Vec3, sigma: f64, dt: f64) -> bool {
    let s2 = sigma * sigma;
    let c = vec3::norm2(r) - s2;
    let b = vec3::dot(r, w);
    let a = vec3::norm2(w);
    let f_dt = c + dt * (2.0 * b + a * dt);
    let tol = 1e-9 * (s2 + a * dt * dt);
    let overlapping = c <= TOUCH * s2;
    let ends_inside = f_dt <= tol;
    let dips_inside = (-b < a * dt) & (b * b - a * c >= 0.0);
    overlapping | ((b < 0.0) & (ends_inside | dips_inside))
}

/// First contact time of two paths in `[t0, t1)` at distance `sigma` (`d` = minimum-image offset
/// added to b's coordinates).
fn path_contact(a: &Path, b: &Path, d: Vec3, sigma: f64, t0: f64, t1: f64) -> Option<f64> {
    let mut cuts = [t0, a.t_break, b.t_break, t1];
    cuts[1..3].sort_by(|x, y| x.partial_cmp(y).expect("finite or infinite times"));
    let mut lo = t0;
    for &hi in cuts[1..].iter() {
        let hi = hi.min(t1);
        if hi <= lo {
            continue;
        }
        let r = vec3::sub(a.at(lo), vec3::add(b.at(lo), d));
        let w = vec3::sub(a.velocity(lo), b.velocity(lo));
        if let Some(t) = contact_time(r, w, sigma, 0.0, hi - lo) {
            return Some(lo + t);
        }
        lo = hi;
        if lo >= t1 {
            break;
        }
    }
    None
}

/// First time in `[t0, t1)` at which the gap between a particle on path `p` with radius `r` [m]
/// and `wall` falls to `inflate` [m] (E16 on each linear piece).
fn path_wall_contact(
    p: &Path,
    r: f64,
    wall: Wall,
    lengths: Vec3,
    inflate: f64,
    t0: f64,
    t1: f64,
) -> Option<f64> {
    let axis = wall.axis as usize;
    let upper = wall.upper;
    let gap_at = |t: f64| wall.gap(p.at(t), r, lengths);
    let mut cuts = [t0, p.t_break.clamp(t0, t1), t1];
    cuts.sort_by(|x, y| x.partial_cmp(y).expect("finite"));
    for w in cuts.windows(2) {
        let (lo, hi) = (w[0], w[1]);
        if hi <= lo && lo != t0 {
            continue;
        }
        let g = gap_at(lo) - inflate;
        if g <= 0.0 {
            return Some(lo);
        }
        let (v, acc) = (p.velocity(lo)[axis], p.g[axis]);
        let (approach, a) = if upper { (v, acc) } else { (-v, -acc) };
        if let Some(t) = wall_time(g, approach, a) {
            if lo + t < hi {
                return Some(lo + t);
            }
        }
    }
    None
}

/// Exact mid-collision state of an open pair window at time `t` (E27a-c, fixed-normal LSD with
/// the geometry-consistent normal n'). Returns (x_a, v_a, x_b, v_b, delta) with positions in each
/// particle's own coordinates, and the angular velocities (w_a, w_b). Uniform gravity `g`
/// [m/s^2] moves only the centre of mass. A tangential impulse (friction) is spread over the
/// contact like the normal one (the impulse fraction f of spec A12).
#[allow(clippy::too_many_arguments)]
fn reconstruct_pair(
    wa: &Window,
    wb: &Window,
    m_a: f64,
    m_b: f64,
    sigma: f64,
    law: &ContactLaw,
    t: f64,
    g: Vec3,
) -> (Vec3, Vec3, Vec3, Vec3, f64, Vec3, Vec3) {
    let tau = t - wa.tau_c;
    let m = m_a + m_b;
    let m_eff = effective_mass(m_a, m_b);
    let n = wa.normal;
    let w_minus = vec3::sub(wa.v_minus, wb.v_minus);
    let big_v = vec3::scale(
        vec3::add(vec3::scale(wa.v_minus, m_a), vec3::scale(wb.v_minus, m_b)),
        1.0 / m,
    );
    let w_t = vec3::axpy(w_minus, -vec3::dot(w_minus, n), n);
    let r_start = vec3::scale(n, -sigma);
    let r0 = vec3::axpy(r_start, tau, w_t);
    let n_p = vec3::scale(r0, -1.0 / vec3::norm(r0));
    let delta = law.overlap_at(m_eff, wa.u0, tau);
    let delta_dot = law.overlap_rate_at(m_eff, wa.u0, tau);
    let r = vec3::scale(n_p, -(sigma - delta));
    let wt_perp = vec3::axpy(w_t, -vec3::dot(w_t, n_p), n_p);
    let wt_len = vec3::norm(w_t);
    let wt_perp_len = vec3::norm(wt_perp);
    let tangential = if wt_perp_len > 0.0 {
        vec3::scale(wt_perp, wt_len / wt_perp_len)
    } else {
        vec3::ZERO
    };
    let r_dot = vec3::axpy(tangential, delta_dot, n_p);
    let dr = vec3::sub(r, r_start);
    let drift = fall(vec3::ZERO, big_v, g, tau);
    let big_v = vec3::axpy(big_v, tau, g);
    let x_a = vec3::add(vec3::axpy(wa.x_c, m_b / m, dr), drift);
    let x_b = vec3::add(vec3::axpy(wb.x_c, -m_a / m, dr), drift);
    let v_a = vec3::axpy(big_v, m_b / m, r_dot);
    let v_b = vec3::axpy(big_v, -m_a / m, r_dot);
    let (f, f_int) = impulse_fraction(law.restitution, wa.u0, delta, delta_dot, tau);
    (
        vec3::axpy(x_a, f_int, wa.dv_t),
        vec3::axpy(v_a, f, wa.dv_t),
        vec3::axpy(x_b, f_int, wb.dv_t),
        vec3::axpy(v_b, f, wb.dv_t),
        delta,
        vec3::axpy(wa.w_minus, f, wa.dw),
        vec3::axpy(wb.w_minus, f, wb.dw),
    )
}

/// Share f [-] of a binary's impulse delivered `tau` [s] into its contact, from the normal
/// motion (delta [m], delta_dot [m/s], approach speed u0 [m/s]): f = (u0 - delta_dot) /
/// ((1 + e) u0); and its integral over the contact so far [s], (u0 tau - delta) / ((1 + e) u0).
#[inline]
fn impulse_fraction(e: f64, u0: f64, delta: f64, delta_dot: f64, tau: f64) -> (f64, f64) {
    let k = 1.0 / ((1.0 + e) * u0);
    ((u0 - delta_dot) * k, (u0 * tau - delta) * k)
}

/// Tangential part of `g` with respect to the unit normal `n`.
#[inline]
fn tangential(g: Vec3, n: Vec3) -> Vec3 {
    vec3::axpy(g, -vec3::dot(g, n), n)
}

/// Exact mid-collision state of an open wall window at `t` (E27d): (x, v, delta). Under gravity
/// the tangential motion keeps falling; the normal part of gravity is carried by the wall for
/// the window's duration (the binary wall model, see `binary_pw`).
fn reconstruct_wall(
    w: &Window,
    m: f64,
    law: &ContactLaw,
    t: f64,
    g: Vec3,
) -> (Vec3, Vec3, f64, Vec3) {
    let tau = t - w.tau_c;
    let n = w.normal;
    let v_t = tangential(w.v_minus, n);
    let g_t = tangential(g, n);
    let delta = law.overlap_at(m, w.u0, tau);
    let delta_dot = law.overlap_rate_at(m, w.u0, tau);
    let x = vec3::axpy(fall(w.x_c, v_t, g_t, tau), delta, n);
    let v = vec3::axpy(vec3::axpy(v_t, tau, g_t), delta_dot, n);
    let (f, f_int) = impulse_fraction(law.restitution, w.u0, delta, delta_dot, tau);
    (
        vec3::axpy(x, f_int, w.dv_t),
        vec3::axpy(v, f, w.dv_t),
        delta,
        vec3::axpy(w.w_minus, f, w.dw),
    )
}

/// Impulse on body a of a binary collision with the 3-parameter model (E18-E22): normal unit
/// vector `n` from a to b [-], relative contact-point velocity `g` [m/s] at contact, inverse
/// masses [1/kg] (0 for a wall), radii [m] and inverse moments of inertia [1/(kg m^2)] (0 for a
/// wall). Returns (J [N s], its tangential part [N s], energy lost [J]: normal, tangential).
///
/// The tangential restitution beta is set to e (spec A12): with k_t = 2/7 k_n and eta_t =
/// 2/7 eta_n the soft tangential spring of a solid-sphere contact oscillates with the normal
/// period and damping ratio, so a contact that sticks throughout reverses its tangential
/// velocity with the factor e, as a sticking binary with beta = e does; a sliding one gets
/// mu times the normal impulse in both models.
#[allow(clippy::too_many_arguments)]
fn binary_impulse(
    law: &ContactLaw,
    n: Vec3,
    g: Vec3,
    inv_m_a: f64,
    inv_m_b: f64,
    r_a: f64,
    r_b: f64,
    inv_i_a: f64,
    inv_i_b: f64,
) -> (Vec3, Vec3, [f64; 2]) {
    let e = law.restitution;
    let m_eff = 1.0 / (inv_m_a + inv_m_b);
    let g_n = vec3::dot(g, n);
    let j_n = (1.0 + e) * m_eff * g_n;
    let mut j = vec3::scale(n, -j_n);
    let loss_n = 0.5 * m_eff * (1.0 - e * e) * g_n * g_n;
    let mut loss = 0.0;
    let mut j_t = vec3::ZERO;
    if law.friction > 0.0 {
        let beta = e;
        let g_t = tangential(g, n);
        let g_t_len = vec3::norm(g_t);
        let b2 = inv_m_a + inv_m_b + r_a * r_a * inv_i_a + r_b * r_b * inv_i_b;
        if g_t_len > 0.0 {
            if (1.0 + beta) * g_t_len / b2 <= law.friction * j_n {
                j_t = vec3::scale(g_t, -(1.0 + beta) / b2);
                loss += (1.0 - beta * beta) * g_t_len * g_t_len / (2.0 * b2);
            } else {
                let js = law.friction * j_n;
                j_t = vec3::scale(g_t, -js / g_t_len);
                loss += js * (g_t_len - 0.5 * js * b2);
            }
            j = vec3::add(j, j_t);
        }
    }
    (j, j_t, [loss_n, loss])
}

/// Union-find over particles.
#[derive(Debug, Clone, Default, serde::Serialize, serde::Deserialize)]
struct UnionFind {
    parent: Vec<u32>,
}

impl UnionFind {
    fn reset(&mut self, n: usize) {
        self.parent.clear();
        self.parent.extend(0..n as u32);
    }
    /// Makes `items` their own sets again: after a step, every particle that was joined to
    /// another is among the ones it lists, so the whole array is the identity again without a
    /// pass over every particle.
    fn reset_some(&mut self, items: &[u32]) {
        for &i in items {
            self.parent[i as usize] = i;
        }
    }
    fn find(&mut self, mut i: u32) -> u32 {
        while self.parent[i as usize] != i {
            let p = self.parent[i as usize];
            self.parent[i as usize] = self.parent[p as usize];
            i = p;
        }
        i
    }
    fn union(&mut self, a: u32, b: u32) {
        let (ra, rb) = (self.find(a), self.find(b));
        if ra != rb {
            // The smaller index is the root: deterministic.
            let (lo, hi) = if ra < rb { (ra, rb) } else { (rb, ra) };
            self.parent[hi as usize] = lo;
        }
    }
}

/// A tentative analytic binary of this step.
#[derive(Debug, Clone, Copy)]
struct Binary {
    a: u32,
    /// Partner particle or `NONE` (wall).
    b: u32,
    wall: u8,
    /// Contact time relative to t_n [s].
    t_c: f64,
    /// Contact normal from a to b (or to the wall).
    n: Vec3,
    /// Post-collision pieces of the virtual paths (see [`Path`]): velocities [m/s] and positions
    /// extrapolated to t_n [m], and the time of the break between the pieces [s] after t_n.
    v_plus_a: Vec3,
    v_plus_b: Vec3,
    x2_a: Vec3,
    x2_b: Vec3,
    t_break: f64,
    /// Angular velocity jumps [rad/s] and tangential velocity jumps [m/s] of a and b (E21).
    dw_a: Vec3,
    dw_b: Vec3,
    dv_t_a: Vec3,
    dv_t_b: Vec3,
    /// Collision duration of this pair type [s].
    t_coll: f64,
    u0: f64,
    lambda_a: f64,
    lambda_b: f64,
    /// Energy lost [J] (E22), normal and tangential.
    loss: [f64; 2],
}

impl Binary {
    /// The virtual path of particle `i` (a or b) over the step, from its stored state.
    fn path(&self, p: &Particles, i: usize, g: Vec3) -> Path {
        let (x2, v2) = if self.a as usize == i {
            (self.x2_a, self.v_plus_a)
        } else {
            (self.x2_b, self.v_plus_b)
        };
        Path {
            x0: p.positions[i],
            v1: p.velocities[i],
            t_break: self.t_break,
            x2,
            v2,
            g,
        }
    }

    /// Bounds over the step `dt` [s] for pass 2: the largest speed of the pieces of both
    /// virtual paths [m/s], their largest jump [m] and the larger deviation margin [m].
    fn bounds(&self, p: &Particles, g: Vec3, dt: f64) -> (f64, f64, f64) {
        let mut out = (0.0f64, 0.0f64, self.lambda_a.max(self.lambda_b));
        for i in [self.a, self.b] {
            if i != NONE {
                let (s, j) = self.path(p, i as usize, g).reach_bounds(0.0, dt);
                out = (out.0.max(s), out.1.max(j), out.2);
            }
        }
        out
    }
}

/// Per-step classification flags of a union-find component.
#[derive(Debug, Clone, Copy, Default)]
struct Component {
    particles: u32,
    predicted_pp: u32,
    walls: u32,
    /// A conflict, a SOFT particle or an existing overlap: always a cluster.
    forced: bool,
    /// The predicted contact of a pp binary (first found).
    pair: (u32, u32, f64, u8),
    wall: (u32, u8, f64),
}

/// A closed window, for reads of particles without a record.
static CLOSED_WINDOW: Window = Window::CLOSED;

/// The window records of all particles: a slot per particle into a pool of records, so a
/// particle without an open window (most of them) costs 4 bytes instead of a 192-byte record.
/// The pool reuses freed records last-in first-out, a deterministic order.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
struct WindowStore {
    slot: Vec<u32>,
    pool: Vec<Window>,
    free: Vec<u32>,
}

impl WindowStore {
    fn new(n: usize) -> Self {
        WindowStore {
            slot: vec![NONE; n],
            pool: Vec::new(),
            free: Vec::new(),
        }
    }
    /// Gives particle `i` a record (closed) unless it has one.
    fn reserve(&mut self, i: usize) {
        if self.slot[i] == NONE {
            self.slot[i] = self.free.pop().unwrap_or_else(|| {
                self.pool.push(Window::CLOSED);
                (self.pool.len() - 1) as u32
            });
        }
    }
    fn close(&mut self, i: usize) {
        let k = self.slot[i];
        if k != NONE {
            self.pool[k as usize] = Window::CLOSED;
            self.free.push(k);
            self.slot[i] = NONE;
        }
    }
    fn get_mut(&mut self, i: usize) -> Option<&mut Window> {
        match self.slot[i] {
            NONE => None,
            k => Some(&mut self.pool[k as usize]),
        }
    }
    /// For a pass over the records of `list`'s particles, at item `q`: fetches the slot of the
    /// particle 16 items ahead and the record of the one 8 ahead, as the window pass does (the
    /// records are scattered; the pair pass's filter of the open windows took 0.054 s instead
    /// of 0.065 s over 60 steps at 1e6 particles).
    #[inline]
    fn prefetch_ahead(&self, list: &[u32], q: usize) {
        if let Some(&a) = list.get(q + 16) {
            par::prefetch(&self.slot[a as usize]);
        }
        if let Some(&a) = list.get(q + 8) {
            let k = self.slot[a as usize];
            if k != NONE {
                par::prefetch(&self.pool[k as usize]);
            }
        }
    }

    /// Records open at time `t` [s] (freed records are closed).
    fn open_count(&self, t: f64) -> usize {
        self.pool.iter().filter(|w| w.open_at(t)).count()
    }
}

impl std::ops::Index<usize> for WindowStore {
    type Output = Window;
    #[inline]
    fn index(&self, i: usize) -> &Window {
        match self.slot[i] {
            NONE => &CLOSED_WINDOW,
            k => &self.pool[k as usize],
        }
    }
}

/// Contacts open at a hand-over: particle pairs (lower index first) and (particle, wall), with
/// their tangential springs [m] (from the first body's side).
pub type OpenContacts = (Vec<((u32, u32), Vec3)>, Vec<((u32, u8), Vec3)>);

/// Kinetic energy, translational and rotational [J].
#[inline]
fn kinetic(m: f64, inv_i: f64, v: Vec3, w: Vec3) -> f64 {
    0.5 * m * vec3::norm2(v) + 0.5 * vec3::norm2(w) / inv_i
}

/// A wall impact slower than this many times `g_n t_w` is an enduring contact: gravity would
/// change its rebound by more than about a tenth (the binary neglects it during the contact).
pub const REST_SPEEDS: f64 = 10.0;

/// What the contact-graph pass found in one chunk of particles, in particle order.
#[derive(Debug, Default)]
struct GraphChunk {
    /// Audit only: pairs skipped, and of those the ones the exact test accepts.
    audit: (u64, u64),
    unions: Vec<(u32, u32)>,
    forced: Vec<u32>,
    pp: Vec<(u32, u32, f64, u8)>,
    walls: Vec<(u32, u8, f64)>,
}

/// State of the hybrid scheme beyond the particle arrays.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct HybridState {
    pub n_sub: usize,
    status: Vec<Status>,
    windows: WindowStore,
    soft_pairs: BTreeMap<(u32, u32), SoftContact>,
    soft_walls: BTreeMap<(u32, u8), SoftContact>,
    pub counters: HybridCounters,
    /// Energy dissipated so far [J]: by normal damping (binaries' E22 normal part, clusters'
    /// dashpots, corrections of absorbed windows), and tangentially (friction).
    pub dissipated: f64,
    pub dissipated_t: f64,
    uf: UnionFind,
    /// Per particle: binary index + 1, or 0.
    binary_of: Vec<u32>,
    /// Per particle: cluster index + 1, or 0.
    cluster_of: Vec<u32>,
    /// Per involved particle: its component index during classification (`NONE` otherwise).
    slot: Vec<u32>,
    /// Scratch: which particles are special this step (open window or SOFT), with each one's
    /// entry in `hot_extra` (its rank), and their details, in particle order (rebuilt every
    /// step, not saved; a bit per particle, the details only for the few special ones).
    #[serde(skip)]
    special: RankedSet,
    #[serde(skip)]
    hot_extra: Vec<HotExtra>,
    /// Scratch: the special particles of the step, ascending (the members of `special`, in
    /// the order of their details in `hot_extra`).
    #[serde(skip)]
    special_list: Vec<u32>,
    /// Particles whose window was opened and may still be open (a superset, possibly with
    /// repeats): the end-of-step close scans these instead of every particle.
    opened: Vec<u32>,
    /// Scratch flags per particle, all false between steps: forced into a cluster by the
    /// contact graph, and marked as a cluster member (reset from the lists that set them).
    forced: Vec<bool>,
    in_cluster: Vec<bool>,
    /// Uniform gravity of the current step [m/s^2] (from the step context).
    #[serde(skip)]
    gravity: Vec3,
    /// Largest particle radius [m] (radii do not change; 0 until the first step).
    #[serde(skip)]
    r_max: f64,
    /// Largest deviation margin of the windows open at the start of the step [m] (0 without
    /// any), from the contact graph's records of the special particles: the bound that pass 2
    /// takes for every neighbour's margin (instead of a read of every record of the pool, open
    /// or not, at every step).
    #[serde(skip)]
    lambda_max: f64,
    /// Particles whose `binary_of` entry is set (scratch, empty between steps).
    #[serde(skip)]
    binary_marked: Vec<u32>,
    /// Wall-clock time of this process's steps per phase (not part of a checkpoint).
    #[serde(skip)]
    pub timings: Timings,
    /// Line predictions of plain pairs (see [`Predictions`]; not saved, rebuilt as needed).
    #[serde(skip)]
    predictions: Predictions,
    #[serde(skip)]
    buffers: StepBuffers,
    /// The particles that the last step's end-of-step scan found at least
    /// `StepContext::risk_floor2` from their place at the list build, per particle chunk,
    /// ascending (the candidates of the next list check, see `NeighborList::holds_exact`;
    /// valid for the positions of that scan only, which the simulation keeps track of).
    #[serde(skip)]
    pub(crate) far_moved: Vec<Vec<u32>>,
}

/// What the pair pass knows about pairs of two plain particles between steps. Two particles
/// whose stored lines do not change (free flight; uniform gravity moves both alike) keep the
/// same relative line, so the first step at which they can touch is known once computed: the
/// pair is skipped until then, or until either line changes (a binary or a cluster commit).
/// The step is found with the distance inflated by 1e-7 of sigma (0.3 nm for 3 mm spheres),
/// far above the round-off that the repeated free-flight updates add to the positions (about
/// 1e-17 m per step even if it never cancelled, so 1e-11 m after 10^6 steps without a change),
/// so a skipped pair is one the exact test would have rejected.
///
/// A record's prediction holds until either line changes: every record is tested in every step
/// and is due when its predicted step has come or when one of its particles has its line
/// flagged as changed for the step (bit `NOW` of `changed`): the particles special in this step
/// (an open window or SOFT: their stored line is not their path in it) and those whose line a
/// commit of the last step changed (or a periodic wrap since). A due record is re-predicted or
/// left stale (`next` = 0, due in every step until it is re-predicted), so that a prediction
/// made in step c is one that no line change up to then has touched, and only the changes of
/// the steps after c can make it lapse: those are the lines flagged in the steps after c, each
/// seen by the test of its step. (Per-particle stamps of the step of the last change, compared
/// with a step stored in each record, did the same with random reads of a 4-byte stamp per
/// particle, 4 MB at 10^6 particles where these flags take 1 MB, and a record 4 bytes larger.
/// One bit per particle, 125 kB, made the test of a record six instructions longer, which
/// cost more at 4000 particles than the smaller reads saved.)
#[derive(Debug, Clone, Default)]
struct Predictions {
    /// The hybrid's own step counter.
    clock: u32,
    /// List build the records belong to (`None`: nothing is known).
    builds: Option<u64>,
    /// Every pair of the list once (the found halves, in particle order), as one stream.
    pairs: Vec<PairRecord>,
    /// The periodic image of each pair of `pairs` (apart: the scan of the predictions streams
    /// the records without them, 12 bytes a pair instead of 16; only the due pairs read their
    /// image).
    images: Vec<u8>,
    /// Start of each particle's pairs in `pairs` (n + 1 entries).
    firsts: Vec<u32>,
    /// Per particle: bit `NOW` if its line changed for this step's predictions (see above),
    /// bit `NEXT` if for the next step's (a commit's changes come after the predictions of its
    /// step).
    changed: Vec<u8>,
    /// The particles that may reach a wall before the list is rebuilt, ascending: those whose
    /// gap to a wall was below the skin at the build. (The list is rebuilt before any particle
    /// has moved by `skin - 4 v_max dt` since; within a step a particle comes closer to a
    /// wall by at most `v_max dt + lambda`, lambda <= 0.57 v_max dt (E28), so a particle
    /// farther at the build cannot touch a wall before the next build.) With each, the axes
    /// (bit k for axis k) of the walls it was that close to: the same bound holds per axis.
    wall_candidates: Vec<(u32, u8)>,
    /// Test hook: when set, every skipped pair is checked with the exact test; the counts of
    /// pairs skipped and of those the exact test would have accepted (must stay zero).
    audit: Option<(u64, u64)>,
    /// Test hook, on with `audit`: neighbours that pass 2 skipped on their start positions, and
    /// of those the ones its exact test would have hit (must stay zero).
    audit_pass2: (u64, u64),
}

/// `PairRecord::next` of a record without a prediction (due in every step).
const STALE: u32 = 0;

/// The bits of `Predictions::changed`: the line changed for this step's predictions, for the
/// next step's (shifted down at the end of each step).
const NOW: u8 = 1;
const NEXT: u8 = 2;

/// A pair of the list with its line prediction.
#[derive(Debug, Clone, Copy)]
struct PairRecord {
    i: u32,
    j: u32,
    /// The first step at which the pair must be tested again while neither line changes
    /// (`STALE`: now; see [`Predictions`]).
    next: u32,
}

thread_local! {
    /// Each thread's list of the due pairs of the pair pass's chunk at hand.
    static DUE_SCRATCH: std::cell::Cell<Vec<u32>> = const { std::cell::Cell::new(Vec::new()) };
}

/// List entries of a tentative binary's particles whose data pass 2 prefetches (the full rows
/// hold about six; see there).
const PASS2_PREFETCH_ENTRIES: usize = 6;

/// Relative inflation of sigma for the line predictions (see [`Predictions`]).
const PREDICT_INFLATE: f64 = 1e-7;

/// Steps from now until the first step in which two lines can come within `sigma` (at least
/// 1: this step was tested), or `u32::MAX` when they never do (E14-E15 on the unbounded line).
#[inline]
fn steps_to_contact(r: Vec3, w: Vec3, sigma: f64, dt: f64) -> u32 {
    // Every value computed and the answer selected, without a branch: whether the pair
    // approaches (b < 0) is as likely as not, and as branches these tests were the pair
    // pass's most mispredicted (callgrind's branch simulation at 4000 particles). Where a test
    // would have returned early, the arithmetic below may give inf or NaN, never read.
    let s = sigma * (1.0 + PREDICT_INFLATE);
    let c = vec3::norm2(r) - s * s;
    let b = vec3::dot(r, w);
    let a = vec3::norm2(w);
    let disc = b * b - a * c;
    let t = c / (-b + disc.max(0.0).sqrt());
    // (t >= 0: the conversion truncates to the floor without the maths library's call; a
    // value from 2^31 - 1/2 on gives u32::MAX / 2 either way; NaN gives 0, then 1.)
    let m = t / dt * (1.0 - 1e-9);
    let steps = if m >= u32::MAX as f64 / 2.0 {
        u32::MAX / 2
    } else {
        (m as u32).max(1)
    };
    let never = (b >= 0.0) | (disc < 0.0);
    let later = if never { u32::MAX } else { steps };
    if c <= 0.0 {
        1
    } else {
        later
    }
}

/// The data of one particle that the pair pass reads.
#[derive(Debug, Clone, Copy, Default)]
struct Hot {
    x: Vec3,
    r: f64,
    v: Vec3,
    /// An open window or SOFT: the pair pass takes the full path for this particle's pairs,
    /// and reads its [`HotExtra`].
    special: bool,
}

/// The rest of a special particle's per-step record (valid only while `Hot::special`).
#[derive(Debug, Clone, Copy)]
struct HotExtra {
    /// Deviation margin of an open window [m] (0 when none).
    lambda: f64,
    /// End of an open window [s] (-inf when none).
    tau_e: f64,
    /// Partner of an open window (`NONE` when none or a wall).
    partner: u32,
    /// Wall of an open window (`NO_WALL` when none or a particle partner).
    wall: u8,
    soft: bool,
}

impl HotExtra {
    const PLAIN: HotExtra = HotExtra {
        lambda: 0.0,
        tau_e: f64::NEG_INFINITY,
        partner: NONE,
        wall: NO_WALL,
        soft: false,
    };
}

/// Everything a hybrid step reads besides the mutable state.
pub struct StepContext<'a> {
    pub law: &'a ContactLaw,
    pub domain: &'a Domain,
    pub shifts: &'a [Vec3; 27],
    /// Start of the step [s] and the step [s].
    pub t_n: f64,
    pub dt: f64,
    /// Uniform gravity [m/s^2].
    pub gravity: Vec3,
    /// Wall planes per axis [m] (infinite on open and periodic axes), for the end-of-step scan.
    pub planes: (Vec3, Vec3),
    /// Bound on the speed of every particle's stored velocity at t_n [m/s].
    pub v_max: f64,
    /// The soft sphere's correction of the dashpot for the clusters' sub-steps dt / n_sub
    /// (see [`DashpotCorrection`]).
    pub dashpot: &'a DashpotCorrection,
    /// Squared displacement since the list build [m^2] from which the end-of-step scan lists
    /// a particle in `HybridState::far_moved` (infinite: none).
    pub risk_floor2: f64,
}

impl HybridState {
    /// Particles with a binary-collision window still open at time `t` [s], and persistent
    /// soft contacts of clusters (pairs and walls) carried into the next step.
    pub fn open_records(&self, t: f64) -> (usize, usize) {
        let windows = self.windows.open_count(t);
        (windows, self.soft_pairs.len() + self.soft_walls.len())
    }

    pub fn new(n: usize, n_sub: usize) -> Self {
        HybridState {
            n_sub,
            status: vec![Status::Free; n],
            windows: WindowStore::new(n),
            soft_pairs: BTreeMap::new(),
            soft_walls: BTreeMap::new(),
            counters: HybridCounters::default(),
            dissipated: 0.0,
            dissipated_t: 0.0,
            uf: UnionFind::default(),
            binary_of: vec![0; n],
            cluster_of: vec![0; n],
            slot: vec![NONE; n],
            special: RankedSet::default(),
            hot_extra: Vec::new(),
            special_list: Vec::new(),
            opened: Vec::new(),
            forced: vec![false; n],
            in_cluster: vec![false; n],
            gravity: vec3::ZERO,
            r_max: 0.0,
            lambda_max: 0.0,
            binary_marked: Vec::new(),
            timings: Timings::default(),
            predictions: Predictions::default(),
            buffers: StepBuffers::default(),
            far_moved: Vec::new(),
        }
    }

    /// Relabels the particles between steps after their storage was permuted (`perm[new] =
    /// old`, `inv[old] = new`): per-particle records move with their particles, partners are
    /// renamed, soft-contact keys keep the lower index first (a swapped pair's spring, kept
    /// from the lower index's side, changes sign) and the line predictions lapse.
    pub fn permute(&mut self, perm: &[u32], inv: &[u32]) {
        self.far_moved.clear();
        let mut done = Vec::new();
        let rename = |k: u32| if k == NONE { NONE } else { inv[k as usize] };
        permute_in_place(&mut self.status, perm, &mut done);
        permute_in_place(&mut self.windows.slot, perm, &mut done);
        for w in self.windows.pool.iter_mut() {
            w.partner = rename(w.partner);
        }
        self.soft_pairs = std::mem::take(&mut self.soft_pairs)
            .into_iter()
            .map(|((a, b), c)| {
                let (a, b) = (inv[a as usize], inv[b as usize]);
                if a < b {
                    ((a, b), c)
                } else {
                    (
                        (b, a),
                        SoftContact {
                            xi: vec3::neg(c.xi),
                        },
                    )
                }
            })
            .collect();
        self.soft_walls = std::mem::take(&mut self.soft_walls)
            .into_iter()
            .map(|((a, w), c)| ((inv[a as usize], w), c))
            .collect();
        for i in self.opened.iter_mut() {
            *i = inv[*i as usize];
        }
        // Scratch that is in its reset state between steps: uniform, so it stays as it is (a
        // scan is cheaper than a move; moved all the same if it were not).
        let uniform = self.binary_of.iter().all(|&k| k == 0)
            && self.cluster_of.iter().all(|&k| k == 0)
            && self.slot.iter().all(|&k| k == NONE)
            && !self.forced.iter().any(|&f| f)
            && !self.in_cluster.iter().any(|&f| f);
        debug_assert!(uniform, "per-step scratch not reset between steps");
        if !uniform {
            permute_in_place(&mut self.binary_of, perm, &mut done);
            permute_in_place(&mut self.cluster_of, perm, &mut done);
            permute_in_place(&mut self.slot, perm, &mut done);
            permute_in_place(&mut self.forced, perm, &mut done);
            permute_in_place(&mut self.in_cluster, perm, &mut done);
        }
        debug_assert!(self.binary_marked.is_empty());
        // (The records go with the predictions; so do the changed lines.)
        self.predictions.changed.fill(0);
        self.forget_predictions();
    }

    /// Keeps the window records consistent when a particle's coordinates are shifted by a
    /// periodic wrap.
    pub fn shift_particle(&mut self, i: usize, delta: Vec3) {
        if let Some(w) = self.windows.get_mut(i) {
            if w.partner != NONE || w.wall != NO_WALL {
                w.x_c = vec3::add(w.x_c, delta);
            }
        }
        // Its pairs change images (and so their keys, which is enough); belt and braces, its
        // predictions lapse too (in the next step: this runs between steps).
        // (Not sized before the first step, which makes every prediction anew.)
        if let Some(c) = self.predictions.changed.get_mut(i) {
            *c |= NOW;
        }
    }

    /// Drops every line prediction (for a caller that may have changed particles between
    /// steps).
    pub fn forget_predictions(&mut self) {
        self.predictions.builds = None;
    }

    /// Test hook: checks every pair that a line prediction skips with the exact swept test
    /// from now on (`true`), or stops (`false`).
    pub fn audit_predictions(&mut self, on: bool) {
        self.predictions.audit = on.then_some((0, 0));
        self.predictions.audit_pass2 = (0, 0);
    }

    /// Neighbours that pass 2 skipped on their start positions since the audit began, and those
    /// of them that its exact test would have hit (must be zero; `None` without the audit).
    pub fn pass2_violations(&self) -> Option<(u64, u64)> {
        self.predictions.audit.map(|_| self.predictions.audit_pass2)
    }

    /// Pairs skipped by a prediction since the audit began, and those of them that the exact
    /// test would have accepted (see [`HybridState::audit_predictions`]; must be zero).
    pub fn prediction_violations(&self) -> Option<(u64, u64)> {
        self.predictions.audit
    }

    /// Deviation bound [m] of particle i's stored line from its true position at time t.
    #[inline]
    fn lambda(&self, i: usize, t: f64) -> f64 {
        let w = &self.windows[i];
        if w.open_at(t) {
            w.lambda
        } else {
            0.0
        }
    }

    /// Hands every particle over to a global soft-sphere integration at time `t` [s] (the
    /// fallback for dense states, see `Simulation`): open binary windows are replaced by their
    /// exact mid-collision state (E27) with the loss they have not yet dissipated taken back, as
    /// when a cluster absorbs them, and closed without an end event (the contact goes on).
    /// Returns the contacts open now, pairs (lower index first) and walls, for the soft scheme's
    /// records; the persistent soft contacts are handed over too.
    pub fn release_to_soft(
        &mut self,
        p: &mut Particles,
        law: &ContactLaw,
        t: f64,
        g: Vec3,
    ) -> OpenContacts {
        let mut pairs: Vec<((u32, u32), Vec3)> =
            self.soft_pairs.iter().map(|(k, c)| (*k, c.xi)).collect();
        let mut walls: Vec<((u32, u8), Vec3)> =
            self.soft_walls.iter().map(|(k, c)| (*k, c.xi)).collect();
        let mut opened = std::mem::take(&mut self.opened);
        opened.sort_unstable();
        opened.dedup();
        let mut correction = 0.0;
        for &i in &opened {
            let i = i as usize;
            let w = self.windows[i];
            if !w.open_at(t) {
                continue;
            }
            let (ma, xa0, va0) = (p.masses[i], p.positions[i], p.velocities[i]);
            let ia_inv = p.inv_inertias[i];
            let stored_a = kinetic(ma, ia_inv, va0, p.angular_velocities[i]);
            if w.partner != NONE {
                let b = w.partner as usize;
                if i > b {
                    continue;
                }
                let (mb, xb0, vb0) = (p.masses[b], p.positions[b], p.velocities[b]);
                let ib_inv = p.inv_inertias[b];
                let sigma = p.radii[i] + p.radii[b];
                let (xa, va, xb, vb, delta, wa, wb) =
                    reconstruct_pair(&w, &self.windows[b], ma, mb, sigma, law, t, g);
                let lift =
                    -ma * vec3::dot(g, vec3::sub(xa, xa0)) - mb * vec3::dot(g, vec3::sub(xb, xb0));
                let phys = kinetic(ma, ia_inv, va, wa) + kinetic(mb, ib_inv, vb, wb) + lift;
                correction += phys + 0.5 * law.stiffness * delta * delta
                    - stored_a
                    - kinetic(mb, ib_inv, vb0, p.angular_velocities[b]);
                (p.positions[i], p.velocities[i], p.angular_velocities[i]) = (xa, va, wa);
                (p.positions[b], p.velocities[b], p.angular_velocities[b]) = (xb, vb, wb);
                pairs.push(((i as u32, b as u32), vec3::ZERO));
                self.windows.close(b);
            } else {
                let (xa, va, delta, wa) = reconstruct_wall(&w, ma, law, t, g);
                let lift = -ma * vec3::dot(g, vec3::sub(xa, xa0));
                correction +=
                    kinetic(ma, ia_inv, va, wa) + lift + 0.5 * law.stiffness * delta * delta
                        - stored_a;
                (p.positions[i], p.velocities[i], p.angular_velocities[i]) = (xa, va, wa);
                walls.push(((i as u32, w.wall), vec3::ZERO));
            }
            self.windows.close(i);
            self.counters.absorbed_windows += 1;
        }
        for &i in &opened {
            self.windows.close(i as usize);
        }
        self.dissipated -= correction;
        self.soft_pairs.clear();
        self.soft_walls.clear();
        self.status.iter_mut().for_each(|s| *s = Status::Free);
        pairs.sort_unstable_by_key(|c| c.0);
        walls.sort_unstable_by_key(|c| c.0);
        (pairs, walls)
    }

    /// Takes particles back from a global soft-sphere integration: the contacts open now
    /// (pairs with the lower index first, walls) persist as soft contacts of their particles,
    /// which start the next step as SOFT (clusters); every other particle is FREE. `dissipated`
    /// [J] is what the soft integration dissipated meanwhile.
    pub fn adopt_from_soft(&mut self, contacts: &OpenContacts, dissipated: f64) {
        // Every line changed while the soft scheme had the particles.
        self.forget_predictions();
        self.dissipated += dissipated;
        for &((a, b), xi) in &contacts.0 {
            self.soft_pairs.insert((a, b), SoftContact { xi });
            self.status[a as usize] = Status::Soft;
            self.status[b as usize] = Status::Soft;
        }
        for &((a, w), xi) in &contacts.1 {
            self.soft_walls.insert((a, w), SoftContact { xi });
            self.status[a as usize] = Status::Soft;
        }
    }

    /// Elastic energy of the persistent soft contacts at the current positions, normal and
    /// tangential springs [J].
    pub fn elastic_energy(&self, p: &Particles, law: &ContactLaw, domain: &Domain) -> f64 {
        let l = domain.lengths.unwrap_or([0.0; 3]);
        let k_t = law.tangential_stiffness();
        let mut e = 0.0;
        for (&(a, b), c) in &self.soft_pairs {
            let (a, b) = (a as usize, b as usize);
            let d = min_image(vec3::sub(p.positions[b], p.positions[a]), domain);
            let delta = p.radii[a] + p.radii[b] - vec3::norm(d);
            if delta > 0.0 {
                e += 0.5 * law.stiffness * delta * delta + 0.5 * k_t * vec3::norm2(c.xi);
            }
        }
        for (&(a, w), c) in &self.soft_walls {
            let a = a as usize;
            let gap = Wall::from_index(w).gap(p.positions[a], p.radii[a], l);
            if gap < 0.0 {
                e += 0.5 * law.stiffness * gap * gap + 0.5 * k_t * vec3::norm2(c.xi);
            }
        }
        e
    }

    /// One hybrid step of length `ctx.dt` from `ctx.t_n` (module docs). Contact starts and ends
    /// are appended to `events` with their times, in no particular order. Returns `None`, with
    /// nothing committed and the state as it was, when the step's clusters hold most particles
    /// (see [`dense_step`]): the caller integrates the step with the soft sphere instead.
    pub(crate) fn step<F: FnOnce() + Send>(
        &mut self,
        p: &mut Particles,
        nl: &NeighborList,
        ctx: &StepContext,
        events: &mut Vec<(f64, ContactChange)>,
        beside: Option<F>,
    ) -> Option<StepScan> {
        let n = p.len();
        let dt = ctx.dt;
        // Restored if the step is handed back (see `dense_step`): the counts of a step that
        // did not happen would mislead.
        let counters_before = self.counters;
        let t_n = ctx.t_n;
        let law = ctx.law;
        let lengths = ctx.domain.lengths.unwrap_or([0.0; 3]);
        let walled = [0, 1, 2].map(|k| ctx.domain.walled(k));
        self.gravity = ctx.gravity;
        let g = ctx.gravity;

        // 1. Contact graph of the step: the tests, then (below) their outcomes replayed.
        let mut clock = Instant::now();
        self.contact_graph(p, nl, ctx);
        self.timings.contact_graph += lap(&mut clock);

        // 2. Components of the particles that have any edge; window partners of particles in
        // clusters join them (5.2-5). Only involved particles are visited.
        let mut involved = std::mem::take(&mut self.buffers.involved);
        let mut comps = std::mem::take(&mut self.buffers.comps);
        let mut serial = || {
            let t = Instant::now();
            let (forced, pp_edges, wall_edges) = self.replay_graph();
            let replay = t.elapsed().as_secs_f64();
            // Ascending and each once, from a bitmap (a sort took 0.6 ms a step of this serial
            // stretch at 1e6 particles).
            let items = pp_edges
                .iter()
                .flat_map(|&(a, b, _, _)| [a, b])
                .chain(wall_edges.iter().map(|e| e.0))
                .chain(forced.iter().copied());
            ascending_set(&mut self.buffers.bits, n, items, &mut involved);
            self.components(&mut involved, &mut comps, &pp_edges, &wall_edges, t_n);
            ((forced, pp_edges, wall_edges), replay)
        };
        // `beside` (work of the caller that does not touch this state) runs on a second thread
        // alongside this serial stretch (the replay, the involved particles and their
        // components), where that thread would otherwise wait.
        let ((forced, pp_edges, wall_edges), replay) = match beside {
            Some(f) => par::join(serial, f).0,
            None => serial(),
        };
        let stretch = lap(&mut clock);
        self.timings.contact_graph += replay;
        self.timings.classify += stretch - replay;

        // 3. Tentative binaries; every other component is a cluster. Their outcomes are pure
        // functions of the state: computed in parallel over fixed chunks, kept in order.
        let mut binary_comps = std::mem::take(&mut self.buffers.binary_comps);
        fill(
            &mut binary_comps,
            comps.iter().filter(|c| is_binary(c)).copied(),
        );
        let mut binaries = std::mem::take(&mut self.buffers.binaries);
        binaries.clear();
        // The binaries' largest speed, jump and margin (for pass 2, see there).
        let mut binary_bounds = (0.0f64, 0.0f64, 0.0f64);
        {
            let this = &*self;
            // Written in place, each chunk into its own stretch (collected per chunk and then
            // copied, the 296-byte records were moved twice: about 7 MB a step at 1e6
            // particles).
            let nb = binary_comps.len();
            binaries.reserve(nb);
            let cuts = par::chunk_cuts(nb);
            let slots = par::split_at_cuts(&mut binaries.spare_capacity_mut()[..nb], &cuts);
            let chunks: Vec<_> = binary_comps.chunks(par::CHUNK).zip(slots).collect();
            let chunks = par::map(chunks, |(cs, out)| {
                assert_eq!(cs.len(), out.len(), "a chunk's binaries and places");
                let mut bounds = (0.0f64, 0.0f64, 0.0f64);
                for (kc, (c, place)) in cs.iter().zip(out.iter_mut()).enumerate() {
                    // The particles are scattered: their data are fetched a few binaries
                    // ahead (measured 35 % faster at 1e5 particles, 17 - 27 % at 4000).
                    if let Some(ahead) = cs.get(kc + 4) {
                        if ahead.predicted_pp == 1 {
                            p.prefetch(ahead.pair.0 as usize);
                            p.prefetch(ahead.pair.1 as usize);
                        } else {
                            p.prefetch(ahead.wall.0 as usize);
                        }
                    }
                    let bin = if c.predicted_pp == 1 {
                        let (a, b, t_c, image) = c.pair;
                        this.binary_pp(p, law, a, b, t_c, ctx.shifts[image as usize])
                    } else {
                        let (a, w, t_c) = c.wall;
                        this.binary_pw(p, law, a, w, t_c)
                    };
                    let b = bin.bounds(p, g, dt);
                    bounds = (bounds.0.max(b.0), bounds.1.max(b.1), bounds.2.max(b.2));
                    place.write(bin);
                }
                bounds
            });
            // SAFETY: the chunks cover the first nb places, each wrote every one of its places
            // (as many as its components, asserted; a panic there leaves the length at 0).
            unsafe { binaries.set_len(nb) };
            for b in chunks {
                binary_bounds = (
                    binary_bounds.0.max(b.0),
                    binary_bounds.1.max(b.1),
                    binary_bounds.2.max(b.2),
                );
            }
        }
        // An involved particle is in a cluster unless its component is one of the binaries.
        // `members` lists the particles marked in `in_cluster`, so that the closure and the
        // grouping below visit them only, not every particle.
        let mut in_cluster = std::mem::take(&mut self.in_cluster);
        let mut members = std::mem::take(&mut self.buffers.members);
        members.clear();
        // A binary's component is its particles only, so an involved particle is in a binary
        // exactly when the index of binaries names it.
        self.index_binaries(&binaries);
        for &i in &involved {
            if self.binary_of[i as usize] == 0 && !in_cluster[i as usize] {
                in_cluster[i as usize] = true;
                members.push(i);
            }
        }

        self.timings.classify += lap(&mut clock);
        // 4. Pass 2 (5.2-3): the neighbours of each tentative binary against its virtual path
        // over [t_c, dt), with the deviation margins; walls too.
        // Read-only tests: in parallel over fixed chunks of binaries, outcomes kept in order.
        // A neighbour whose start position is farther from the binary's particle than any
        // path can close over the step is skipped on that position alone (most are: the list's
        // skin spans many steps of motion), before its path and margin are read. In the frame
        // falling with gravity (which moves both alike) every particle stays within
        // `reach_all` of its start: stored speeds are below v_max, a tentative binary's
        // pieces below its own bound, and only binaries jump (at their impulse centroid).
        // A margin (a window's lambda plus a binary's) is bounded by the largest lambda of any
        // window record plus the largest of any binary.
        if self.r_max == 0.0 {
            self.r_max = p.max_radius();
        }
        let reach_all = ctx.v_max.max(binary_bounds.0) * dt + binary_bounds.1;
        let margin_all = self.lambda_max + binary_bounds.2;
        let (r_max, half_g) = (self.r_max, vec3::scale(g, 0.5));
        let audit = self.predictions.audit.is_some();
        if audit {
            // Test hook: the bound holds for every particle's margin.
            assert!(
                (0..n).all(|i| self.lambda(i, t_n) <= self.lambda_max),
                "a window's margin above the bound"
            );
        }
        // The demoted binaries (index, the neighbours they hit) and the audit's counts.
        type Demotions = Vec<(usize, Vec<u32>)>;
        let (demote, audit_pass2): (Demotions, (u64, u64)) = {
            let this = &*self;
            let binaries = &binaries;
            let ranges: Vec<(usize, usize)> = (0..binaries.len())
                .step_by(par::CHUNK)
                .map(|a| (a, (a + par::CHUNK).min(binaries.len())))
                .collect();
            let chunks = par::map(ranges, |(lo, hi)| {
                let mut out = Vec::new();
                let mut audited = (0u64, 0u64);
                for k in lo..hi {
                    // The binaries' neighbours are scattered: the list rows a few binaries
                    // ahead, the neighbours' positions (read from those rows) half as far
                    // (measured 32 % faster at 1e5 particles, the same at 4000), and their
                    // velocities and binary indices, read for the near ones (pass 2 7 % faster
                    // at 1e6, the same at 4000); for a fixed number of entries of each row, not
                    // a loop over exactly the row (whose exit mispredicted: pass 2 9 % faster
                    // at 4000, 1 % at 1e6).
                    if let Some(ahead) = binaries.get(k + 4) {
                        for i in [ahead.a, ahead.b].into_iter().filter(|&i| i != NONE) {
                            if let Some(e) = nl.of(i as usize).first() {
                                par::prefetch(e);
                            }
                        }
                    }
                    if let Some(ahead) = binaries.get(k + 2) {
                        for i in [ahead.a, ahead.b].into_iter().filter(|&i| i != NONE) {
                            for e in nl.about::<PASS2_PREFETCH_ENTRIES>(i as usize) {
                                par::prefetch_ends(&p.positions[e.j as usize]);
                                par::prefetch_ends(&p.velocities[e.j as usize]);
                                par::prefetch(&this.binary_of[e.j as usize]);
                            }
                        }
                    }
                    let bin = &binaries[k];
                    let mut hit = false;
                    let mut extra = Vec::new();
                    for (who, lam) in [(bin.a, bin.lambda_a), (bin.b, bin.lambda_b)] {
                        if who == NONE {
                            continue;
                        }
                        let wi = who as usize;
                        let path_w = this.path_of(p, binaries, wi);
                        let x_w = path_w.at(bin.t_c);
                        let (s_w, j_w) = path_w.reach_bounds(bin.t_c, dt);
                        let span = dt - bin.t_c;
                        // w's position at t_c in the falling frame that starts at t_n.
                        let x_w0 = vec3::axpy(x_w, -bin.t_c * bin.t_c, half_g);
                        let far = (p.radii[wi] + r_max + lam + margin_all) * (1.0 + 1e-9)
                            + s_w * span
                            + j_w
                            + reach_all;
                        for e in nl.of(wi) {
                            let q = e.j;
                            // The binary's own particles are skipped in the same branch as the
                            // far ones (most), so that it mispredicts on neither (apart, a row
                            // took one miss at the partner's place).
                            let own = (q == bin.a) | (q == bin.b);
                            let x_q0 =
                                vec3::add(p.positions[q as usize], ctx.shifts[e.image as usize]);
                            if own | (vec3::norm2(vec3::sub(x_w0, x_q0)) > far * far) {
                                if audit && !own {
                                    // Test hook: the exact test below must find no contact.
                                    let path_q = this.path_of(p, binaries, q as usize);
                                    let sigma = p.radii[wi]
                                        + p.radii[q as usize]
                                        + lam
                                        + this.margin(q as usize, t_n, binaries);
                                    let shift = ctx.shifts[e.image as usize];
                                    audited.0 += 1;
                                    audited.1 +=
                                        path_contact(&path_w, &path_q, shift, sigma, bin.t_c, dt)
                                            .is_some()
                                            as u64;
                                }
                                continue;
                            }
                            let path_q = this.path_of(p, binaries, q as usize);
                            let sigma = p.radii[wi]
                                + p.radii[q as usize]
                                + lam
                                + this.margin(q as usize, t_n, binaries);
                            // Apart at t_c by more than both paths can close over the rest of
                            // the step (relative motion: speeds and jumps; gravity cancels):
                            // no contact, without solving the pieces.
                            let (s_q, j_q) = path_q.reach_bounds(bin.t_c, dt);
                            let shift = ctx.shifts[e.image as usize];
                            let gap =
                                vec3::norm(vec3::sub(x_w, vec3::add(path_q.at(bin.t_c), shift)));
                            if gap - (s_w + s_q) * span - j_w - j_q > sigma * (1.0 + 1e-9) {
                                continue;
                            }
                            if path_contact(
                                &path_w,
                                &path_q,
                                ctx.shifts[e.image as usize],
                                sigma,
                                bin.t_c,
                                dt,
                            )
                            .is_some()
                            {
                                hit = true;
                                extra.push(q);
                            }
                        }
                        for axis in (0..3).filter(|&k| walled[k]) {
                            // The same bound against the walls, where gravity does not cancel.
                            let reach = s_w * span
                                + j_w
                                + 0.5 * g[axis].abs() * (dt * dt - bin.t_c * bin.t_c)
                                + lam;
                            let (xa, r) = (x_w[axis], p.radii[wi]);
                            let far = |gap: f64| gap > reach * (1.0 + 1e-9) + 1e-9 * r;
                            if far(xa - r) && far(lengths[axis] - xa - r) {
                                continue;
                            }
                            for upper in [false, true] {
                                let wall = Wall {
                                    axis: axis as u8,
                                    upper,
                                };
                                if bin.b == NONE && bin.wall == wall.index() {
                                    continue;
                                }
                                if path_wall_contact(
                                    &path_w,
                                    p.radii[wi],
                                    wall,
                                    lengths,
                                    lam,
                                    bin.t_c,
                                    dt,
                                )
                                .is_some()
                                {
                                    hit = true;
                                }
                            }
                        }
                    }
                    if hit {
                        out.push((k, extra));
                    }
                }
                (out, audited)
            });
            let mut audited = (0, 0);
            let mut demote = Vec::new();
            for (out, a) in chunks {
                demote.extend(out);
                audited = (audited.0 + a.0, audited.1 + a.1);
            }
            (demote, audited)
        };
        self.predictions.audit_pass2.0 += audit_pass2.0;
        self.predictions.audit_pass2.1 += audit_pass2.1;
        self.timings.pass2 += lap(&mut clock);
        self.counters.demotions += demote.len() as u64;
        for (k, extra) in &demote {
            let bin = binaries[*k];
            for &q in std::iter::once(&bin.a)
                .chain(std::iter::once(&bin.b))
                .chain(extra)
            {
                if q != NONE {
                    self.uf.union(bin.a, q);
                    if !in_cluster[q as usize] {
                        in_cluster[q as usize] = true;
                        members.push(q);
                    }
                }
            }
        }
        // Close the cluster sets: window partners, and binaries touching a cluster, join.
        // A worklist reaches the same closed set as repeated sweeps; the union-find's roots are
        // the smallest index of each set, so the partition does not depend on the visit order.
        let mut next = 0;
        while next < members.len() {
            let i = members[next] as usize;
            next += 1;
            let w = self.windows[i];
            if w.open_at(t_n) && w.partner != NONE && !in_cluster[w.partner as usize] {
                self.uf.union(i as u32, w.partner);
                in_cluster[w.partner as usize] = true;
                members.push(w.partner);
            }
            if let kb @ 1.. = self.binary_of[i] {
                let bin = binaries[kb as usize - 1];
                for q in [bin.a, bin.b] {
                    if q != NONE && !in_cluster[q as usize] {
                        self.uf.union(i as u32, q);
                        in_cluster[q as usize] = true;
                        members.push(q);
                    }
                }
            }
        }
        binaries.retain(|b| !in_cluster[b.a as usize]);
        self.index_binaries(&binaries);
        // The clusters in the order of their roots, each listing its particles by index.
        let mut grouping = std::mem::take(&mut self.buffers.grouping);
        grouping.clear();
        for &i in &members {
            grouping.push((self.uf.find(i), i));
        }
        grouping.sort_unstable();
        // (Each cluster's list is one of an earlier step's, refilled.)
        let mut spare_lists = std::mem::take(&mut self.buffers.spare_clusters);
        let mut clusters = std::mem::take(&mut self.buffers.clusters);
        for group in grouping.chunk_by(|a, b| a.0 == b.0) {
            let mut c = spare_lists.pop().unwrap_or_default();
            fill(&mut c, group.iter().map(|&(_, i)| i));
            clusters.push(c);
        }
        for &i in &members {
            in_cluster[i as usize] = false;
        }
        self.in_cluster = in_cluster;

        self.timings.classify += lap(&mut clock);
        if dense_step(members.len(), n) {
            // Handed back before any cluster is integrated: the per-step scratch is reset as
            // at the end of a step, and nothing that describes the state (particles, windows,
            // soft contacts, statuses) has been written. The line predictions are kept: they
            // describe the stored lines, which have not changed (and the fallback that takes
            // the step over drops them).
            let outcomes = std::mem::take(&mut self.buffers.outcomes);
            self.end_step(
                (clusters, spare_lists),
                (forced, involved, members, grouping),
                (
                    pp_edges,
                    wall_edges,
                    comps,
                    binary_comps,
                    binaries,
                    outcomes,
                ),
            );
            self.counters = counters_before;
            return None;
        }
        // 5. Clusters with closure restarts; nothing is committed until every cluster has
        // converged, so absorbing an already integrated cluster only discards its outcome.
        let mut outcomes = std::mem::take(&mut self.buffers.outcomes);
        outcomes.clear();
        outcomes.resize_with(clusters.len(), || None);
        // `cluster_of` is all zero between steps (reset from the clusters at the end).
        for (k, c) in clusters.iter().enumerate() {
            for &i in c {
                self.cluster_of[i as usize] = k as u32 + 1;
            }
        }
        // Rounds: every cluster without an outcome is integrated from the same state (pure
        // functions of it, in parallel over fixed groups of clusters); then, in cluster
        // order, a closure hit merges what it touched into the cluster (discarding the
        // outcomes of clusters it absorbs), and the next round integrates the merged ones. The
        // rounds depend on the state only, so any thread count gives the same clusters.
        let mut scratches = std::mem::take(&mut self.buffers.cluster_scratches);
        let mut pool = std::mem::take(&mut self.buffers.outcome_pool);
        loop {
            let pending: Vec<usize> = (0..clusters.len())
                .filter(|&k| outcomes[k].is_none() && !clusters[k].is_empty())
                .collect();
            if pending.is_empty() {
                break;
            }
            let groups: Vec<&[usize]> = pending.chunks(CLUSTER_GROUP).collect();
            let n_groups = groups.len();
            scratches.resize_with(n_groups.max(scratches.len()), ClusterScratch::default);
            for (scratch, ks) in scratches.iter_mut().zip(&groups) {
                while scratch.shells.len() < ks.len() {
                    match pool.pop() {
                        Some(o) => scratch.shells.push(o),
                        None => break,
                    }
                }
            }
            {
                let (this, clusters, binaries) = (&*self, &clusters, &binaries);
                let items: Vec<_> = groups.into_iter().zip(scratches.iter_mut()).collect();
                par::for_each(items, |(ks, scratch)| {
                    let mut done = std::mem::take(&mut scratch.done);
                    done.clear();
                    for (idx, &k) in ks.iter().enumerate() {
                        // The clusters' particles and their outside neighbours are
                        // scattered: fetched one and two clusters ahead (measured 15 %
                        // faster at 1e5 particles, the same at 4000).
                        if let Some(&ka) = ks.get(idx + 1) {
                            for &g in &clusters[ka] {
                                let g = g as usize;
                                p.prefetch(g);
                                par::prefetch(&this.windows.slot[g]);
                                if let Some(e) = nl.of(g).first() {
                                    par::prefetch(e);
                                }
                            }
                        }
                        if let Some(&ka) = ks.get(idx + 2) {
                            for &g in &clusters[ka] {
                                for e in nl.of(g as usize) {
                                    let j = e.j as usize;
                                    par::prefetch_ends(&p.positions[j]);
                                    par::prefetch_ends(&p.velocities[j]);
                                    par::prefetch(&p.radii[j]);
                                    par::prefetch(&this.binary_of[j]);
                                    par::prefetch(&this.windows.slot[j]);
                                }
                            }
                        }
                        let mut shell = scratch.shells.pop().unwrap_or_default();
                        let result = this.integrate_cluster_in(
                            p,
                            nl,
                            ctx,
                            &clusters[k],
                            binaries,
                            scratch,
                            &mut shell,
                        );
                        match result {
                            Ok(()) => done.push((k, Ok(shell))),
                            Err(hits) => {
                                scratch.shells.push(shell);
                                done.push((k, Err(hits)));
                            }
                        }
                    }
                    scratch.done = done;
                });
            }
            let results = scratches[..n_groups]
                .iter_mut()
                .flat_map(|s| s.done.drain(..));
            for (k, result) in results {
                if clusters[k].is_empty() {
                    // Absorbed by an earlier cluster of this round.
                    if let Ok(o) = result {
                        pool.push(o);
                    }
                    continue;
                }
                match result {
                    Ok(outcome) => outcomes[k] = Some(outcome),
                    Err(hits) => {
                        self.counters.closure_restarts += 1;
                        // What joins cluster k, each body once: `in_cluster` (all false
                        // during the rounds) marks the bodies in `add`, so that absorbing a
                        // large cluster costs its size, not its size times the list's (a
                        // search of `add` for every body pushed).
                        let mut add: Vec<u32> = hits;
                        let in_add = &mut self.in_cluster;
                        for &q in &add {
                            in_add[q as usize] = true;
                        }
                        let mut push = |add: &mut Vec<u32>, r: u32| {
                            if !std::mem::replace(&mut in_add[r as usize], true) {
                                add.push(r);
                            }
                        };
                        let mut i = 0;
                        while i < add.len() {
                            let q = add[i] as usize;
                            i += 1;
                            let w = self.windows[q];
                            if w.open_at(t_n) && w.partner != NONE {
                                push(&mut add, w.partner);
                            }
                            if let kb @ 1.. = self.binary_of[q] {
                                let bin = &mut binaries[kb as usize - 1];
                                for r in [bin.a, bin.b] {
                                    if r != NONE {
                                        push(&mut add, r);
                                    }
                                }
                                self.binary_of[bin.a as usize] = 0;
                                if bin.b != NONE {
                                    self.binary_of[bin.b as usize] = 0;
                                }
                                bin.a = NONE;
                            }
                            if let kc @ 1.. = self.cluster_of[q] {
                                let kc = kc as usize - 1;
                                if kc != k {
                                    let absorbed = std::mem::take(&mut clusters[kc]);
                                    for &r in &absorbed {
                                        push(&mut add, r);
                                    }
                                    spare_lists.push(absorbed);
                                    pool.extend(outcomes[kc].take());
                                }
                            }
                        }
                        for &q in &add {
                            self.in_cluster[q as usize] = false;
                        }
                        let c = &mut clusters[k];
                        c.extend(add);
                        c.sort_unstable();
                        c.dedup();
                        for &q in c.iter() {
                            self.cluster_of[q as usize] = k as u32 + 1;
                        }
                    }
                }
            }
        }
        self.buffers.cluster_scratches = scratches;
        self.buffers.outcome_pool = pool;
        self.timings.clusters += lap(&mut clock);
        self.commit_clusters(p, &mut outcomes, events);

        // 6. Commit binaries, free flight for everyone else.
        self.commit_binaries(p, &binaries, t_n, dt, events);
        // Free flight, and on the way the scan of every particle's final state for the next
        // step's list check and the health check (every other position is final by now).
        let falling = g != [0.0; 3];
        let scan = {
            let cuts = par::chunk_cuts(n);
            let (cluster_of, binary_of) = (&self.cluster_of, &self.binary_of);
            let (radii, refs) = (&p.radii, &nl.reference);
            let (lo, hi) = ctx.planes;
            let floor2 = ctx.risk_floor2;
            let xs = par::split_at_cuts(&mut p.positions, &cuts);
            let vs = par::split_at_cuts(&mut p.velocities, &cuts);
            let far = &mut self.far_moved;
            far.resize_with(cuts.len() - 1, Vec::new);
            far.truncate(cuts.len() - 1);
            let parts: Vec<_> = xs
                .into_iter()
                .zip(vs)
                .zip(far.iter_mut())
                .zip(cuts.windows(2))
                .collect();
            par::map(parts, |(((x, v), far), c)| {
                far.clear();
                let mut scan = StepScan::default();
                let (i0, m) = (c[0], x.len());
                let v = &mut v[..m];
                let (cluster_of, binary_of) = (&cluster_of[i0..i0 + m], &binary_of[i0..i0 + m]);
                let (radii, refs) = (&radii[i0..i0 + m], &refs[i0..i0 + m]);
                for k in 0..m {
                    // On copies: the scan would otherwise reload the vectors just stored in
                    // pieces, a store-forwarding stall per particle.
                    let (mut xk, mut vk) = (x[k], v[k]);
                    if (cluster_of[k] | binary_of[k]) == 0 {
                        if falling {
                            xk = fall(xk, vk, g, dt);
                            vk = vec3::axpy(vk, dt, g);
                            v[k] = vk;
                        } else {
                            xk = vec3::axpy(xk, dt, vk);
                        }
                        x[k] = xk;
                    }
                    let d2 = scan.push(i0 + k, xk, vk, radii[k], refs[k], lo, hi);
                    if d2 >= floor2 {
                        far.push((i0 + k) as u32);
                    }
                }
                scan
            })
            .into_iter()
            .fold(StepScan::default(), StepScan::merge)
        };
        for c in &clusters {
            for &i in c {
                self.cluster_of[i as usize] = 0;
            }
        }
        // 7. Windows that end within this step close their contact, in particle order (as a scan
        // over every particle would), from the list of the ones opened. Each piece of the list
        // reads and closes the records of its own particles (in parallel); the freed records
        // return to the pool in particle order.
        let t_end = t_n + dt;
        let mut opened = std::mem::take(&mut self.opened);
        // The list is the last step's ascending one followed by this step's openings: their
        // union, ascending and each once, from a bitmap of the particles (all zero between
        // steps, cleared as it is read): a pass over n/64 words and the list, without a sort.
        // (With a sort of the openings and a merge this took 0.7 ms a step at 1e6 particles,
        // 2.5 us at 4000; with a parallel sort of the whole list the commit phase took 3 - 15 %
        // longer at 1e6 particles on two threads.)
        {
            let mut all = std::mem::take(&mut self.buffers.added_windows);
            std::mem::swap(&mut all, &mut opened);
            ascending_set(&mut self.buffers.bits, n, all.iter().copied(), &mut opened);
            self.buffers.added_windows = all;
        }
        let mut closed = std::mem::take(&mut self.buffers.closed_windows);
        {
            let slot = par::Shared::new(&mut self.windows.slot);
            let pool = par::Shared::new(&mut self.windows.pool);
            let pieces: Vec<&[u32]> = opened.chunks(par::CHUNK).collect();
            closed.resize_with(pieces.len().max(closed.len()), Default::default);
            let items: Vec<_> = pieces.into_iter().zip(closed.iter_mut()).collect();
            par::for_each(items, |(piece, (keep, ends, freed))| {
                for (q, &i) in piece.iter().enumerate() {
                    // The records are scattered: fetched some particles ahead, the slot (to
                    // know the record) twice as far (measured 29 % faster at 1e5 particles,
                    // the same at 4000).
                    if let Some(&a) = piece.get(q + 16) {
                        slot.prefetch(a as usize);
                    }
                    if let Some(&a) = piece.get(q + 8) {
                        // SAFETY: as below (read only; written by this piece alone).
                        let k = unsafe { slot.get(a as usize) };
                        if k != NONE {
                            pool.prefetch(k as usize);
                        }
                    }
                    // SAFETY (every access here): the list holds each particle once after the
                    // dedup, and each particle has its own record.
                    let k = unsafe { slot.get(i as usize) };
                    if k == NONE {
                        continue;
                    }
                    let w = unsafe { pool.get(k as usize) };
                    if w.partner == NONE && w.wall == NO_WALL {
                        continue;
                    }
                    if w.tau_e <= t_end {
                        ends.extend(w.end_event(i as usize));
                        unsafe {
                            pool.set(k as usize, Window::CLOSED);
                            slot.set(i as usize, NONE);
                        }
                        freed.push(k);
                    } else {
                        keep.push(i);
                    }
                }
            });
        }
        let pieces = opened.len().div_ceil(par::CHUNK);
        opened.clear();
        for (keep, ends, freed) in &mut closed[..pieces] {
            opened.append(keep);
            events.append(ends);
            self.windows.free.append(freed);
        }
        self.buffers.closed_windows = closed;
        self.opened = opened;
        let pr = &mut self.predictions;
        pr.clock = pr.clock.saturating_add(1);
        pr.changed.iter_mut().for_each(|c| *c >>= 1);
        self.end_step(
            (clusters, spare_lists),
            (forced, involved, members, grouping),
            (
                pp_edges,
                wall_edges,
                comps,
                binary_comps,
                binaries,
                outcomes,
            ),
        );
        self.timings.commit += lap(&mut clock);
        Some(scan)
    }

    /// Resets the step's per-particle scratch that its lists name (binary indices, forced flags,
    /// union-find sets) and puts the lists back for the next step, emptied.
    #[allow(clippy::type_complexity)]
    fn end_step(
        &mut self,
        (mut clusters, mut spare_lists): (Vec<Vec<u32>>, Vec<Vec<u32>>),
        (forced, involved, members, mut grouping): (Vec<u32>, Vec<u32>, Vec<u32>, Vec<(u32, u32)>),
        (pp_edges, wall_edges, comps, binary_comps, binaries, outcomes): (
            Vec<(u32, u32, f64, u8)>,
            Vec<(u32, u8, f64)>,
            Vec<Component>,
            Vec<Component>,
            Vec<Binary>,
            Vec<Option<ClusterOutcome>>,
        ),
    ) {
        spare_lists.append(&mut clusters);
        self.buffers.spare_clusters = spare_lists;
        self.buffers.clusters = clusters;
        self.index_binaries(&[]);
        for &i in &forced {
            self.forced[i as usize] = false;
        }
        // Every union joined involved particles, or cluster members (partners, demoted and
        // absorbed bodies), to each other.
        self.uf.reset_some(&involved);
        self.uf.reset_some(&members);
        let b = &mut self.buffers;
        for (v, keep) in [
            (&mut b.forced, forced),
            (&mut b.involved, involved),
            (&mut b.members, members),
        ] {
            *v = keep;
            v.clear();
        }
        grouping.clear();
        b.grouping = grouping;
        (b.pp_edges, b.wall_edges) = (pp_edges, wall_edges);
        (b.comps, b.binary_comps) = (comps, binary_comps);
        (b.binaries, b.outcomes) = (binaries, outcomes);
    }

    /// Spec 5.2-5: the components of the involved particles (`involved`, ascending) over the
    /// step's edges, each numbered in the order of its root (its smallest particle), with its
    /// counts; window partners of particles outside binaries join their components, so
    /// `involved` grows by the partners not yet in it.
    fn components(
        &mut self,
        involved: &mut Vec<u32>,
        comps: &mut Vec<Component>,
        pp_edges: &[(u32, u32, f64, u8)],
        wall_edges: &[(u32, u8, f64)],
        t_n: f64,
    ) {
        loop {
            comps.clear();
            // Every involved particle gets its component's number in `slot` (one find each):
            // a set's root is its smallest index, so it comes first in the sorted list and
            // numbers the component before its other particles read it. Every particle of a
            // set is involved, so a particle outside the list has no number (NONE).
            for (q, &i) in involved.iter().enumerate() {
                // The involved particles are sparse over arrays that leave the caches at large N:
                // their entries are fetched some particles ahead (measured at 1e6 particles).
                if let Some(&a) = involved.get(q + 16) {
                    par::prefetch(&self.uf.parent[a as usize]);
                    par::prefetch(&self.slot[a as usize]);
                    par::prefetch(&self.forced[a as usize]);
                }
                let root = self.uf.find(i) as usize;
                if self.slot[root] == NONE {
                    assert_eq!(root, i as usize, "a set's root comes first");
                    self.slot[root] = comps.len() as u32;
                    comps.push(Component::default());
                }
                let k = self.slot[root];
                self.slot[i as usize] = k;
                let c = &mut comps[k as usize];
                c.particles += 1;
                c.forced |= self.forced[i as usize];
            }
            for (q, &(a, b, t_c, image)) in pp_edges.iter().enumerate() {
                if let Some(e) = pp_edges.get(q + 16) {
                    par::prefetch(&self.slot[e.0 as usize]);
                }
                let c = &mut comps[self.slot[a as usize] as usize];
                c.predicted_pp += 1;
                c.pair = (a, b, t_c, image);
            }
            for &(a, w, t_c) in wall_edges {
                let c = &mut comps[self.slot[a as usize] as usize];
                c.walls += 1;
                c.wall = (a, w, t_c);
            }
            let mut joined = Vec::new();
            for &i in involved.iter() {
                // Binaries first (most components, and their record is at hand): the window
                // records are scattered.
                let k = self.slot[i as usize];
                if is_binary(&comps[k as usize]) {
                    continue;
                }
                let w = self.windows[i as usize];
                if w.open_at(t_n) && w.partner != NONE && self.slot[w.partner as usize] != k {
                    joined.push((i, w.partner));
                }
            }
            for &i in involved.iter() {
                self.slot[i as usize] = NONE;
            }
            if joined.is_empty() {
                break;
            }
            // The partner's own component (if any) merges into the cluster; partners not yet
            // involved join the sorted list in one merge. (Inserted one by one, each shifted the
            // rest of the list, a cost quadratic in N: at 1e5 particles about 80 partners a step
            // into a list of about 5000, some 0.8 MB moved.)
            for &(i, q) in &joined {
                self.uf.union(i, q);
            }
            let mut add: Vec<u32> = joined
                .iter()
                .map(|&(_, q)| q)
                .filter(|q| involved.binary_search(q).is_err())
                .collect();
            add.sort_unstable();
            add.dedup();
            merge_sorted_union(involved, &add);
        }
    }

    /// The tests for the edges of the step's contact graph (spec 5.2-1, 5.2-2, 5.2-4), whose
    /// outcomes per particle chunk wait in `buffers.graph_chunks` for [`HybridState::replay_graph`]:
    /// particles that must be in a cluster, predicted pair contacts (a, b, t_c, image) and wall
    /// contacts (a, wall, t_c).
    #[inline(never)]
    fn contact_graph(&mut self, p: &Particles, nl: &NeighborList, ctx: &StepContext) {
        let n = p.len();
        let dt = ctx.dt;
        let t_n = ctx.t_n;
        let lengths = ctx.domain.lengths.unwrap_or([0.0; 3]);
        let walled = [0, 1, 2].map(|k| ctx.domain.walled(k));
        let g = ctx.gravity;
        let law = ctx.law;
        if self.uf.parent.len() != n {
            self.uf.reset(n);
        }
        if self.predictions.audit.is_some() {
            // Test hook: the step before left every particle in its own set.
            assert!(
                self.uf
                    .parent
                    .iter()
                    .enumerate()
                    .all(|(i, &q)| i == q as usize),
                "union-find not reset"
            );
        }
        let cuts = par::chunk_cuts(n);
        let pr = &mut self.predictions;
        if pr.builds != Some(nl.builds) || pr.firsts.len() != n + 1 {
            // A new list: pairs that were in the old one keep their prediction (found from
            // either side; from the other one the image is the inverse, code 26 - c).
            let carry = pr.builds.is_some() && pr.firsts.len() == n + 1;
            let old = std::mem::take(&mut pr.pairs);
            let old_images = std::mem::take(&mut pr.images);
            let old_firsts = std::mem::take(&mut pr.firsts);
            // The pairs particle a found in the old list, and their images.
            let own_row = |a: usize| {
                let r = old_firsts[a] as usize..old_firsts[a + 1] as usize;
                (&old[r.clone()], &old_images[r])
            };
            pr.firsts.clear();
            crate::neighbor::fit(&mut pr.firsts, n + 1);
            pr.firsts.push(0);
            for i in 0..n {
                let own = nl.upper_end[i] - nl.start[i];
                pr.firsts.push(pr.firsts[i] + own);
            }
            // Every pair once: half the list's entries; each particle chunk fills its own
            // stretch (the lookups only read), in place, without a serial pass that sets the
            // records first (which took about 0.3 ms of the 3 ms of this carry-over per build
            // at 1e5 particles on two threads).
            let total = pr.firsts[n] as usize;
            pr.pairs.clear();
            pr.images.clear();
            crate::neighbor::fit(&mut pr.pairs, total);
            crate::neighbor::fit(&mut pr.images, total);
            let pair_cuts: Vec<usize> = cuts.iter().map(|&i| pr.firsts[i] as usize).collect();
            let parts: Vec<_> =
                par::split_at_cuts(&mut pr.pairs.spare_capacity_mut()[..total], &pair_cuts)
                    .into_iter()
                    .zip(par::split_at_cuts(
                        &mut pr.images.spare_capacity_mut()[..total],
                        &pair_cuts,
                    ))
                    .zip(cuts.windows(2))
                    .collect();
            par::for_each(parts, |((recs, imgs), c)| {
                let len = recs.len();
                assert_eq!(len, imgs.len(), "records and images split alike");
                let mut out = recs.iter_mut().zip(imgs.iter_mut());
                for i in c[0]..c[1] {
                    let (row, row_images) = if carry {
                        own_row(i)
                    } else {
                        (&[][..], &[][..])
                    };
                    // Where the last pair was found in the old row.
                    let mut at = 0;
                    for e in nl.upper(i) {
                        let next = if carry {
                            // Two builds list the pairs they share mostly in the same order
                            // (cells in stencil order, then storage order), so the old entry
                            // after the last one found is tried first (the same entry as the
                            // search finds: a row holds each pair once). (A search of the row
                            // for every pair took 9 - 15 ns a pair, 6 % of a step at 4000
                            // particles.)
                            let same = |k: usize| row[k].j == e.j && row_images[k] == e.image;
                            let found = if at < row.len() && same(at) {
                                Some(at)
                            } else {
                                (0..row.len()).find(|&k| same(k))
                            };
                            match found {
                                Some(k) => {
                                    at = k + 1;
                                    row[k].next
                                }
                                None => {
                                    let (other, other_images) = own_row(e.j as usize);
                                    (0..other.len())
                                        .find(|&k| {
                                            other[k].j == i as u32
                                                && other_images[k] == 26 - e.image
                                        })
                                        .map_or(STALE, |k| other[k].next)
                                }
                            }
                        } else {
                            STALE
                        };
                        let (rec, image) = out.next().expect("sized from the list");
                        rec.write(PairRecord {
                            i: i as u32,
                            j: e.j,
                            next,
                        });
                        image.write(e.image);
                    }
                }
                assert!(out.next().is_none(), "{len} records sized from the list");
            });
            // SAFETY: the chunks cover the first `total` places of both, and each chunk wrote
            // every one of its places (asserted above; a panic there leaves the lengths at 0).
            unsafe {
                pr.pairs.set_len(total);
                pr.images.set_len(total);
            }
            // The wall candidates of this list, from the positions at its build.
            let (refs, skin) = (&nl.reference, nl.skin);
            let found = par::map(cuts.windows(2).collect(), |c| {
                (c[0]..c[1])
                    .filter_map(|i| {
                        let (x, r) = (refs[i], p.radii[i]);
                        let axes = (0..3).fold(0u8, |axes, k| {
                            let near =
                                walled[k] & ((x[k] - r < skin) | (lengths[k] - x[k] - r < skin));
                            axes | (near as u8) << k
                        });
                        (axes != 0).then_some((i as u32, axes))
                    })
                    .collect::<Vec<(u32, u8)>>()
            });
            pr.wall_candidates.clear();
            pr.wall_candidates.extend(found.into_iter().flatten());
            pr.builds = Some(nl.builds);
        }
        pr.changed.resize(n, 0);
        // Within reach of a wall of `axis` during the step (walls only).
        // (`lambda` [m]: the particle's window margin, 0 without one.)
        let near_wall = |x: Vec3, v: Vec3, r: f64, lambda: f64, axis: usize| {
            let reach = v[axis].abs() * dt + 0.5 * g[axis].abs() * dt * dt + lambda;
            walled[axis] & ((x[axis] - r <= reach) | (lengths[axis] - x[axis] - r <= reach))
        };
        let mut special = std::mem::take(&mut self.special);
        let mut extra = std::mem::take(&mut self.hot_extra);
        let mut special_list = std::mem::take(&mut self.special_list);
        extra.clear();
        // Special particles (an open window or SOFT) from the lists that hold them, not from a
        // pass over every particle: open windows are all in `opened`, SOFT particles in the
        // soft contacts. In particle order, so that `hot_extra` is numbered as a scan would.
        special_list.clear();
        {
            // The reads of the window records are the cost: in parallel over fixed pieces of
            // the list, gathered in order.
            // (Into lists kept from step to step, one per piece.)
            let windows = &self.windows;
            let pieces: Vec<&[u32]> = self.opened.chunks(par::CHUNK).collect();
            let n_pieces = pieces.len();
            let mut open = std::mem::take(&mut self.buffers.open_windows);
            open.resize_with(n_pieces.max(open.len()), Vec::new);
            let items: Vec<_> = pieces.into_iter().zip(open.iter_mut()).collect();
            par::for_each(items, |(piece, out)| {
                out.extend((0..piece.len()).filter_map(|q| {
                    windows.prefetch_ahead(piece, q);
                    windows[piece[q] as usize].open_at(t_n).then_some(piece[q])
                }));
            });
            for list in &mut open[..n_pieces] {
                special_list.append(list);
            }
            self.buffers.open_windows = open;
        }
        // `opened` is ascending after a step (its window pass leaves it so), hence the open ones
        // too: then only the SOFT particles are sorted, and the two lists merged. (A sort of
        // the whole list, in parallel, took 1.2 ms a step at 1e6 particles on two threads.) A
        // re-sort of the storage renames the list out of order: sorted here.
        if !special_list.windows(2).all(|w| w[0] < w[1]) {
            special_list.sort_unstable();
            special_list.dedup();
        }
        let mut soft = std::mem::take(&mut self.buffers.soft_specials);
        soft.clear();
        soft.extend(self.soft_pairs.keys().flat_map(|&(a, b)| [a, b]));
        soft.extend(self.soft_walls.keys().map(|&(a, _)| a));
        soft.sort_unstable();
        soft.dedup();
        merge_sorted_union(&mut special_list, &soft);
        self.buffers.soft_specials = soft;
        {
            // Each particle chunk writes the records of its special particles; the k-th special
            // particle (ascending) gets entry k of `hot_extra`.
            special.fill(n, &special_list);
            extra.resize(special_list.len(), HotExtra::PLAIN);
            let list_cuts = cuts_of_sorted(&special_list, |&i| i, &cuts);
            let changed = par::Shared::new(&mut self.predictions.changed);
            let (windows, status, list) = (&self.windows, &self.status, &special_list);
            let items: Vec<_> = par::split_at_cuts(&mut extra, &list_cuts)
                .into_iter()
                .zip(list_cuts.windows(2))
                .collect();
            par::for_each(items, |(ex, l)| {
                let mine = &list[l[0]..l[1]];
                for (q, &i) in mine.iter().enumerate() {
                    windows.prefetch_ahead(mine, q);
                    let i = i as usize;
                    let w = &windows[i];
                    let mut e = HotExtra {
                        soft: status[i] == Status::Soft,
                        ..HotExtra::PLAIN
                    };
                    if w.open_at(t_n) {
                        e.lambda = w.lambda;
                        e.tau_e = w.tau_e;
                        e.partner = w.partner;
                        e.wall = w.wall;
                    }
                    ex[q] = e;
                    // A special particle takes the full path: its predictions lapse, and the
                    // pair pass sees that without reading its record.
                    // SAFETY: the list holds each particle once, in one piece.
                    unsafe { changed.set(i, changed.get(i) | NOW) };
                }
            });
        }
        self.lambda_max = extra.iter().fold(0.0, |m, e| m.max(e.lambda));
        // The wall tests of each chunk: its wall candidates, in particle order, with the axes to
        // test; SOFT ones always (every axis), the other special ones on every axis where they
        // are within reach of a wall, the rest on the axes where they are within reach (of those
        // near it at the build). A particle that is not a candidate cannot reach a wall within
        // the step, special or not: its gap was at least the skin at the build and has shrunk by
        // at most its displacement since, which the list check keeps below the skin less
        // 4 v_max dt, more than any reach (v_max dt and a window's margin, below 0.6 v_max dt by
        // E28, see `Simulation::hybrid_step`). (When they visited every special particle as
        // well, the wall tests took 11 - 14 % of the pair pass at 10^6 particles.)
        let wall_due: Vec<Vec<(u32, u8)>> = {
            let cand = &self.predictions.wall_candidates;
            let cand_cuts = cuts_of_sorted(cand, |&(i, _)| i, &cuts);
            let (special, extra) = (&special, &extra);
            let mut lists = std::mem::take(&mut self.buffers.wall_due);
            lists.resize_with(cuts.len() - 1, Vec::new);
            let items: Vec<_> = cand_cuts.windows(2).zip(lists).collect();
            par::map(items, |(c, mut due)| {
                const EVERY_AXIS: u8 = 0b111;
                for &(i, mut axes) in &cand[c[0]..c[1]] {
                    let i = i as usize;
                    let mut lambda = 0.0;
                    if let Some(k) = special.rank(i) {
                        let e = &extra[k];
                        if e.soft {
                            due.push((i as u32, EVERY_AXIS));
                            continue;
                        }
                        lambda = e.lambda.max(0.0);
                        axes = EVERY_AXIS;
                    }
                    let (x, v, r) = (p.positions[i], p.velocities[i], p.radii[i]);
                    let near = (0..3).fold(0u8, |near, axis| {
                        let test = axes >> axis & 1 == 1;
                        // (`&`, not `&&`: both sides are cheap, and the short cut was a branch
                        // that mispredicted.)
                        near | ((test & near_wall(x, v, r, lambda, axis)) as u8) << axis
                    });
                    if near != 0 {
                        due.push((i as u32, near));
                    }
                }
                due
            })
        };
        if let Some(audit) = self.predictions.audit.as_mut() {
            // Test hook: the scan over every particle that the lists replace must find no
            // special particle and no wall contact that they miss.
            let due: std::collections::BTreeSet<u32> =
                wall_due.iter().flatten().map(|&(i, _)| i).collect();
            for i in 0..n {
                let w = &self.windows[i];
                let open = w.open_at(t_n);
                let soft = self.status[i] == Status::Soft;
                if (soft || open) != special.contains(i) {
                    audit.1 += 1;
                }
                let lambda = if open { w.lambda.max(0.0) } else { 0.0 };
                let (x, v, r) = (p.positions[i], p.velocities[i], p.radii[i]);
                let near = (0..3).fold(false, |near, axis| near | near_wall(x, v, r, lambda, axis));
                let soft_wall = soft
                    && self
                        .soft_walls
                        .range((i as u32, 0)..=(i as u32, u8::MAX))
                        .next()
                        .is_some();
                if !due.contains(&(i as u32)) {
                    audit.0 += 1;
                    if near || soft_wall {
                        audit.1 += 1;
                    }
                }
            }
        }
        // The pair and wall tests only read; they run in parallel over fixed chunks of
        // particles, and their outcomes (unions, forced particles, edges) are replayed below in
        // particle order, so the result is the serial one, bit for bit, for any thread count.
        let (soft_pairs, soft_walls) = (&self.soft_pairs, &self.soft_walls);
        let (special_ref, extra_ref) = (&special, &extra);
        let pr = &mut self.predictions;
        let clock = pr.clock;
        let changed = pr.changed.as_slice();
        let audit = pr.audit.is_some();
        // The pairs of each particle chunk, in the chunk order of the particles that found them.
        let pair_cuts: Vec<usize> = cuts.iter().map(|&i| pr.firsts[i] as usize).collect();
        let mut outs = std::mem::take(&mut self.buffers.graph_chunks);
        outs.resize_with(pair_cuts.len() - 1, GraphChunk::default);
        let items: Vec<_> = par::split_at_cuts(&mut pr.pairs, &pair_cuts)
            .into_iter()
            .zip(pair_cuts.windows(2).map(|c| &pr.images[c[0]..c[1]]))
            .zip(&wall_due)
            .zip(outs)
            .collect();
        let chunks = par::map(items, |(((recs, images), wall_due), mut out)| {
            // (Copies, held in registers through the scan below; else reloaded at every
            // record, as the stores to `due` might change them.)
            let (clock, changed, special_words) = (clock, changed, special_ref.words.as_slice());
            // A particle's record, read where it is needed (most pairs never are).
            let hot = |i: usize| {
                debug_assert!(i < n && special_ref.covers(i));
                // SAFETY: i is a particle of the records or the wall lists (< n, every array
                // here has n entries, the set was filled for n).
                unsafe {
                    Hot {
                        x: *p.positions.get_unchecked(i),
                        r: *p.radii.get_unchecked(i),
                        v: *p.velocities.get_unchecked(i),
                        special: special_words.get_unchecked(i / 64).bits >> (i % 64) & 1 == 1,
                    }
                }
            };
            let ext = |i: usize, h: &Hot| {
                if h.special {
                    extra_ref[special_ref.rank(i).expect("a special particle")]
                } else {
                    HotExtra::PLAIN
                }
            };
            // The pairs whose prediction has lapsed (a line changed, a special particle, or
            // the predicted step reached), gathered without a branch per pair; special
            // particles are in `changed`.
            // Into this thread's scratch (allocated and zeroed once, not per chunk and step;
            // its contents beyond `count` never matter).
            let mut due_buf = DUE_SCRATCH.take();
            if due_buf.len() < recs.len() {
                due_buf.resize(recs.len(), 0);
            }
            let due = &mut due_buf[..recs.len()];
            let mut count = 0;
            debug_assert!(recs.iter().all(|r| (r.i.max(r.j) as usize) < n));
            debug_assert!(changed.len() == n);
            for (q, rec) in recs.iter().enumerate() {
                // SAFETY: the records hold pairs of the list's n particles (`i`, `j` < n, made
                // from it above) and `changed` was resized to n above; `count` <= q <
                // `due.len()`. (The checked accesses were a fifth of this scan's instructions.)
                let flags = |k: u32| unsafe { *changed.get_unchecked(k as usize) };
                let moved = (flags(rec.i) | flags(rec.j)) & NOW != 0;
                // (A record without a prediction has `next` = 0: always due.)
                let known = !moved & (clock < rec.next);
                unsafe { *due.get_unchecked_mut(count) = q as u32 };
                count += !known as usize;
            }
            let due = &due[..count];
            if audit {
                let mut next_due = due.iter().peekable();
                for (q, rec) in recs.iter().enumerate() {
                    if next_due.peek() == Some(&&(q as u32)) {
                        next_due.next();
                        continue;
                    }
                    let (hi, hj) = (&hot(rec.i as usize), &hot(rec.j as usize));
                    let shift = ctx.shifts[images[q] as usize];
                    let r = vec3::sub(hi.x, vec3::add(hj.x, shift));
                    let w = vec3::sub(hi.v, hj.v);
                    out.audit.0 += 1;
                    if contact_time(r, w, hi.r + hj.r, 0.0, dt).is_some() {
                        out.audit.1 += 1;
                    }
                }
            }
            // The due pairs are scattered: their particles' data are fetched some pairs ahead,
            // their records twice as far, so that the indices are at hand (the partners'
            // measured 20 % faster at 1e5 particles, the same at 4000; the finders' as well, the
            // pair pass 2 % faster at 1e6, the same at 4000; both lines of the vectors that
            // straddle two, the due pairs 5 % faster at 1e6, see `par::prefetch_ends`).
            const AHEAD: usize = 32;
            for (k, &q) in due.iter().enumerate() {
                if let Some(&qa) = due.get(k + 2 * AHEAD) {
                    par::prefetch(&recs[qa as usize]);
                }
                if let Some(&qa) = due.get(k + AHEAD) {
                    let ahead = &recs[qa as usize];
                    for a in [ahead.i as usize, ahead.j as usize] {
                        par::prefetch_ends(&p.positions[a]);
                        par::prefetch_ends(&p.velocities[a]);
                        par::prefetch(&p.radii[a]);
                        special_ref.prefetch(a);
                    }
                }
                let rec = &mut recs[q as usize];
                let (i, j) = (rec.i as usize, rec.j as usize);
                // Stale unless re-predicted below: due again in the next step (see
                // `Predictions`).
                rec.next = STALE;
                let image = images[q as usize];
                let hi = hot(i);
                let ei = ext(i, &hi);
                let open_i = ei.tau_e > t_n;
                let hj = hot(j);
                let plain = !(hi.special || hj.special);
                let shift = ctx.shifts[image as usize];
                let r = vec3::sub(hi.x, vec3::add(hj.x, shift));
                let w = vec3::sub(hi.v, hj.v);
                let sigma = hi.r + hj.r;
                if plain {
                    // Two plain lines (most pairs): a branch-free test that keeps every
                    // pair `contact_time` could accept, so that only the rare candidates
                    // take the exact path below; a rejected pair learns when to look again.
                    if !may_touch(r, w, sigma, dt) {
                        rec.next = clock.saturating_add(steps_to_contact(r, w, sigma, dt));
                        continue;
                    }
                }
                let ej = ext(j, &hj);
                let open_j = ej.tau_e > t_n;
                if open_i && open_j && ei.partner == j as u32 && ej.partner == i as u32 {
                    continue;
                }
                // Open windows without SOFT: both tests below use at most the inflated
                // distance over at most the step, so the same prefilter applies to it.
                if !(ei.soft || ej.soft || may_touch(r, w, sigma + ei.lambda + ej.lambda, dt)) {
                    // From the next step on the stored lines are the true paths (a window
                    // still open then makes the particle special again, a commit this step
                    // changes its line): the lines' prediction holds from then.
                    rec.next = clock.saturating_add(steps_to_contact(r, w, sigma, dt));
                    continue;
                }
                if ei.soft || ej.soft {
                    if contact_time(r, w, sigma, 0.0, dt).is_some()
                        || soft_pairs.contains_key(&(i.min(j) as u32, i.max(j) as u32))
                    {
                        out.unions.push((i as u32, j as u32));
                        out.forced.push(i as u32);
                        out.forced.push(j as u32);
                    }
                    continue;
                }
                if open_i || open_j {
                    let inflate = ei.lambda + ej.lambda;
                    let until = (ei.tau_e.max(ej.tau_e) - t_n).min(dt);
                    if contact_time(r, w, sigma + inflate, 0.0, until).is_some() {
                        out.unions.push((i as u32, j as u32));
                        out.forced.push(i as u32);
                        out.forced.push(j as u32);
                        continue;
                    }
                }
                if let Some(t_c) = contact_time(r, w, sigma, 0.0, dt) {
                    out.unions.push((i as u32, j as u32));
                    if vec3::norm2(r) < sigma * sigma * (1.0 - TOUCH) {
                        // An overlap that is not a window's virtual one: resolve it softly.
                        out.forced.push(i as u32);
                        out.forced.push(j as u32);
                    } else {
                        out.pp.push((i as u32, j as u32, t_c, image));
                    }
                }
            }
            // Walls, for the particles near one (or SOFT), gathered with the records.
            for &(iu, axes) in wall_due {
                let i = iu as usize;
                let hi = hot(i);
                let ei = ext(i, &hi);
                let open_i = ei.tau_e > t_n;
                for axis in 0..3 {
                    if !walled[axis] || axes >> axis & 1 == 0 {
                        continue;
                    }
                    for upper in [false, true] {
                        let wall = Wall {
                            axis: axis as u8,
                            upper,
                        };
                        let widx = wall.index();
                        let gap = wall.gap(hi.x, hi.r, lengths);
                        let (vn, a) = if upper {
                            (hi.v[axis], g[axis])
                        } else {
                            (-hi.v[axis], -g[axis])
                        };
                        let closes_within =
                            |gap: f64, t: f64| wall_time(gap, vn, a).is_some_and(|tc| tc < t);
                        if ei.soft {
                            if gap < 0.0
                                || closes_within(gap, dt)
                                || soft_walls.contains_key(&(i as u32, widx))
                            {
                                out.forced.push(i as u32);
                                out.walls.push((i as u32, widx, 0.0));
                            }
                            continue;
                        }
                        if open_i && ei.wall == widx {
                            continue; // leaving that wall virtually
                        }
                        if open_i {
                            let until = (ei.tau_e - t_n).min(dt);
                            let reduced = gap - ei.lambda;
                            if reduced <= 0.0 || closes_within(reduced, until) {
                                out.forced.push(i as u32);
                                out.walls.push((i as u32, widx, 0.0));
                                continue;
                            }
                        }
                        if gap < 0.0 {
                            out.forced.push(i as u32);
                            out.walls.push((i as u32, widx, 0.0));
                        } else if let Some(t_c) = wall_time(gap, vn, a).filter(|&t| t < dt) {
                            out.walls.push((i as u32, widx, t_c));
                            // An impact too slow for gravity to be negligible over the contact
                            // (a particle coming to rest): an enduring contact, integrated softly.
                            if a > 0.0
                                && vn + a * t_c < REST_SPEEDS * a * law.collision_time(p.masses[i])
                            {
                                out.forced.push(i as u32);
                            }
                        }
                    }
                }
            }
            DUE_SCRATCH.set(due_buf);
            out
        });
        self.buffers.graph_chunks = chunks;
        self.buffers.wall_due = wall_due;
        self.buffers.wall_due.iter_mut().for_each(Vec::clear);
        // (The special set is remade at the next step's fill: a re-sort need not move it.)
        self.special = special;
        self.hot_extra = extra;
        self.special_list = special_list;
    }

    /// The second half of [`HybridState::contact_graph`]: the outcomes of its tests, replayed in
    /// particle order into the union-find and the step's lists of forced particles and of pair
    /// and wall edges.
    #[allow(clippy::type_complexity)]
    fn replay_graph(&mut self) -> (Vec<u32>, Vec<(u32, u32, f64, u8)>, Vec<(u32, u8, f64)>) {
        let mut forced = std::mem::take(&mut self.buffers.forced);
        let mut pp_edges = std::mem::take(&mut self.buffers.pp_edges);
        let mut wall_edges = std::mem::take(&mut self.buffers.wall_edges);
        forced.clear();
        pp_edges.clear();
        wall_edges.clear();
        let mut chunks = std::mem::take(&mut self.buffers.graph_chunks);
        for c in &mut chunks {
            if let Some(v) = self.predictions.audit.as_mut() {
                v.0 += c.audit.0;
                v.1 += c.audit.1;
            }
            for q in 0..c.unions.len() {
                // Scattered particles: their union-find entries fetched some unions ahead.
                if let Some(&(a, b)) = c.unions.get(q + 16) {
                    par::prefetch(&self.uf.parent[a as usize]);
                    par::prefetch(&self.uf.parent[b as usize]);
                }
                let (a, b) = c.unions[q];
                self.uf.union(a, b);
            }
            c.unions.clear();
            for i in c.forced.drain(..) {
                if !self.forced[i as usize] {
                    self.forced[i as usize] = true;
                    forced.push(i);
                }
            }
            pp_edges.append(&mut c.pp);
            wall_edges.append(&mut c.walls);
            c.audit = (0, 0);
        }
        self.buffers.graph_chunks = chunks;
        (forced, pp_edges, wall_edges)
    }

    /// Points `binary_of` at `binaries` (and nowhere else: the entries set by the last call are
    /// cleared, so no per-step pass over every particle is needed).
    fn index_binaries(&mut self, binaries: &[Binary]) {
        for &i in &self.binary_marked {
            self.binary_of[i as usize] = 0;
        }
        self.binary_marked.clear();
        for (k, b) in binaries.iter().enumerate() {
            // Scattered particles: their entries fetched some binaries ahead.
            if let Some(ahead) = binaries.get(k + 16) {
                par::prefetch(&self.binary_of[ahead.a as usize]);
                if ahead.b != NONE {
                    par::prefetch(&self.binary_of[ahead.b as usize]);
                }
            }
            self.binary_of[b.a as usize] = k as u32 + 1;
            self.binary_marked.push(b.a);
            if b.b != NONE {
                self.binary_marked.push(b.b);
                self.binary_of[b.b as usize] = k as u32 + 1;
            }
        }
    }

    /// Deviation margin [m] of particle q's path this step: its open window's lambda, or its
    /// tentative binary's.
    fn margin(&self, q: usize, t_n: f64, binaries: &[Binary]) -> f64 {
        self.lambda(q, t_n)
            + match self.binary_of[q] {
                0 => 0.0,
                kb => {
                    let b = &binaries[kb as usize - 1];
                    if b.a as usize == q {
                        b.lambda_a
                    } else {
                        b.lambda_b
                    }
                }
            }
    }

    /// The path of particle `i` over this step: its virtual path if it is a tentative binary,
    /// else its stored line (positions at t_n in its own coordinates).
    fn path_of(&self, p: &Particles, binaries: &[Binary], i: usize) -> Path {
        match self.binary_of[i] {
            0 => Path::line(p.positions[i], p.velocities[i], self.gravity),
            k => binaries[k as usize - 1].path(p, i, self.gravity),
        }
    }

    /// Outcome of a particle-particle binary with contact at `t_c` after t_n (E18-E22, mu = 0).
    fn binary_pp(
        &self,
        p: &Particles,
        law: &ContactLaw,
        a: u32,
        b: u32,
        t_c: f64,
        shift: Vec3,
    ) -> Binary {
        let (ia, ib) = (a as usize, b as usize);
        let g = self.gravity;
        let xa = fall(p.positions[ia], p.velocities[ia], g, t_c);
        let xb = fall(vec3::add(p.positions[ib], shift), p.velocities[ib], g, t_c);
        let d = vec3::sub(xb, xa);
        let n = vec3::scale(d, 1.0 / vec3::norm(d));
        let (ra, rb) = (p.radii[ia], p.radii[ib]);
        let (wa, wb) = (p.angular_velocities[ia], p.angular_velocities[ib]);
        let spin = vec3::add(vec3::scale(wa, ra), vec3::scale(wb, rb));
        let g = vec3::add(
            vec3::sub(p.velocities[ia], p.velocities[ib]),
            vec3::cross(spin, n),
        );
        let g_n = vec3::dot(g, n);
        let (ma, mb) = (p.masses[ia], p.masses[ib]);
        let m_eff = effective_mass(ma, mb);
        let e = law.restitution;
        // E18-E21 (with mu = 0 the tangential impulse vanishes).
        let (j, j_t, loss) = binary_impulse(
            law,
            n,
            g,
            p.inv_masses[ia],
            p.inv_masses[ib],
            ra,
            rb,
            p.inv_inertias[ia],
            p.inv_inertias[ib],
        );
        // E21: omega+ = omega- + (r/I) n x J, in which only the tangential part of J acts
        // (n x n = 0); n x J with the whole impulse left round-off spin (about 1e-16 rad/s)
        // on frictionless particles.
        let n_x_j = vec3::cross(n, j_t);
        let t_coll = law.collision_time(m_eff);
        // Gravity moves both alike: the impulse applies to the falling-frame velocities, and the
        // post-collision piece meets the pre-collision one at the impulse centroid (E25).
        let s = e / (1.0 + e);
        let t_break = t_c + s * t_coll;
        let v_plus_a = vec3::axpy(p.velocities[ia], 1.0 / ma, j);
        let v_plus_b = vec3::axpy(p.velocities[ib], -1.0 / mb, j);
        Binary {
            a,
            b,
            wall: NO_WALL,
            t_c,
            n,
            v_plus_a,
            v_plus_b,
            x2_a: vec3::axpy(
                p.positions[ia],
                t_break,
                vec3::sub(p.velocities[ia], v_plus_a),
            ),
            x2_b: vec3::axpy(
                p.positions[ib],
                t_break,
                vec3::sub(p.velocities[ib], v_plus_b),
            ),
            t_break,
            dw_a: vec3::scale(n_x_j, ra * p.inv_inertias[ia]),
            dw_b: vec3::scale(n_x_j, rb * p.inv_inertias[ib]),
            dv_t_a: vec3::scale(j_t, 1.0 / ma),
            dv_t_b: vec3::scale(j_t, -1.0 / mb),
            t_coll,
            u0: g_n,
            // The tangential impulse moves the particles off the stored lines by at most
            // |dv_t| t_coll during the contact (E23 is approximate for mu > 0, spec 4.2).
            lambda_a: C_LAMBDA * (mb / (ma + mb)) * g_n * t_coll + vec3::norm(j_t) / ma * t_coll,
            lambda_b: C_LAMBDA * (ma / (ma + mb)) * g_n * t_coll + vec3::norm(j_t) / mb * t_coll,
            loss,
        }
    }

    /// Outcome of a particle-wall binary (E16, E18 with m_b -> infinity).
    ///
    /// Under gravity the particle meets the wall at `t_c` with `v_c = v + g t_c`; for the
    /// contact's duration t_w the wall carries the normal part of gravity (the binary is the
    /// gravity-free LSD contact, the hard-sphere limit), and the particle leaves the touching
    /// position at `t_c + t_w` with normal speed `e u0` and free fall after. So a ball bouncing
    /// on a floor rises to e^2 times its drop height above the touching position, exactly; the
    /// soft sphere differs by O(g t_w / u0), its restitution becoming speed dependent
    /// (arXiv:2204.10917). Slower impacts than `REST_SPEEDS` g t_w are enduring contacts and go
    /// to clusters (see `contact_graph`).
    fn binary_pw(&self, p: &Particles, law: &ContactLaw, a: u32, wall: u8, t_c: f64) -> Binary {
        let ia = a as usize;
        let g = self.gravity;
        let n = Wall::from_index(wall).normal();
        let m = p.masses[ia];
        let (x_n, v_n) = (p.positions[ia], p.velocities[ia]);
        let v_c = vec3::axpy(v_n, t_c, g);
        let r = p.radii[ia];
        let rel = vec3::add(
            v_c,
            vec3::cross(vec3::scale(p.angular_velocities[ia], r), n),
        );
        let g_n = vec3::dot(v_c, n);
        let e = law.restitution;
        let inv_i = p.inv_inertias[ia];
        let (j, j_t, loss) = binary_impulse(law, n, rel, 1.0 / m, 0.0, r, 0.0, inv_i, 0.0);
        let t_coll = law.collision_time(m);
        let s = e / (1.0 + e);
        let (v_plus, x2) = if g == [0.0; 3] {
            let v_plus = vec3::axpy(v_n, 1.0 / m, j);
            (
                v_plus,
                vec3::axpy(x_n, t_c + s * t_coll, vec3::sub(v_n, v_plus)),
            )
        } else {
            // The free fall after the window, x_e + v_e (t - t_e) + g (t - t_e)^2 / 2, written
            // as x2 + v2 t + g t^2 / 2.
            let g_t = tangential(g, n);
            let t_e = t_c + t_coll;
            let x_c = fall(x_n, v_n, g, t_c);
            // Tangentially the impulse acts at the centroid too (E23, approximate for mu > 0).
            let v_t = vec3::axpy(vec3::axpy(v_c, -g_n, n), (1.0 - s) / m, j_t);
            let x_e = fall(x_c, v_t, g_t, t_coll);
            let v_e = vec3::axpy(vec3::axpy(v_c, 1.0 / m, j), t_coll, g_t);
            let v2 = vec3::axpy(v_e, -t_e, g);
            let x2 = vec3::axpy(vec3::axpy(x_e, -t_e, v_e), 0.5 * t_e * t_e, g);
            (v2, x2)
        };
        let sag = 0.5 * vec3::dot(g, n).abs() * t_coll * t_coll;
        Binary {
            a,
            b: NONE,
            wall,
            t_c,
            n,
            v_plus_a: v_plus,
            v_plus_b: vec3::ZERO,
            x2_a: x2,
            x2_b: vec3::ZERO,
            t_break: t_c + s * t_coll,
            dw_a: vec3::scale(vec3::cross(n, j_t), r * inv_i),
            dw_b: vec3::ZERO,
            dv_t_a: vec3::scale(j_t, 1.0 / m),
            dv_t_b: vec3::ZERO,
            t_coll,
            u0: g_n,
            lambda_a: C_LAMBDA * g_n * t_coll + sag + vec3::norm(j_t) / m * t_coll,
            lambda_b: 0.0,
            loss,
        }
    }

    /// Applies the step's binaries: v+, x(t_n+1) on the virtual path (E25), the window records
    /// (4.4). Binaries are disjoint pairs of particles, each with its own window record, so
    /// every binary writes entries no other one touches: in parallel over fixed chunks of
    /// binaries, with the events and opened windows gathered in binary order and the losses
    /// summed in it, which is the serial outcome for any thread count.
    fn commit_binaries(
        &mut self,
        p: &mut Particles,
        binaries: &[Binary],
        t_n: f64,
        dt: f64,
        events: &mut Vec<(f64, ContactChange)>,
    ) {
        // Records first, serially in binary order, so the pool hands them out in a fixed order
        // (a particle that has one keeps it: closing and reopening it returns the same one).
        for (k, bin) in binaries.iter().enumerate() {
            // Scattered particles: their slots fetched some binaries ahead.
            if let Some(ahead) = binaries.get(k + 16) {
                for i in [ahead.a, ahead.b].into_iter().filter(|&i| i != NONE) {
                    par::prefetch(&self.windows.slot[i as usize]);
                }
            }
            if bin.a == NONE {
                continue;
            }
            self.windows.reserve(bin.a as usize);
            if bin.b != NONE {
                self.windows.reserve(bin.b as usize);
            }
        }
        let g = self.gravity;
        let slot = &self.windows.slot;
        let pool = par::Shared::new(&mut self.windows.pool);
        let xs = par::Shared::new(&mut p.positions);
        let vs = par::Shared::new(&mut p.velocities);
        let ws = par::Shared::new(&mut p.angular_velocities);
        // The line changes after this step's predictions were made: they count for the next
        // step's (see `Predictions`).
        let changed = par::Shared::new(&mut self.predictions.changed);
        let chunks: Vec<&[Binary]> = binaries.chunks(par::CHUNK).collect();
        let out = par::map(chunks, |bins| {
            let mut ev = Vec::with_capacity(3 * bins.len());
            let mut opened = Vec::with_capacity(2 * bins.len());
            for (kb, bin) in bins.iter().enumerate() {
                // The particles' records and states are scattered: fetched a few binaries
                // ahead (measured 13 - 17 % faster at 4000 and at 1e5 particles), the slots
                // (to know the records) and the changed-line flags twice as far, the records
                // whole (they are rewritten whole).
                if let Some(ahead) = bins.get(kb + 16).filter(|b| b.a != NONE) {
                    for i in [ahead.a, ahead.b].into_iter().filter(|&i| i != NONE) {
                        par::prefetch(&slot[i as usize]);
                        changed.prefetch(i as usize);
                    }
                }
                if let Some(ahead) = bins.get(kb + 8).filter(|b| b.a != NONE) {
                    for i in [ahead.a, ahead.b].into_iter().filter(|&i| i != NONE) {
                        let i = i as usize;
                        pool.prefetch_all(slot[i] as usize);
                        xs.prefetch_ends(i);
                        vs.prefetch_ends(i);
                        ws.prefetch_ends(i);
                    }
                }
                if bin.a == NONE {
                    continue;
                }
                let tau_c = t_n + bin.t_c;
                for (who, x2, v2, normal, lambda, partner, dw, dv_t) in [
                    (
                        bin.a,
                        bin.x2_a,
                        bin.v_plus_a,
                        bin.n,
                        bin.lambda_a,
                        bin.b,
                        bin.dw_a,
                        bin.dv_t_a,
                    ),
                    (
                        bin.b,
                        bin.x2_b,
                        bin.v_plus_b,
                        vec3::neg(bin.n),
                        bin.lambda_b,
                        bin.a,
                        bin.dw_b,
                        bin.dv_t_b,
                    ),
                ] {
                    if who == NONE {
                        continue;
                    }
                    let (i, k) = (who as usize, slot[who as usize] as usize);
                    // SAFETY (every access below): particle i and its record k belong to this
                    // binary alone (binaries are disjoint; records are per particle).
                    let old = unsafe { pool.get(k) };
                    // A legitimate sequential binary: the previous window ended before this
                    // contact; its end is reported as `close_window` does.
                    if let Some(end) = old.end_event(i) {
                        ev.push(end);
                    }
                    let (x_n, v_n) = unsafe { (xs.get(i), vs.get(i)) };
                    let v_minus = vec3::axpy(v_n, bin.t_c, g);
                    let x_c = fall(x_n, v_n, g, bin.t_c);
                    // The stored state is the post-collision flight at t_n+1 (spec 4.3).
                    let post = Path {
                        x0: x_n,
                        v1: v_n,
                        t_break: bin.t_break,
                        x2,
                        v2,
                        g,
                    };
                    let (x1, v1) = post.post(dt);
                    let w_minus = unsafe { ws.get(i) };
                    let window = Window {
                        partner,
                        wall: if partner == NONE { bin.wall } else { NO_WALL },
                        tau_c,
                        tau_e: tau_c + bin.t_coll,
                        normal,
                        x_c,
                        v_minus,
                        w_minus,
                        dv_t,
                        dw,
                        u0: bin.u0,
                        lambda,
                    };
                    unsafe {
                        xs.set(i, x1);
                        vs.set(i, v1);
                        ws.set(i, vec3::add(w_minus, dw));
                        changed.set(i, changed.get(i) | NEXT);
                        pool.set(k, window);
                    }
                    opened.push(who);
                }
                let (first, other) = if bin.b == NONE {
                    (bin.a, Body::Wall(bin.wall))
                } else {
                    (bin.a.min(bin.b), Body::Particle(bin.b.max(bin.a)))
                };
                ev.push((
                    tau_c,
                    ContactChange {
                        particle: first,
                        other,
                        started: true,
                    },
                ));
            }
            (ev, opened)
        });
        for (ev, opened) in out {
            events.extend(ev);
            self.opened.extend(opened);
        }
        for bin in binaries.iter().filter(|b| b.a != NONE) {
            self.dissipated += bin.loss[0];
            self.dissipated_t += bin.loss[1];
            if bin.b == NONE {
                self.counters.binaries_pw += 1;
            } else {
                self.counters.binaries_pp += 1;
            }
        }
    }

    /// Integrates one cluster over the step (spec section 6) from the stored state (the exact
    /// one, reconstructed with E27 for open windows), in the working arrays of an earlier
    /// cluster. On a closure hit returns the bodies hit (the caller absorbs them and restarts);
    /// otherwise writes the outcome, to be committed, into `out` (an earlier outcome's arrays).
    /// Reads the state only.
    fn integrate_cluster_in(
        &self,
        p: &Particles,
        nl: &NeighborList,
        ctx: &StepContext,
        members: &[u32],
        binaries: &[Binary],
        scratch: &mut ClusterScratch,
        out: &mut ClusterOutcome,
    ) -> std::result::Result<(), Vec<u32>> {
        let ClusterScratch {
            masses,
            radii,
            inv_i,
            pairs,
            outside,
            paths,
            pair_touch,
            wall_touch,
            pair_xi,
            wall_xi,
            f,
            tq,
            slack,
            drift_of_path,
            jump_of_path,
            kick_v,
            kick_w,
            touch_pairs,
            touch_walls,
            shells: _,
            done: _,
        } = scratch;
        let law = ctx.law;
        let t_n = ctx.t_n;
        let n_sub = self.n_sub;
        let h = ctx.dt / n_sub as f64;
        let grav = ctx.gravity;
        let lengths = ctx.domain.lengths.unwrap_or([0.0; 3]);
        let walled = [0, 1, 2].map(|k| ctx.domain.walled(k));
        let m = members.len();
        // Both partners of an open window must be integrated together (5.2-5): a missing one is
        // absorbed like a closure hit.
        let missing: Vec<u32> = members
            .iter()
            .filter_map(|&g| {
                let w = self.windows[g as usize];
                (w.open_at(t_n) && w.partner != NONE && members.binary_search(&w.partner).is_err())
                    .then_some(w.partner)
            })
            .collect();
        if !missing.is_empty() {
            return Err(missing);
        }
        // Members are in ascending order: a member's local index is its place there.
        let local = |g: u32| members.binary_search(&g).expect("a member") as u32;
        let (x, v, w) = (&mut out.x, &mut out.v, &mut out.w);
        fill(x, members.iter().map(|&g| p.positions[g as usize]));
        fill(v, members.iter().map(|&g| p.velocities[g as usize]));
        fill(w, members.iter().map(|&g| p.angular_velocities[g as usize]));
        fill(masses, members.iter().map(|&g| p.masses[g as usize]));
        fill(radii, members.iter().map(|&g| p.radii[g as usize]));
        fill(inv_i, members.iter().map(|&g| p.inv_inertias[g as usize]));
        let friction = law.friction > 0.0;
        // The contacts open at the start, as sorted lists (a later entry of a key replaces an
        // earlier one, as in a map).
        touch_pairs.clear();
        touch_walls.clear();
        // Energy the exact contacts of absorbed windows have yet to dissipate [J].
        let mut loss_correction = 0.0;
        let mut absorbed = 0;
        for (k, &g) in members.iter().enumerate() {
            let gi = g as usize;
            let win = self.windows[gi];
            if !win.open_at(t_n) {
                continue;
            }
            let stored_a = kinetic(masses[k], inv_i[k], v[k], w[k]);
            if win.partner != NONE {
                if g > win.partner {
                    continue;
                }
                let pb = win.partner as usize;
                let kb = local(win.partner) as usize;
                let stored = stored_a + kinetic(masses[kb], inv_i[kb], v[kb], w[kb]);
                let sigma = radii[k] + radii[kb];
                let (xa, va, xb, vb, delta, wa, wb) = reconstruct_pair(
                    &win,
                    &self.windows[pb],
                    masses[k],
                    masses[kb],
                    sigma,
                    law,
                    t_n,
                    grav,
                );
                // Potential energy of the move from the stored to the physical positions.
                let lift = -masses[k] * vec3::dot(grav, vec3::sub(xa, x[k]))
                    - masses[kb] * vec3::dot(grav, vec3::sub(xb, x[kb]));
                (x[k], v[k], x[kb], v[kb]) = (xa, va, xb, vb);
                (w[k], w[kb]) = (wa, wb);
                let phys = kinetic(masses[k], inv_i[k], va, wa)
                    + kinetic(masses[kb], inv_i[kb], vb, wb)
                    + lift;
                loss_correction += phys + 0.5 * law.stiffness * delta * delta - stored;
                touch_pairs.push(((g, win.partner), SoftContact::default()));
            } else {
                let (xa, va, delta, wa) = reconstruct_wall(&win, masses[k], law, t_n, grav);
                let lift = -masses[k] * vec3::dot(grav, vec3::sub(xa, x[k]));
                (x[k], v[k], w[k]) = (xa, va, wa);
                let phys = kinetic(masses[k], inv_i[k], va, wa) + lift;
                loss_correction += phys + 0.5 * law.stiffness * delta * delta - stored_a;
                touch_walls.push(((g, win.wall), SoftContact::default()));
            }
            absorbed += 1;
        }
        // Persistent soft contacts of SOFT members (keys have the lower index first; only a
        // SOFT particle has any, see `commit_clusters`).
        for &g in members
            .iter()
            .filter(|&&g| self.status[g as usize] == Status::Soft)
        {
            for (&key, c) in self.soft_pairs.range((g, 0)..=(g, u32::MAX)) {
                touch_pairs.push((key, *c));
            }
            for (&key, c) in self.soft_walls.range((g, 0)..=(g, u8::MAX)) {
                touch_walls.push((key, *c));
            }
        }
        sort_keep_last(touch_pairs);
        sort_keep_last(touch_walls);
        let touching_pair = |key: (u32, u32)| {
            touch_pairs
                .binary_search_by_key(&key, |e| e.0)
                .ok()
                .map(|k| touch_pairs[k].1)
        };
        let touching_wall = |key: (u32, u8)| {
            touch_walls
                .binary_search_by_key(&key, |e| e.0)
                .ok()
                .map(|k| touch_walls[k].1)
        };
        // Member pairs from the Verlet list (lower index first) and outside neighbours.
        pairs.clear();
        outside.clear();
        for (k, &g) in members.iter().enumerate() {
            for e in nl.of(g as usize) {
                let shift = ctx.shifts[e.image as usize];
                if let Ok(kj) = members.binary_search(&e.j) {
                    if e.j > g {
                        pairs.push((k as u32, kj as u32, shift));
                    }
                } else {
                    outside.push((k as u32, e.j, shift));
                }
            }
        }
        fill(
            paths,
            outside.iter().map(|&(_, j, _)| {
                (
                    self.path_of(p, binaries, j as usize),
                    self.margin(j as usize, t_n, binaries),
                )
            }),
        );
        let events = &mut out.events;
        events.clear();
        let mut dissipated = 0.0;
        let mut dissipated_t = 0.0;
        // Touching state per member pair and per member wall, as local flags (the maps are only
        // read here and rebuilt at the end).
        fill(
            pair_touch,
            pairs.iter().map(|&(la, lb, _)| {
                touching_pair((members[la as usize], members[lb as usize])).is_some()
            }),
        );
        fill(
            wall_touch,
            members.iter().map(|&g| {
                (0..6u8)
                    .filter(|&w| touching_wall((g, w)).is_some())
                    .fold(0u8, |acc, w| acc | (1 << w))
            }),
        );
        // Tangential springs [m] of member pairs (from the lower index) and member walls.
        fill(
            pair_xi,
            pairs.iter().map(|&(la, lb, _)| {
                touching_pair((members[la as usize], members[lb as usize]))
                    .map_or(vec3::ZERO, |c| c.xi)
            }),
        );
        fill(
            wall_xi,
            members.iter().map(|&g| {
                let mut a = [vec3::ZERO; 6];
                for (wi, slot) in a.iter_mut().enumerate() {
                    if let Some(c) = touching_wall((g, wi as u8)) {
                        *slot = c.xi;
                    }
                }
                a
            }),
        );
        // The dashpot as in the soft sphere (`soft::particle_forces`): weighted by the share of
        // the sub-step's kick interval in contact, also on a gap that closes or opened within
        // it, and corrected to the discrete map. With the plain law a cluster's head-on
        // restitution at n_sub = 10 was off by up to 9 % at e = 0.5 and 62 % at e = 0.1 (see
        // `accuracy`). A gap closes by at most twice the members' largest speed per sub-step
        // (their own collisions can speed some up; the outside ones do not touch them).
        let damped = law.zeta > 0.0;
        let v_members = v.iter().map(|&vk| vec3::norm(vk)).fold(0.0, f64::max);
        let band = if damped { 2.0 * h * v_members } else { 0.0 };
        let (dashpot, k_n) = (ctx.dashpot, law.stiffness);
        let eta_scale = |delta: f64, g_n: f64, m_eff: f64| {
            if damped {
                dashpot_weight(delta, g_n, h) * dashpot.factor_for(m_eff, h, k_n)
            } else {
                1.0
            }
        };
        let mut forces = |x: &[Vec3],
                          v: &[Vec3],
                          w: &[Vec3],
                          time: f64,
                          hstep: f64,
                          f: &mut Vec<Vec3>,
                          tq: &mut Vec<Vec3>| {
            f.iter_mut().for_each(|fk| *fk = vec3::ZERO);
            tq.iter_mut().for_each(|t| *t = vec3::ZERO);
            for (q, &(la, lb, shift)) in pairs.iter().enumerate() {
                let (la, lb) = (la as usize, lb as usize);
                let d = vec3::sub(vec3::add(x[lb], shift), x[la]);
                let sigma = radii[la] + radii[lb];
                let dist2 = vec3::norm2(d);
                let touching = dist2 < sigma * sigma;
                let reach = sigma + band;
                if touching || (damped && dist2 < reach * reach) {
                    let dist = dist2.sqrt();
                    let n = vec3::scale(d, 1.0 / dist);
                    let m_eff = effective_mass(masses[la], masses[lb]);
                    let spin =
                        vec3::add(vec3::scale(w[la], radii[la]), vec3::scale(w[lb], radii[lb]));
                    let g = vec3::add(vec3::sub(v[la], v[lb]), vec3::cross(spin, n));
                    let g_n = vec3::dot(g, n);
                    let scale = eta_scale(sigma - dist, g_n, m_eff);
                    let cf = if touching {
                        soft_contact(
                            law,
                            n,
                            sigma - dist,
                            g,
                            m_eff,
                            &mut pair_xi[q],
                            hstep,
                            scale,
                        )
                    } else if scale > 0.0 {
                        gap_dashpot(law, n, g_n, m_eff, hstep, scale)
                    } else {
                        Default::default()
                    };
                    f[la] = vec3::add(f[la], cf.force);
                    f[lb] = vec3::sub(f[lb], cf.force);
                    if friction {
                        let arm = vec3::cross(n, cf.tangential);
                        tq[la] = vec3::axpy(tq[la], radii[la], arm);
                        tq[lb] = vec3::axpy(tq[lb], radii[lb], arm);
                    }
                    dissipated += cf.dissipated_normal;
                    dissipated_t += cf.dissipated_tangential;
                }
                if !touching && pair_xi[q] != vec3::ZERO {
                    // The spring's energy goes with the contact (as in the soft sphere).
                    let n = vec3::scale(d, 1.0 / dist2.sqrt());
                    let spin =
                        vec3::add(vec3::scale(w[la], radii[la]), vec3::scale(w[lb], radii[lb]));
                    let g = vec3::add(vec3::sub(v[la], v[lb]), vec3::cross(spin, n));
                    dissipated_t += spring_release(law, pair_xi[q], g, hstep);
                    pair_xi[q] = vec3::ZERO;
                }
                if touching != pair_touch[q] {
                    pair_touch[q] = touching;
                    let c = ContactChange {
                        particle: members[la],
                        other: Body::Particle(members[lb]),
                        started: touching,
                    };
                    events.push((time, c));
                }
            }
            for k in 0..m {
                // Clear of every wall and touching none: nothing happens at the walls (a
                // wall's spring is zero whenever its contact flag is off).
                if wall_touch[k] == 0
                    && (0..3).all(|a| {
                        !walled[a]
                            || (x[k][a] - radii[k] >= band
                                && lengths[a] - x[k][a] - radii[k] >= band)
                    })
                {
                    continue;
                }
                for axis in (0..3).filter(|&a| walled[a]) {
                    for upper in [false, true] {
                        let wall = Wall {
                            axis: axis as u8,
                            upper,
                        };
                        let widx = wall.index();
                        let bit = 1u8 << widx;
                        let gap = wall.gap(x[k], radii[k], lengths);
                        let touching = gap < 0.0;
                        if touching || (damped && gap < band) {
                            let n = wall.normal();
                            let g = vec3::add(v[k], vec3::cross(vec3::scale(w[k], radii[k]), n));
                            let g_n = vec3::dot(g, n);
                            let scale = eta_scale(-gap, g_n, masses[k]);
                            let xi = &mut wall_xi[k][widx as usize];
                            let cf = if touching {
                                soft_contact(law, n, -gap, g, masses[k], xi, hstep, scale)
                            } else if scale > 0.0 {
                                gap_dashpot(law, n, g_n, masses[k], hstep, scale)
                            } else {
                                Default::default()
                            };
                            f[k] = vec3::add(f[k], cf.force);
                            if friction {
                                let arm = vec3::cross(n, cf.tangential);
                                tq[k] = vec3::axpy(tq[k], radii[k], arm);
                            }
                            dissipated += cf.dissipated_normal;
                            dissipated_t += cf.dissipated_tangential;
                        }
                        let xi = &mut wall_xi[k][widx as usize];
                        if !touching && *xi != vec3::ZERO {
                            let n = wall.normal();
                            let g = vec3::add(v[k], vec3::cross(vec3::scale(w[k], radii[k]), n));
                            dissipated_t += spring_release(law, *xi, g, hstep);
                            *xi = vec3::ZERO;
                        }
                        if touching != (wall_touch[k] & bit != 0) {
                            wall_touch[k] ^= bit;
                            let c = ContactChange {
                                particle: members[k],
                                other: Body::Wall(widx),
                                started: touching,
                            };
                            events.push((time, c));
                        }
                    }
                }
            }
        };
        fill(f, (0..m).map(|_| vec3::ZERO));
        fill(tq, (0..m).map(|_| vec3::ZERO));
        forces(x, v, w, t_n, 0.0, f, tq);
        let mut hits: Vec<u32> = Vec::new();
        // Closure slack of each outside neighbour [m]: a lower bound on its surface gap to its
        // member (minus the margin), lowered every sub-step by how far both can have moved
        // (the members' largest drift, the path's speed bound and any break jump); only when it
        // is used up is the gap measured again, so the test is exact at every sub-step.
        let g_speed = vec3::norm(grav) * ctx.dt;
        fill(slack, outside.iter().map(|_| -1.0));
        fill(
            drift_of_path,
            paths
                .iter()
                .map(|(path, _)| path.reach_bounds(0.0, ctx.dt).0 + g_speed),
        );
        fill(
            jump_of_path,
            paths
                .iter()
                .map(|(path, _)| path.reach_bounds(0.0, ctx.dt).1),
        );
        // (The same products and quotients as evaluated in every half kick before: once per
        // cluster and step instead of a division per member and half kick.)
        fill(kick_v, masses.iter().map(|&mk| 0.5 * h / mk));
        fill(kick_w, inv_i.iter().map(|&ik| 0.5 * h * ik));
        // A half kick of every member (the loops run over equal lengths, without index checks).
        let half_kick = |v: &mut [Vec3], w: &mut [Vec3], f: &[Vec3], tq: &[Vec3]| {
            for ((vk, &kv), fk) in v.iter_mut().zip(kick_v.iter()).zip(f) {
                *vk = vec3::axpy(vec3::axpy(*vk, kv, *fk), 0.5 * h, grav);
            }
            if friction {
                for ((wk, &kw), tk) in w.iter_mut().zip(kick_w.iter()).zip(tq) {
                    *wk = vec3::axpy(*wk, kw, *tk);
                }
            }
        };
        for s in 0..n_sub {
            // Velocity Verlet, kick-drift-kick (spec 6.3): no half-step velocities at hand-over.
            half_kick(v, w, f, tq);
            // How far any member moved [m]: the largest speed's drift bounds every member's
            // (one square root a sub-step instead of one a member; the slack below is a lower
            // bound either way, and the gaps are measured where it runs out).
            let mut v2 = 0.0f64;
            for (xk, vk) in x.iter_mut().zip(v.iter()) {
                *xk = vec3::axpy(*xk, h, *vk);
                v2 = v2.max(vec3::norm2(*vk));
            }
            let moved = h * v2.sqrt();
            let tau = (s + 1) as f64 * h;
            let per_outside = outside
                .iter()
                .zip(slack.iter_mut())
                .zip(drift_of_path.iter().zip(jump_of_path.iter()))
                .zip(paths.iter());
            for (((&(k, j, shift), slack), (&path_drift, &jump)), (path, lam)) in per_outside {
                *slack -= moved + path_drift * h;
                if *slack > 0.0 {
                    continue;
                }
                let xj = vec3::add(path.at(tau), shift);
                let sigma = radii[k as usize] + p.radii[j as usize] + lam;
                let d2 = vec3::norm2(vec3::sub(xj, x[k as usize]));
                if d2 < sigma * sigma {
                    hits.push(j);
                }
                // (less 1e-9 sigma, far above the round-off of the drift sums)
                *slack = d2.sqrt() - sigma * (1.0 + 1e-9) - jump;
            }
            if !hits.is_empty() {
                hits.sort_unstable();
                hits.dedup();
                return Err(hits);
            }
            forces(x, v, w, t_n + tau, h, f, tq);
            half_kick(v, w, f, tq);
        }
        // Contacts open at the end persist into the next step (each key once, in no order).
        fill(
            &mut out.touching_pairs,
            pairs
                .iter()
                .zip(pair_touch.iter())
                .zip(pair_xi.iter())
                .filter(|((_, &t), _)| t)
                .map(|((&(la, lb, _), _), &xi)| {
                    (
                        (members[la as usize], members[lb as usize]),
                        SoftContact { xi },
                    )
                }),
        );
        fill(
            &mut out.touching_walls,
            members
                .iter()
                .zip(wall_touch.iter())
                .zip(wall_xi.iter())
                .flat_map(|((&g, &bits), xis)| {
                    (0..6u8)
                        .filter(move |wi| bits & (1 << wi) != 0)
                        .map(move |wi| {
                            (
                                (g, wi),
                                SoftContact {
                                    xi: xis[wi as usize],
                                },
                            )
                        })
                }),
        );
        fill(&mut out.members, members.iter().copied());
        out.dissipated = dissipated - loss_correction;
        out.dissipated_t = dissipated_t;
        out.absorbed = absorbed;
        Ok(())
    }

    /// Writes the converged clusters' end states: contacts still open persist (SOFT), the other
    /// members are FREE with their exact state and no window (spec 6.5). Clusters are disjoint:
    /// the members' states and window records are written in parallel over fixed groups of
    /// clusters (the freed records return to the pool in cluster order); the soft contacts,
    /// statuses, events and sums follow on one thread in cluster order.
    fn commit_clusters(
        &mut self,
        p: &mut Particles,
        outcomes: &mut Vec<Option<ClusterOutcome>>,
        events: &mut Vec<(f64, ContactChange)>,
    ) {
        // Per group of clusters: the window records freed and the members that were SOFT (whose
        // soft contacts end below). The members' statuses are written here too: FREE, then
        // SOFT for the bodies of the contacts open at the end (the cluster's own members).
        let mut done = std::mem::take(&mut self.buffers.committed_clusters);
        let groups = outcomes.len().div_ceil(CLUSTER_GROUP);
        done.resize_with(groups.max(done.len()), Default::default);
        {
            let xs = par::Shared::new(&mut p.positions);
            let vs = par::Shared::new(&mut p.velocities);
            let ws = par::Shared::new(&mut p.angular_velocities);
            // (For the next step's predictions, as the binaries' changes.)
            let changed = par::Shared::new(&mut self.predictions.changed);
            let slot = par::Shared::new(&mut self.windows.slot);
            let pool = par::Shared::new(&mut self.windows.pool);
            let status = par::Shared::new(&mut self.status);
            let items: Vec<_> = outcomes
                .chunks(CLUSTER_GROUP)
                .zip(done.iter_mut())
                .collect();
            par::for_each(items, |(group, (freed, was_soft))| {
                for o in group.iter().flatten() {
                    for (k, &g) in o.members.iter().enumerate() {
                        let gi = g as usize;
                        // SAFETY (every access here): a particle is a member of one cluster,
                        // and its window record is its own.
                        unsafe {
                            changed.set(gi, changed.get(gi) | NEXT);
                            xs.set(gi, o.x[k]);
                            vs.set(gi, o.v[k]);
                            ws.set(gi, o.w[k]);
                            let r = slot.get(gi);
                            if r != NONE {
                                pool.set(r as usize, Window::CLOSED);
                                slot.set(gi, NONE);
                                freed.push(r);
                            }
                            if status.get(gi) == Status::Soft {
                                was_soft.push(g);
                            }
                            status.set(gi, Status::Free);
                        }
                    }
                    // SAFETY: as above (both bodies of a contact are members of its cluster).
                    for &((a, b), _) in &o.touching_pairs {
                        unsafe {
                            status.set(a as usize, Status::Soft);
                            status.set(b as usize, Status::Soft);
                        }
                    }
                    for &((a, _), _) in &o.touching_walls {
                        unsafe { status.set(a as usize, Status::Soft) };
                    }
                }
            });
        }
        let mut ended = std::mem::take(&mut self.buffers.ended_soft);
        ended.clear();
        for (freed, was_soft) in &mut done[..groups] {
            self.windows.free.append(freed);
            ended.append(was_soft);
        }
        self.buffers.committed_clusters = done;
        let mut pairs = std::mem::take(&mut self.buffers.touching_pairs);
        let mut walls = std::mem::take(&mut self.buffers.touching_walls);
        pairs.clear();
        walls.clear();
        for o in outcomes.drain(..).flatten() {
            self.dissipated += o.dissipated;
            self.dissipated_t += o.dissipated_t;
            self.counters.absorbed_windows += o.absorbed;
            self.counters.clusters += 1;
            self.counters.cluster_particle_steps += o.members.len() as u64;
            self.counters.sub_steps += (o.members.len() * self.n_sub) as u64;
            pairs.extend_from_slice(&o.touching_pairs);
            walls.extend_from_slice(&o.touching_walls);
            events.extend_from_slice(&o.events);
            self.buffers.outcome_pool.push(o);
        }
        // The soft contacts of the members that were SOFT end (only a SOFT particle has any,
        // keyed by its lower index: both bodies of one are in the same cluster), and the ones
        // open at the end persist; clusters are disjoint, so this is what ending and inserting
        // cluster by cluster gives.
        ended.sort_unstable();
        replace_keyed_by(&mut self.soft_pairs, &ended, &mut pairs, 0, u32::MAX);
        replace_keyed_by(&mut self.soft_walls, &ended, &mut walls, 0, u8::MAX);
        self.buffers.ended_soft = ended;
        self.buffers.touching_pairs = pairs;
        self.buffers.touching_walls = walls;
    }
}

/// A set of particles, a bit each, that also gives each member's rank (its place in the
/// ascending list of the members): the word of 64 particles holds the members before it.
/// 16 bytes per 64 particles (250 kB at 10^6), where an index per particle took 4 MB, read at
/// random for both particles of every due pair of the pair pass.
#[derive(Debug, Clone, Default)]
struct RankedSet {
    words: Vec<RankedWord>,
}

#[derive(Debug, Clone, Copy, Default)]
#[repr(C, align(16))]
struct RankedWord {
    bits: u64,
    /// Members in the words before this one.
    below: u32,
}

impl RankedSet {
    /// Makes the set that of the ascending `members` (each below `n`).
    fn fill(&mut self, n: usize, members: &[u32]) {
        self.words.clear();
        self.words.resize(n.div_ceil(64), RankedWord::default());
        for &i in members {
            self.words[i as usize / 64].bits |= 1 << (i % 64);
        }
        let mut below = 0;
        for w in &mut self.words {
            w.below = below;
            below += w.bits.count_ones();
        }
    }

    fn covers(&self, i: usize) -> bool {
        i / 64 < self.words.len()
    }

    fn contains(&self, i: usize) -> bool {
        self.words[i / 64].bits >> (i % 64) & 1 == 1
    }

    /// The rank of `i` if it is a member.
    #[inline]
    fn rank(&self, i: usize) -> Option<usize> {
        let w = self.words[i / 64];
        let bit = 1u64 << (i % 64);
        (w.bits & bit != 0).then(|| w.below as usize + (w.bits & (bit - 1)).count_ones() as usize)
    }

    fn prefetch(&self, i: usize) {
        par::prefetch(&self.words[i / 64]);
    }
}

/// The per-step lists of a hybrid step, kept from one step to the next so that a step does not
/// allocate in proportion to N (only their contents are per step; empty between steps).
#[derive(Debug, Default)]
struct StepBuffers {
    forced: Vec<u32>,
    pp_edges: Vec<(u32, u32, f64, u8)>,
    wall_edges: Vec<(u32, u8, f64)>,
    involved: Vec<u32>,
    comps: Vec<Component>,
    binary_comps: Vec<Component>,
    binaries: Vec<Binary>,
    /// (root, particle) of every cluster particle, for grouping them into clusters.
    grouping: Vec<(u32, u32)>,
    members: Vec<u32>,
    outcomes: Vec<Option<ClusterOutcome>>,
    /// Committed outcomes, whose arrays the next step's clusters fill.
    outcome_pool: Vec<ClusterOutcome>,
    /// The step's clusters (each its particles, ascending; empty between steps), and the
    /// lists of earlier steps' clusters, for the next ones.
    clusters: Vec<Vec<u32>>,
    spare_clusters: Vec<Vec<u32>>,
    /// Per piece of the open windows' list at the end of a step: the ones still open, the end
    /// events and the freed records (empty between steps).
    #[allow(clippy::type_complexity)]
    closed_windows: Vec<(Vec<u32>, Vec<(f64, ContactChange)>, Vec<u32>)>,
    /// Per group of committed clusters: the window records freed and the members that were
    /// SOFT (empty between steps).
    committed_clusters: Vec<(Vec<u32>, Vec<u32>)>,
    /// Per piece of the list of opened windows: the ones open at the start of the step (empty
    /// between steps).
    open_windows: Vec<Vec<u32>>,
    /// Working arrays of each group of clusters integrated together.
    cluster_scratches: Vec<ClusterScratch>,
    /// The pair pass's outcome lists, one set per particle chunk (grown from empty in every
    /// chunk and step they were a ninth of a step's allocations: 92.9k -> 82.7k mallocs over
    /// 215 steps at 4000 particles, callgrind).
    graph_chunks: Vec<GraphChunk>,
    /// The wall tests of each particle chunk (as `graph_chunks`).
    wall_due: Vec<Vec<(u32, u8)>>,
    /// The SOFT particles of the pair pass, ascending.
    soft_specials: Vec<u32>,
    /// One bit per particle, for the sets made by `ascending_set` (all zero between its uses).
    bits: Vec<u64>,
    /// The open windows and a step's openings, before their union.
    added_windows: Vec<u32>,
    /// The cluster members that were SOFT, and the soft contacts open at the end of the
    /// clusters, for the update of the soft contacts.
    ended_soft: Vec<u32>,
    touching_pairs: Vec<((u32, u32), SoftContact)>,
    touching_walls: Vec<((u32, u8), SoftContact)>,
}

impl Clone for StepBuffers {
    /// Buffers hold nothing between steps: a clone starts empty.
    fn clone(&self) -> Self {
        StepBuffers::default()
    }
}

/// Clusters per work item of a round of cluster integrations (a fixed grouping, so that the
/// work and its results do not depend on the thread count).
const CLUSTER_GROUP: usize = 4;

/// Working arrays of a cluster integration, kept from one cluster to the next so that a
/// cluster allocates only what its outcome carries away.
#[derive(Debug, Clone, Default)]
struct ClusterScratch {
    masses: Vec<f64>,
    radii: Vec<f64>,
    inv_i: Vec<f64>,
    pairs: Vec<(u32, u32, Vec3)>,
    outside: Vec<(u32, u32, Vec3)>,
    paths: Vec<(Path, f64)>,
    pair_touch: Vec<bool>,
    wall_touch: Vec<u8>,
    pair_xi: Vec<Vec3>,
    wall_xi: Vec<[Vec3; 6]>,
    f: Vec<Vec3>,
    tq: Vec<Vec3>,
    slack: Vec<f64>,
    drift_of_path: Vec<f64>,
    jump_of_path: Vec<f64>,
    /// Per member: the half kicks' velocity change per unit force [s/kg] and spin change per
    /// unit torque [s/(kg m^2)], fixed over the step.
    kick_v: Vec<f64>,
    kick_w: Vec<f64>,
    /// The contacts open at the start of the cluster's step, sorted by key.
    touch_pairs: Vec<((u32, u32), SoftContact)>,
    touch_walls: Vec<((u32, u8), SoftContact)>,
    /// Outcomes of earlier steps, whose arrays the next clusters of this group fill (topped up
    /// before every round from `StepBuffers::outcome_pool`): a step allocates nothing per
    /// cluster once warm (at 1e5 particles the clusters' arrays and maps were over half of a
    /// step's 4857 allocations).
    shells: Vec<ClusterOutcome>,
    /// The group's results of a round, in cluster order (its clusters' indices).
    done: Vec<(usize, std::result::Result<ClusterOutcome, Vec<u32>>)>,
}

/// Sorts `v` by key, and of equal keys keeps the last one pushed (what inserting them in turn
/// into a map would keep).
fn sort_keep_last<K: Ord + Copy, V: Copy>(v: &mut Vec<(K, V)>) {
    v.sort_by_key(|e| e.0);
    let mut kept = 0;
    for k in 0..v.len() {
        if kept > 0 && v[kept - 1].0 == v[k].0 {
            v[kept - 1] = v[k];
        } else {
            v[kept] = v[k];
            kept += 1;
        }
    }
    v.truncate(kept);
}

/// Replaces the contents of `v` with `items`, keeping its allocation.
fn fill<T>(v: &mut Vec<T>, items: impl Iterator<Item = T>) {
    v.clear();
    v.extend(items);
}

/// The result of integrating one cluster over a step, not yet committed. Its arrays are reused
/// from step to step (see `ClusterScratch::shells`).
#[derive(Debug, Clone, Default)]
struct ClusterOutcome {
    members: Vec<u32>,
    x: Vec<Vec3>,
    v: Vec<Vec3>,
    w: Vec<Vec3>,
    /// The contacts open at the end, each key once, in no particular order.
    touching_pairs: Vec<((u32, u32), SoftContact)>,
    touching_walls: Vec<((u32, u8), SoftContact)>,
    /// Energy dissipated in the cluster minus the loss already booked for absorbed windows [J]
    /// (normal dashpot), and by the tangential dashpot and slip [J].
    dissipated: f64,
    dissipated_t: f64,
    absorbed: u64,
    events: Vec<(f64, ContactChange)>,
}

/// Removes the soft contacts keyed by particle `g` first (`lo..=hi`: every second key).
fn remove_keyed_by<K: Ord + Copy, V>(map: &mut BTreeMap<(u32, K), V>, g: u32, lo: K, hi: K) {
    // One key at a time (a particle has a few): no list of the keys to allocate.
    while let Some(key) = map.range((g, lo)..=(g, hi)).next().map(|(k, _)| *k) {
        map.remove(&key);
    }
}

/// Removes the soft contacts keyed by the particles of `ended` (ascending) first (`lo..=hi`:
/// every second key), then inserts `add` (drained), as removing them particle by particle and
/// inserting them one by one would. When the change is a good part of the map, the map is
/// rebuilt in one pass (at 10^6 particles the one-by-one updates were about 2 ms of a 60 ms
/// step on two threads).
fn replace_keyed_by<K: Ord + Copy, V>(
    map: &mut BTreeMap<(u32, K), V>,
    ended: &[u32],
    add: &mut Vec<((u32, K), V)>,
    lo: K,
    hi: K,
) {
    let rebuild = 8 * (ended.len() + add.len()) >= map.len();
    replace_keyed_by_with(map, ended, add, lo, hi, rebuild);
}

/// [`replace_keyed_by`], one by one or (`rebuild`) in one pass.
fn replace_keyed_by_with<K: Ord + Copy, V>(
    map: &mut BTreeMap<(u32, K), V>,
    ended: &[u32],
    add: &mut Vec<((u32, K), V)>,
    lo: K,
    hi: K,
    rebuild: bool,
) {
    if !rebuild {
        for &g in ended {
            remove_keyed_by(map, g, lo, hi);
        }
        map.extend(add.drain(..));
        return;
    }
    // Two ascending runs, the kept contacts then the added ones: `collect` sorts them stably
    // (a merge of the runs) and of equal keys keeps the last, as an insertion would.
    let kept = std::mem::take(map)
        .into_iter()
        .filter(|(k, _)| ended.binary_search(&k.0).is_err());
    add.sort_unstable_by_key(|a| a.0);
    *map = kept.chain(add.drain(..)).collect();
}

/// For each cut (ascending particle indices), the number of items of `list` (ascending by
/// `key`) whose particle lies below it: the places where the list splits at the cuts, found in
/// one walk instead of a binary search per cut (3907 cuts at 10^6 particles).
fn cuts_of_sorted<T>(list: &[T], key: impl Fn(&T) -> u32, cuts: &[usize]) -> Vec<usize> {
    let mut k = 0;
    cuts.iter()
        .map(|&c| {
            while k < list.len() && (key(&list[k]) as usize) < c {
                k += 1;
            }
            k
        })
        .collect()
}

/// Writes the distinct `items` (particle indices below `n`) into `out`, ascending, by a bitmap
/// (`bits`: all zero before and after): a pass over the items and n/64 words instead of a sort.
fn ascending_set(
    bits: &mut Vec<u64>,
    n: usize,
    items: impl IntoIterator<Item = u32>,
    out: &mut Vec<u32>,
) {
    bits.resize(n.div_ceil(64), 0);
    for i in items {
        bits[i as usize / 64] |= 1u64 << (i % 64);
    }
    out.clear();
    for (k, word) in bits.iter_mut().enumerate() {
        let mut b = std::mem::take(word);
        while b != 0 {
            out.push((k * 64) as u32 + b.trailing_zeros());
            b &= b - 1;
        }
    }
}

/// Makes the ascending `list` the ascending union of itself and the ascending `add` (each value
/// once; neither may repeat one), in place: merged from the back into the room at the end, then
/// moved down over the room the shared values left.
fn merge_sorted_union(list: &mut Vec<u32>, add: &[u32]) {
    let (mut i, mut j) = (list.len(), add.len());
    list.resize(i + j, 0);
    let mut w = list.len();
    // The merged values are list[w..]; list[..i] still waits, and w - i >= j throughout.
    while j > 0 {
        w -= 1;
        if i > 0 && list[i - 1] > add[j - 1] {
            i -= 1;
            list[w] = list[i];
        } else {
            if i > 0 && list[i - 1] == add[j - 1] {
                i -= 1;
            }
            j -= 1;
            list[w] = add[j];
        }
    }
    if w > i {
        let end = list.len();
        list.copy_within(w..end, i);
        list.truncate(i + end - w);
    }
}

/// Whether a step whose clusters hold `members` of the `n` particles is dense: handed to the
/// soft-sphere fallback before its clusters are integrated, whatever the running share that
/// otherwise decides (see `Simulation`). Most particles would take such a step in cluster
/// sub-steps, each dearer than a plain soft sub-step (closure tests against the paths outside,
/// on the hybrid's list, which holds every pair within four steps of the fastest motion), and
/// closure restarts integrate a merged cluster again: in a fast dense gas (2000 particles at up to
/// 10 m/s, 1.5 collisions a particle-step, 884 list entries a particle) the first step's
/// clusters held 1739 particles, grew by 93 restarts and took 3.4 s, a fallback step about
/// 2 ms. A few members (a three-body collision in a small system) are not a dense state: at
/// least `DENSE_MIN_MEMBERS`.
fn dense_step(members: usize, n: usize) -> bool {
    members >= DENSE_MIN_MEMBERS && members as f64 > DENSE_SHARE * n as f64
}

/// Share of particles in a step's clusters above which the step is dense (see `dense_step`).
pub const DENSE_SHARE: f64 = 0.5;
/// Fewest cluster members of a dense step (see `dense_step`).
pub const DENSE_MIN_MEMBERS: usize = 64;

fn is_binary(c: &Component) -> bool {
    !c.forced
        && ((c.particles == 2 && c.predicted_pp == 1 && c.walls == 0)
            || (c.particles == 1 && c.walls == 1 && c.predicted_pp == 0))
}

/// Minimum-image difference on periodic axes.
fn min_image(mut d: Vec3, domain: &Domain) -> Vec3 {
    if let Some(l) = domain.lengths {
        for k in 0..3 {
            if domain.periodic[k] {
                d[k] -= l[k] * (d[k] / l[k]).round();
            }
        }
    }
    d
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// `steps_to_contact` as the obvious early returns give it (its branch-free form must
    /// agree bit for bit).
    fn steps_to_contact_branching(r: Vec3, w: Vec3, sigma: f64, dt: f64) -> u32 {
        let s = sigma * (1.0 + PREDICT_INFLATE);
        let c = vec3::norm2(r) - s * s;
        if c <= 0.0 {
            return 1;
        }
        let b = vec3::dot(r, w);
        if b >= 0.0 {
            return u32::MAX;
        }
        let a = vec3::norm2(w);
        let disc = b * b - a * c;
        if disc < 0.0 {
            return u32::MAX;
        }
        let m = c / (-b + disc.sqrt()) / dt * (1.0 - 1e-9);
        if m >= u32::MAX as f64 / 2.0 {
            u32::MAX / 2
        } else {
            (m as u32).max(1)
        }
    }

    proptest! {
        /// The line prediction without branches gives what the early returns give: for pairs
        /// apart, touching and overlapping, approaching, receding and passing, slow enough to
        /// take more than 2^31 steps, and for non-finite values.
        #[test]
        fn steps_to_contact_equals_its_branching_form(
            r in proptest::array::uniform3(-3e-3f64..3e-3),
            w in proptest::array::uniform3(-2.0f64..2.0),
            slow in 0u32..4,
            special in 0u32..8,
        ) {
            let (sigma, dt) = (1e-3, 1e-5);
            // Every fourth case much slower (predictions far beyond u32 steps), some with a
            // zero or non-finite velocity or position.
            let w = if slow == 0 { vec3::scale(w, 1e-9) } else { w };
            let (r, w) = match special {
                0 => (r, [0.0; 3]),
                1 => ([f64::NAN, r[1], r[2]], w),
                2 => (r, [w[0], f64::INFINITY, w[2]]),
                _ => (r, w),
            };
            prop_assert_eq!(
                steps_to_contact(r, w, sigma, dt),
                steps_to_contact_branching(r, w, sigma, dt)
            );
        }

        /// The bitmap's set is the sorted, deduplicated list of the items.
        #[test]
        fn ascending_set_is_the_sorted_dedup(
            n in 1usize..300,
            items in proptest::collection::vec(0u32..300, 0..200),
        ) {
            let items: Vec<u32> = items.into_iter().filter(|&i| (i as usize) < n).collect();
            let mut bits = Vec::new();
            let mut out = vec![7, 7];
            ascending_set(&mut bits, n, items.iter().copied(), &mut out);
            let mut expected = items.clone();
            expected.sort_unstable();
            expected.dedup();
            prop_assert_eq!(out, expected);
            // The bitmap is left all zero for the next use.
            prop_assert!(bits.iter().all(|&w| w == 0));
        }

        #[test]
        fn ranked_set_ranks_are_places_in_the_ascending_members(
            n in 1usize..400,
            items in proptest::collection::vec(0u32..400, 0..200),
            again in proptest::collection::vec(0u32..400, 0..50),
            // (A second fill of the same set: nothing of the first may remain.)
        ) {
            let mut set = RankedSet::default();
            for items in [items, again] {
                let mut members: Vec<u32> =
                    items.into_iter().filter(|&i| (i as usize) < n).collect();
                members.sort_unstable();
                members.dedup();
                set.fill(n, &members);
                for i in 0..n {
                    let place = members.binary_search(&(i as u32)).ok();
                    prop_assert_eq!(set.rank(i), place);
                    prop_assert_eq!(set.contains(i), place.is_some());
                }
            }
        }

        /// The merge gives the sorted union, as inserting each new value at its place did.
        #[test]
        fn merge_is_the_sorted_union(
            list in proptest::collection::btree_set(0u32..200, 0..40),
            add in proptest::collection::btree_set(0u32..200, 0..20),
        ) {
            let add: Vec<u32> = add.difference(&list).copied().collect();
            let mut merged: Vec<u32> = list.iter().copied().collect();
            merge_sorted_union(&mut merged, &add);
            let mut inserted: Vec<u32> = list.iter().copied().collect();
            for &q in &add {
                let pos = inserted.partition_point(|&x| x < q);
                inserted.insert(pos, q);
            }
            prop_assert_eq!(merged, inserted);
        }

        /// The soft-contact update gives, one by one and rebuilt, what removing every contact
        /// keyed by an ended particle and then inserting the added ones gives.
        #[test]
        fn soft_contact_update_is_removal_then_insertion(
            map in proptest::collection::btree_map((0u32..30, 0u32..30), 0u32..1000, 0..60),
            ended in proptest::collection::btree_set(0u32..30, 0..10),
            add in proptest::collection::btree_map((0u32..30, 0u32..30), 1000u32..2000, 0..20),
        ) {
            let ended: Vec<u32> = ended.into_iter().collect();
            let mut expected = map.clone();
            expected.retain(|k, _| !ended.contains(&k.0));
            expected.extend(add.iter().map(|(&k, &v)| (k, v)));
            for rebuild in [false, true] {
                let mut got = map.clone();
                // In the order the clusters give them: not sorted.
                let mut add: Vec<((u32, u32), u32)> = add.iter().rev().map(|(&k, &v)| (k, v)).collect();
                replace_keyed_by_with(&mut got, &ended, &mut add, 0, u32::MAX, rebuild);
                prop_assert_eq!(&got, &expected);
                prop_assert!(add.is_empty());
            }
        }

        /// The union merge gives the sorted union of two ascending lists that may share values.
        #[test]
        fn union_merge_is_the_sorted_union(
            list in proptest::collection::btree_set(0u32..200, 0..40),
            add in proptest::collection::btree_set(0u32..200, 0..40),
        ) {
            let mut merged: Vec<u32> = list.iter().copied().collect();
            let add: Vec<u32> = add.iter().copied().collect();
            merge_sorted_union(&mut merged, &add);
            let mut expected: Vec<u32> = list.iter().copied().chain(add.iter().copied()).collect();
            expected.sort_unstable();
            expected.dedup();
            prop_assert_eq!(merged, expected);
        }
    }
}
