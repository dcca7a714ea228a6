//! Initial states: random non-overlapping packings at solids fractions up to about 0.58, their
//! equilibration, Gaussian velocity fields, and the paper's bounding-box case (spec section 9).
//!
//! Random sequential addition saturates near phi = 0.38 in 3D (Torquato, Uche & Stillinger,
//! PRE 74, 061308, 2006), so the packing follows the spec's recipe 9.3:
//!
//! 1. uniform random centres, overlaps ignored;
//! 2. overlap removal by Jacobi projection at a diameter inflated by `1 + EPS`: every pair closer
//!    than that is pushed apart by half its overlap along its axis (the pushes on one particle
//!    averaged), until every residual overlap is below `EPS sigma / 2`, which leaves a true gap of
//!    at least `EPS sigma / 2` between every pair; near jamming (phi above about 0.55), where
//!    that converges slowly, it continues with FIRE after `JACOBI_ITER` iterations, and a
//!    packing that jams is refused;
//! 3. hard-sphere Monte-Carlo displacement sweeps at the diameter `sigma (1 + EPS/2)`, which keep
//!    that gap, to remove the excess of near-contacts that step 2 leaves (without it the early
//!    collision rate is about twice the equilibrium one and MBCs are over-represented, spec 9.3).
//!    The sweeps are checkerboard-parallel: cells at least one interaction range wide, an even
//!    number of them per axis, a random grid offset per sweep; cells of one of the 8 colours are
//!    independent and run in parallel, each with its own random stream derived from
//!    (seed, sweep, cell), so the result does not depend on the thread count.
//!
//! Velocities (spec 9.1): each Cartesian component ~ N(0, (v_max/2)^2), redrawn while beyond
//! +-v_max, then the mean velocity is removed.

use crate::domain::Domain;
use crate::error::{check, Error, Result};
use crate::neighbor::NeighborList;
use crate::par;
use crate::vec3::{self, Vec3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use rand_pcg::Pcg64Mcg;
use serde::Serialize;
use std::f64::consts::PI;

/// Relative inflation of the diameter during overlap removal [-].
pub const EPS: f64 = 0.01;
/// Largest solids fraction the packer accepts [-] (random close packing is near 0.64).
pub const MAX_SOLIDS_FRACTION: f64 = 0.6;

/// How the packing was made, for the record.
#[derive(Debug, Clone, PartialEq, Serialize, Default)]
pub struct PackingReport {
    /// Overlap-removal iterations until no overlap remained (Jacobi projection, then FIRE).
    pub projection_iterations: usize,
    /// Of those, the FIRE iterations (0 when the Jacobi projection converged within its cap of
    /// 5000 iterations, as it does up to phi of about 0.55).
    pub fire_iterations: usize,
    /// Monte-Carlo sweeps (one trial move per particle each).
    pub mc_sweeps: usize,
    /// Acceptance ratio of the last sweeps [-].
    pub mc_acceptance: f64,
    /// Final maximum trial displacement [m].
    pub mc_step: f64,
    /// Smallest surface gap over the mean diameter [-] (> 0: no overlaps).
    pub min_gap_over_diameter: f64,
    /// Pairs with surface gap below 2 % of their contact distance (at the Monte-Carlo hard-core
    /// diameter), over the number expected in an equilibrium hard-sphere fluid with the
    /// Carnahan-Starling contact value [-]; about 1 when equilibrated (monodisperse estimate),
    /// about 5 straight after overlap removal at phi = 0.4.
    pub near_contact_excess: f64,
}

/// How diameters spread between `diameter` and `size_ratio * diameter`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum SizeDistribution {
    /// Diameters evenly spread (by number) over [d, r d].
    #[default]
    Uniform,
    /// Half the particles (by number) of diameter d, half of r d.
    Bidisperse,
}

impl SizeDistribution {
    pub fn parse(s: &str) -> Result<Self> {
        match s {
            "uniform" => Ok(SizeDistribution::Uniform),
            "bidisperse" => Ok(SizeDistribution::Bidisperse),
            _ => Err(Error::config(
                "size_distribution",
                format!("{s:?}"),
                "must be \"uniform\" or \"bidisperse\"",
            )),
        }
    }
}

/// The paper's test problem (spec 9.1): spheres with random velocities in a cubic box holding the
/// solids fraction phi, six walls (or periodic axes); monodisperse (the paper) unless
/// `size_ratio > 1`, edge `L = (sum pi d_i^3 / (6 phi))^(1/3)`.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BoundingBox {
    /// Number of particles [-], >= 1.
    pub n: usize,
    /// Solids fraction phi [-], in (0, 0.6].
    pub solids_fraction: f64,
    /// Normal restitution e [-], in (0, 1].
    pub restitution: f64,
    /// Normal stiffness k_n [N/m].
    pub stiffness: f64,
    /// Particle diameter d [m].
    pub diameter: f64,
    /// Particle density rho [kg/m^3].
    pub density: f64,
    /// Velocity cap v_max [m/s]; components have standard deviation v_max / 2.
    pub max_velocity: f64,
    /// Seed of the packing (and of the velocities unless `velocity_seed` is set).
    pub seed: u64,
    /// Seed of the velocities; `None` = `seed`.
    pub velocity_seed: Option<u64>,
    /// Coulomb friction mu [-] (the paper: 0).
    pub friction: f64,
    /// Periodic axes instead of walls (the paper: all walled).
    pub periodic: [bool; 3],
    /// Hard-sphere Monte-Carlo sweeps that equilibrate the structure.
    pub equilibration_sweeps: usize,
    /// Largest over smallest diameter [-], in [1, 10]; 1 = monodisperse (the paper).
    pub size_ratio: f64,
    /// Spread of the diameters between `diameter` and `size_ratio * diameter`.
    pub size_distribution: SizeDistribution,
}

impl Default for BoundingBox {
    fn default() -> Self {
        BoundingBox {
            n: 4000,
            solids_fraction: 0.4,
            restitution: 1.0,
            stiffness: 2e4,
            diameter: 3e-3,
            density: 2500.0,
            max_velocity: 0.15,
            seed: 1,
            velocity_seed: None,
            friction: 0.0,
            periodic: [false; 3],
            equilibration_sweeps: DEFAULT_SWEEPS,
            size_ratio: 1.0,
            size_distribution: SizeDistribution::Uniform,
        }
    }
}

