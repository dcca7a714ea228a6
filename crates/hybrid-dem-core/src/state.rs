//! Particle state as a structure of arrays.
//!
//! Vectors are `[f64; 3]`, so `positions` is one C-contiguous `(N, 3)` float64 block. Every
//! particle has a stable `id` apart from its storage index, so storage may be reordered for
//! locality without changing what the user sees.

use crate::error::{check, Error, Result};
use crate::vec3::Vec3;
use std::f64::consts::PI;

#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Particles {
    /// Stable particle ids (the index in the user's input arrays).
    pub ids: Vec<u64>,
    /// Centre positions [m].
    pub positions: Vec<Vec3>,
    /// Translational velocities [m/s].
    pub velocities: Vec<Vec3>,
    /// Angular velocities [rad/s].
    pub angular_velocities: Vec<Vec3>,
    /// Radii R [m].
    pub radii: Vec<f64>,
    /// Masses m = rho (4/3) pi R^3 [kg].
    pub masses: Vec<f64>,
    /// 1/m [1/kg].
    pub inv_masses: Vec<f64>,
    /// 1/I with I = (2/5) m R^2 (solid sphere) [1/(kg m^2)].
    pub inv_inertias: Vec<f64>,
    /// Periodic images crossed since the start, per axis, so unwrapped = x + images L.
    pub images: Vec<[i32; 3]>,
}

/// `v[k] = v_old[perm[k]]` for every k, in place by following the permutation's cycles (no
/// copy of `v`: a copy per array, freed again, is what fragments the heap at 10^6 particles).
/// `done` is scratch (one flag per entry). Arrays of another length are left alone.
pub fn permute_in_place<T: Copy>(v: &mut [T], perm: &[u32], done: &mut Vec<bool>) {
    if v.len() != perm.len() {
        return;
    }
    done.clear();
    done.resize(v.len(), false);
    for start in 0..v.len() {
        if done[start] {
            continue;
        }
        let first = v[start];
        let mut k = start;
        loop {
            done[k] = true;
            let src = perm[k] as usize;
            if src == start {
                v[k] = first;
                break;
            }
            v[k] = v[src];
            k = src;
        }
    }
}

impl Particles {
    /// Asks the cache for every array's entry of particle i ahead of its use (a hint, see
    /// [`crate::par::prefetch`]), for passes over scattered particles.
    #[inline(always)]
    pub fn prefetch(&self, i: usize) {
        use crate::par::{prefetch, prefetch_ends};
        prefetch_ends(&self.positions[i]);
        prefetch_ends(&self.velocities[i]);
        prefetch_ends(&self.angular_velocities[i]);
        prefetch(&self.radii[i]);
        prefetch(&self.masses[i]);
        prefetch(&self.inv_masses[i]);
        prefetch(&self.inv_inertias[i]);
    }

