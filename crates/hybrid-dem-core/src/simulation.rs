//! The simulation: owns the particles, the domain, the contact law, the neighbour list, the
//! diagnostics and the thread pool, and advances them with the chosen scheme.

use crate::accuracy;
use crate::collisions::{CollisionStatistics, CollisionTracker, ContactChange};
use crate::contact::{damping_ratio, effective_mass, ContactLaw, DashpotCorrection};
use crate::diagnostics::Sample;
use crate::domain::{Domain, Wall};
use crate::error::{check, Error, Result};
use crate::integrate::hybrid::{self, HybridState, StepContext};
use crate::integrate::soft::{self, ForceInputs, ForceOutputs, Reaction, Sphere};
use crate::integrate::Scheme;
use crate::neighbor::{larger, NeighborList, Top2};
use crate::par::{self, split_at_cuts};
use crate::state::{permute_in_place, Particles};
use crate::timing::{lap, Timings};
use crate::vec3::{self, Vec3};
use std::time::Instant;

/// Everything but the particles and the domain.
#[derive(Debug, Clone, PartialEq)]
pub struct SimulationParams {
    /// Normal spring stiffness k_n [N/m] (particle-particle and particle-wall).
    pub stiffness: f64,
    /// Normal restitution e [-] in (0, 1] (particle-particle and particle-wall).
    pub restitution: f64,
    /// Coulomb friction coefficient mu [-] >= 0.
    pub friction: f64,
    /// Uniform gravitational acceleration [m/s^2].
    pub gravity: Vec3,
    pub scheme: Scheme,
    /// Soft-sphere steps per collision time [-]: `dt = t_coll / dt_factor`; the soft sphere
    /// needs more than [`accuracy::min_steps_per_collision`] (pi / 2 at e = 1, 16.8 at
    /// e = 1e-6: velocity Verlet is unstable for the contact below), and warns where a
    /// head-on collision's restitution is off by more than 5 %.
    pub dt_factor: f64,
    /// Verlet-list skin [m]; `None` = 0.1 mean diameter (soft) or 0.2 (hybrid).
    pub skin: Option<f64>,
    /// Worker threads; `None` = all cores. Results do not depend on it.
    pub threads: Option<usize>,
    /// Hybrid: soft-sphere sub-steps per step in multi-body clusters [-], more than
    /// [`accuracy::min_steps_per_collision`] (so >= 2; 17 at e = 1e-6), with the same warning.
    pub n_sub: usize,
    /// Neighbour-list builds between re-sorts of the particle storage along a Morton curve
    /// (0 = never); `None` = every [`DEFAULT_SORT_EVERY`] builds from
    /// [`SORT_MIN_PARTICLES`] particles on, never below. Particles keep their ids, and every
    /// output is in id order; results change only by round-off (summation orders).
    pub sort_every: Option<u64>,
}

/// Neighbour-list builds between spatial re-sorts of the particle storage by default: a build
/// follows when the fastest particles have moved about half the skin, so in ten builds they
/// move about a diameter, one cell, and the order is restored before it decays further. A
/// re-sort costs one or two steps (20 - 70 ms at 2e5 particles, a hybrid step 32 - 42 ms).
pub const DEFAULT_SORT_EVERY: u64 = 10;
/// Smallest system that is re-sorted by default: below it the whole state (about 0.5 kB per
/// particle, 8 MB at this size) stays in the last-level cache, where the order matters little.
pub const SORT_MIN_PARTICLES: usize = 16384;

/// Particles from which the soft sphere's force pass prefetches the partners of a particle
/// some places ahead (see `compute_forces`).
pub const SOFT_PREFETCH_MIN: usize = 131_072;
/// How many particles ahead the soft sphere's force pass prefetches.
const SOFT_PREFETCH_AHEAD: usize = 16;
/// How many list entries from the start of that particle's row it prefetches (the rows hold
/// about two; see `compute_forces`).
const SOFT_PREFETCH_ENTRIES: usize = 3;

impl SimulationParams {
    /// Checks the run parameters and their fit to the scheme; case files call it before any
    /// particle is generated.
    pub fn validate(&self) -> Result<()> {
        let params = self;
        check("dt_factor", params.dt_factor).positive("(dimensionless)")?;
        for (k, &g) in params.gravity.iter().enumerate() {
            check(&format!("gravity[{k}]"), g).finite()?;
        }
        if let Some(t) = params.threads {
            if t == 0 {
                return Err(Error::config(
                    "threads",
                    t,
                    "must be >= 1 (or None for all cores)",
                ));
            }
        }
        // The contacts' explicit integration must be stable: a bound on the steps per collision
        // time that depends on e alone (`accuracy`; the law itself refuses a bad e).
        let e = params.restitution;
        // (max: e = 1 gives -0, which would print as such.)
        let zeta = if e > 0.0 && e <= 1.0 {
            damping_ratio(e).max(0.0)
        } else {
            0.0
        };
        let f_min = accuracy::min_steps_per_collision(zeta);
        let unstable = format!(
            "at fewer steps per collision time velocity Verlet is unstable for the contact \
             (omega0 h >= 2 (sqrt(1 + zeta^2) - zeta), damping ratio zeta = {zeta:.4} for \
             restitution e = {e}; see docs/schemes.md)"
        );
        match params.scheme {
            Scheme::Soft if params.dt_factor <= f_min => {
                return Err(Error::config(
                    "dt_factor",
                    params.dt_factor,
                    format!("must be > {f_min:.3} [-]: {unstable}"),
                ));
            }
            Scheme::Hybrid if params.n_sub as f64 <= f_min => {
                return Err(Error::config(
                    "n_sub",
                    params.n_sub,
                    format!(
                        "must be >= {} [-]: the multi-body clusters take sub-steps of dt / n_sub, \
                         and {unstable}",
                        f_min.floor() as u64 + 1
                    ),
                ));
            }
            _ => {}
        }
        Ok(())
    }
}

impl Default for SimulationParams {
    fn default() -> Self {
        SimulationParams {
            stiffness: 2e4,
            restitution: 1.0,
            friction: 0.0,
            gravity: [0.0; 3],
            scheme: Scheme::Hybrid,
            dt_factor: 10.0,
            skin: None,
            threads: None,
            n_sub: hybrid::DEFAULT_N_SUB,
            sort_every: None,
        }
    }
}

/// Share of particles in soft-sphere clusters per hybrid step (running mean over about eight
/// steps) above which the hybrid hands the whole system to the soft-sphere integrator: there a
/// cluster particle-step costs several plain soft steps, and measured on the dense box
/// (`benchmarks/crossover.py`) the hybrid stops paying at about a fifth of particle-steps in
/// clusters.
pub const FALLBACK_ENTER_SHARE: f64 = 0.15;
/// Steps [dt] of the first global soft-sphere stretch; the stretch doubles, up to
/// `FALLBACK_MAX_STRETCH`, each time the hybrid falls back again soon after returning.
pub const FALLBACK_MIN_STRETCH: u64 = 16;
pub const FALLBACK_MAX_STRETCH: u64 = 1024;

/// One chunk of the soft scheme's kick-drift pass (see `Simulation::kick_drift`).
struct KickDriftChunk<'a> {
    x: &'a mut [Vec3],
    spheres: &'a mut [Sphere],
    v: &'a mut [Vec3],
    w: &'a mut [Vec3],
    forces: &'a [Vec3],
    /// Empty unless `ROTATE`.
    torques: &'a [Vec3],
    inv_m: &'a [f64],
    inv_i: &'a [f64],
    radii: &'a [f64],
    refs: &'a [Vec3],
}

impl KickDriftChunk<'_> {
    /// The kicks and the drift of every particle of the chunk, with gravity `g` [m/s^2], the
    /// step `h` [s] and the wall planes `lo`, `hi` [m]; returns the two largest squared
    /// displacements since the build, the largest squared speed and the first particle (index
    /// in the chunk) that left the box or is not finite.
    #[inline(always)]
    fn run<const PENDING: bool, const ROTATE: bool>(
        self,
        g: Vec3,
        h: f64,
        lo: Vec3,
        hi: Vec3,
    ) -> (Top2, f64, Option<usize>) {
        let mut max2 = Top2::default();
        let mut speed2 = 0.0f64;
        let mut first_bad = usize::MAX;
        let n = self.x.len();
        let (v, w, forces) = (&mut self.v[..n], &mut self.w[..n], &self.forces[..n]);
        let torques = if ROTATE { &self.torques[..n] } else { &[][..] };
        let spheres = &mut self.spheres[..n];
        let (im, ii, radii, refs) = (
            &self.inv_m[..n],
            &self.inv_i[..n],
            &self.radii[..n],
            &self.refs[..n],
        );
        for k in 0..n {
            // On copies: the scans below would otherwise reload the vectors just stored in
            // pieces, a store-forwarding stall per particle.
            let (mut vk, mut wk) = (v[k], w[k]);
            let t = if ROTATE { torques[k] } else { vec3::ZERO };
            if PENDING {
                soft::half_kick(&mut vk, &mut wk, &forces[k], &t, im[k], ii[k], g, h, ROTATE);
            }
            soft::half_kick(&mut vk, &mut wk, &forces[k], &t, im[k], ii[k], g, h, ROTATE);
            let p = vec3::axpy(self.x[k], h, vk);
            v[k] = vk;
            if ROTATE {
                w[k] = wk;
            }
            self.x[k] = p;
            speed2 = larger(speed2, vec3::norm2(vk));
            let r = radii[k];
            spheres[k] = Sphere { x: p, r };
            // A centre beyond a wall by more than its radius has left the box; the open bounds
            // of other axes are infinite, and NaN fails every comparison, so one test covers
            // both.
            let ok = (p[0] > lo[0] - r)
                & (p[0] < hi[0] + r)
                & (p[1] > lo[1] - r)
                & (p[1] < hi[1] + r)
                & (p[2] > lo[2] - r)
                & (p[2] < hi[2] + r);
            first_bad = first_bad.min(if ok { usize::MAX } else { k });
            max2.push(vec3::norm2(vec3::sub(p, refs[k])));
        }
        (max2, speed2, (first_bad != usize::MAX).then_some(first_bad))
    }
}

/// What a pass over the particles after a hybrid step gathers (see `scan_state`; the hybrid's
/// free flight fills it on its way): the largest squared speed [m^2/s^2], the two largest
/// squared displacements since the list build [m^2], and the first particle that is not
/// healthy (non-finite velocity or position, or a centre beyond a wall by more than its
/// radius).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct StepScan {
    pub v2_max: f64,
    pub d2: Top2,
    /// Index of the first unhealthy particle (`usize::MAX`: none).
    first_bad: usize,
}

impl Default for StepScan {
    fn default() -> Self {
        StepScan {
            v2_max: 0.0,
            d2: Top2::default(),
            first_bad: usize::MAX,
        }
    }
}