/// Default upper limit of equilibration sweeps; they stop earlier once the near-contact excess
/// (see [`PackingReport`]) is below [`TARGET_EXCESS`].
pub const DEFAULT_SWEEPS: usize = 1000;
/// Near-contact excess at which the structure counts as equilibrated [-].
pub const TARGET_EXCESS: f64 = 1.1;
/// Sweeps between two checks of the near-contact excess.
const CHECK_EVERY: usize = 50;

/// A generated initial state.
#[derive(Debug, Clone, PartialEq)]
pub struct Case {
    pub positions: Vec<Vec3>,
    pub velocities: Vec<Vec3>,
    /// Radius of each particle [m].
    pub radii: Vec<f64>,
    /// Density of each particle [kg/m^3].
    pub densities: Vec<f64>,
    pub domain: Domain,
    pub restitution: f64,
    pub stiffness: f64,
    pub friction: f64,
    pub packing: PackingReport,
}

impl BoundingBox {
    /// Diameter of each particle [m], in index order (the packing then places them at random).
    pub fn diameters(&self) -> Vec<f64> {
        let (d, r, n) = (self.diameter, self.size_ratio, self.n);
        (0..n)
            .map(|i| match self.size_distribution {
                _ if r == 1.0 => d,
                SizeDistribution::Uniform if n == 1 => d,
                SizeDistribution::Uniform => d * (1.0 + (r - 1.0) * i as f64 / (n - 1) as f64),
                SizeDistribution::Bidisperse => {
                    if i % 2 == 0 {
                        d
                    } else {
                        r * d
                    }
                }
            })
            .collect()
    }

    /// Box edge L = (sum pi d_i^3 / (6 phi))^(1/3) [m]; (n pi d^3 / (6 phi))^(1/3) when
    /// monodisperse.
    pub fn box_length(&self) -> f64 {
        let volume: f64 = if self.size_ratio == 1.0 {
            self.n as f64 * PI * self.diameter.powi(3) / 6.0
        } else {
            self.diameters().iter().map(|d| PI * d.powi(3) / 6.0).sum()
        };
        (volume / self.solids_fraction).cbrt()
    }

    /// Checks every parameter; called before any work.
    pub fn validate(&self) -> Result<()> {
        if self.n < 1 {
            return Err(Error::config("n", self.n, "must be >= 1"));
        }
        check("solids_fraction", self.solids_fraction).in_half_open(0.0, MAX_SOLIDS_FRACTION)?;
        check("restitution", self.restitution).in_half_open(0.0, 1.0)?;
        check("stiffness", self.stiffness).positive("N/m")?;
        check("diameter", self.diameter).positive("m")?;
        check("density", self.density).positive("kg/m^3")?;
        check("max_velocity", self.max_velocity).non_negative("m/s")?;
        check("friction", self.friction).non_negative("(dimensionless)")?;
        check("size_ratio", self.size_ratio).finite()?;
        if !(1.0..=10.0).contains(&self.size_ratio) {
            return Err(Error::config(
                "size_ratio",
                self.size_ratio,
                "valid range is [1, 10] (largest / smallest diameter)",
            ));
        }
        // A closed box too small for its spheres cannot be packed: said before any work, with
        // the box in diameters (the packing would only report that it jammed). Centres of
        // spheres of diameter d lie in a cube of edge a = L - d; two of them at least d apart
        // need its diagonal, a sqrt(3) >= d, and three or more need a sqrt(2) >= d (the most
        // points of mutual distance d in a cube of edge below d / sqrt(2) is two).
        let l = self.box_length();
        let (d_min, d_max) = (self.diameter, self.diameter * self.size_ratio);
        if self.periodic.iter().all(|&p| !p) {
            let a = l - d_min;
            let fits = match self.n {
                1 => l >= d_max,
                2 => a * 3f64.sqrt() >= d_min && l >= d_max,
                _ => a * 2f64.sqrt() >= d_min && l >= d_max,
            };
            if !fits {
                return Err(Error::config(
                    "solids_fraction",
                    self.solids_fraction,
                    format!(
                        "{} spheres of diameter {d_min:.3e} m{} do not fit without overlap in \
                         the closed box of edge {l:.3e} m ({:.2} diameters) that this fraction \
                         gives for n = {}; use a lower solids_fraction or more particles",
                        self.n,
                        if d_max > d_min {
                            format!(" (up to {d_max:.3e} m)")
                        } else {
                            String::new()
                        },
                        l / d_min,
                        self.n
                    ),
                ));
            }
        }
        if self.periodic.iter().any(|&p| p)
            && self.box_length() < 5.0 * self.diameter * self.size_ratio
        {
            return Err(Error::config(
                "n",
                self.n,
                format!(
                    "a periodic box needs an edge of at least 5 largest diameters; this one is \
                     {:.2} of them",
                    self.box_length() / (self.diameter * self.size_ratio)
                ),
            ));
        }
        Ok(())
    }

    /// Generates the packing and the velocities.
    pub fn generate(&self) -> Result<Case> {
        self.validate()?;
        let l = self.box_length();
        let domain = Domain::new(Some([l; 3]), self.periodic)?;
        let radii: Vec<f64> = self.diameters().iter().map(|d| 0.5 * d).collect();
        let (positions, packing) =
            random_packing(&radii, &domain, self.seed, self.equilibration_sweeps)?;
        // Neighbours in space become neighbours in memory: the engine's pair passes then read
        // mostly cached data (faster at large N).
        let order = spatial_order(&positions, self.diameter * self.size_ratio);
        let positions: Vec<Vec3> = order.iter().map(|&k| positions[k as usize]).collect();
        let radii: Vec<f64> = order.iter().map(|&k| radii[k as usize]).collect();
        let velocities = gaussian_velocities(
            self.n,
            self.max_velocity,
            self.velocity_seed.unwrap_or(self.seed),
        );
        Ok(Case {
            positions,
            velocities,
            densities: vec![self.density; self.n],
            radii,
            domain,
            restitution: self.restitution,
            stiffness: self.stiffness,
            friction: self.friction,
            packing,
        })
    }
}

