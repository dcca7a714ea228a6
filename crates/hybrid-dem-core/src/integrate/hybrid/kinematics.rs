//! Free flight and contact times on the stored lines and virtual paths of a step: the paths of
//! particles relative to t_n (free flight under uniform gravity, or a binary's virtual path),
//! swept contact times of pairs and walls (spec E14-E16) and the line predictions of when a pair
//! must be tested again.

use super::*;

/// The path of a particle over the current step, relative to t_n: free flight, or the virtual
/// path of a binary (pre-collision flight until `t_break`, then the post-collision flight).
///
/// Each piece is `x + v t + g t^2 / 2` with the same uniform gravity `g` for every particle, so
/// the motion of one particle relative to another stays linear on each piece (E14 unchanged,
/// spec section 7): `x0, v1` are the pre-collision piece, `x2, v2` the post-collision piece
/// extrapolated to t = 0 (for a pair binary the two meet at `t_break`; for a wall binary under
/// gravity they are apart by at most g t_w^2 / 2, which its margin covers).
#[derive(Debug, Clone, Copy)]
pub(super) struct Path {
    pub(super) x0: Vec3,
    pub(super) v1: Vec3,
    pub(super) t_break: f64,
    pub(super) x2: Vec3,
    pub(super) v2: Vec3,
    pub(super) g: Vec3,
}

impl Path {
    pub(super) fn line(x0: Vec3, v: Vec3, g: Vec3) -> Path {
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
    pub(super) fn at(&self, t: f64) -> Vec3 {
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
    pub(super) fn reach_bounds(&self, t0: f64, t1: f64) -> (f64, f64) {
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
    pub(super) fn post(&self, t: f64) -> (Vec3, Vec3) {
        (
            fall(self.x2, self.v2, self.g, t),
            vec3::axpy(self.v2, t, self.g),
        )
    }
}

/// Free flight under uniform gravity: `x + v t + g t^2 / 2` [m].
#[inline]
pub(super) fn fall(x: Vec3, v: Vec3, g: Vec3, t: f64) -> Vec3 {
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
pub(super) fn wall_time(gap: f64, vn: f64, a: f64) -> Option<f64> {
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
pub(super) const TOUCH: f64 = 1e-12;

/// First time in `[t0, t1)` at which `|r + w t| = sigma` while approaching (E14-E15, in the
/// cancellation-free form); `t0` if the pair already overlaps at `t0`, or touches and approaches.
#[inline]
pub(super) fn contact_time(r: Vec3, w: Vec3, sigma: f64, t0: f64, t1: f64) -> Option<f64> {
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
pub(super) fn may_touch(r: Vec3, w: Vec3, sigma: f64, dt: f64) -> bool {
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
pub(super) fn path_contact(
    a: &Path,
    b: &Path,
    d: Vec3,
    sigma: f64,
    t0: f64,
    t1: f64,
) -> Option<f64> {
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
pub(super) fn path_wall_contact(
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

/// Relative inflation of sigma for the line predictions (see [`Predictions`]).
pub(super) const PREDICT_INFLATE: f64 = 1e-7;

/// Steps from now until the first step in which two lines can come within `sigma` (at least
/// 1: this step was tested), or `u32::MAX` when they never do (E14-E15 on the unbounded line).
#[inline]
pub(super) fn steps_to_contact(r: Vec3, w: Vec3, sigma: f64, dt: f64) -> u32 {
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

/// Minimum-image difference on periodic axes.
pub(super) fn min_image(mut d: Vec3, domain: &Domain) -> Vec3 {
    if let Some(l) = domain.lengths {
        for k in 0..3 {
            if domain.periodic[k] {
                d[k] -= l[k] * (d[k] / l[k]).round();
            }
        }
    }
    d
}