impl StepScan {
    /// The first unhealthy particle, if any.
    pub(crate) fn bad(&self) -> Option<usize> {
        (self.first_bad != usize::MAX).then_some(self.first_bad)
    }

    /// Adds particle i (visited in ascending order within a chunk); `lo`, `hi` are the wall
    /// planes (infinite on open axes).
    #[inline]
    pub(crate) fn push(
        &mut self,
        i: usize,
        x: Vec3,
        v: Vec3,
        r: f64,
        reference: Vec3,
        lo: Vec3,
        hi: Vec3,
    ) -> f64 {
        let v2 = vec3::norm2(v);
        self.v2_max = larger(self.v2_max, v2);
        let d2 = vec3::norm2(vec3::sub(x, reference));
        self.d2.push(d2);
        // NaN fails every comparison; open axes have infinite bounds. The squared speed is
        // finite for a finite velocity (an infinite or NaN component makes it infinite or NaN;
        // speeds beyond 1e154 m/s count as unhealthy too). A centre within the wall planes is
        // healthy whatever its radius: the test with the radius (about 24 instructions a
        // particle with the search for the first bad one, counted with callgrind) only for the
        // rare others, a branch almost never taken.
        let within = |margin: f64| {
            (x[0] > lo[0] - margin)
                & (x[0] < hi[0] + margin)
                & (x[1] > lo[1] - margin)
                & (x[1] < hi[1] + margin)
                & (x[2] > lo[2] - margin)
                & (x[2] < hi[2] + margin)
                & (v2 < f64::INFINITY)
        };
        if !within(0.0) && !within(r) {
            self.first_bad = self.first_bad.min(i);
        }
        d2
    }
    /// Merges chunks given in ascending particle order (maxima do not depend on the order;
    /// the first bad particle is the one of lowest index, as in a serial scan).
    pub(crate) fn merge(self, o: StepScan) -> StepScan {
        StepScan {
            v2_max: self.v2_max.max(o.v2_max),
            d2: self.d2.merge(o.d2),
            first_bad: self.first_bad.min(o.first_bad),
        }
    }
}

/// The positions for which a hybrid step's end-of-step scan listed the particles that had
/// moved far since the list build (`HybridState::far_moved`): those after step `step`, with
/// the list of build `builds`; listed from a displacement of (skin - `need`) / 2 on, at most
/// the list check's threshold while its need is at most `need` [m]; `largest2` [m^2] the
/// largest squared displacement of all.
#[derive(Debug, Clone, Copy, PartialEq)]
struct FarMoved {
    step: u64,
    builds: u64,
    need: f64,
    largest2: f64,
}

/// State of the hybrid's global soft-sphere fallback for dense states.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Fallback {
    /// Integrating every particle with the soft-sphere scheme (dt / n_sub steps) now.
    pub active: bool,
    /// Step at which the current stretch ends, and its length [steps].
    until: u64,
    stretch: u64,
    /// Step of the last return to the hybrid.
    last_exit: u64,
    /// Running mean of the share of particles in clusters per hybrid step [-].
    share: f64,
    /// Steps spent in the fallback, and how often it was entered; of the entries, those at a
    /// dense step (handed over before its clusters were integrated, see `hybrid::dense_step`).
    pub steps: u64,
    pub entries: u64,
    pub dense_entries: u64,
    /// The soft scheme's default skin [m] (0.1 mean diameter), used in the fallback in place of
    /// the hybrid's (0 when the user chose the skin: then it is kept throughout); and the
    /// hybrid's skin [m] to return to, while active.
    soft_skin: f64,
    hybrid_skin: f64,
}

#[derive(Debug, serde::Serialize, serde::Deserialize)]
pub struct Simulation {
    /// Read from outside through [`Simulation::particles`]: the step's records (the neighbour
    /// list, the hybrid's line predictions, the soft scheme's forces) hold only while the
    /// particles change by the steps alone.
    particles: Particles,
    pub domain: Domain,
    pub law: ContactLaw,
    pub gravity: Vec3,
    pub scheme: Scheme,
    pub dt_factor: f64,
    /// Global time step [s].
    dt: f64,
    /// Duration of the shortest particle-particle contact (or the wall contact if N = 1) [s].
    collision_time: f64,
    step: u64,
    /// The second half kick of the last step is still to be applied (it is fused into the next
    /// step's pass, or applied by [`Simulation::synchronize`] before anyone reads velocities).
    pending_kick: bool,
    neighbors: NeighborList,
    shifts: [Vec3; 27],
    cuts: Vec<usize>,
    /// The soft scheme's force [N] and torque [N m] on each particle from the last force
    /// pass (torques only with friction: without, every torque is zero).
    forces: Vec<Vec3>,
    torques: Vec<Vec3>,
    dissipated: Vec<[f64; 2]>,
    wall_touching: Vec<u8>,
    wall_xi: Vec<[Vec3; 3]>,
    change_buffers: Vec<Vec<ContactChange>>,
    /// Per particle chunk: the partners' shares of its pair contacts (see [`soft::Reaction`];
    /// scratch, empty between steps, sized by `restore_derived`).
    #[serde(skip)]
    reaction_buffers: Vec<Vec<Reaction>>,
    /// The soft scheme's positions and radii packed for its force pass (see [`Sphere`]):
    /// written by the kick-drift pass; `spheres_fresh` while they are the present positions
    /// (a list build, which may wrap or re-sort them, or a force pass ends that). Scratch,
    /// allocated by the first soft step (the hybrid does not pay for it).
    #[serde(skip)]
    spheres: Vec<Sphere>,
    #[serde(skip)]
    spheres_fresh: bool,
    tracker: CollisionTracker,
    /// State of the hybrid scheme (`None` for the soft scheme).
    hybrid: Option<HybridState>,
    /// Scratch for the contact events of a hybrid step, with their times (its saved contents
    /// are not read).
    events: Vec<(f64, ContactChange)>,
    /// The last hybrid step's contact events, in the order the step made them, not yet fed to
    /// the collision statistics: the next step sorts and feeds them while it runs (on a second
    /// thread when there is one), and anything that reads the statistics or relabels particles
    /// feeds them first (`flush_events`); empty between calls of `run_steps`.
    #[serde(skip)]
    pending_events: Vec<(f64, ContactChange)>,
    /// Hybrid: (largest speed [m/s], sum of the two largest displacements since the list build
    /// [m]) after the
    /// last step; `None` before the first.
    scan: Option<(f64, f64)>,
    /// Hybrid: the global soft-sphere fallback for dense states.
    fallback: Fallback,
    /// Neighbour-list builds between spatial re-sorts (0 = never), and re-sorts so far.
    sort_every: u64,
    sorts: u64,
    /// Checks of the list pair by pair among near particles (see `list_holds_near`).
    near_checks: u64,
    /// The least margin [m] of the last such check that passed since the list's build, and
    /// the sum of the two largest displacements [m] then.
    near_slack: Option<(f64, f64)>,
    /// What the last hybrid step's end-of-step scan left for the next list check (with the
    /// particles in `HybridState::far_moved`); not part of a checkpoint (a check without it
    /// scans every particle, with the same answer).
    #[serde(skip)]
    far_moved: Option<FarMoved>,
    /// Not part of a checkpoint: results do not depend on it, and a restart picks its own.
    #[serde(skip)]
    threads: std::sync::Arc<par::Threads>,
    /// Soft scheme's dashpot correction table (derived from the law and dt; rebuilt on load).
    #[serde(skip)]
    dashpot: DashpotCorrection,
    /// Wall-clock time per phase of this process's steps (not part of a checkpoint).
    #[serde(skip)]
    timings: Timings,
    samples: Vec<Sample>,
    /// Cautions about the input found at construction (see [`Simulation::warnings`]).
    warnings: Vec<String>,
}

impl Simulation {
    /// Validates the input and prepares the first step (forces at t = 0).
    pub fn new(particles: Particles, domain: Domain, params: &SimulationParams) -> Result<Self> {
        let law = ContactLaw::new(params.stiffness, params.restitution, params.friction)?;
        params.validate()?;
        let mean_d = 2.0 * particles.radii.iter().sum::<f64>() / particles.len() as f64;
        let default_skin = if params.scheme == Scheme::Hybrid {
            0.2
        } else {
            0.1
        };
        let collision_time = shortest_collision_time(&particles, &law);
        let dt = match params.scheme {
            Scheme::Soft => collision_time / params.dt_factor,
            // The step is one contact duration (spec A10): the shortest pair type.
            Scheme::Hybrid => collision_time,
        };
        let (skin, mut warnings) =
            speed_checks(&particles, &law, params, dt, default_skin * mean_d)?;
        warnings.extend(restitution_warning(params, &law));
        check("skin", skin).positive("m")?;
        let mut particles = particles;
        let contacts = validate_geometry(&mut particles, &domain, skin)?;

        let n = particles.len();
        let friction = law.friction > 0.0;
        let soft = params.scheme == Scheme::Soft;
        let mut sim = Simulation {
            shifts: domain.image_shifts(),
            cuts: par::chunk_cuts(n),
            // Per-particle force, dissipation and wall-contact records of the soft scheme; the
            // hybrid keeps its own (smaller) records, so it does not pay for these.
            forces: vec![vec3::ZERO; if soft { n } else { 0 }],
            torques: vec![vec3::ZERO; if soft && friction { n } else { 0 }],
            dissipated: vec![[0.0; 2]; if soft { n } else { 0 }],
            wall_touching: vec![0; if soft { n } else { 0 }],
            wall_xi: if friction {
                vec![[[0.0; 3]; 3]; n]
            } else {
                Vec::new()
            },
            change_buffers: Vec::new(),
            reaction_buffers: Vec::new(),
            spheres: Vec::new(),
            spheres_fresh: false,
            tracker: CollisionTracker::new(n),
            hybrid: (params.scheme == Scheme::Hybrid).then(|| HybridState::new(n, params.n_sub)),
            events: Vec::new(),
            pending_events: Vec::new(),
            scan: None,
            far_moved: None,
            timings: Timings::default(),
            fallback: Fallback {
                soft_skin: if params.skin.is_some() {
                    0.0
                } else {
                    0.1 * mean_d
                },
                ..Fallback::default()
            },
            sort_every: params.sort_every.unwrap_or(if n >= SORT_MIN_PARTICLES {
                DEFAULT_SORT_EVERY
            } else {
                0
            }),
            sorts: 0,
            near_checks: 0,
            near_slack: None,
            threads: std::sync::Arc::new(par::Threads::new(params.threads)?),
            neighbors: NeighborList::new(skin),
            dashpot: DashpotCorrection::default(),
            samples: Vec::new(),
            particles,
            domain,
            law,
            gravity: params.gravity,
            scheme: params.scheme,
            dt_factor: params.dt_factor,
            dt,
            collision_time,
            step: 0,
            pending_kick: false,
            warnings,
        };
        sim.change_buffers = vec![Vec::new(); sim.cuts.len() - 1];
        sim.restore_derived();
        let threads = sim.threads.clone();
        threads.install(|| {
            sim.rebuild_neighbors_sorted();
            if sim.scheme == Scheme::Soft {
                let v_max = sim.particles.velocities.iter().map(|&v| vec3::norm2(v));
                let band = sim.gap_band(v_max.fold(0.0, f64::max).sqrt(), sim.dt);
                sim.compute_forces(0.0, sim.dt, band);
            } else if contacts {
                // The hybrid's binaries start from an approach and its clusters from contacts it
                // saw begin: a state with contacts starts in the soft-sphere fallback, which
                // finds them touching (their springs in the initial energy) and hands those
                // still open back as persistent soft contacts, as after any fallback stretch.
                sim.enter_fallback();
            }
        });
        // The phase times are those of the steps (the set-up is timed by the caller).
        sim.timings = Timings::default();
        Ok(sim)
    }