/// Spreads the low 21 bits of `v` to every third bit (Morton encoding).
fn spread3(v: u64) -> u64 {
    let mut x = v & 0x1f_ffff;
    x = (x | x << 32) & 0x001f_0000_0000_ffff;
    x = (x | x << 16) & 0x001f_0000_ff00_00ff;
    x = (x | x << 8) & 0x100f_00f0_0f00_f00f;
    x = (x | x << 4) & 0x10c3_0c30_c30c_30c3;
    x = (x | x << 2) & 0x1249_2492_4924_9249;
    x
}

/// The order of `positions` along a Morton (Z-order) curve over cells of edge `cell` [m]; ties
/// keep the input order, so the result is deterministic.
pub fn spatial_order(positions: &[Vec3], cell: f64) -> Vec<u32> {
    let lo = positions.iter().fold([f64::INFINITY; 3], |m, x| {
        [m[0].min(x[0]), m[1].min(x[1]), m[2].min(x[2])]
    });
    let key = |x: &Vec3| {
        let c = |k: usize| (((x[k] - lo[k]) / cell).max(0.0) as u64).min(0x1f_ffff);
        spread3(c(0)) | spread3(c(1)) << 1 | spread3(c(2)) << 2
    };
    // Keys (in place, no second copy at the peak memory of a re-sort) and sort in parallel:
    // every item is distinct (its index), so the unstable sort of any thread count gives the
    // same order.
    let cuts = par::chunk_cuts(positions.len());
    let mut order: Vec<(u64, u32)> = vec![(0, 0); positions.len()];
    let parts: Vec<_> = par::split_at_cuts(&mut order, &cuts)
        .into_iter()
        .zip(cuts.windows(2))
        .collect();
    par::for_each(parts, |(out, c)| {
        for (o, i) in out.iter_mut().zip(c[0]..c[1]) {
            *o = (key(&positions[i]), i as u32);
        }
    });
    par::sort_unstable_by(&mut order, |a, b| a.cmp(b));
    order.into_iter().map(|(_, i)| i).collect()
}

/// SplitMix64 finaliser: decorrelates seeds derived from (seed, sweep, cell).
fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

fn stream(seed: u64, a: u64, b: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(mix(mix(mix(seed) ^ a) ^ b))
}

/// A cheap portable stream for one Monte-Carlo cell and pass (seeded per cell, so cheap seeding
/// matters more than period).
fn cell_stream(seed: u64, a: u64, b: u64) -> Pcg64Mcg {
    Pcg64Mcg::new((mix(mix(mix(seed) ^ a) ^ b) as u128) << 64 | mix(b ^ 0x5bd1e995) as u128 | 1)
}

/// Velocities with each component ~ N(0, (v_max/2)^2), redrawn beyond +-v_max, mean removed
/// (spec 9.1) [m/s].
pub fn gaussian_velocities(n: usize, max_velocity: f64, seed: u64) -> Vec<Vec3> {
    let mut rng = stream(seed, 0x7665_6c6f, 0);
    let sigma = 0.5 * max_velocity;
    let mut v: Vec<Vec3> = (0..n)
        .map(|_| {
            let mut c = [0.0; 3];
            for x in c.iter_mut() {
                loop {
                    let z: f64 = StandardNormal.sample(&mut rng);
                    *x = sigma * z;
                    if x.abs() <= max_velocity {
                        break;
                    }
                }
            }
            c
        })
        .collect();
    if n > 1 {
        let mut mean = [0.0; 3];
        for c in &v {
            mean = vec3::add(mean, *c);
        }
        mean = vec3::scale(mean, 1.0 / n as f64);
        for c in v.iter_mut() {
            *c = vec3::sub(*c, mean);
        }
    }
    v
}

/// A random non-overlapping packing of spheres with the given radii in a box, equilibrated by
/// `sweeps` hard-sphere Monte-Carlo sweeps (module docs). Positions [m].
pub fn random_packing(
    radii: &[f64],
    domain: &Domain,
    seed: u64,
    sweeps: usize,
) -> Result<(Vec<Vec3>, PackingReport)> {
    let l = domain
        .lengths
        .ok_or_else(|| Error::config("box", "None", "a packing needs a box"))?;
    let n = radii.len();
    let volume: f64 = radii.iter().map(|r| 4.0 / 3.0 * PI * r * r * r).sum();
    let phi = volume / (l[0] * l[1] * l[2]);
    // (The fraction recomputed from the radii and the box may exceed the one asked for by
    // round-off.)
    if phi > MAX_SOLIDS_FRACTION * (1.0 + 1e-12) {
        return Err(Error::config(
            "solids_fraction",
            phi,
            format!("valid range is (0, {MAX_SOLIDS_FRACTION}]"),
        ));
    }
    let r_max = radii.iter().cloned().fold(0.0, f64::max);
    for k in 0..3 {
        if l[k] <= 2.0 * r_max * (1.0 + EPS) {
            return Err(Error::config(
                format!("box[{k}]"),
                l[k],
                format!(
                    "must be longer than one particle diameter ({:.3e} m)",
                    2.0 * r_max
                ),
            ));
        }
    }
    let inflated: Vec<f64> = radii.iter().map(|r| r * (1.0 + EPS)).collect();
    let mut rng = stream(seed, 0x706f_7369, 0);
    let mut x: Vec<Vec3> = inflated
        .iter()
        .map(|&r| {
            let mut p = [0.0; 3];
            for k in 0..3 {
                p[k] = if domain.periodic[k] {
                    rng.random::<f64>() * l[k]
                } else {
                    r + rng.random::<f64>() * (l[k] - 2.0 * r)
                };
            }
            p
        })
        .collect();
    let mut report = PackingReport::default();
    if n > 1 {
        remove_overlaps(&mut x, &inflated, domain, radii, phi, &mut report)?;
        let mc_radii: Vec<f64> = radii.iter().map(|r| r * (1.0 + 0.5 * EPS)).collect();
        monte_carlo(&mut x, &mc_radii, domain, seed, sweeps, &mut report);
    }
    let (min_gap, excess) = gap_statistics(&x, radii, domain);
    report.min_gap_over_diameter = min_gap;
    report.near_contact_excess = excess;
    Ok((x, report))
}