    /// Builds solid spheres from radii [m] and densities [kg/m^3], validating every value.
    pub fn new(
        positions: Vec<Vec3>,
        velocities: Vec<Vec3>,
        radii: Vec<f64>,
        densities: Vec<f64>,
    ) -> Result<Self> {
        let n = positions.len();
        if n == 0 {
            return Err(Error::config(
                "positions",
                "0 particles",
                "need n >= 1 particles",
            ));
        }
        for (name, len) in [
            ("velocities", velocities.len()),
            ("radius", radii.len()),
            ("density", densities.len()),
        ] {
            if len != n {
                return Err(Error::config(
                    name,
                    format!("length {len}"),
                    format!("must have one entry per particle ({n})"),
                ));
            }
        }
        for i in 0..n {
            for k in 0..3 {
                if !positions[i][k].is_finite() {
                    return Err(Error::config(
                        format!("positions[{i}][{k}]"),
                        positions[i][k],
                        "must be finite [m]",
                    ));
                }
                if !velocities[i][k].is_finite() {
                    return Err(Error::config(
                        format!("velocities[{i}][{k}]"),
                        velocities[i][k],
                        "must be finite [m/s]",
                    ));
                }
            }
            // The names are formatted only for a value that fails (formatted for every
            // particle, they were 0.5 % of a 300-step run at 4000 particles).
            if !(radii[i].is_finite() && radii[i] > 0.0) {
                check(&format!("radius[{i}]"), radii[i]).positive("m")?;
            }
            if !(densities[i].is_finite() && densities[i] > 0.0) {
                check(&format!("density[{i}]"), densities[i]).positive("kg/m^3")?;
            }
        }
        let masses: Vec<f64> = radii
            .iter()
            .zip(&densities)
            .map(|(&r, &rho)| rho * 4.0 / 3.0 * PI * r * r * r)
            .collect();
        let inv_masses = masses.iter().map(|m| 1.0 / m).collect();
        let inv_inertias = masses
            .iter()
            .zip(&radii)
            .map(|(&m, &r)| 1.0 / (0.4 * m * r * r))
            .collect();
        Ok(Particles {
            ids: (0..n as u64).collect(),
            angular_velocities: vec![[0.0; 3]; n],
            images: vec![[0; 3]; n],
            positions,
            velocities,
            radii,
            masses,
            inv_masses,
            inv_inertias,
        })
    }

    #[inline]
    pub fn len(&self) -> usize {
        self.positions.len()
    }

    #[inline]
    pub fn is_empty(&self) -> bool {
        self.positions.is_empty()
    }

    pub fn max_radius(&self) -> f64 {
        self.radii.iter().cloned().fold(0.0, f64::max)
    }

    /// Moment of inertia I_i [kg m^2].
    #[inline]
    pub fn inertia(&self, i: usize) -> f64 {
        1.0 / self.inv_inertias[i]
    }

    /// Position of particle `i` with its periodic images undone, `x + images L` [m], for box
    /// lengths `lengths` [m] (any value on axes that are not periodic, whose images stay 0).
    #[inline]
    pub fn unwrapped(&self, i: usize, lengths: Vec3) -> Vec3 {
        let (x, img) = (self.positions[i], self.images[i]);
        [0, 1, 2].map(|k| x[k] + img[k] as f64 * lengths[k])
    }

    /// Moves particle `perm[k]` to storage index k for every k (`perm` a permutation of the
    /// storage indices); ids travel with their particles.
    pub fn permute(&mut self, perm: &[u32]) {
        // The arrays are independent: two groups of about equal bytes side by side.
        let (a, b) = (&mut Vec::new(), &mut Vec::new());
        crate::par::join(
            || {
                permute_in_place(&mut self.positions, perm, a);
                permute_in_place(&mut self.velocities, perm, a);
                permute_in_place(&mut self.ids, perm, a);
            },
            || {
                permute_in_place(&mut self.angular_velocities, perm, b);
                permute_in_place(&mut self.radii, perm, b);
                permute_in_place(&mut self.masses, perm, b);
                permute_in_place(&mut self.inv_masses, perm, b);
                permute_in_place(&mut self.inv_inertias, perm, b);
                permute_in_place(&mut self.images, perm, b);
            },
        );
    }

    /// The values of a per-particle array `v` (in storage order) in id order: entry k is that
    /// of the particle with id k. Ids are always a permutation of 0..n.
    pub fn by_id<T: Copy + Default>(&self, v: &[T]) -> Vec<T> {
        let mut out = vec![T::default(); v.len()];
        for (x, &id) in v.iter().zip(&self.ids) {
            out[id as usize] = *x;
        }
        out
    }

    /// Total linear momentum [kg m/s], summed in index order (deterministic).
    pub fn momentum(&self) -> Vec3 {
        let mut p = [0.0; 3];
        for (m, v) in self.masses.iter().zip(&self.velocities) {
            for k in 0..3 {
                p[k] += m * v[k];
            }
        }
        p
    }
}