    /// Global time step [s].
    pub fn dt(&self) -> f64 {
        self.dt
    }
    /// Duration of one particle-particle contact, t_coll = pi / omega_d (E6) [s].
    pub fn collision_time(&self) -> f64 {
        self.collision_time
    }
    /// Steps taken so far.
    pub fn steps(&self) -> u64 {
        self.step
    }
    /// Simulated time [s].
    pub fn time(&self) -> f64 {
        self.step as f64 * self.dt
    }
    /// The particles (storage order; `ids` maps storage to input order) [SI units].
    pub fn particles(&self) -> &Particles {
        &self.particles
    }

    /// Rebuilds what a checkpoint does not store because it follows from the rest.
    pub(crate) fn restore_derived(&mut self) {
        self.reaction_buffers = vec![Vec::new(); self.cuts.len() - 1];
        // The largest omega0 h is that of the lightest pair (m_eff = m_min / 2).
        let m_min = self
            .particles
            .masses
            .iter()
            .copied()
            .fold(f64::INFINITY, f64::min);
        // The soft steps: dt for the soft scheme, dt / n_sub in the hybrid's fallback.
        let h = match &self.hybrid {
            Some(hs) => self.dt / hs.n_sub as f64,
            None => self.dt,
        };
        let x_max = h * (2.0 * self.law.stiffness / m_min).sqrt();
        let masses = &self.particles.masses;
        let table = DashpotCorrection::new(self.law.zeta, x_max * (1.0 + 1e-9));
        self.dashpot = if masses.iter().all(|&m| m == masses[0]) {
            table.with_uniform_mass(masses[0], h, self.law.stiffness)
        } else {
            table
        };
    }

    /// Gap band [m] of the soft scheme's end-of-contact dashpot for largest speed `v_max`
    /// [m/s]: no pair closes by more than `2 v_max dt` in a step, and the dashpot of a gap acts
    /// only within half of that (`contact::dashpot_weight`); 0 without damping.
    fn gap_band(&self, v_max: f64, h: f64) -> f64 {
        if self.law.zeta > 0.0 {
            h * v_max * (1.0 + 1e-12)
        } else {
            0.0
        }
    }

    /// Test hook of the hybrid's line predictions (see `HybridState::audit_predictions`):
    /// turns the audit on or off; `prediction_violations` then counts the skipped pairs that
    /// the exact test would have accepted (`None` for the soft scheme or without audit).
    #[doc(hidden)]
    pub fn audit_predictions(&mut self, on: bool) {
        if let Some(h) = self.hybrid.as_mut() {
            h.audit_predictions(on);
        }
    }

    #[doc(hidden)]
    pub fn prediction_violations(&self) -> Option<(u64, u64)> {
        self.hybrid.as_ref().and_then(|h| h.prediction_violations())
    }

    #[doc(hidden)]
    pub fn pass2_violations(&self) -> Option<(u64, u64)> {
        self.hybrid.as_ref().and_then(|h| h.pass2_violations())
    }

    /// Wall-clock time per phase of the steps run by this process [s] (see [`Timings`]; not
    /// restored from a checkpoint).
    pub fn timings(&self) -> Timings {
        match &self.hybrid {
            Some(h) => self.timings.plus(&h.timings),
            None => self.timings,
        }
    }

    /// Uses `threads` workers from now on (`None` = all cores); results do not depend on it.
    pub fn set_threads(&mut self, threads: Option<usize>) -> Result<()> {
        if threads == Some(0) {
            return Err(Error::config(
                "threads",
                0,
                "must be >= 1 (or None for all cores)",
            ));
        }
        self.threads = std::sync::Arc::new(par::Threads::new(threads)?);
        Ok(())
    }
    /// Cautions about the input, found at construction: contacts that overlap by more than a
    /// tenth of a radius at the speeds present, or a Verlet skin that the speeds cross in a few
    /// steps. The run is valid but slow or inaccurate; the Python layer turns them into
    /// `HybridDemWarning`s.
    pub fn warnings(&self) -> &[String] {
        &self.warnings
    }
    /// Number of worker threads in use.
    pub fn threads(&self) -> usize {
        self.threads.count()
    }
    /// Neighbour-list builds so far.
    pub fn neighbor_builds(&self) -> u64 {
        self.neighbors.builds
    }
    /// Entries in the (full) Verlet list, each pair counted twice (the soft force pass visits
    /// half of them, each pair once).
    pub fn neighbor_entries(&self) -> usize {
        self.neighbors.entries.len()
    }
    /// Whether the hybrid is in its soft-sphere fallback for dense states now (see `hybrid`).
    pub fn in_fallback(&self) -> bool {
        self.fallback.active
    }

    /// Verlet-list skin [m] (in the hybrid's fallback the soft scheme's).
    pub fn skin(&self) -> f64 {
        self.neighbors.skin
    }
    pub fn samples(&self) -> &[Sample] {
        &self.samples
    }
    pub fn collision_statistics(&self) -> CollisionStatistics {
        let mut s = self.tracker.statistics();
        if let Some(h) = &self.hybrid {
            let c = &h.counters;
            s.analytic_binaries = c.binaries_pp + c.binaries_pw;
            s.clusters = c.clusters;
            let particle_steps = (self.step * self.particles.len() as u64).max(1);
            s.cluster_particle_step_share = c.cluster_particle_steps as f64 / particle_steps as f64;
            s.sub_steps = c.sub_steps;
            s.closure_restarts = c.closure_restarts;
            s.demotions = c.demotions;
            s.fallback_steps = self.fallback.steps;
            s.fallback_entries = self.fallback.entries;
            s.fallback_dense_entries = self.fallback.dense_entries;
        }
        s
    }

    /// Hybrid: (particles in an open binary-collision window, persistent soft contacts of
    /// clusters) at the current time; `None` for the soft scheme.
    pub fn hybrid_open_records(&self) -> Option<(usize, usize)> {
        self.hybrid.as_ref().map(|h| h.open_records(self.time()))
    }

    /// Work counters of the hybrid scheme (`None` for the soft scheme).
    pub fn hybrid_counters(&self) -> Option<hybrid::HybridCounters> {
        self.hybrid.as_ref().map(|h| h.counters)
    }

    /// Steps needed to reach `end_time` [s] from now (the last step may end just past it).
    pub fn steps_until(&self, end_time: f64) -> Result<u64> {
        check("end_time", end_time).positive("s")?;
        if end_time < self.time() - 1e-9 * self.dt {
            return Err(Error::config(
                "end_time",
                end_time,
                format!("must not be before the current time {:.6e} s", self.time()),
            ));
        }
        let remaining = (end_time - self.time()) / self.dt;
        Ok(if remaining <= 1e-9 {
            0
        } else {
            (remaining - 1e-9).ceil() as u64
        })
    }

    /// Advances `n` steps, sampling whenever the step counter is a multiple of `sample_interval`
    /// (and at step 0 if nothing has been sampled yet).
    pub fn run_steps(&mut self, n: u64, sample_interval: u64) -> Result<()> {
        let interval = sample_interval.max(1);
        let threads = self.threads.clone();
        threads.install(|| {
            if self.samples.is_empty() {
                let s = self.sample();
                self.samples.push(s);
            }
            let result = (|| {
                for _ in 0..n {
                    self.step_once()?;
                    if self.step % interval == 0 {
                        let mut t = Instant::now();
                        self.synchronize();
                        self.flush_events();
                        let s = self.sample();
                        self.samples.push(s);
                        self.timings.sampling += lap(&mut t);
                    }
                }
                Ok(())
            })();
            self.synchronize();
            self.flush_events();
            result
        })
    }

    /// Runs until `end_time` [s], sampling about every `sample_every` [s], and always at the end.
    pub fn run_until(&mut self, end_time: f64, sample_every: Option<f64>) -> Result<()> {
        let steps = self.steps_until(end_time)?;
        let interval =
            self.sample_interval(sample_every.unwrap_or((end_time - self.time()) / 100.0))?;
        self.run_steps(steps, interval)?;
        self.sample_now();
        Ok(())
    }

    /// Steps between samples for a sampling period `every` [s].
    pub fn sample_interval(&self, every: f64) -> Result<u64> {
        check("sample_every", every).positive("s")?;
        Ok(((every / self.dt).round() as u64).max(1))
    }

    /// Feeds the last hybrid step's contact events to the collision statistics (see
    /// `pending_events`).
    fn flush_events(&mut self) {
        if !self.pending_events.is_empty() {
            apply_events(&mut self.tracker, &self.pending_events);
            self.pending_events.clear();
        }
    }

    /// Appends a sample of the current state unless the last one is already of this step.
    pub fn sample_now(&mut self) {
        self.flush_events();
        if self.samples.last().map(|s| s.step) != Some(self.step) {
            let threads = self.threads.clone();
            let s = threads.install(|| self.sample());
            self.samples.push(s);
        }
    }

    fn step_once(&mut self) -> Result<()> {
        match self.scheme {
            Scheme::Soft => self.soft_step(),
            Scheme::Hybrid => self.hybrid_step(),
        }
    }

    /// One velocity-Verlet step of the classic soft-sphere scheme (see [`soft`]). The second
    /// half kick is left pending and fused into the next step's pass.
    fn soft_step(&mut self) -> Result<()> {
        self.soft_substep(self.dt)?;
        self.step += 1;
        Ok(())
    }

    /// One velocity-Verlet step of length `h` [s] over every particle, the soft scheme's (also
    /// in the hybrid's fallback, so that it is the soft scheme at dt_factor = n_sub).
    fn soft_substep(&mut self, h: f64) -> Result<()> {
        let mut t = Instant::now();
        let (reach, max_speed2) = self.kick_drift(h)?;
        let band = self.gap_band(max_speed2.sqrt(), h);
        self.timings.soft += lap(&mut t);
        // Pairs within the band of contact must be in the list: a pair outside it has come
        // closer by at most the sum of the two largest displacements since the build (`Top2`).
        // (The finer check of the hybrid's list, `list_holds_near`, does not pay here: a soft
        // step moves the particles a tenth as far, so the check would run at every step for
        // tens of steps before each build, at the cost of half a step each time at 1e6
        // particles.)
        if reach > self.neighbors.skin - band {
            self.rebuild_neighbors_sorted();
            t = Instant::now();
        }
        self.compute_forces(h, h, band);
        self.pending_kick = true;
        self.timings.soft += lap(&mut t);
        Ok(())
    }