/// Jacobi iterations of the overlap removal after which it continues with FIRE (see
/// [`remove_overlaps`]); packings that converge sooner (phi up to about 0.55) are untouched by
/// it.
const JACOBI_ITER: usize = 5_000;
/// Cap on the overlap removal's iterations, Jacobi and FIRE together.
const MAX_ITER: usize = 100_000;
/// FIRE iterations within which the worst overlap must shrink by a tenth (see
/// [`remove_overlaps`]).
const STALL_ITER: usize = 5_000;

/// FIRE's constants (Bitzek, Koskinen, Gähler, Moseler & Gumbsch, PRL 97, 170201, 2006), in
/// the time unit of the overlap energy `sum delta^2 / 2` with unit masses: the first and the
/// largest step (below the stability limit 2 / omega_max = 0.41, omega_max^2 <= 2 z by
/// Gershgorin for z <= 12 contacts of unit stiffness), the steps of downhill motion before it
/// speeds up, the growth and cut of the step, the start and the decay of the mixing.
const FIRE_DT0: f64 = 0.05;
const FIRE_DT_MAX: f64 = 0.25;
const FIRE_N_MIN: u32 = 5;
const FIRE_INC: f64 = 1.1;
const FIRE_DEC: f64 = 0.5;
const FIRE_ALPHA0: f64 = 0.1;
const FIRE_F_ALPHA: f64 = 0.99;

