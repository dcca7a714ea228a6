//! Minimal 3-vector arithmetic on `[f64; 3]`.
//!
//! Positions and velocities are stored as `[f64; 3]` so that an `(N, 3)` array is one C-contiguous
//! float64 block for NumPy. Every operation here is written so that negating an input negates the
//! output *exactly* in IEEE arithmetic, so a pair kernel gives the same (negated) result whichever
//! particle of the pair evaluates it.

pub type Vec3 = [f64; 3];

#[inline(always)]
pub fn add(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

#[inline(always)]
pub fn sub(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

#[inline(always)]
pub fn scale(a: Vec3, s: f64) -> Vec3 {
    [a[0] * s, a[1] * s, a[2] * s]
}

/// `a + s b`.
#[inline(always)]
pub fn axpy(a: Vec3, s: f64, b: Vec3) -> Vec3 {
    [a[0] + s * b[0], a[1] + s * b[1], a[2] + s * b[2]]
}

#[inline(always)]
pub fn dot(a: Vec3, b: Vec3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

#[inline(always)]
pub fn cross(a: Vec3, b: Vec3) -> Vec3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

#[inline(always)]
pub fn norm2(a: Vec3) -> f64 {
    dot(a, a)
}

#[inline(always)]
pub fn norm(a: Vec3) -> f64 {
    dot(a, a).sqrt()
}

#[inline(always)]
pub fn neg(a: Vec3) -> Vec3 {
    [-a[0], -a[1], -a[2]]
}

#[inline(always)]
pub fn is_finite(a: Vec3) -> bool {
    a[0].is_finite() && a[1].is_finite() && a[2].is_finite()
}

pub const ZERO: Vec3 = [0.0; 3];

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn negation_symmetry_is_exact() {
        let a = [0.1234567, -2.5e-3, 7.77];
        let b = [-1.0 / 3.0, 0.2, 1e-9];
        assert_eq!(cross(neg(a), neg(b)), cross(a, b));
        assert_eq!(cross(a, neg(b)), neg(cross(a, b)));
        assert_eq!(dot(neg(a), neg(b)), dot(a, b));
        assert_eq!(sub(b, a), neg(sub(a, b)));
    }
}