    /// Length [s] of the soft-sphere steps now: dt for the soft scheme, dt / n_sub in the
    /// hybrid's fallback.
    fn soft_h(&self) -> f64 {
        match &self.hybrid {
            Some(h) if self.fallback.active => self.dt / h.n_sub as f64,
            _ => self.dt,
        }
    }

    /// A step of the hybrid's fallback: n_sub soft-sphere steps of every particle.
    fn fallback_step(&mut self) -> Result<()> {
        let n_sub = self.hybrid.as_ref().expect("hybrid state").n_sub;
        let h = self.dt / n_sub as f64;
        for _ in 0..n_sub {
            self.soft_substep(h)?;
        }
        self.step += 1;
        let n = self.particles.len() as u64;
        let c = &mut self.hybrid.as_mut().expect("hybrid state").counters;
        c.cluster_particle_steps += n;
        c.sub_steps += n * n_sub as u64;
        self.fallback.steps += 1;
        if self.step >= self.fallback.until {
            self.leave_fallback();
        }
        Ok(())
    }

    /// Hands every particle from the hybrid to the soft-sphere integrator (see
    /// [`FALLBACK_ENTER_SHARE`]), with the contacts open now carried over.
    fn enter_fallback(&mut self) {
        // The soft steps feed the statistics directly, after the last hybrid step's events.
        self.flush_events();
        self.far_moved = None;
        let t = self.time();
        let h = self.hybrid.as_mut().expect("hybrid state");
        let (pairs, walls) = h.release_to_soft(&mut self.particles, &self.law, t, self.gravity);
        let friction = self.law.friction > 0.0;
        let fb = &mut self.fallback;
        let soon = fb.entries > 0 && self.step - fb.last_exit <= 2 * fb.stretch;
        fb.stretch = if soon {
            (2 * fb.stretch).min(FALLBACK_MAX_STRETCH)
        } else {
            FALLBACK_MIN_STRETCH
        };
        fb.until = self.step + fb.stretch;
        fb.active = true;
        fb.entries += 1;
        // The largest speed [m/s] and the sub-step [s] of the stretch (velocities do not change
        // below until the first force evaluation).
        let v_max = self
            .particles
            .velocities
            .iter()
            .map(|&v| vec3::norm2(v))
            .fold(0.0, f64::max)
            .sqrt();
        let h = self.soft_h();
        if self.fallback.soft_skin > 0.0 {
            // The fallback is the soft scheme at dt_factor = n_sub: its list is the soft
            // scheme's too (skin 0.1 d, widened as `speed_checks` widens it for the speeds
            // present), not the hybrid's (0.2 d), whose extra entries cost the fallback's every
            // sub-step (a settled bed of 4000: 4.75 entries a particle against 3.97).
            self.fallback.hybrid_skin = self.neighbors.skin;
            self.neighbors.skin = self
                .fallback
                .soft_skin
                .max(8.0 * v_max * h)
                .min(self.fallback.hybrid_skin);
        }
        let n = self.particles.len();
        if self.forces.len() != n {
            self.forces = vec![vec3::ZERO; n];
            if self.law.friction > 0.0 {
                self.torques = vec![vec3::ZERO; n];
            }
            self.dissipated = vec![[0.0; 2]; n];
            self.wall_touching = vec![0; n];
        }
        self.rebuild_neighbors();
        // The contacts open now are touching in the soft scheme's records (nearest image), so
        // that they end, not start, in its statistics.
        let p = &self.particles;
        let nl = &mut self.neighbors;
        for &((a, b), xi) in &pairs {
            // The pair's state lives in the entry of the particle that found it (the nearest
            // image); the spring comes from the lower index's side, the other side holds -xi.
            let nearest = [(a as usize, b, xi), (b as usize, a, vec3::neg(xi))]
                .into_iter()
                .flat_map(|(i, j, xi)| {
                    let own = nl.start[i] as usize..nl.upper_end[i] as usize;
                    let (p, shifts, entries) = (p, &self.shifts, &nl.entries);
                    own.filter(move |&k| entries[k].j == j).map(move |k| {
                        let e = entries[k];
                        let d = vec3::sub(
                            vec3::add(p.positions[e.j as usize], shifts[e.image as usize]),
                            p.positions[i],
                        );
                        (vec3::norm2(d), k, xi)
                    })
                })
                .min_by(|x, y| x.0.total_cmp(&y.0));
            if let Some((_, k, xi)) = nearest {
                nl.entries[k].touching = true;
                if friction {
                    nl.xi[k] = xi;
                }
            }
        }
        for &((a, w), xi) in &walls {
            self.wall_touching[a as usize] |= 1 << w;
            if friction {
                self.wall_xi[a as usize][w as usize / 2] = xi;
            }
        }
        let band = self.gap_band(v_max, h);
        self.compute_forces(0.0, h, band);
        self.pending_kick = false;
    }

    /// Returns every particle to the hybrid: contacts open now persist as its soft contacts.
    fn leave_fallback(&mut self) {
        self.synchronize();
        let friction = self.law.friction > 0.0;
        let nl = &mut self.neighbors;
        let mut pairs = Vec::new();
        for i in 0..self.particles.len() {
            // Each pair's state is in the entry of the particle that found it; the hybrid
            // keeps the spring from the lower index's side.
            let own = nl.start[i] as usize..nl.upper_end[i] as usize;
            for k in own {
                let e = &mut nl.entries[k];
                if e.touching {
                    let xi = if friction { nl.xi[k] } else { vec3::ZERO };
                    let (a, b) = ((i as u32).min(e.j), (i as u32).max(e.j));
                    pairs.push(((a, b), if a == i as u32 { xi } else { vec3::neg(xi) }));
                }
                e.touching = false;
            }
        }
        pairs.sort_unstable_by_key(|c| c.0);
        pairs.dedup_by_key(|c| c.0);
        let mut walls = Vec::new();
        let mut dissipated = [0.0; 2];
        for i in 0..self.particles.len() {
            let bits = std::mem::take(&mut self.wall_touching[i]);
            for w in (0..6u8).filter(|w| bits & (1 << w) != 0) {
                let xi = if friction {
                    std::mem::take(&mut self.wall_xi[i][w as usize / 2])
                } else {
                    vec3::ZERO
                };
                walls.push(((i as u32, w), xi));
            }
            let d = std::mem::take(&mut self.dissipated[i]);
            dissipated[0] += d[0];
            dissipated[1] += d[1];
        }
        let h = self.hybrid.as_mut().expect("hybrid state");
        h.adopt_from_soft(&(pairs, walls), dissipated[0]);
        h.dissipated_t += dissipated[1];
        let fb = &mut self.fallback;
        fb.active = false;
        fb.last_exit = self.step;
        // One dense step brings it back.
        fb.share = 0.9 * FALLBACK_ENTER_SHARE;
        if fb.soft_skin > 0.0 {
            self.neighbors.skin = fb.hybrid_skin;
        }
        self.rebuild_neighbors();
        self.scan = None;
    }

    /// One step of the hybrid scheme (see [`hybrid`]).
    fn hybrid_step(&mut self) -> Result<()> {
        if self.fallback.active {
            return self.fallback_step();
        }
        let dt = self.dt;
        let in_clusters_before = self
            .hybrid
            .as_ref()
            .map_or(0, |h| h.counters.cluster_particle_steps);
        // The Verlet list must hold every pair that can touch within this step on the stored
        // lines, the virtual paths and the window margins: gap < 2 v_max dt + 2 lambda_max, with
        // lambda <= 0.2 (2 v_max) sqrt(2) dt (E28); 4 v_max dt covers it. A pair outside the list
        // had a gap >= skin at the build and has closed it by at most D since, the sum of the two
        // largest displacements (`Top2`). v_max and D come from the scan at the end of the
        // previous step (`scan_state`).
        let (v_max, d) = match self.scan {
            Some(s) => s,
            None => self.scan_state()?,
        };
        // Gravity speeds particles up by at most |g| dt within the step.
        let v_max = v_max + vec3::norm(self.gravity) * dt;
        let need = 4.0 * v_max * dt;
        if need > 0.5 * self.neighbors.skin {
            self.neighbors.skin = 2.0 * need;
            self.rebuild_neighbors_sorted();
        } else if d + need > self.neighbors.skin && !self.list_holds_near(d, need) {
            self.rebuild_neighbors_sorted();
        }
        // The end-of-step scan lists the particles that the next step's list check will test
        // if its need is at most a quarter larger than this step's (a particle at risk has moved
        // (skin - need) / 2; see `NeighborList::holds_exact`), so that the check need not scan
        // every particle again. (Periodic domains have no such check.)
        let far_need = 1.25 * need;
        let periodic = self.domain.periodic.iter().any(|&p| p);
        let far_floor2 = if far_need < self.neighbors.skin && !periodic {
            (0.5 * (self.neighbors.skin - far_need)).powi(2)
        } else {
            f64::INFINITY
        };
        self.far_moved = None;
        let ctx = StepContext {
            law: &self.law,
            domain: &self.domain,
            shifts: &self.shifts,
            t_n: self.time(),
            dt,
            gravity: self.gravity,
            planes: self.wall_planes(),
            v_max,
            dashpot: &self.dashpot,
            risk_floor2: far_floor2,
        };
        let mut events = std::mem::take(&mut self.events);
        events.clear();
        let pending = std::mem::take(&mut self.pending_events);
        let state = self.hybrid.as_mut().expect("hybrid state");
        let tracker = &mut self.tracker;
        let particles = &mut self.particles;
        let neighbors = &self.neighbors;
        // The last step's events are sorted and go to the statistics alongside this step (which
        // does not read them): the statistics do not depend on when, only on the order of the
        // events. (Sorted after the step instead, they were a serial 3 % of a step on two
        // threads at 1e5 particles.)
        // On two or more threads the step feeds them on a second thread alongside its serial
        // classification (at the start of the step, the feed took that thread from the step's
        // first parallel passes); on one thread the feed runs after the step, outside its phases.
        let scan = if self.threads.count() > 1 {
            let feed = || apply_events(tracker, &pending);
            state.step(particles, neighbors, &ctx, &mut events, Some(feed))
        } else {
            let scan = state.step(particles, neighbors, &ctx, &mut events, None::<fn()>);
            let t = Instant::now();
            apply_events(tracker, &pending);
            self.timings.bookkeeping += t.elapsed().as_secs_f64();
            scan
        };
        let mut t = Instant::now();
        self.pending_events = events;
        self.events = pending;
        let Some(scan) = scan else {
            // A dense step, handed back with nothing committed (the last step's events are
            // fed, this one's list is empty): the fallback integrates it from the same state.
            self.fallback.dense_entries += 1;
            self.enter_fallback();
            return self.fallback_step();
        };
        self.step += 1;
        self.scan = Some(self.judge_scan(scan)?);
        self.far_moved = far_floor2.is_finite().then_some(FarMoved {
            step: self.step,
            builds: self.neighbors.builds,
            need: far_need,
            largest2: scan.d2.0,
        });
        self.timings.bookkeeping += lap(&mut t);
        let in_clusters = self
            .hybrid
            .as_ref()
            .map_or(0, |h| h.counters.cluster_particle_steps)
            - in_clusters_before;
        let share = in_clusters as f64 / self.particles.len() as f64;
        let fb = &mut self.fallback;
        fb.share = 0.875 * fb.share + 0.125 * share;
        if fb.share > FALLBACK_ENTER_SHARE {
            self.enter_fallback();
        }
        Ok(())
    }