/// Overlap removal (module docs, step 2) of a packing at solids fraction `phi` [-]; records the
/// iterations used (Jacobi and FIRE) in `report`.
///
/// Jacobi projection: every particle moves by the mean of half its overlaps, along their axes.
/// Near jamming (phi above about 0.55) that converges slowly (96 439 iterations at phi = 0.58),
/// so after [`JACOBI_ITER`] iterations the removal continues with FIRE, a damped descent of the
/// overlap energy with inertia that converges in far fewer (`report.fire_iterations`).
///
/// The passes run over the particles in Morton order of their first positions, with the
/// neighbour list's rows copied in that order and their partners renumbered: the reads of the
/// partners' positions then stay near each other in memory instead of scattering over arrays
/// larger than the caches (at 1e6 particles the pass took half of the generation). Each
/// particle's pushes are still added in the order of its list row, so the result is the same
/// bit for bit as a pass in index order.
fn remove_overlaps(
    x: &mut [Vec3],
    inflated: &[f64],
    domain: &Domain,
    radii: &[f64],
    phi: f64,
    report: &mut PackingReport,
) -> Result<()> {
    let l = domain.lengths.expect("box");
    let n = x.len();
    let shifts = domain.image_shifts();
    let mean_d = 2.0 * radii.iter().sum::<f64>() / radii.len() as f64;
    let tolerance = 0.5 * EPS * 2.0 * radii.iter().cloned().fold(f64::INFINITY, f64::min);
    let skin = 0.3 * mean_d;
    // Storage slot s holds particle ids[s]; particle i sits in slot slot_of[i].
    let ids = spatial_order(x, mean_d);
    let mut slot_of = vec![0u32; n];
    for (s, &i) in ids.iter().enumerate() {
        slot_of[i as usize] = s as u32;
    }
    let mut xs: Vec<Vec3> = ids.iter().map(|&i| x[i as usize]).collect();
    let rs: Vec<f64> = ids.iter().map(|&i| inflated[i as usize]).collect();
    let mut reference = xs.clone();
    // The list's rows in slot order: partners as (slot, image).
    let mut row_start = vec![0u32; n + 1];
    let mut rows: Vec<(u32, u8)> = Vec::new();
    // Per slot: the Jacobi displacement [m], or FIRE's force (the sum of the overlaps along
    // their axes) [m].
    let mut disp = vec![[0.0; 3]; n];
    let cuts = par::chunk_cuts(n);
    // FIRE's state: velocities, step, mixing, downhill steps so far.
    let mut fire_v: Vec<Vec3> = Vec::new();
    let (mut dt, mut alpha, mut downhill) = (FIRE_DT0, FIRE_ALPHA0, 0u32);
    // The smallest worst overlap [m] of the FIRE iterations, and its value at the last check.
    let (mut best, mut best_before) = (f64::INFINITY, f64::INFINITY);
    let jammed = |iter: usize, worst: f64| {
        Error::config(
            "solids_fraction",
            format!("{phi:.4}"),
            format!(
                "the random packing jammed: overlap removal left overlaps of {:.1} % of a \
                 diameter after {iter} iterations; use a lower solids fraction (0.58 is \
                 reached at N = 4000 with walls, not always in smaller boxes; 0.6 is not)",
                100.0 * worst / mean_d
            ),
        )
    };
    for iter in 0..MAX_ITER {
        wrap(&mut xs, domain);
        let half = 0.5 * skin;
        let moved = xs
            .iter()
            .zip(&reference)
            .map(|(a, b)| vec3::norm2(vec3::sub(*a, *b)))
            .fold(0.0, f64::max);
        if iter == 0 || moved > half * half {
            // A fresh list, dropped once its rows are copied (the copy replaces it at the
            // peak of memory).
            rows = Vec::new();
            scatter(x, &xs, &ids);
            let mut list = NeighborList::new(skin);
            list.build(x, inflated, domain, &shifts, false);
            reference.copy_from_slice(&xs);
            rows.reserve_exact(list.start[n] as usize);
            for (s, &i) in ids.iter().enumerate() {
                rows.extend(
                    list.of(i as usize)
                        .iter()
                        .map(|e| (slot_of[e.j as usize], e.image)),
                );
                row_start[s + 1] = rows.len() as u32;
            }
        }
        let jacobi = iter < JACOBI_ITER;
        let (xr, rows, row_start, ids) = (&xs, &rows, &row_start, &ids);
        let items: Vec<_> = par::split_at_cuts(&mut disp, &cuts)
            .into_iter()
            .zip(cuts.windows(2))
            .collect();
        let worst = par::map(items, |(out, c)| {
            let mut worst = 0.0f64;
            for (o, s) in out.iter_mut().zip(c[0]..c[1]) {
                let mut push = [0.0; 3];
                let mut count = 0u32;
                for &(t, image) in &rows[row_start[s] as usize..row_start[s + 1] as usize] {
                    let t = t as usize;
                    let d = vec3::sub(xr[s], vec3::add(xr[t], shifts[image as usize]));
                    let sigma = rs[s] + rs[t];
                    let dist2 = vec3::norm2(d);
                    if dist2 < sigma * sigma {
                        let dist = dist2.sqrt();
                        let overlap = sigma - dist;
                        worst = worst.max(overlap);
                        // Coincident centres: push along a direction fixed by the indices.
                        let axis = if dist > 0.0 {
                            vec3::scale(d, 1.0 / dist)
                        } else if ids[s] < ids[t] {
                            [1.0, 0.0, 0.0]
                        } else {
                            [-1.0, 0.0, 0.0]
                        };
                        let share = if jacobi { 0.5 * overlap } else { overlap };
                        push = vec3::axpy(push, share, axis);
                        count += 1;
                    }
                }
                *o = if count > 0 && jacobi {
                    vec3::scale(push, 1.0 / count as f64)
                } else {
                    push
                };
            }
            worst
        })
        .into_iter()
        .fold(0.0f64, f64::max);
        if worst < tolerance {
            scatter(x, &xs, ids);
            report.projection_iterations = iter;
            report.fire_iterations = iter.saturating_sub(JACOBI_ITER);
            return Ok(());
        }
        if !jacobi {
            // A jammed packing (a local minimum of the overlap energy with overlaps left) stops
            // the descent: refused once the worst overlap has not shrunk by a tenth within
            // STALL_ITER iterations, instead of running to the cap.
            best = best.min(worst);
            if (iter - JACOBI_ITER) % STALL_ITER == 0 {
                if best > 0.9 * best_before {
                    return Err(jammed(iter, best));
                }
                best_before = best;
            }
        }
        if jacobi {
            for ((p, d), &r) in xs.iter_mut().zip(&disp).zip(&rs) {
                for k in 0..3 {
                    let mut v = p[k] + d[k];
                    if !domain.periodic[k] {
                        v = v.clamp(r, l[k] - r);
                    }
                    p[k] = v;
                }
            }
            continue;
        }
        // FIRE (the "FIRE 2.0" order of Guénolé et al., Comput. Mater. Sci. 175, 109584,
        // 2020): judge the last motion by the power F.v, then a semi-implicit Euler step
        // with the velocity mixed towards the force. The sums are taken per fixed chunk and
        // added in chunk order, so they do not depend on the thread count.
        if fire_v.is_empty() {
            fire_v = vec![[0.0; 3]; n];
        }
        let sums = |f: &(dyn Fn(usize) -> f64 + Sync)| -> f64 {
            par::map(cuts.windows(2).collect(), |c| {
                (c[0]..c[1]).map(f).sum::<f64>()
            })
            .into_iter()
            .sum()
        };
        let (force, vel) = (&disp, &fire_v);
        let power = sums(&|s| vec3::dot(force[s], vel[s]));
        // (Zero power: at rest, as at the start; not a reason to slow down.)
        if power >= 0.0 {
            downhill += 1;
            if downhill > FIRE_N_MIN {
                dt = (dt * FIRE_INC).min(FIRE_DT_MAX);
                alpha *= FIRE_F_ALPHA;
            }
        } else {
            downhill = 0;
            dt *= FIRE_DEC;
            alpha = FIRE_ALPHA0;
            fire_v.iter_mut().for_each(|v| *v = [0.0; 3]);
        }
        for (v, f) in fire_v.iter_mut().zip(&disp) {
            *v = vec3::axpy(*v, dt, *f);
        }
        let (force, vel) = (&disp, &fire_v);
        let v_norm = sums(&|s| vec3::norm2(vel[s])).sqrt();
        let f_norm = sums(&|s| vec3::norm2(force[s])).sqrt();
        let mix = if f_norm > 0.0 {
            alpha * v_norm / f_norm
        } else {
            0.0
        };
        for (((p, v), f), &r) in xs.iter_mut().zip(&mut fire_v).zip(&disp).zip(&rs) {
            *v = vec3::axpy(vec3::scale(*v, 1.0 - alpha), mix, *f);
            for k in 0..3 {
                let mut q = p[k] + dt * v[k];
                if !domain.periodic[k] && !(r..=l[k] - r).contains(&q) {
                    // Held by the wall: the motion into it stops.
                    q = q.clamp(r, l[k] - r);
                    v[k] = 0.0;
                }
                p[k] = q;
            }
        }
    }
    Err(jammed(MAX_ITER, best))
}

fn wrap(x: &mut [Vec3], domain: &Domain) {
    if let Some(l) = domain.lengths {
        for p in x.iter_mut() {
            for k in 0..3 {
                if domain.periodic[k] {
                    p[k] = p[k].rem_euclid(l[k]);
                    if p[k] >= l[k] {
                        p[k] = 0.0;
                    }
                }
            }
        }
    }
}

/// `x[ids[k]] = from[k]` for every k.
fn scatter(x: &mut [Vec3], from: &[Vec3], ids: &[u32]) {
    for (p, &i) in from.iter().zip(ids) {
        x[i as usize] = *p;
    }
}

/// The neighbouring cells on one axis of the Monte-Carlo grid, which wraps (the grid's offset
/// moves particles near one end into the last cell even on a walled axis).
struct AxisCells {
    /// Per cell: the distinct cells next to it, itself first (1 to 3).
    rows: Vec<([usize; 3], usize)>,
    /// Per cell: the same cells as runs of consecutive indices `[a, b)` (1 or 2).
    runs: Vec<([(usize, usize); 2], usize)>,
}

