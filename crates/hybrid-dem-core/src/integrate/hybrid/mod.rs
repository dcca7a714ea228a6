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
//!
//! Here: the state, the step in the order above (pass 2, the rounds of cluster integrations, the
//! free flight and the close of windows inline), the fallback's hand-over. Its parts:
//! `kinematics` (paths and swept contact times, E14-E16), `graph` (the contact graph's tests
//! with their line predictions, the union-find and the components, 5.2), `binary` (analytic
//! binaries, E18-E27) and `cluster` (soft-sphere sub-steps with closure, section 6).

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

mod binary;
mod cluster;
mod graph;
mod kinematics;

use binary::*;
use cluster::*;
use graph::*;
use kinematics::*;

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

/// Items from which a list of the step is sorted in parallel (below, the threads' start costs
/// more than they save).
const PARALLEL_SORT_MIN: usize = 1 << 14;

/// List entries of a tentative binary's particles whose data pass 2 prefetches (the full rows
/// hold about six; see there).
const PASS2_PREFETCH_ENTRIES: usize = 6;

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
        // The binaries that joined a cluster are dropped where they stand (`a` = NONE, as the
        // cluster rounds below drop the ones they absorb), so the others keep their places and
        // index: found from the members (both particles of such a binary are members), not by
        // moving every later 296-byte record down (at 1e6 particles, with the index made anew,
        // 0.65 ms of a step on two threads).
        for &i in &members {
            if let kb @ 1.. = self.binary_of[i as usize] {
                binaries[kb as usize - 1].drop_from(&mut self.binary_of);
            }
        }
        // The clusters in the order of their roots, each listing its particles by index.
        let mut grouping = std::mem::take(&mut self.buffers.grouping);
        grouping.clear();
        for &i in &members {
            grouping.push((self.uf.find(i), i));
        }
        // Every pair is distinct (a particle is in one cluster): the same order on any number
        // of threads. (At 1e6 particles on two threads the grouping, with its sort serial,
        // took 0.7 ms of a step: 25 000 pairs.)
        if grouping.len() >= PARALLEL_SORT_MIN {
            par::sort_unstable_by(&mut grouping, |a, b| a.cmp(b));
        } else {
            grouping.sort_unstable();
        }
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
                                bin.drop_from(&mut self.binary_of);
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