    /// One pass over the particles after a hybrid step: the largest speed [m/s] and the largest
    /// displacement since the last list build [m] for the next step's list check, and the health
    /// check (non-finite values, a particle beyond a wall by more than its radius).
    fn scan_state(&self) -> Result<(f64, f64)> {
        let (lo, hi) = self.wall_planes();
        let p = &self.particles;
        let refs = &self.neighbors.reference;
        // Maxima do not depend on the order of the chunks; the first bad particle is the one
        // of lowest index, as in a serial scan.
        let ranges: Vec<(usize, usize)> = self.cuts.windows(2).map(|w| (w[0], w[1])).collect();
        let parts = par::map(ranges, |(a, b)| {
            let mut scan = StepScan::default();
            for i in a..b {
                let (x, r, v) = (p.positions[i], p.radii[i], p.velocities[i]);
                scan.push(i, x, v, r, refs[i], lo, hi);
            }
            scan
        });
        let scan = parts.into_iter().fold(StepScan::default(), StepScan::merge);
        self.judge_scan(scan)
    }

    /// The list-check figures of a scan (largest speed [m/s], sum of the two largest
    /// displacements [m]), or the error for its first unhealthy particle.
    fn judge_scan(&self, scan: StepScan) -> Result<(f64, f64)> {
        let p = &self.particles;
        if let Some(i) = scan.bad() {
            let x = p.positions[i];
            let what = if vec3::is_finite(x) && vec3::is_finite(p.velocities[i]) {
                "left the box through a wall"
            } else {
                "has a non-finite position or velocity"
            };
            return Err(Error::Numerical {
                step: self.step,
                time: self.time(),
                particle: p.ids[i],
                position: x,
                what: what.to_string(),
            });
        }
        Ok((scan.v2_max.sqrt(), scan.d2.pair_reach()))
    }

    /// Applies a pending second half kick, so that velocities are those at the current time.
    fn synchronize(&mut self) {
        if self.pending_kick {
            self.kick(self.soft_h());
            self.pending_kick = false;
        }
    }

    fn kick(&mut self, h: f64) {
        let p = &mut self.particles;
        let g = self.gravity;
        let v = split_at_cuts(&mut p.velocities, &self.cuts);
        let w = split_at_cuts(&mut p.angular_velocities, &self.cuts);
        let items: Vec<_> = v.into_iter().zip(w).zip(self.cuts.windows(2)).collect();
        let (forces, torques) = (&self.forces, &self.torques);
        let (im, ii) = (&p.inv_masses, &p.inv_inertias);
        let rotate = self.law.friction > 0.0;
        par::for_each(items, |((v, w), c)| {
            for k in 0..v.len() {
                let i = c[0] + k;
                let t = if rotate { torques[i] } else { vec3::ZERO };
                soft::half_kick(
                    &mut v[k], &mut w[k], &forces[i], &t, im[i], ii[i], g, h, rotate,
                );
            }
        });
    }

    /// The pending second half kick of the last step (if any), the first half kick of this one
    /// and the drift in one pass: `v += (F/m + g) h/2` (twice, in that order, so the rounding
    /// is that of two separate kicks), `x += v h`. Returns the sum of the two largest
    /// displacements since the last neighbour build [m] and the largest squared speed
    /// [m^2/s^2]; fails on a non-finite position or a particle that left the box.
    fn kick_drift(&mut self, h: f64) -> Result<(f64, f64)> {
        let (lo, hi) = self.wall_planes();
        let p = &mut self.particles;
        self.spheres.resize(p.len(), Sphere::default());
        let g = self.gravity;
        let x = split_at_cuts(&mut p.positions, &self.cuts);
        let spheres = split_at_cuts(&mut self.spheres, &self.cuts);
        let v = split_at_cuts(&mut p.velocities, &self.cuts);
        let w = split_at_cuts(&mut p.angular_velocities, &self.cuts);
        let items: Vec<_> = x
            .into_iter()
            .zip(spheres)
            .zip(v)
            .zip(w)
            .zip(self.cuts.windows(2))
            .collect();
        let (forces, torques) = (&self.forces, &self.torques);
        let (im, ii) = (&p.inv_masses, &p.inv_inertias);
        let rotate = self.law.friction > 0.0;
        let (refs, radii) = (&self.neighbors.reference, &p.radii);
        let pending = self.pending_kick;
        let results = par::map(items, |((((x, spheres), v), w), c)| {
            let (i0, i1) = (c[0], c[1]);
            let chunk = KickDriftChunk {
                x,
                spheres,
                v,
                w,
                forces: &forces[i0..i1],
                torques: if rotate { &torques[i0..i1] } else { &[] },
                inv_m: &im[i0..i1],
                inv_i: &ii[i0..i1],
                radii: &radii[i0..i1],
                refs: &refs[i0..i1],
            };
            // The per-step choices as constants, so that the loop tests none of them.
            let scan = match (pending, rotate) {
                (true, true) => chunk.run::<true, true>(g, h, lo, hi),
                (true, false) => chunk.run::<true, false>(g, h, lo, hi),
                (false, true) => chunk.run::<false, true>(g, h, lo, hi),
                (false, false) => chunk.run::<false, false>(g, h, lo, hi),
            };
            (scan.0, scan.1, scan.2.map(|k| i0 + k))
        });
        self.pending_kick = false;
        self.spheres_fresh = true;
        if let Some(i) = results.iter().find_map(|r| r.2) {
            let x = self.particles.positions[i];
            let what = if vec3::is_finite(x) && vec3::is_finite(self.particles.velocities[i]) {
                "left the box through a wall (the contact stiffness is too low for its speed, or the time step too long)".to_string()
            } else {
                "has a non-finite position or velocity".to_string()
            };
            return Err(Error::Numerical {
                step: self.step + 1,
                time: (self.step + 1) as f64 * self.dt,
                particle: self.particles.ids[i],
                position: x,
                what,
            });
        }
        Ok(results.iter().fold((Top2::default(), 0.0), |(a, b), r| {
            (a.merge(r.0), f64::max(b, r.1))
        }))
        .map(|(d, v2)| (d.pair_reach(), v2))
    }

    /// Wall planes per axis [m]: (0, L) on walled axes, (-inf, +inf) on periodic or open ones.
    fn wall_planes(&self) -> (Vec3, Vec3) {
        let l = self.domain.lengths.unwrap_or([0.0; 3]);
        let walled = [0, 1, 2].map(|k| self.domain.walled(k));
        (
            [0, 1, 2].map(|k| if walled[k] { 0.0 } else { f64::NEG_INFINITY }),
            [0, 1, 2].map(|k| if walled[k] { l[k] } else { f64::INFINITY }),
        )
    }

    /// As [`Simulation::rebuild_neighbors`], re-sorting the particle storage first when it is
    /// due (see [`SimulationParams::sort_every`]). Only between steps, where no index is held
    /// outside the simulation's own records.
    fn rebuild_neighbors_sorted(&mut self) {
        let b = self.neighbors.builds;
        if self.sort_every > 0 && b % self.sort_every == 0 {
            let start = Instant::now();
            self.wrap_periodic();
            self.sort_particles();
            self.timings.neighbor += start.elapsed().as_secs_f64();
        }
        self.rebuild_neighbors();
    }

    /// Number of spatial re-sorts of the particle storage so far.
    pub fn sorts(&self) -> u64 {
        self.sorts
    }

    /// Number of finer checks of the Verlet list so far: steps at which the two largest
    /// displacements since its build asked for a rebuild and the list was checked pair by pair
    /// (see [`NeighborList::holds_exact`] and [`NeighborList::holds_near`]); those that found it
    /// holding saved a build.
    pub fn near_checks(&self) -> u64 {
        self.near_checks
    }

    /// Moves the particles into Morton order of cells one largest diameter wide (ties keep the
    /// present order, so the result is deterministic), and relabels every record that holds a
    /// storage index. Nothing is done if the order is already right.
    pub fn sort_particles(&mut self) {
        // The pending events name particles by their present storage index.
        self.flush_events();
        self.far_moved = None;
        // The cells of `BoundingBox::generate`'s order, so that a generated box is in order at
        // the first build. (With the list's cells, 2 R_max + skin, the first sort moved every
        // particle: 0.2 s at 1e6 particles on one thread, 2 % of a 0.01 s run.)
        let r_max = self.particles.max_radius();
        let perm = crate::setup::spatial_order(&self.particles.positions, 2.0 * r_max);
        if perm.iter().enumerate().all(|(k, &i)| k == i as usize) {
            return;
        }
        let mut inv = vec![0u32; perm.len()];
        for (k, &i) in perm.iter().enumerate() {
            inv[i as usize] = k as u32;
        }
        // The records are independent and each is moved by one serial pass (in place, see
        // `permute_in_place`): the passes run side by side (on one thread, in turn). The list,
        // whose new arrays are the largest allocations, is moved on this thread (the first
        // task of a join stays on it), so that they come from this thread's heap, as the
        // list's other arrays do (a second heap would keep its own freed memory).
        let (perm, inv) = (&perm, &inv);
        let (particles, neighbors) = (&mut self.particles, &mut self.neighbors);
        let (tracker, hybrid) = (&mut self.tracker, self.hybrid.as_mut());
        let (forces, torques) = (&mut self.forces, &mut self.torques);
        let dissipated = &mut self.dissipated;
        let (wall_touching, wall_xi) = (&mut self.wall_touching, &mut self.wall_xi);
        par::join(
            || neighbors.permute(perm, inv),
            || {
                par::join(
                    || particles.permute(perm),
                    || {
                        let mut done = Vec::new();
                        tracker.permute(perm, inv);
                        permute_in_place(forces, perm, &mut done);
                        permute_in_place(torques, perm, &mut done);
                        permute_in_place(dissipated, perm, &mut done);
                        permute_in_place(wall_touching, perm, &mut done);
                        permute_in_place(wall_xi, perm, &mut done);
                        if let Some(h) = hybrid {
                            h.permute(perm, inv);
                        }
                    },
                )
            },
        );
        self.sorts += 1;
    }