impl AxisCells {
    fn new(dim: usize) -> Self {
        let mut rows = Vec::with_capacity(dim);
        let mut runs = Vec::with_capacity(dim);
        for c in 0..dim {
            let mut v = [c, (c + dim - 1) % dim, (c + 1) % dim];
            let mut n = 1;
            for k in 1..3 {
                if !v[..n].contains(&v[k]) {
                    v[n] = v[k];
                    n += 1;
                }
            }
            rows.push((v, n));
            let mut sorted = v[..n].to_vec();
            sorted.sort_unstable();
            let mut r = [(0, 0); 2];
            let mut m = 0;
            for q in sorted {
                if m > 0 && r[m - 1].1 == q {
                    r[m - 1].1 = q + 1;
                } else {
                    r[m] = (q, q + 1);
                    m += 1;
                }
            }
            runs.push((r, m));
        }
        AxisCells { rows, runs }
    }
    fn rows(&self, c: usize) -> &[usize] {
        let (v, n) = &self.rows[c];
        &v[..*n]
    }
    fn runs(&self, c: usize) -> &[(usize, usize)] {
        let (r, m) = &self.runs[c];
        &r[..*m]
    }
}

/// Hard-sphere Monte Carlo with checkerboard-parallel cells (module docs, step 3).
fn monte_carlo(
    x: &mut [Vec3],
    radii: &[f64],
    domain: &Domain,
    seed: u64,
    sweeps: usize,
    report: &mut PackingReport,
) {
    let l = domain.lengths.expect("box");
    let n = x.len();
    let r_max = radii.iter().cloned().fold(0.0, f64::max);
    let r_min = radii.iter().cloned().fold(f64::INFINITY, f64::min);
    let range = 2.0 * r_max;
    let mut dims = [1usize; 3];
    let mut width = [0.0; 3];
    for k in 0..3 {
        let mut c = (l[k] / range).floor() as usize;
        if c % 2 == 1 {
            c -= 1;
        }
        dims[k] = c.max(1);
        width[k] = l[k] / dims[k] as f64;
    }
    let n_cells = dims[0] * dims[1] * dims[2];
    let mut step = 0.1 * r_min;
    let mut sorted = vec![[0.0; 3]; n];
    let mut sorted_r = vec![0.0; n];
    let mut order = vec![0u32; n];
    // The particles in the slot order of the last sweep, with their indices: from one sweep to
    // the next the cells change little, so the counting sort reads and writes nearly in
    // sequence instead of scattering over arrays larger than the caches.
    let mut work_x = x.to_vec();
    let mut work_r = radii.to_vec();
    let mut work_id: Vec<u32> = (0..n as u32).collect();
    let mut cells = vec![0u32; n];
    let mut cell_start = vec![0u32; n_cells + 1];
    let mut accepted_recent = 0u64;
    let mut trials_recent = 0u64;
    // Cells of each of the 8 checkerboard colours (parity per axis).
    let colors: Vec<Vec<usize>> = (0..8usize)
        .map(|color| {
            let par_k = [color & 1, (color >> 1) & 1, (color >> 2) & 1];
            (0..n_cells)
                .filter(|&c| {
                    let cc = [
                        c % dims[0],
                        (c / dims[0]) % dims[1],
                        c / (dims[0] * dims[1]),
                    ];
                    (0..3).all(|k| cc[k] % 2 == par_k[k])
                })
                .collect()
        })
        .collect();
    let tables = dims.map(AxisCells::new);
    // (One test per candidate pair instead of one per axis where no axis is periodic.)
    let any_periodic = domain.periodic.iter().any(|&p| p);
    let mut done = 0;
    for sweep in 0..sweeps {
        let mut rng = stream(seed, 0x6d63_6f66, sweep as u64);
        let offset: Vec3 = [0, 1, 2].map(|k| rng.random::<f64>() * width[k]);
        // The cell of a position, numbered x fastest.
        let cell_of = |p: &Vec3| -> usize {
            let (mut index, mut stride) = (0, 1);
            for k in 0..3 {
                // `(p - offset) mod L` for p in [0, L) and an offset in [0, L): the same value
                // as `rem_euclid` without its call to the maths library.
                debug_assert!((0.0..l[k]).contains(&p[k]));
                let mut u = p[k] - offset[k];
                if u < 0.0 {
                    u += l[k];
                }
                index += ((u / width[k]) as usize).min(dims[k] - 1) * stride;
                stride *= dims[k];
            }
            index
        };
        // Counting sort by cell.
        cell_start.fill(0);
        for (c, p) in cells.iter_mut().zip(&work_x) {
            *c = cell_of(p) as u32;
        }
        for &c in &cells {
            cell_start[c as usize + 1] += 1;
        }
        for c in 0..n_cells {
            cell_start[c + 1] += cell_start[c];
        }
        let mut fill = cell_start.clone();
        for (w, &c) in cells.iter().enumerate() {
            let slot = fill[c as usize] as usize;
            order[slot] = work_id[w];
            sorted[slot] = work_x[w];
            sorted_r[slot] = work_r[w];
            fill[c as usize] += 1;
        }
        // Within a cell by particle index, as the trial moves pick slots (a cell holds about
        // one particle: insertion sort).
        for c in 0..n_cells {
            let (lo, hi) = (cell_start[c] as usize, cell_start[c + 1] as usize);
            for a in lo + 1..hi {
                let mut b = a;
                while b > lo && order[b - 1] > order[b] {
                    order.swap(b - 1, b);
                    sorted.swap(b - 1, b);
                    sorted_r.swap(b - 1, b);
                    b -= 1;
                }
            }
        }
        // During a colour pass every task writes only the entries of its own cell and reads
        // only its own cell and the 26 neighbouring ones, which have other colours (an even
        // number of cells per axis, or one) and are not written during that pass.
        let shared = par::Shared::new(&mut sorted);
        let (starts, rs) = (&cell_start, &sorted_r);
        let mut accepted = 0u64;
        let mut trials = 0u64;
        for (color, active) in colors.iter().enumerate() {
            let counts = par::map(active.clone(), |c| {
                let (lo, hi) = (starts[c] as usize, starts[c + 1] as usize);
                if lo == hi {
                    return (0u64, 0u64);
                }
                let mut rng = cell_stream(seed, sweep as u64, (color * n_cells + c) as u64 + 1);
                // The slots of this cell and its neighbours: per row of cells along x (y, z
                // fixed), the neighbouring cells are one run of slots, or two where the row
                // wraps; this cell's row first, where an overlap is likeliest (a rejected trial
                // stops at the first one; the order of the scan does not change the outcome).
                let mut runs = [(0usize, 0usize); 18];
                let mut n_runs = 0;
                let (cx, cy, cz) = (
                    c % dims[0],
                    (c / dims[0]) % dims[1],
                    c / (dims[0] * dims[1]),
                );
                for &qz in tables[2].rows(cz) {
                    for &qy in tables[1].rows(cy) {
                        let row = dims[0] * (qy + dims[1] * qz);
                        for &(a, b) in tables[0].runs(cx) {
                            let (lo, hi) = (starts[row + a] as usize, starts[row + b] as usize);
                            runs[n_runs] = (lo, hi);
                            n_runs += (lo < hi) as usize;
                        }
                    }
                }
                let runs = &runs[..n_runs];
                let mut acc = 0u64;
                let m = (hi - lo) as u64;
                for _ in 0..m {
                    let s = lo + rng.random_range(0..hi - lo);
                    // SAFETY: s is in this task's cell (see `shared`).
                    let old = unsafe { shared.get(s) };
                    let r = rs[s];
                    let mut new = old;
                    for k in 0..3 {
                        new[k] += step * (2.0 * rng.random::<f64>() - 1.0);
                        if domain.periodic[k] {
                            new[k] = new[k].rem_euclid(l[k]);
                            if new[k] >= l[k] {
                                new[k] = 0.0;
                            }
                        }
                    }
                    if (0..3).any(|k| !domain.periodic[k] && (new[k] < r || new[k] > l[k] - r)) {
                        continue;
                    }
                    if cell_of(&new) != c {
                        continue;
                    }
                    let mut free = true;
                    'scan: for &(lo, hi) in runs {
                        for t in lo..hi {
                            if t == s {
                                continue;
                            }
                            // SAFETY: t is in this cell or a neighbouring one (contract).
                            let p = unsafe { shared.get(t) };
                            let sigma = r + rs[t];
                            // A shifted cell may straddle the periodic boundary: the minimum
                            // image rather than a per-cell shift (L >= 2 range holds).
                            let mut d2 = 0.0;
                            for k in 0..3 {
                                let mut d = p[k] - new[k];
                                if any_periodic && domain.periodic[k] {
                                    d -= l[k] * (d / l[k]).round();
                                }
                                d2 += d * d;
                            }
                            if d2 < sigma * sigma {
                                free = false;
                                break 'scan;
                            }
                        }
                    }
                    if free {
                        // SAFETY: s is in this task's cell.
                        unsafe { shared.set(s, new) };
                        acc += 1;
                    }
                }
                (acc, m)
            });
            for (a, t) in counts {
                accepted += a;
                trials += t;
            }
        }
        std::mem::swap(&mut work_x, &mut sorted);
        std::mem::swap(&mut work_r, &mut sorted_r);
        std::mem::swap(&mut work_id, &mut order);
        accepted_recent += accepted;
        trials_recent += trials;
        // Tune the step towards 30-50 % acceptance every 10 sweeps (integer counts: deterministic).
        if (sweep + 1) % 10 == 0 && trials_recent > 0 {
            let a = accepted_recent as f64 / trials_recent as f64;
            report.mc_acceptance = a;
            if a < 0.3 {
                step *= 0.8;
            } else if a > 0.5 {
                step = (step * 1.25).min(0.5 * r_min);
            }
            accepted_recent = 0;
            trials_recent = 0;
        }
        done = sweep + 1;
        // Stop once the near-contact excess has relaxed to its equilibrium value.
        if done % CHECK_EVERY == 0 {
            scatter(x, &work_x, &work_id);
            if near_contact_excess(x, radii, domain) < TARGET_EXCESS {
                break;
            }
        }
    }
    scatter(x, &work_x, &work_id);
    report.mc_sweeps = done;
    report.mc_step = step;
}

/// Relative width of the shell of near contacts [-].
const SHELL: f64 = 0.02;

/// Pairs in the shell `[sigma, sigma (1 + SHELL)]` of the given (hard-core) radii, over the
/// number expected in an equilibrium hard-sphere fluid: `N/2 * 24 phi SHELL chi_CS(phi)` with
/// the Carnahan-Starling contact value `chi = (1 - phi/2)/(1 - phi)^3` (monodisperse estimate).
fn near_contact_excess(x: &[Vec3], radii: &[f64], domain: &Domain) -> f64 {
    let volume: f64 = radii.iter().map(|r| 4.0 / 3.0 * PI * r * r * r).sum();
    let phi = volume / domain.volume().expect("box");
    let near = pair_gaps(x, radii, domain, SHELL)
        .iter()
        .filter(|&&(gap, sigma)| gap < SHELL * sigma)
        .count();
    let chi = (1.0 - 0.5 * phi) / (1.0 - phi).powi(3);
    near as f64 / (0.5 * x.len() as f64 * 24.0 * phi * SHELL * chi)
}

/// (surface gap [m], contact distance [m]) of every pair closer than `shell` contact distances.
fn pair_gaps(x: &[Vec3], radii: &[f64], domain: &Domain, shell: f64) -> Vec<(f64, f64)> {
    let r_max = radii.iter().cloned().fold(0.0, f64::max);
    let mut list = NeighborList::new(shell * 2.0 * r_max);
    let shifts = domain.image_shifts();
    list.build(x, radii, domain, &shifts, false);
    let mut out = Vec::new();
    for i in 0..x.len() {
        for e in list.of(i) {
            let j = e.j as usize;
            if j > i {
                let sigma = radii[i] + radii[j];
                let dist = vec3::norm(vec3::sub(vec3::add(x[j], shifts[e.image as usize]), x[i]));
                out.push((dist - sigma, sigma));
            }
        }
    }
    out
}