    /// Wraps periodic coordinates into `[0, L)` (a no-op for particles already inside).
    fn wrap_periodic(&mut self) {
        if let Some(l) = self.domain.lengths {
            let p = &mut self.particles;
            for k in 0..3 {
                if !self.domain.periodic[k] {
                    continue;
                }
                for (i, (x, img)) in p.positions.iter_mut().zip(p.images.iter_mut()).enumerate() {
                    let shift = (x[k] / l[k]).floor();
                    if shift != 0.0 {
                        let before = x[k];
                        x[k] -= shift * l[k];
                        if x[k] >= l[k] {
                            x[k] -= l[k];
                        }
                        img[k] += shift as i32;
                        if let Some(h) = self.hybrid.as_mut() {
                            let mut delta = [0.0; 3];
                            delta[k] = x[k] - before;
                            h.shift_particle(i, delta);
                        }
                    }
                }
            }
        }
    }

    /// Whether the Verlet list still holds every pair whose gap can be below `need` [m], when
    /// the two largest displacements since its build (which sum to `reach` [m]) do not show it:
    /// without periodic axes pair by pair at the present positions for the particles that
    /// moved by half the margin (see [`NeighborList::holds_exact`]; it keeps the hybrid's list
    /// about 1.5 times as many steps as the bounds below, 190 builds in 3000 steps at 4000
    /// particles against 290), else by bounds pair by pair among near particles (see
    /// [`NeighborList::holds_near`]). Timed with the list builds it saves.
    ///
    /// A bounds check that passed leaves its least margin: once the two largest displacements
    /// have grown by as much since, the sums of the pairs it checked have most likely grown
    /// past it too (those of the fastest particles grow as fast), and the list is rebuilt
    /// without another check (which would most likely fail; a rebuild is never wrong).
    fn list_holds_near(&mut self, reach: f64, need: f64) -> bool {
        let start = Instant::now();
        let (positions, radii) = (&self.particles.positions, &self.particles.radii);
        // The last step's list of the particles that moved far, if it is for these positions
        // and was made from a threshold at most this check's.
        let far = self
            .far_moved
            .filter(|f| f.step == self.step && f.builds == self.neighbors.builds && need <= f.need)
            .and_then(|f| Some((&self.hybrid.as_ref()?.far_moved[..], f.largest2)));
        let holds = match self
            .neighbors
            .holds_exact(positions, radii, &self.domain, need, far)
        {
            Some(holds) => holds,
            None => {
                if let Some((slack, then)) = self.near_slack {
                    if reach - then >= slack {
                        return false;
                    }
                }
                let found = self
                    .neighbors
                    .holds_near(positions, &self.domain, reach, need);
                self.near_slack = found.map(|slack| (slack, reach));
                found.is_some()
            }
        };
        self.timings.neighbor += start.elapsed().as_secs_f64();
        self.near_checks += 1;
        holds
    }

    /// Wraps periodic coordinates into `[0, L)` and rebuilds the Verlet list.
    fn rebuild_neighbors(&mut self) {
        let start = Instant::now();
        self.near_slack = None;
        self.spheres_fresh = false;
        self.wrap_periodic();
        let friction = self.law.friction > 0.0;
        // The soft scheme keeps its contact history in the list; the hybrid keeps its soft
        // contacts in its own maps and walks each pair once, from the side that found it (`upper`).
        let soft = self.scheme == Scheme::Soft || self.fallback.active;
        self.neighbors.half = soft;
        self.neighbors.build_with(
            &self.particles.positions,
            &self.particles.radii,
            &self.domain,
            &self.shifts,
            friction,
            soft,
        );
        self.timings.neighbor += start.elapsed().as_secs_f64();
    }

    /// Evaluates all contact forces at the current positions with the current velocities, and
    /// feeds started/ended contacts to the collision statistics.
    /// `h` [s]: the step over which springs grow and dissipation accrues (0 at the start);
    /// `kick` [s]: the step these forces act over; `band` [m]: see `ForceInputs::band`.
    fn compute_forces(&mut self, h: f64, kick: f64, band: f64) {
        if !self.spheres_fresh {
            self.pack_spheres();
        }
        // Consumed: the next pass needs the next kick-drift's positions.
        self.spheres_fresh = false;
        debug_assert!(self
            .spheres
            .iter()
            .zip(&self.particles.positions)
            .all(|(s, x)| s.x == *x));
        let (wall_lo, wall_hi) = self.wall_planes();
        let friction = self.law.friction > 0.0;
        let p = &self.particles;
        let inp = ForceInputs {
            spheres: &self.spheres,
            velocities: &p.velocities,
            angular_velocities: &p.angular_velocities,
            masses: &p.masses,
            law: &self.law,
            shifts: &self.shifts,
            lengths: self.domain.lengths.unwrap_or([0.0; 3]),
            walled: [0, 1, 2].map(|k| self.domain.walled(k)),
            periodic: self.domain.periodic.iter().any(|&p| p),
            wall_lo,
            wall_hi,
            h,
            kick,
            band,
            dashpot: &self.dashpot,
        };
        let cuts = &self.cuts;
        let nl = &mut self.neighbors;
        let entry_cuts: Vec<usize> = cuts.iter().map(|&i| nl.start[i] as usize).collect();
        let forces = split_at_cuts(&mut self.forces, cuts);
        let mut torques = if friction {
            split_at_cuts(&mut self.torques, cuts)
        } else {
            Vec::new()
        };
        let diss = split_at_cuts(&mut self.dissipated, cuts);
        let entries = split_at_cuts(&mut nl.entries, &entry_cuts);
        let mut xi = if friction {
            split_at_cuts(&mut nl.xi, &entry_cuts)
        } else {
            Vec::new()
        };
        let mut wall_xi = if friction {
            split_at_cuts(&mut self.wall_xi, cuts)
        } else {
            Vec::new()
        };
        let touching = split_at_cuts(&mut self.wall_touching, cuts);
        let (starts, upper_end) = (&nl.start, &nl.upper_end);
        let items: Vec<_> = forces
            .into_iter()
            .zip(diss)
            .zip(entries)
            .zip(touching)
            .zip(
                self.change_buffers
                    .iter_mut()
                    .zip(self.reaction_buffers.iter_mut()),
            )
            .enumerate()
            .map(|(c, ((((f, d), e), t), ch))| {
                let tq = if friction {
                    Some(std::mem::take(&mut torques[c]))
                } else {
                    None
                };
                let x = if friction {
                    Some(std::mem::take(&mut xi[c]))
                } else {
                    None
                };
                let wx = if friction {
                    Some(std::mem::take(&mut wall_xi[c]))
                } else {
                    None
                };
                (c, (f, tq), d, e, t, ch, x, wx)
            })
            .collect();
        // From about SOFT_PREFETCH_MIN particles on the partners' positions and radii are
        // scattered over arrays larger than the last-level cache: fetched for the particle
        // SOFT_PREFETCH_AHEAD places ahead, from the first SOFT_PREFETCH_ENTRIES places of its
        // list row, whatever the row's length (the next particles' entries past its end),
        // without a loop over exactly the row: that loop mispredicted its exit about once a
        // particle, and cost more than the hints gained at 16384 - 1e5 particles (the force
        // pass 20 - 25 % slower there than without hints; 1e6: 13 % faster with these than
        // with the loop, 28 % than without hints). Below, the partners come from the
        // last-level cache fast enough (1e5: 1 - 5 % slower with the hints, 1.5e5 even, 3e5
        // 10 % faster). (16 places ahead instead of 8: 1e6 and 3e5 2 - 3 % faster, 4 and 32
        // no better.)
        let prefetch = self.particles.len() >= SOFT_PREFETCH_MIN;
        par::for_each(
            items,
            |(c, (f, mut tq), d, e, t, (ch, re), mut x, mut wx)| {
                ch.clear();
                re.clear();
                let first = cuts[c];
                let base = starts[first] as usize;
                let prefetch = prefetch && !e.is_empty();
                let last = e.len().saturating_sub(1);
                for k in 0..f.len() {
                    let i = first + k;
                    if prefetch && k + SOFT_PREFETCH_AHEAD < f.len() {
                        let a = i + SOFT_PREFETCH_AHEAD;
                        let lo = starts[a] as usize - base;
                        for t in 0..SOFT_PREFETCH_ENTRIES {
                            let ea = e[(lo + t).min(last)];
                            par::prefetch(&inp.spheres[ea.j as usize]);
                        }
                    }
                    // The pairs that i found itself: each pair once (see `soft`).
                    let (lo, hi) = (starts[i] as usize - base, upper_end[i] as usize - base);
                    let xi_i: &mut [Vec3] = match x.as_deref_mut() {
                        Some(s) => &mut s[lo..hi],
                        None => &mut [],
                    };
                    let load = soft::particle_forces(
                        i,
                        &inp,
                        ForceOutputs {
                            dissipated: &mut d[k],
                            entries: &mut e[lo..hi],
                            xi: xi_i,
                            wall_touching: &mut t[k],
                            wall_xi: wx.as_deref_mut().map(|s| &mut s[k]),
                            changes: ch,
                            reactions: re,
                        },
                    );
                    f[k] = load.force;
                    if let Some(tq) = tq.as_deref_mut() {
                        tq[k] = load.torque;
                    }
                }
            },
        );
        self.apply_reactions();
        // All ends of this evaluation before any start, whatever chunk reported them: a
        // contact that ended and one that started here never coexisted.
        self.tracker.apply_batches(&self.change_buffers);
    }

    /// Packs the present positions and radii for the force pass (after a list build, or
    /// before the first pass).
    fn pack_spheres(&mut self) {
        let p = &self.particles;
        self.spheres.resize(p.len(), Sphere::default());
        let parts = split_at_cuts(&mut self.spheres, &self.cuts);
        let items: Vec<_> = parts.into_iter().zip(self.cuts.windows(2)).collect();
        par::for_each(items, |(s, c)| {
            for (k, s) in s.iter_mut().enumerate() {
                let i = c[0] + k;
                *s = Sphere {
                    x: p.positions[i],
                    r: p.radii[i],
                };
            }
        });
    }

    /// Adds the partners' shares of the pair contacts queued by the force pass (see
    /// [`apply_reactions`]).
    fn apply_reactions(&mut self) {
        let total: usize = self.reaction_buffers.iter().map(Vec::len).sum();
        // Few reactions (a gas): one serial pass is cheaper than grouping them.
        let grouped = total > self.forces.len() / 8;
        apply_reactions(
            &self.reaction_buffers,
            &self.cuts,
            &mut self.forces,
            &mut self.torques,
            &mut self.dissipated,
            grouped,
        );
    }

    /// Energies and contact counts of the current state.
    pub fn sample(&self) -> Sample {
        let mut s = self.sample_state();
        if let (Some(h), true) = (&self.hybrid, self.fallback.active) {
            s.dissipated_normal += h.dissipated;
            s.dissipated_tangential += h.dissipated_t;
        }
        s
    }