/// Smallest gap over the mean diameter, and the near-contact excess at the MC diameter.
fn gap_statistics(x: &[Vec3], radii: &[f64], domain: &Domain) -> (f64, f64) {
    if x.len() < 2 {
        return (f64::INFINITY, 0.0);
    }
    let mean_d = 2.0 * radii.iter().sum::<f64>() / x.len() as f64;
    let min_gap = pair_gaps(x, radii, domain, SHELL)
        .iter()
        .map(|&(gap, _)| gap)
        .fold(f64::INFINITY, f64::min);
    let mc_radii: Vec<f64> = radii.iter().map(|r| r * (1.0 + 0.5 * EPS)).collect();
    (min_gap / mean_d, near_contact_excess(x, &mc_radii, domain))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spatial_order_is_a_permutation_along_a_z_curve() {
        let pts: Vec<Vec3> = (0..512)
            .map(|k| [(k % 8) as f64, ((k / 8) % 8) as f64, (k / 64) as f64])
            .rev()
            .collect();
        let order = spatial_order(&pts, 1.0);
        let mut seen = order.clone();
        seen.sort_unstable();
        assert!(seen.iter().enumerate().all(|(i, &k)| k as usize == i));
        // A Z curve over a 8^3 lattice visits each aligned 2x2x2 block in 8 consecutive steps.
        for block in order.chunks(8) {
            let x: Vec<Vec3> = block.iter().map(|&k| pts[k as usize]).collect();
            for k in 0..3 {
                let lo = x.iter().map(|p| p[k]).fold(f64::INFINITY, f64::min);
                let hi = x.iter().map(|p| p[k]).fold(f64::NEG_INFINITY, f64::max);
                assert_eq!(hi - lo, 1.0);
            }
        }
    }

    #[test]
    fn velocities_are_capped_and_mean_free() {
        let v = gaussian_velocities(5000, 0.15, 3);
        let mut mean = [0.0; 3];
        let mut var = 0.0;
        for c in &v {
            mean = vec3::add(mean, *c);
            var += vec3::norm2(*c) / 3.0;
            for x in c {
                assert!(x.abs() <= 0.15 + 0.01);
            }
        }
        assert!(vec3::norm(mean) < 1e-12);
        // Truncated normal at 2 sigma: variance 0.774 sigma^2 (spec 9.1).
        let theta = var / 5000.0;
        assert!(
            (theta / (0.774 * 0.075f64.powi(2)) - 1.0).abs() < 0.05,
            "{theta}"
        );
    }

    #[test]
    fn packing_has_no_overlaps_and_reaches_high_fractions() {
        for &(phi, periodic) in &[(0.4, false), (0.55, false), (0.3, true)] {
            let b = BoundingBox {
                n: 500,
                solids_fraction: phi,
                periodic: [periodic; 3],
                equilibration_sweeps: 50,
                ..Default::default()
            };
            let c = b.generate().unwrap();
            assert!(
                c.packing.min_gap_over_diameter >= 0.5 * EPS * 0.999,
                "{:?}",
                c.packing
            );
            for p in &c.positions {
                for k in 0..3 {
                    let l = b.box_length();
                    if periodic {
                        assert!(p[k] >= 0.0 && p[k] < l);
                    } else {
                        assert!(p[k] >= 0.5 * b.diameter && p[k] <= l - 0.5 * b.diameter);
                    }
                }
            }
        }
    }

    #[test]
    fn dense_packing_continues_with_fire_without_overlaps_on_any_thread_count() {
        // phi = 0.57 at N = 2000 needs more Jacobi iterations than JACOBI_ITER (about 5900 in
        // all), so FIRE finishes it; its sums are per fixed chunk, so 1 and 2 threads agree.
        let b = BoundingBox {
            n: 2000,
            solids_fraction: 0.57,
            equilibration_sweeps: 0,
            ..Default::default()
        };
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| b.generate().unwrap())
        };
        let (one, two) = (run(1), run(2));
        assert!(one.packing.fire_iterations > 0, "{:?}", one.packing);
        assert!(
            one.packing.min_gap_over_diameter >= 0.5 * EPS * 0.999,
            "{:?}",
            one.packing
        );
        let l = b.box_length();
        let r = 0.5 * b.diameter;
        assert!(one
            .positions
            .iter()
            .all(|p| p.iter().all(|&c| c >= r && c <= l - r)));
        assert_eq!(one.positions, two.positions);
        assert_eq!(one.packing, two.packing);
    }

    #[test]
    fn a_closed_box_too_small_for_its_spheres_is_refused_before_the_packing() {
        // Two spheres at phi = 0.4: a box of 1.38 diameters, whose free region for the centres
        // (0.38 d across, 0.65 d along its diagonal) cannot hold two centres d apart; three
        // need 0.71 d across (1.58 d box: 0.58 d). Four fit (1.74 d: 0.74 d, tetrahedron).
        for n in [2, 3] {
            let b = BoundingBox {
                n,
                ..Default::default()
            };
            match b.validate() {
                Err(Error::Config {
                    parameter,
                    expected,
                    ..
                }) => {
                    assert_eq!(parameter, "solids_fraction");
                    assert!(expected.contains("do not fit"), "{expected}");
                }
                other => panic!("n = {n}: expected a refusal, got {other:?}"),
            }
        }
        let four = BoundingBox {
            n: 4,
            ..Default::default()
        };
        assert!(four.validate().is_ok());
        // One sphere fits unless the fraction makes the box narrower than it.
        let one = |phi: f64| BoundingBox {
            n: 1,
            solids_fraction: phi,
            ..Default::default()
        };
        assert!(one(0.4).validate().is_ok());
        assert!(one(0.6).validate().is_err());
    }

    #[test]
    fn jammed_packing_is_refused_naming_the_solids_fraction() {
        let b = BoundingBox {
            n: 300,
            solids_fraction: MAX_SOLIDS_FRACTION,
            equilibration_sweeps: 0,
            ..Default::default()
        };
        match b.generate() {
            Err(Error::Config {
                parameter,
                value,
                expected,
            }) => {
                assert_eq!(parameter, "solids_fraction");
                assert_eq!(value, "0.6000");
                assert!(expected.contains("jammed"), "{expected}");
            }
            other => panic!("expected a jammed packing to be refused, got {other:?}"),
        }
    }
}