    fn sample_state(&self) -> Sample {
        if let (Some(h), false) = (&self.hybrid, self.fallback.active) {
            // Stored velocities are post-collision for open binaries (kinetic energy of an
            // elastic gas stays flat); their loss is booked at once; elastic energy is that of the
            // persistent soft contacts of clusters.
            // Sums per fixed chunk, added in chunk order: the same for any thread count.
            let p = &self.particles;
            let g = self.gravity;
            let lengths = self.domain.lengths.unwrap_or([0.0; 3]);
            let ranges: Vec<(usize, usize)> = self.cuts.windows(2).map(|w| (w[0], w[1])).collect();
            let parts = par::map(ranges, |(a, b)| {
                let mut s = [0.0f64; 3];
                for i in a..b {
                    s[0] += 0.5 * p.masses[i] * vec3::norm2(p.velocities[i]);
                    s[1] += 0.5 * p.inertia(i) * vec3::norm2(p.angular_velocities[i]);
                    s[2] -= p.masses[i] * vec3::dot(g, p.unwrapped(i, lengths));
                }
                s
            });
            let (mut kin, mut rot, mut pot) = (0.0, 0.0, 0.0);
            for s in parts {
                kin += s[0];
                rot += s[1];
                pot += s[2];
            }
            let (pp, pw) = self.tracker.open_contacts();
            return Sample {
                step: self.step,
                time: self.time(),
                kinetic_translational: kin,
                kinetic_rotational: rot,
                elastic: h.elastic_energy(p, &self.law, &self.domain),
                potential: pot,
                dissipated_normal: h.dissipated,
                dissipated_tangential: h.dissipated_t,
                particle_contacts: pp,
                wall_contacts: pw,
            };
        }
        let p = &self.particles;
        let ranges: Vec<(usize, usize)> = self.cuts.windows(2).map(|w| (w[0], w[1])).collect();
        let k_t = self.law.tangential_stiffness();
        let k_n = self.law.stiffness;
        let lengths = self.domain.lengths.unwrap_or([0.0; 3]);
        let g = self.gravity;
        let nl = &self.neighbors;
        let parts = par::map(ranges, |(a, b)| {
            let mut s = [0.0f64; 6];
            for i in a..b {
                let v = p.velocities[i];
                s[0] += 0.5 * p.masses[i] * vec3::norm2(v);
                s[1] += 0.5 * p.inertia(i) * vec3::norm2(p.angular_velocities[i]);
                s[3] -= p.masses[i] * vec3::dot(g, p.unwrapped(i, lengths));
                s[4] += self.dissipated[i][0];
                s[5] += self.dissipated[i][1];
                let lo = nl.start[i] as usize;
                // Each pair once: its state is in the entry of the particle that found it.
                for (k, e) in nl.upper(i).iter().enumerate() {
                    if e.touching {
                        let j = e.j as usize;
                        let d = vec3::sub(
                            vec3::add(p.positions[j], self.shifts[e.image as usize]),
                            p.positions[i],
                        );
                        let delta = p.radii[i] + p.radii[j] - vec3::norm(d);
                        s[2] += 0.5 * k_n * delta * delta;
                        if !nl.xi.is_empty() {
                            s[2] += 0.5 * k_t * vec3::norm2(nl.xi[lo + k]);
                        }
                    }
                }
                let t = self.wall_touching[i];
                if t != 0 {
                    for bit in 0..6u8 {
                        if t & (1 << bit) != 0 {
                            let axis = (bit / 2) as usize;
                            let gap =
                                Wall::from_index(bit).gap(p.positions[i], p.radii[i], lengths);
                            s[2] += 0.5 * k_n * gap * gap;
                            if !self.wall_xi.is_empty() {
                                s[2] += 0.5 * k_t * vec3::norm2(self.wall_xi[i][axis]);
                            }
                        }
                    }
                }
            }
            s
        });
        let mut tot = [0.0f64; 6];
        for s in parts {
            for k in 0..6 {
                tot[k] += s[k];
            }
        }
        let (pp, pw) = self.tracker.open_contacts();
        Sample {
            step: self.step,
            time: self.time(),
            kinetic_translational: tot[0],
            kinetic_rotational: tot[1],
            elastic: tot[2],
            potential: tot[3],
            dissipated_normal: tot[4],
            dissipated_tangential: tot[5],
            particle_contacts: pp,
            wall_contacts: pw,
        }
    }
}

/// Adds the partners' shares of the pair contacts (`bufs`, one list per particle chunk of
/// `cuts`) to their `forces`, `torques` (empty without friction: every torque is zero) and
/// dissipation `diss`, in the order of the chunks and, within a chunk, of the force pass, so
/// that every particle's sum has the same order for any thread count. `grouped` (for many
/// reactions: dense packings) and more than one thread: added in parallel over pieces of the
/// particles (whole chunks, one piece per thread), each adding only into its own particles;
/// else one serial pass. Both give the same sums, bit for bit.
///
/// A piece takes, in this order, the reactions onto its particles queued by the pieces before
/// it, its own, and those of the pieces after it, each in the pass order: for every particle
/// that is the serial pass's order. The reactions onto another piece's particles (few: partners
/// are near in the storage's order, and a piece is a long run of it) are listed by a first
/// parallel pass, and every piece reads every piece's list. (Until the twenty-sixth session the
/// reactions were grouped by a comparison sort of (partner, chunk, place), on one thread too:
/// in a settled bed of 4000 particles that sort took a quarter of the soft sphere's step.)
fn apply_reactions(
    bufs: &[Vec<Reaction>],
    cuts: &[usize],
    forces: &mut [Vec3],
    torques: &mut [Vec3],
    diss: &mut [[f64; 2]],
    grouped: bool,
) {
    let add = |f: &mut Vec3, t: Option<&mut Vec3>, d: &mut [f64; 2], r: &Reaction| {
        *f = vec3::add(*f, r.load.force);
        if let Some(t) = t {
            *t = vec3::add(*t, r.load.torque);
        }
        d[0] += r.dissipated[0];
        d[1] += r.dissipated[1];
    };
    let chunks = cuts.len() - 1;
    let pieces = par::threads().clamp(1, chunks.max(1));
    if !grouped || pieces == 1 {
        for r in bufs.iter().flatten() {
            let j = r.j as usize;
            add(&mut forces[j], torques.get_mut(j), &mut diss[j], r);
        }
        return;
    }
    let piece_chunks: Vec<usize> = (0..=pieces).map(|p| p * chunks / pieces).collect();
    let piece_cuts: Vec<usize> = piece_chunks.iter().map(|&k| cuts[k]).collect();
    // Whether particle j is in piece p (plain loops below: the iterator adaptors were not
    // inlined, 3 % of a dense bed's step on two threads).
    let within = |p: usize, j: u32| {
        (j as usize).wrapping_sub(piece_cuts[p]) < piece_cuts[p + 1] - piece_cuts[p]
    };
    let outboxes: Vec<Vec<(u32, u32)>> = par::map((0..pieces).collect(), |p| {
        let mut out = Vec::new();
        for c in piece_chunks[p]..piece_chunks[p + 1] {
            for (k, r) in bufs[c].iter().enumerate() {
                if !within(p, r.j) {
                    out.push((c as u32, k as u32));
                }
            }
        }
        out
    });
    let t = if torques.is_empty() {
        (0..pieces).map(|_| &mut [][..]).collect()
    } else {
        split_at_cuts(torques, &piece_cuts)
    };
    let items: Vec<_> = split_at_cuts(forces, &piece_cuts)
        .into_iter()
        .zip(t)
        .zip(split_at_cuts(diss, &piece_cuts))
        .enumerate()
        .collect();
    let outboxes = &outboxes;
    par::for_each(items, |(p, ((f, t), d))| {
        let base = piece_cuts[p];
        let mut add_here = |r: &Reaction| {
            let jj = r.j as usize - base;
            add(&mut f[jj], t.get_mut(jj), &mut d[jj], r);
        };
        for (q, outbox) in outboxes.iter().enumerate() {
            if q == p {
                for buf in &bufs[piece_chunks[p]..piece_chunks[p + 1]] {
                    for r in buf {
                        if within(p, r.j) {
                            add_here(r);
                        }
                    }
                }
                continue;
            }
            for &(c, k) in outbox {
                let r = &bufs[c as usize][k as usize];
                if within(p, r.j) {
                    add_here(r);
                }
            }
        }
    });
}

/// Feeds contact events to the statistics in time order; at equal times ends first (they never
/// coexisted). The key orders every field of an event, so the order does not depend on the
/// order the events came in.
fn apply_events(tracker: &mut CollisionTracker, events: &[(f64, ContactChange)]) {
    tracker.apply_timed(events);
}

/// The skin to use and the cautions for the speeds present; refuses a stiffness so low that a
/// head-on contact at the largest speeds would overlap by more than the smallest radius.
fn speed_checks(
    p: &Particles,
    law: &ContactLaw,
    params: &SimulationParams,
    dt: f64,
    default_skin: f64,
) -> Result<(f64, Vec<String>)> {
    let mut warnings = Vec::new();
    let v_max = p
        .velocities
        .iter()
        .map(|v| vec3::norm(*v))
        .fold(0.0, f64::max);
    let r_min = p.radii.iter().copied().fold(f64::INFINITY, f64::min);
    let m_min = p.masses.iter().copied().fold(f64::INFINITY, f64::min);
    // Undamped peak overlap of the lightest pair meeting head-on at 2 v_max (E7-E8):
    // delta = g / omega_0 with omega_0 = sqrt(k / m_eff); damping only lowers it.
    let omega0 = (law.stiffness / (0.5 * m_min)).sqrt();
    let overlap = 2.0 * v_max / omega0;
    if p.len() > 1 && overlap > r_min {
        return Err(Error::config(
            "stiffness",
            law.stiffness,
            format!(
                "too soft for the speeds present: two of the lightest particles meeting head-on \
                 at 2 x the largest speed ({v_max:.3e} m/s) would overlap by {overlap:.3e} m, more \
                 than the smallest radius {r_min:.3e} m; raise the stiffness (N/m) or lower the \
                 speeds"
            ),
        ));
    }
    if p.len() > 1 && overlap > 0.1 * r_min {
        warnings.push(format!(
            "stiffness = {} N/m is low for the speeds present: head-on overlaps up to {:.0} % \
             of the smallest radius (keep below 10 % for the linear contact law to hold)",
            law.stiffness,
            100.0 * overlap / r_min
        ));
    }
    // The list must hold every pair that can touch within one step (hybrid: 4 v_max dt,
    // see `hybrid_step`; soft: a rebuild when two displacements sum to the skin).
    let reach = match params.scheme {
        Scheme::Hybrid => 4.0 * v_max * dt,
        Scheme::Soft => 2.0 * v_max * dt,
    };
    let skin = match params.skin {
        Some(s) => {
            if s <= 2.0 * reach && s > 0.0 {
                warnings.push(format!(
                    "skin = {s:.3e} m is small for the speeds present: the fastest particles \
                     cross it in {:.1} steps, so the neighbour list is rebuilt about every step \
                     (slow); a skin of at least {:.3e} m is advised",
                    s / (v_max * dt).max(f64::MIN_POSITIVE),
                    4.0 * reach
                ));
            }
            s
        }
        // Without a user's choice, widen the default so a rebuild covers a few steps.
        None => default_skin.max(4.0 * reach),
    };
    Ok((skin, warnings))
}

/// A caution when the soft steps of the run (the soft sphere's dt, the hybrid's cluster
/// sub-steps dt / n_sub) integrate a head-on contact with a restitution off e by more than
/// [`accuracy::RESTITUTION_TOLERANCE`] at some phase of its start (strongly damped contacts at
/// a coarse step; see [`accuracy`]).
pub(crate) fn restitution_warning(params: &SimulationParams, law: &ContactLaw) -> Option<String> {
    let e = law.restitution;
    let (name, f, what) = match params.scheme {
        Scheme::Soft => (
            "dt_factor",
            params.dt_factor,
            "integrates head-on collisions",
        ),
        Scheme::Hybrid => (
            "n_sub",
            params.n_sub as f64,
            "integrates head-on contacts in multi-body clusters (binary collisions are exact)",
        ),
    };
    let tolerance = accuracy::RESTITUTION_TOLERANCE;
    let found = accuracy::restitution_range(law.zeta, accuracy::step_at(law.zeta, f));
    let error = accuracy::range_error(e, found);
    if error <= tolerance {
        return None;
    }
    let range = match found {
        Some((lo, hi)) => format!(
            "with a restitution of {lo:.4} to {hi:.4} instead of e = {e} ({:.0} % off at the \
             worst phase of a contact's start within a step)",
            100.0 * error
        ),
        None => format!("with e = {e} at a step where some contacts do not end"),
    };
    let advice = match accuracy::steps_for_error(e, f, tolerance) {
        Some(n) => format!("; {name} >= {n} keeps it within {:.0} %", 100.0 * tolerance),
        None => String::new(),
    };
    Some(format!("{name} = {f} {what} {range}{advice}"))
}

/// t_coll [s] of the lightest particle pair (E6), or of the wall contact for a single particle.
fn shortest_collision_time(p: &Particles, law: &ContactLaw) -> f64 {
    let mut m1 = f64::INFINITY;
    let mut m2 = f64::INFINITY;
    for &m in &p.masses {
        if m < m1 {
            m2 = m1;
            m1 = m;
        } else if m < m2 {
            m2 = m;
        }
    }
    if p.len() == 1 {
        law.collision_time(m1)
    } else {
        law.collision_time(effective_mass(m1, m2))
    }
}

/// Refuses centres outside the walls, overlaps as deep as the smaller radius of the pair, and
/// periodic boxes too short for the minimum-image convention; wraps positions on periodic axes
/// into `[0, L)`. Contacts at
/// the start (a packing or a settled bed from another code, a LAMMPS data file of a state with
/// contacts) are accepted, each overlap below the smaller radius of its pair (a wall's: below
/// the particle's radius, so that its centre is inside the box); returns whether there are any.
/// The soft scheme's first force evaluation, at construction, finds them touching, so that the
/// initial energy includes their springs; the hybrid, whose binaries start from an approach,
/// starts such a state in its soft-sphere fallback (see `Simulation::new`).
fn validate_geometry(p: &mut Particles, domain: &Domain, skin: f64) -> Result<bool> {
    let mut contacts = false;
    let r_max = p.max_radius();
    if let Some(l) = domain.lengths {
        for k in 0..3 {
            let axis = ["x", "y", "z"][k];
            if domain.periodic[k] {
                let need = 2.0 * (2.0 * r_max + skin);
                if l[k] <= need {
                    return Err(Error::config(
                        format!("box[{k}]"),
                        l[k],
                        format!(
                            "a periodic axis must be longer than 2 (2 R_max + skin) = {need:.6e} m"
                        ),
                    ));
                }
                for (x, img) in p.positions.iter_mut().zip(p.images.iter_mut()) {
                    let s = (x[k] / l[k]).floor();
                    x[k] -= s * l[k];
                    img[k] += s as i32;
                }
            } else {
                for i in 0..p.len() {
                    let (x, r) = (p.positions[i][k], p.radii[i]);
                    if !(x > 0.0 && x < l[k]) {
                        return Err(Error::config(
                            format!("positions[{}]", p.ids[i]),
                            format!("{x:.6e} m on {axis}"),
                            format!(
                                "the centre of a particle must lie inside the walls: 0 < {axis} < {:.6e} m (an overlap with a wall below the radius, {r:.3e} m, is accepted)",
                                l[k]
                            ),
                        ));
                    }
                    contacts |= x < r || x > l[k] - r;
                }
            }
        }
    }
    // A list with zero skin holds exactly the overlapping pairs.
    let shifts = domain.image_shifts();
    let mut probe = NeighborList::new(0.0);
    probe.build(&p.positions, &p.radii, domain, &shifts, false);
    for i in 0..p.len() {
        for e in probe.of(i) {
            let j = e.j as usize;
            let d = vec3::sub(
                vec3::add(p.positions[j], shifts[e.image as usize]),
                p.positions[i],
            );
            let overlap = p.radii[i] + p.radii[j] - vec3::norm(d);
            let r_min = p.radii[i].min(p.radii[j]);
            contacts = true;
            if overlap < r_min {
                continue;
            }
            let (a, b) = (p.ids[i].min(p.ids[j]), p.ids[i].max(p.ids[j]));
            return Err(Error::config(
                "positions",
                format!("particles {a} and {b} overlap by {overlap:.3e} m"),
                format!(
                    "an initial overlap must be below the smaller radius of the pair, {r_min:.3e} m"
                ),
            ));
        }
    }
    Ok(contacts)
}

#[cfg(test)]
mod tests {
    use super::{apply_reactions, par, Reaction, StepScan, Top2};
    use crate::integrate::soft::Load;

    #[test]
    fn the_health_scan_flags_the_first_centre_beyond_a_wall_by_more_than_its_radius() {
        // Walls at 0 and 1 on x, open on y and z (infinite planes); radius 0.1.
        let (lo, hi) = (
            [0.0, f64::NEG_INFINITY, f64::NEG_INFINITY],
            [1.0, f64::INFINITY, 1e300],
        );
        let r = 0.1;
        let v = [1.0, 0.0, 0.0];
        let scan_of = |xs: &[[f64; 3]], vs: &[[f64; 3]]| {
            let mut s = StepScan::default();
            for (i, (&x, &v)) in xs.iter().zip(vs).enumerate() {
                s.push(i, x, v, r, x, lo, hi);
            }
            s.bad()
        };
        let inside = [0.5, 3.0, -7.0];
        // Centres past a plane by less than the radius are healthy (a contact's overlap).
        let touching = [[-0.05, 0.0, 0.0], [1.0999, 0.0, 0.0], [0.0, 0.0, 0.0]];
        assert_eq!(
            scan_of(&[inside, touching[0], touching[1], touching[2]], &[v; 4]),
            None
        );
        // Past it by more: the first such one, whichever test caught it.
        let out = [[-0.2, 0.0, 0.0], [1.2, 0.0, 0.0]];
        assert_eq!(scan_of(&[inside, out[1], inside, out[0]], &[v; 4]), Some(1));
        assert_eq!(scan_of(&[inside, inside, out[0]], &[v; 3]), Some(2));
        // Non-finite positions and velocities, and speeds beyond 1e154 m/s.
        let nan = [f64::NAN, 0.5, 0.5];
        assert_eq!(scan_of(&[inside, nan], &[v; 2]), Some(1));
        assert_eq!(
            scan_of(&[inside, [0.5, f64::INFINITY, 0.0]], &[v; 2]),
            Some(1)
        );
        assert_eq!(
            scan_of(&[inside, inside], &[v, [f64::NAN, 0.0, 0.0]]),
            Some(1)
        );
        assert_eq!(scan_of(&[inside, inside], &[[2e154, 0.0, 0.0], v]), Some(0));
    }

    #[test]
    fn grouped_reactions_sum_as_the_serial_pass_on_any_thread_count() {
        // Pseudo-random reactions (an LCG) onto 1000 particles, several per partner.
        let n = 1000;
        let cuts = par::chunk_cuts(n);
        let mut state = 12345u64;
        let mut next = move || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        let bufs: Vec<Vec<Reaction>> = (0..cuts.len() - 1)
            .map(|_| {
                (0..700)
                    .map(|_| Reaction {
                        j: (next() * n as f64) as u32,
                        load: Load {
                            force: [next() - 0.5, next() * 1e-3, -next()],
                            torque: [next(), 0.0, next() - 0.3],
                        },
                        dissipated: [next() * 1e-9, next()],
                    })
                    .collect()
            })
            .collect();
        let start = |k: usize| (vec![[0.0; 3]; k], vec![[0.0; 3]; k], vec![[0.0; 2]; k]);
        let (mut f0, mut t0, mut d0) = start(n);
        apply_reactions(&bufs, &cuts, &mut f0, &mut t0, &mut d0, false);
        for threads in [1, 2, 3] {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            let (mut f1, mut t1, mut d1) = start(n);
            pool.install(|| apply_reactions(&bufs, &cuts, &mut f1, &mut t1, &mut d1, true));
            assert_eq!(f0, f1, "{threads} threads");
            assert_eq!(t0, t1, "{threads} threads");
            assert_eq!(d0, d1, "{threads} threads");
            // Without friction there is no torque array: the forces are the same.
            let (mut f2, _, mut d2) = start(n);
            pool.install(|| apply_reactions(&bufs, &cuts, &mut f2, &mut [], &mut d2, true));
            assert_eq!(f0, f2, "{threads} threads, no torques");
        }
        // About 2.8 reactions per particle: most particles sum several.
        let hit = f0.iter().filter(|&&f| f != [0.0; 3]).count();
        assert!(hit > 9 * n / 10, "only {hit} particles got a reaction");
    }

    #[test]
    fn top2_keeps_the_two_largest_whatever_the_split() {
        let xs = [4.0, 1.0, 9.0, 9.0, 0.0, 16.0, 2.0];
        let mut all = Top2::default();
        xs.iter().for_each(|&x| all.push(x));
        assert_eq!(all, Top2(16.0, 9.0));
        assert_eq!(all.pair_reach(), 7.0);
        for cut in 0..=xs.len() {
            let (mut a, mut b) = (Top2::default(), Top2::default());
            xs[..cut].iter().for_each(|&x| a.push(x));
            xs[cut..].iter().for_each(|&x| b.push(x));
            assert_eq!(a.merge(b), all, "split at {cut}");
        }
    }
}
