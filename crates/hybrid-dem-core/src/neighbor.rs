//! Neighbour search: a cell list that feeds a full Verlet list with skin, and a brute-force
//! search kept as the test oracle.
//!
//! The Verlet list of particle i holds every j != i (and the periodic image of j) whose surface
//! gap is below `skin`: `|x_j + s - x_i| < R_i + R_j + skin`. Each pair is found once (a half
//! stencil over cell-sorted positions) and stored from both sides: first in the list of the
//! particle that found it (`upper`, each pair once: the soft scheme's force pass and the hybrid
//! walk these), then transposed into the partner's (for the hybrid's per-particle tests; the
//! soft scheme's lists, `half`, keep no transposes). The
//! list stays valid while the two largest displacements since the build sum to less than `skin`
//! (then no pair can have closed the gap unseen); when they do not, the hybrid checks the sums
//! of near pairs only ([`NeighborList::holds_near`]) before it rebuilds, since at large N the
//! two largest displacements are those of two particles far apart.
//!
//! Per-entry contact state (`touching`, the tangential spring `xi`) lives beside the entry of the
//! particle that found the pair (its `upper` entries; the transposes carry none) and is carried
//! over to the new list at every rebuild, keyed by the partner j (only one image of j can be
//! within reach, since the box is validated to be longer than twice the list cut-off).

use crate::domain::{image_code, Domain, IDENTITY_IMAGE};
use crate::par;
use crate::vec3::{self, Vec3};

/// One neighbour of a particle.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub struct Entry {
    /// Storage index of the neighbour.
    pub j: u32,
    /// Periodic image of j that is near i (see [`crate::domain::image_code`]).
    pub image: u8,
    /// Whether the pair overlapped at the last force evaluation.
    pub touching: bool,
}

/// Pieces of the particles that a grid's counting sort splits between threads at most (each
/// holds a count per cell: 4 bytes per cell and piece while the grid is built).
const SORT_PIECES: usize = 4;

/// Lower and upper bounds of a set of positions on each axis [m].
type Bounds = ([f64; 3], [f64; 3]);

/// The bounds of `positions`, per fixed chunk in parallel (min and max do not depend on the
/// order).
fn bounds(positions: &[Vec3]) -> Bounds {
    let cuts = par::chunk_cuts(positions.len());
    let ranges: Vec<(usize, usize)> = cuts.windows(2).map(|w| (w[0], w[1])).collect();
    let widen = |(mut lo, mut hi): Bounds, (l, h): Bounds| {
        for k in 0..3 {
            lo[k] = lo[k].min(l[k]);
            hi[k] = hi[k].max(h[k]);
        }
        (lo, hi)
    };
    let none: Bounds = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    let parts = par::map(ranges, |(a, b)| {
        positions[a..b]
            .iter()
            .fold(none, |acc, &x| widen(acc, (x, x)))
    });
    parts.into_iter().fold(none, widen)
}

/// `max` as one instruction: a select, without `f64::max`'s NaN handling (the scans that use
/// it report non-finite values by their own test).
#[inline(always)]
pub(crate) fn larger(a: f64, b: f64) -> f64 {
    if b > a {
        b
    } else {
        a
    }
}

#[inline(always)]
fn smaller(a: f64, b: f64) -> f64 {
    if b < a {
        b
    } else {
        a
    }
}

/// The two largest of a set of non-negative values (squared displacements [m^2]): a pair that
/// was not in the Verlet list has closed its gap by at most the sum of its two particles'
/// displacements, so the list stays valid while the two largest displacements sum to less than
/// the skin (twice the largest would be the cruder bound).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub(crate) struct Top2(pub(crate) f64, pub(crate) f64);

impl Top2 {
    /// Branch-free (the per-particle scans of both schemes run it for every particle): the
    /// largest of the old pair and x, and the larger of the old second and the smaller of the
    /// old first and x, which is the same pair as the obvious branches give.
    #[inline]
    pub(crate) fn push(&mut self, x: f64) {
        let first = self.0;
        self.0 = larger(first, x);
        self.1 = larger(self.1, smaller(first, x));
    }
    pub(crate) fn merge(mut self, o: Top2) -> Top2 {
        self.push(o.0);
        self.push(o.1);
        self
    }
    /// Sum of the square roots [m].
    pub(crate) fn pair_reach(self) -> f64 {
        self.0.sqrt() + self.1.sqrt()
    }
}

/// A uniform grid of cells, each at least `cell` wide, with particles bucketed by counting sort.
#[derive(Debug, Clone)]
pub struct CellGrid {
    origin: Vec3,
    width: Vec3,
    pub dims: [usize; 3],
    periodic: [bool; 3],
    /// CSR offsets into `particles`, one per cell plus one.
    pub cell_start: Vec<u32>,
    /// Particle indices, sorted by cell, ascending within a cell (followed, in the list
    /// search's grid below `STRAIGHT_MAX_PARTICLES` particles, by `RUN_LANES` places of
    /// padding).
    pub particles: Vec<u32>,
    /// Cell of every particle.
    pub cell_of: Vec<u32>,
    /// Place of every particle in `particles`.
    pub rank: Vec<u32>,
}

/// Share of the particles at risk [-] above which [`NeighborList::holds_exact`] asks for a
/// rebuild instead of testing them (a particle at risk is tested against the particles of 27
/// cells, about 1.3 each at the paper's solids fraction 0.4).
pub const EXACT_RISK_SHARE: f64 = 0.05;

/// Places of each run of cells that the list search tests in straight-line code, below
/// `STRAIGHT_MAX_PARTICLES` particles (see there).
const RUN_LANES: usize = 6;

/// Particles from which the list search tests each run's candidates one by one (see
/// `RUN_LANES`).
const STRAIGHT_MAX_PARTICLES: usize = 16_384;

/// Makes the capacity of the empty `v` about `len`: exact when it grows (the amortised doubling
/// of a plain resize would leave up to twice the memory the list needs), and shrunk when it
/// holds more than a quarter too much.
pub(crate) fn fit<T>(v: &mut Vec<T>, len: usize) {
    if v.capacity() < len {
        v.reserve_exact(len);
    } else if v.capacity() > len + len / 4 + 1024 {
        v.shrink_to(len);
    }
}

impl CellGrid {
    /// Buckets `positions` into cells no narrower than `cell` [m]. Positions on periodic axes
    /// must lie in `[0, L)` up to the drift allowed by the skin.
    pub fn new(positions: &[Vec3], domain: &Domain, cell: f64) -> Self {
        CellGrid::new_within(bounds(positions), positions, domain, cell)
    }

    /// As [`CellGrid::new`], with the bounds of `positions` known.
    fn new_within(b: Bounds, positions: &[Vec3], domain: &Domain, cell: f64) -> Self {
        let mut grid = CellGrid::frame_within(b, positions.len(), domain, cell);
        grid.bucket(positions);
        grid
    }

    /// The grid's frame alone (origin, widths, cell counts) for `n` positions within `(lo,
    /// hi)` [m] and cells no narrower than `cell` [m]: no particle is bucketed (the arrays are
    /// empty).
    fn frame_within((lo, hi): Bounds, n: usize, domain: &Domain, cell: f64) -> Self {
        let mut origin = [0.0; 3];
        let mut extent = [0.0; 3];
        for k in 0..3 {
            if domain.periodic[k] {
                extent[k] = domain.lengths.expect("periodic axis has a length")[k];
            } else {
                origin[k] = lo[k];
                extent[k] = (hi[k] - lo[k]).max(0.0);
            }
        }
        // Cap the number of cells near 2N (a dilute gas in a huge domain must not allocate a
        // grid much larger than the particle count).
        let mut cell = cell;
        loop {
            let cells: f64 = (0..3)
                .map(|k| (extent[k] / cell).floor().max(1.0))
                .product();
            if cells <= 2.0 * n as f64 + 27.0 {
                break;
            }
            cell *= 1.26;
        }
        let mut dims = [1usize; 3];
        let mut width = [cell; 3];
        for k in 0..3 {
            dims[k] = ((extent[k] / cell).floor() as usize).max(1);
            width[k] = if dims[k] > 1 {
                extent[k] / dims[k] as f64
            } else {
                extent[k].max(cell)
            };
        }
        CellGrid {
            origin,
            width,
            dims,
            periodic: domain.periodic,
            cell_start: Vec::new(),
            particles: Vec::new(),
            cell_of: Vec::new(),
            rank: Vec::new(),
        }
    }

    /// Buckets `positions` (those the frame was made for) by counting sort.
    fn bucket(&mut self, positions: &[Vec3]) {
        let n = positions.len();
        let cuts = par::chunk_cuts(n);
        let ranges: Vec<(usize, usize)> = cuts.windows(2).map(|w| (w[0], w[1])).collect();
        let dims = self.dims;
        let grid = self;
        grid.cell_start = vec![0; dims[0] * dims[1] * dims[2] + 1];
        grid.particles = vec![0; n];
        grid.rank = vec![0; n];
        let mut cell_of = vec![0u32; n];
        {
            let g = &*grid;
            let parts = par::split_at_cuts(&mut cell_of, &cuts);
            par::for_each(parts.into_iter().zip(ranges).collect(), |(out, (a, b))| {
                for (o, &x) in out.iter_mut().zip(&positions[a..b]) {
                    *o = g.cell_index(g.coords(x)) as u32;
                }
            });
        }
        grid.cell_of = cell_of;
        // Counting sort in parallel over pieces of the particles, one per thread (at most
        // `SORT_PIECES`, each with a count per cell): a cell holds the particles of the first
        // piece first, so every cell lists its particles in ascending order, as one serial pass
        // would, whatever the split.
        let cells = grid.cell_start.len() - 1;
        let pieces = par::threads().clamp(1, SORT_PIECES).min(n.max(1));
        let piece_cuts: Vec<usize> = (0..=pieces).map(|p| p * n / pieces).collect();
        let cell_of = &grid.cell_of;
        // (Allocated here, on the calling thread, as every array of a build: a worker thread's
        // heap would keep the memory it frees for itself.)
        let mut next: Vec<Vec<u32>> = vec![vec![0u32; cells]; pieces];
        par::for_each(
            next.iter_mut().zip(piece_cuts.windows(2)).collect(),
            |(count, r)| {
                for &c in &cell_of[r[0]..r[1]] {
                    count[c as usize] += 1;
                }
            },
        );
        // Each piece's first place in each cell.
        let mut run = 0u32;
        for c in 0..cells {
            grid.cell_start[c] = run;
            for piece in next.iter_mut() {
                let k = piece[c];
                piece[c] = run;
                run += k;
            }
        }
        grid.cell_start[cells] = run;
        {
            let particles = par::Shared::new(&mut grid.particles);
            let ranks = par::split_at_cuts(&mut grid.rank, &piece_cuts);
            let items: Vec<_> = next
                .iter_mut()
                .zip(ranks)
                .zip(piece_cuts.windows(2))
                .collect();
            par::for_each(items, |((next, rank), r)| {
                for (i, rank) in (r[0]..r[1]).zip(rank) {
                    let place = &mut next[cell_of[i] as usize];
                    // SAFETY: every place is taken once (the pieces' places in a cell are
                    // disjoint ranges of it, and each particle is in one piece).
                    unsafe { particles.set(*place as usize, i as u32) };
                    *rank = *place;
                    *place += 1;
                }
            });
        }
    }

    #[inline]
    fn coords(&self, x: Vec3) -> [usize; 3] {
        let mut c = [0usize; 3];
        for k in 0..3 {
            let t = (x[k] - self.origin[k]) / self.width[k];
            let d = self.dims[k];
            c[k] = if t.abs() < 4.0e15 {
                // floor(t) in integers, exact where every integer is a double: the baseline
                // x86-64 has no rounding instruction, and `f64::floor` and `rem_euclid` were
                // calls into the maths library (a tenth of a hybrid list build's instructions).
                let i = t as i64;
                let f = i - (t < i as f64) as i64;
                let f = if self.periodic[k] {
                    f.rem_euclid(d as i64)
                } else {
                    f
                };
                f.clamp(0, d as i64 - 1) as usize
            } else {
                // Far outside the grid, or not finite (a NaN goes to cell 0).
                let f = t.floor();
                let f = if self.periodic[k] {
                    f.rem_euclid(d as f64)
                } else {
                    f
                };
                f.clamp(0.0, d as f64 - 1.0) as usize
            };
        }
        c
    }

    #[inline]
    fn cell_index(&self, c: [usize; 3]) -> usize {
        c[0] + self.dims[0] * (c[1] + self.dims[1] * c[2])
    }

    /// The half stencil of every cell as runs of cell-sorted particle positions: the later
    /// particles of the cell itself and the next cell in x (row dy = dz = 0, dx in {0, 1}), and
    /// the rows (dy, dz) in {(1, 0), (-1, 1), (0, 1), (1, 1)}, dx in {-1, 0, 1}: the 13 offsets
    /// that are positive in (z, y, x) order, so each pair (and each periodic image of it) is
    /// met from exactly one side. Returns CSR offsets per cell and the runs, as cell ranges
    /// (they depend on the grid's shape only, so a list keeps them across builds).
    pub fn half_stencil(&self) -> (Vec<u32>, Vec<Run>) {
        let cells = self.dims[0] * self.dims[1] * self.dims[2];
        let mut start = Vec::with_capacity(cells + 1);
        let mut runs: Vec<Run> = Vec::new();
        start.push(0u32);
        const ROWS: [(i32, i32, i32); 5] =
            [(0, 0, 0), (1, 0, -1), (-1, 1, -1), (0, 1, -1), (1, 1, -1)];
        for cell in 0..cells {
            let c = [
                (cell % self.dims[0]) as i32,
                ((cell / self.dims[0]) % self.dims[1]) as i32,
                (cell / (self.dims[0] * self.dims[1])) as i32,
            ];
            // Interior cells (most) store nothing: their runs are fixed offsets
            // (`CellGrid::interior_runs`), marked by an empty range.
            if (0..3).all(|k| c[k] >= 1 && c[k] + 1 < self.dims[k] as i32) {
                start.push(runs.len() as u32);
                continue;
            }
            for (row, &(dy, dz, dx0)) in ROWS.iter().enumerate() {
                let mut img = [0i32; 3];
                let mut yz = [0usize; 2];
                let mut valid = true;
                for (slot, (k, o)) in [(1usize, dy), (2, dz)].into_iter().enumerate() {
                    match self.wrap(k, c[k] + o) {
                        Some((v, im)) => {
                            yz[slot] = v;
                            img[k] = im;
                        }
                        None => valid = false,
                    }
                }
                if !valid {
                    continue;
                }
                for dx in dx0..=1 {
                    let Some((x, im)) = self.wrap(0, c[0] + dx) else {
                        continue;
                    };
                    img[0] = im;
                    let target = self.cell_index([x, yz[0], yz[1]]);
                    let image = image_code(img);
                    let own = row == 0 && dx == 0;
                    // Cells next to each other in x with the same image: one run.
                    let here = runs.len() > start[cell] as usize;
                    if let Some(last) = runs.last_mut() {
                        if here && last.image == image && last.end == target as u32 {
                            last.end += 1;
                            continue;
                        }
                    }
                    runs.push(Run {
                        first: target as u32,
                        end: target as u32 + 1,
                        image,
                        own,
                    });
                }
            }
            start.push(runs.len() as u32);
            assert!(
                runs.len() - start[cell] as usize <= MAX_RUNS,
                "a cell's half stencil has at most {MAX_RUNS} runs"
            );
        }
        (start, runs)
    }

    /// The half stencil of an interior cell (no wrap, no image): the cell and the next in x,
    /// then the four rows of three cells (see [`CellGrid::half_stencil`]).
    #[inline]
    pub fn interior_runs(&self, cell: usize) -> [Run; 5] {
        let (d0, d01) = (self.dims[0], self.dims[0] * self.dims[1]);
        let row = |dy: usize, dz: usize, back: usize| {
            let first = (cell + dy + dz - back) as u32;
            Run {
                first,
                end: first + 3,
                image: IDENTITY_IMAGE,
                own: false,
            }
        };
        [
            Run {
                first: cell as u32,
                end: cell as u32 + 2,
                image: IDENTITY_IMAGE,
                own: true,
            },
            row(d0, 0, 1),
            row(d01, 0, d0 + 1),
            row(d01, 0, 1),
            row(d01 + d0, 0, 1),
        ]
    }

    /// Cell coordinate `v` on axis k, wrapped on a periodic axis (with the image offset), or
    /// `None` outside a bounded grid.
    #[inline]
    fn wrap(&self, k: usize, v: i32) -> Option<(usize, i32)> {
        let d = self.dims[k] as i32;
        if (0..d).contains(&v) {
            Some((v as usize, 0))
        } else if self.periodic[k] {
            Some((v.rem_euclid(d) as usize, if v < 0 { -1 } else { 1 }))
        } else {
            None
        }
    }
}

/// Runs of a cell's half stencil at most: the two cells of its own row and four rows of three
/// (fewer where neighbouring cells in x merge into one run).
const MAX_RUNS: usize = 14;

/// A run of consecutive cells `first..end` that a half stencil visits (their particles are
/// one run of cell-sorted positions), with the periodic image that brings them next to the
/// visiting cell; `own`: it starts with the visiting cell itself, so only the particles after
/// the visitor count.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Run {
    pub first: u32,
    pub end: u32,
    pub image: u8,
    pub own: bool,
}

/// The half stencil of a grid shape (see [`CellGrid::half_stencil`]).
#[derive(Debug, Clone, Default)]
struct Stencil {
    dims: [usize; 3],
    periodic: [bool; 3],
    start: Vec<u32>,
    runs: Vec<Run>,
}

/// Full Verlet list in CSR form, with per-entry contact history.
#[derive(Debug, Clone, Default, serde::Serialize, serde::Deserialize)]
pub struct NeighborList {
    /// Surface-gap margin of the list [m].
    pub skin: f64,
    /// CSR offsets: the entries of particle i are `entries[start[i]..start[i+1]]`.
    pub start: Vec<u32>,
    pub entries: Vec<Entry>,
    /// Tangential spring of each entry [m] (empty when friction is off).
    pub xi: Vec<Vec3>,
    /// End of the entries of particle i that it found itself (they come first in its list);
    /// the rest are the transposes of entries found by its neighbours.
    pub upper_end: Vec<u32>,
    /// Positions at the last build [m].
    pub reference: Vec<Vec3>,
    /// Number of builds so far.
    pub builds: u64,
    /// Whether the next builds keep only the entries each particle found (`upper`, each pair
    /// once), without the transposes: the soft scheme reads nothing else, and its rows are
    /// then half as long (less memory, and half the list's stream in the force pass).
    pub half: bool,
    /// Largest radius at the last build [m] (0 before the first: then
    /// [`NeighborList::holds_near`] asks for a rebuild).
    r_max: f64,
    /// Bounds of the positions at the last build [m].
    reference_bounds: Bounds,
    /// The half stencil of the last grid shape.
    #[serde(skip)]
    stencil: Stencil,
    /// The arrays of a build, kept for the next one (see [`BuildBuffers`]).
    #[serde(skip)]
    spare: BuildBuffers,
    /// The build's positions bucketed into cells of the build's reach, for
    /// [`NeighborList::holds_exact`]: the build's own grid (none for periodic domains), or,
    /// after a restart or a re-sort, made anew from `reference` at the first check (the same
    /// cells and order either way); replaced at the next build.
    #[serde(skip)]
    reference_grid: Option<CellGrid>,
}

/// The previous list's CSR arrays, kept from one build to the next as the arrays of the next
/// list (their contents are dead once the history has been carried over): the list's arrays,
/// the largest of a build, are then never freed and reallocated, sized exactly. (The search's
/// scratch arrays are freed after each build: keeping them too was measured to raise the
/// resident peak of a hybrid run at 2e5 particles, 634 against 550 bytes per particle.)
#[derive(Debug, Clone, Default)]
struct BuildBuffers {
    /// Each particle chunk's own finds (counts per particle, entries), kept so that the
    /// worker threads do not allocate (and their heaps retain) them anew at every build.
    chunks: Vec<(Vec<u32>, Vec<Entry>)>,
    start: Vec<u32>,
    upper_end: Vec<u32>,
    entries: Vec<Entry>,
    xi: Vec<Vec3>,
}

impl NeighborList {
    pub fn new(skin: f64) -> Self {
        NeighborList {
            skin,
            ..Default::default()
        }
    }

    /// Entries of particle i.
    #[inline]
    pub fn of(&self, i: usize) -> &[Entry] {
        &self.entries[self.start[i] as usize..self.start[i + 1] as usize]
    }

    /// The `K` entries from the start of particle i's row, whatever its length (those of the
    /// next rows past its end, the last entry of the list past the list's): for prefetching
    /// the partners of scattered particles without a loop over exactly the row, whose exit a
    /// branch predictor misses about once a row. Empty lists give none.
    #[inline(always)]
    pub fn about<const K: usize>(&self, i: usize) -> impl Iterator<Item = &Entry> {
        let first = self.start[i] as usize;
        let last = self.entries.len().saturating_sub(1);
        let n = if self.entries.is_empty() { 0 } else { K };
        (0..n).map(move |t| &self.entries[(first + t).min(last)])
    }

    /// The entries that particle i found itself: each pair (with each periodic image) exactly
    /// once over all i, not necessarily with j > i.
    #[inline]
    pub fn upper(&self, i: usize) -> &[Entry] {
        &self.entries[self.start[i] as usize..self.upper_end[i] as usize]
    }

    /// Whether the list still holds every pair whose surface gap can be below `need` [m] at
    /// `positions`, judged pair by pair among near particles, for when the two largest
    /// displacements since the build (which sum to `reach` [m]) do not show it: `Some(slack)`
    /// when it holds, with `slack` [m] the least margin found (skin - need - d_i - d_j over the
    /// pairs it checked, and a bound on it for the others), `None` when a rebuild is due.
    ///
    /// A pair that is not in the list had a gap of at least the skin at the build and has
    /// closed it by at most d_i + d_j, its particles' displacements since; so the list holds
    /// while d_i + d_j + need <= skin for every pair. The two largest displacements bound every
    /// sum, but at large N they belong to the tail of the speed distribution, two particles
    /// that are almost never near each other (the bound then asks for a rebuild before one is
    /// due, the more often the larger N). A pair that can matter had its centres within
    /// 2 R_max + reach + need of each other at the build: in the same or neighbouring cells at
    /// least that wide over the build's positions. So: the two largest displacements of each
    /// cell, and for every particle with d_i >= (skin - need) / 2 (one of any pair at risk
    /// has it) the largest d_j (j != i) of the 27 cells around it. Maxima only: the answer does
    /// not depend on the thread count.
    pub fn holds_near(
        &self,
        positions: &[Vec3],
        domain: &Domain,
        reach: f64,
        need: f64,
    ) -> Option<f64> {
        let n = positions.len();
        let budget = self.skin - need;
        if !(budget > 0.0 && self.r_max > 0.0) || self.reference.len() != n {
            return None;
        }
        let refs = &self.reference;
        // Cells twice as wide as they need be: an eighth of the cells to clear and merge, and
        // the largest displacements of 27 cells of about ten particles each instead of about
        // two, hardly larger. (A relative margin on the width: the coordinates are rounded.)
        let width = 2.0 * (2.0 * self.r_max + reach + need) * (1.0 + 1e-9);
        let grid = CellGrid::frame_within(self.reference_bounds, n, domain, width);
        let dims = grid.dims;
        let cells = dims.iter().product();
        let (origin, inv) = (grid.origin, grid.width.map(|w| 1.0 / w));
        // The build's positions lie within the frame (periodic ones in [0, L)): a coordinate
        // is the truncation, clamped against the rounding at the upper end.
        let cell_of = |x: Vec3| {
            let c = |k: usize| (((x[k] - origin[k]) * inv[k]) as usize).min(dims[k] - 1);
            c(0) + dims[0] * (c(1) + dims[1] * c(2))
        };
        let half2 = 0.25 * budget * budget;
        // Per piece of the particles (one per thread): the two largest squared displacements of
        // each cell, the particles at risk (cell, squared displacement) and the largest squared
        // displacement of the others.
        type Found = (Vec<Top2>, Vec<(u32, f64)>, f64);
        let pieces = par::threads().clamp(1, SORT_PIECES).min(n.max(1));
        let piece_cuts: Vec<usize> = (0..=pieces).map(|p| p * n / pieces).collect();
        let found: Vec<Found> = par::map(piece_cuts.windows(2).collect(), |r| {
            let mut top = vec![Top2::default(); cells];
            let mut risk = Vec::new();
            let mut calm = 0.0f64;
            for i in r[0]..r[1] {
                let d2 = vec3::norm2(vec3::sub(positions[i], refs[i]));
                let c = cell_of(refs[i]);
                top[c].push(d2);
                if d2 >= half2 {
                    risk.push((c as u32, d2));
                } else {
                    calm = calm.max(d2);
                }
            }
            (top, risk, calm)
        });
        let mut parts = found.into_iter();
        let (mut top, mut risk, mut calm) = parts.next().unwrap_or_default();
        for (t, r, m) in parts {
            for (a, b) in top.iter_mut().zip(t) {
                *a = a.merge(b);
            }
            risk.extend(r);
            calm = calm.max(m);
        }
        // Two particles below the risk both: their sum is below twice the larger.
        let mut worst = 2.0 * calm.sqrt();
        for (c, d2) in risk {
            let c = c as usize;
            let at = [
                c % dims[0],
                (c / dims[0]) % dims[1],
                c / (dims[0] * dims[1]),
            ];
            let d = d2.sqrt();
            for dz in -1..=1 {
                for dy in -1..=1 {
                    for dx in -1..=1 {
                        let mut q = [0usize; 3];
                        let mut inside = true;
                        for (k, o) in [dx, dy, dz].into_iter().enumerate() {
                            match grid.wrap(k, at[k] as i32 + o) {
                                Some((v, _)) => q[k] = v,
                                None => inside = false,
                            }
                        }
                        if !inside {
                            continue;
                        }
                        let cq = grid.cell_index(q);
                        let t = top[cq];
                        // In its own cell the particle is the largest or not: the other's is
                        // the second or the first.
                        let other = if cq == c && d2 == t.0 { t.1 } else { t.0 };
                        worst = worst.max(d + other.sqrt());
                    }
                }
            }
            if worst > budget {
                return None;
            }
        }
        Some(budget - worst)
    }

    /// Whether the list holds every pair whose surface gap is below `need` [m] at `positions`,
    /// tested pair by pair at the present positions: `Some(true)` when it does, `Some(false)`
    /// when a rebuild is due, `None` where this test does not apply (periodic axes; then see
    /// [`NeighborList::holds_near`]).
    ///
    /// A pair that is not in the list had a gap of at least the skin at the build, and has
    /// closed it by at most d_i + d_j, its particles' displacements since; so one of any pair
    /// that can be within `need` has moved by at least (skin - need) / 2 (it is "at risk").
    /// Each particle at risk is tested against every particle whose build position lies in the
    /// 27 cells of the build's reach (2 R_max + skin) around its present position, which holds
    /// every particle within 2 R_max + need of it while no particle has moved by more than
    /// skin - need (beyond that, `Some(false)`: the hybrid's wall candidates ask for it too).
    /// Where more than `EXACT_RISK_SHARE` of the particles are at risk, a rebuild is cheaper
    /// (`Some(false)`). Unlike the bounds of [`NeighborList::holds_near`], a pair of particles
    /// that moved far but not towards each other keeps the list: it lasts until a pair
    /// outside it comes within `need`, or a particle has moved by skin - need.
    ///
    /// `far`: where known, the particles that moved at least (skin - need) / 2 (and maybe
    /// others), ascending in pieces, and the largest squared displacement [m^2] of all (as the
    /// hybrid's end-of-step scan finds them): then only those are read (the answer is the
    /// same).
    pub fn holds_exact(
        &mut self,
        positions: &[Vec3],
        radii: &[f64],
        domain: &Domain,
        need: f64,
        far: Option<(&[Vec<u32>], f64)>,
    ) -> Option<bool> {
        if domain.periodic.iter().any(|&p| p) {
            return None;
        }
        let n = positions.len();
        let budget = self.skin - need;
        if !(budget > 0.0 && self.r_max > 0.0) || self.reference.len() != n || radii.len() != n {
            return Some(false);
        }
        let refs = &self.reference;
        // The displacements: those at risk (ascending, whatever the split) and the largest.
        let half2 = 0.25 * budget * budget;
        let d2 = |i: usize| vec3::norm2(vec3::sub(positions[i], refs[i]));
        let (found, largest): (Vec<Vec<u32>>, f64) = match far {
            Some((pieces, largest)) => {
                let found = par::map(pieces.iter().collect(), |piece| {
                    let risk = piece.iter().copied().filter(|&i| d2(i as usize) >= half2);
                    risk.collect()
                });
                (found, largest)
            }
            None => {
                let scanned = par::map(par::chunk_cuts(n).windows(2).collect(), |c| {
                    let mut risk = Vec::new();
                    let mut largest = 0.0f64;
                    for i in c[0]..c[1] {
                        let di2 = d2(i);
                        largest = largest.max(di2);
                        if di2 >= half2 {
                            risk.push(i as u32);
                        }
                    }
                    (risk, largest)
                });
                let largest = scanned.iter().fold(0.0f64, |m, f| m.max(f.1));
                (scanned.into_iter().map(|f| f.0).collect(), largest)
            }
        };
        let at_risk: usize = found.iter().map(Vec::len).sum();
        if largest > budget * budget || at_risk as f64 > EXACT_RISK_SHARE * n as f64 {
            return Some(false);
        }
        let (bounds, cell) = (self.reference_bounds, 2.0 * self.r_max + self.skin);
        let grid = self.reference_grid.get_or_insert_with(|| {
            let mut g = CellGrid::new_within(bounds, refs, domain, cell);
            // Only the cells' particles are read.
            (g.cell_of, g.rank) = (Vec::new(), Vec::new());
            g
        });
        let grid = &*grid;
        let (starts, cells_of) = (&self.start, &grid.particles);
        let (entries, half, upper_end) = (&self.entries, self.half, &self.upper_end);
        let listed = |i: usize, j: u32| {
            let row = &entries[starts[i] as usize..starts[i + 1] as usize];
            // A half list holds each pair in the row of the particle that found it.
            row.iter().any(|e| e.j == j)
                || (half && {
                    let jr = &entries[starts[j as usize] as usize..upper_end[j as usize] as usize];
                    jr.iter().any(|e| e.j == i as u32)
                })
        };
        let r_max = self.r_max;
        let missing = par::map(found.iter().collect(), |risk: &Vec<u32>| {
            risk.iter().any(|&i| {
                let i = i as usize;
                let (xi, ri) = (positions[i], radii[i]);
                // The largest radius first: the partner's own is read only for the few within
                // that reach (an addition rounds monotonically, so none within its own reach
                // is passed over).
                let wide = ri + r_max + need;
                let at = grid.coords(xi);
                let lo = |k: usize| at[k].saturating_sub(1);
                let hi = |k: usize| (at[k] + 1).min(grid.dims[k] - 1);
                for z in lo(2)..=hi(2) {
                    for y in lo(1)..=hi(1) {
                        // A row of cells in x is one run of the cells' particles.
                        let first = grid.cell_index([lo(0), y, z]);
                        let last = grid.cell_index([hi(0), y, z]);
                        let run =
                            grid.cell_start[first] as usize..grid.cell_start[last + 1] as usize;
                        for &j in &cells_of[run] {
                            let d2 = vec3::norm2(vec3::sub(positions[j as usize], xi));
                            if d2 < wide * wide && j as usize != i {
                                let reach = ri + radii[j as usize] + need;
                                if d2 < reach * reach && !listed(i, j) {
                                    return true;
                                }
                            }
                        }
                    }
                }
                false
            })
        });
        Some(!missing.into_iter().any(|m| m))
    }

    /// Rebuilds the list from scratch and carries over `touching` and `xi` of existing pairs.
    pub fn build(
        &mut self,
        positions: &[Vec3],
        radii: &[f64],
        domain: &Domain,
        shifts: &[Vec3; 27],
        with_springs: bool,
    ) {
        self.build_with(positions, radii, domain, shifts, with_springs, true)
    }

    /// As [`NeighborList::build`]; `carry_history = false` skips carrying the per-entry contact
    /// state over (for users of the list that keep their contacts elsewhere).
    ///
    /// Each pair is found once, from the particle whose cell comes first (a half stencil of 13
    /// neighbour cells, and the later particles of its own cell), and the other side's entry is
    /// its transpose: half the distance tests of a full stencil. Particles are visited in index
    /// order, but their candidates are read from a copy of the positions in cell order, where a
    /// row of three neighbouring cells is one contiguous run.
    pub fn build_with(
        &mut self,
        positions: &[Vec3],
        radii: &[f64],
        domain: &Domain,
        shifts: &[Vec3; 27],
        with_springs: bool,
        carry_history: bool,
    ) {
        let n = positions.len();
        let r_max = radii.iter().cloned().fold(0.0, f64::max);
        self.r_max = r_max;
        let mut spare = std::mem::take(&mut self.spare);
        if !carry_history {
            // Nothing is carried over: the new list goes into the old one's array, so that
            // the two never coexist (the peak memory of a rebuild).
            spare.entries = std::mem::take(&mut self.entries);
            spare.xi = std::mem::take(&mut self.xi);
        }
        self.reference_grid = None;
        self.reference_bounds = bounds(positions);
        let mut grid = CellGrid::new_within(
            self.reference_bounds,
            positions,
            domain,
            2.0 * r_max + self.skin,
        );
        // Below STRAIGHT_MAX_PARTICLES, RUN_LANES places of padding after the candidates'
        // arrays (here and below), read by the search's straight-line lanes and never kept.
        let straight = n < STRAIGHT_MAX_PARTICLES;
        if straight {
            grid.particles.resize(n + RUN_LANES, 0);
        }
        if self.stencil.dims != grid.dims || self.stencil.periodic != grid.periodic {
            let (start, runs) = grid.half_stencil();
            self.stencil = Stencil {
                dims: grid.dims,
                periodic: grid.periodic,
                start,
                runs,
            };
        }
        let (seg_start, segs) = (&self.stencil.start, &self.stencil.runs);
        let cell_start = &grid.cell_start;
        let cuts = par::chunk_cuts(n);
        // The positions and radii in cell order, gathered in parallel (every place once): below
        // STRAIGHT_MAX_PARTICLES as four arrays (coordinates and radius apart, so that the
        // straight-line lanes load each for RUN_LANES candidates at once into vector
        // registers), above packed per candidate (one cache line for one candidate read on its
        // own).
        let order = &grid.particles;
        let mut packed: Vec<[f64; 4]> = Vec::new();
        let mut lanes: [Vec<f64>; 4] = Default::default();
        if straight {
            for (k, a) in lanes.iter_mut().enumerate() {
                // Padding past the last candidate: never within reach, masked anyway.
                let pad = if k < 3 { f64::INFINITY } else { 0.0 };
                a.resize(n + RUN_LANES, pad);
            }
            let [lx, ly, lz, lr] = &mut lanes;
            let items: Vec<_> = par::split_at_cuts(&mut lx[..n], &cuts)
                .into_iter()
                .zip(par::split_at_cuts(&mut ly[..n], &cuts))
                .zip(par::split_at_cuts(&mut lz[..n], &cuts))
                .zip(par::split_at_cuts(&mut lr[..n], &cuts))
                .zip(cuts.windows(2))
                .collect();
            par::for_each(items, |((((ox, oy), oz), or), c)| {
                for (k, &j) in order[c[0]..c[1]].iter().enumerate() {
                    let x = positions[j as usize];
                    (ox[k], oy[k], oz[k]) = (x[0], x[1], x[2]);
                    or[k] = radii[j as usize];
                }
            });
        } else {
            packed.reserve_exact(n);
            let slots = par::split_at_cuts(&mut packed.spare_capacity_mut()[..n], &cuts);
            par::for_each(
                slots.into_iter().zip(cuts.windows(2)).collect(),
                |(out, c)| {
                    for (o, &j) in out.iter_mut().zip(&order[c[0]..c[1]]) {
                        let x = positions[j as usize];
                        o.write([x[0], x[1], x[2], radii[j as usize]]);
                    }
                },
            );
            // SAFETY: the chunks cover the first n places and each wrote every one of its
            // places.
            unsafe { packed.set_len(n) };
        }
        let room = if straight { RUN_LANES } else { 0 };
        let rank = &grid.rank;
        let skin = self.skin;
        let ranges: Vec<(usize, usize)> = cuts.windows(2).map(|w| (w[0], w[1])).collect();
        let mut bufs = std::mem::take(&mut spare.chunks);
        bufs.resize_with(ranges.len(), Default::default);
        let items: Vec<_> = ranges.into_iter().zip(bufs).collect();
        let per_chunk: Vec<(Vec<u32>, Vec<Entry>)> = par::map(items, |((a, b), buf)| {
            let (mut counts, mut entries): (Vec<u32>, Vec<Entry>) = buf;
            counts.clear();
            entries.clear();
            for i in a..b {
                let before = entries.len();
                let xi = positions[i];
                let ri = radii[i];
                let own = rank[i] + 1;
                let c = grid.cell_of[i] as usize;
                let interior;
                let runs = match &segs[seg_start[c] as usize..seg_start[c + 1] as usize] {
                    [] => {
                        interior = grid.interior_runs(c);
                        &interior[..]
                    }
                    stored => stored,
                };
                // Room for every candidate of the particle at once; each is written and kept
                // only if it is within reach: no branch per candidate (about one in seven is).
                let range = |seg: &Run| {
                    let (lo, hi) = (cell_start[seg.first as usize], cell_start[seg.end as usize]);
                    let lo = if seg.own { lo.max(own) } else { lo };
                    (lo as usize, (hi as usize).max(lo as usize))
                };
                // Each run's candidates once (they were looked up twice, for the count and the
                // loop).
                debug_assert!(runs.len() <= MAX_RUNS);
                let mut spans = [(0usize, 0usize); MAX_RUNS];
                let mut candidates = 0;
                for (span, seg) in spans.iter_mut().zip(runs) {
                    *span = range(seg);
                    candidates += span.1 - span.0;
                }
                // (`room` places more: the straight-line lanes past a run write there too.)
                entries.reserve(candidates + room);
                let out = &mut entries.spare_capacity_mut()[..candidates + room];
                let mut w = 0;
                let ri_skin = ri + skin;
                for (seg, &(lo, hi)) in runs.iter().zip(&spans) {
                    // The candidate's image relative to i, as i's position in its frame (a
                    // different rounding than shifting every candidate, at most an ulp at the
                    // reach, where the skin makes either answer safe).
                    let xs = vec3::sub(xi, shifts[seg.image as usize]);
                    // Whether a candidate at `x` [m] with radius `r` [m] is within reach.
                    let near = |x: Vec3, r: f64| {
                        let reach = ri_skin + r;
                        vec3::norm2(vec3::sub(x, xs)) < reach * reach
                    };
                    let test = |out: &mut [std::mem::MaybeUninit<Entry>],
                                q: &[f64; 4],
                                j: u32,
                                w: &mut usize| {
                        out[*w].write(Entry {
                            j,
                            image: seg.image,
                            touching: false,
                        });
                        *w += near([q[0], q[1], q[2]], q[3]) as usize;
                    };
                    // Below STRAIGHT_MAX_PARTICLES the first RUN_LANES places of the run in
                    // straight-line code, those past its end masked (a run holds about four
                    // candidates, and a loop over exactly its own mispredicts its exit about
                    // once a run), then the rest one by one; above, every candidate one by
                    // one (there the search waits on memory, and the padding cost more than
                    // the lanes saved).
                    if straight {
                        let head = |a: &[f64]| -> [f64; RUN_LANES] {
                            a[lo..lo + RUN_LANES].try_into().expect("padded")
                        };
                        let (hx, hy, hz, hr) = (
                            head(&lanes[0]),
                            head(&lanes[1]),
                            head(&lanes[2]),
                            head(&lanes[3]),
                        );
                        let head_js: &[u32; RUN_LANES] = grid.particles[lo..lo + RUN_LANES]
                            .try_into()
                            .expect("padded");
                        // Every lane's test first (lane by lane: the compiler keeps them in
                        // vector registers), then the writes.
                        let mut keep = [false; RUN_LANES];
                        for l in 0..RUN_LANES {
                            keep[l] = (lo + l < hi) & near([hx[l], hy[l], hz[l]], hr[l]);
                        }
                        debug_assert!(w + RUN_LANES <= out.len());
                        for l in 0..RUN_LANES {
                            // SAFETY: `out` has room for every candidate of the particle and
                            // RUN_LANES places more, and `w` counts kept candidates only (of
                            // the runs so far, this one's real lanes included): below the
                            // particle's candidates, so within `out`.
                            unsafe { out.get_unchecked_mut(w) }.write(Entry {
                                j: head_js[l],
                                image: seg.image,
                                touching: false,
                            });
                            w += keep[l] as usize;
                        }
                        for q in (lo + RUN_LANES).min(hi)..hi {
                            let c = [lanes[0][q], lanes[1][q], lanes[2][q], lanes[3][q]];
                            test(out, &c, grid.particles[q], &mut w);
                        }
                    } else {
                        for (q, &j) in packed[lo..hi].iter().zip(&grid.particles[lo..hi]) {
                            test(out, q, j, &mut w);
                        }
                    }
                }
                // SAFETY: places `before..before + w` were written: place k when w was k (the
                // later writes go to places at or beyond the kept count), within the reserve.
                unsafe { entries.set_len(before + w) };
                counts.push((entries.len() - before) as u32);
            }
            (counts, entries)
        });
        // The search's copies go before the list is assembled (the peak memory of a build).
        drop(packed);
        drop(lanes);
        // The grid is the one the list check buckets the build's positions into (the same
        // frame, cells and order: `holds_exact`), kept for it where it applies (the hybrid's
        // full lists without periodic axes; the soft sphere's half lists are never checked so),
        // less the arrays it does not read. (Made anew at the first check, it took 18 ms a
        // build at 1e6 particles on two threads, 2 % of a hybrid step.)
        if self.half || domain.periodic.iter().any(|&p| p) {
            drop(grid);
        } else {
            grid.particles.truncate(n);
            (grid.cell_of, grid.rank) = (Vec::new(), Vec::new());
            self.reference_grid = Some(grid);
        }
        // CSR: each particle's own finds first (`upper`), then the transposed ones, in the order
        // of the particles that found them. Assembled in parallel over pieces of the rows (whole
        // chunks, one piece per thread), each writing only into its own rows: the finds of a
        // piece's particles whose partner is in another piece (few: partners are near in the
        // Morton order of the storage) go through that piece's outbox, read by the others in
        // piece order, so that every row gets its transposes in the order of their finders, as
        // in one serial pass, whatever the split (integers placed, nothing summed). (Serially,
        // on two threads, the assembly took 0.6 of the whole search's time at 1e5 particles.)
        let chunks = cuts.len() - 1;
        let pieces = par::threads().clamp(1, chunks);
        let piece_chunks: Vec<usize> = (0..=pieces).map(|p| p * chunks / pieces).collect();
        let piece_cuts: Vec<usize> = piece_chunks.iter().map(|&k| cuts[k]).collect();
        // Rows `lo .. lo + len` of a piece.
        let rows_of = |p: usize| {
            (
                piece_cuts[p] as u32,
                (piece_cuts[p + 1] - piece_cuts[p]) as u32,
            )
        };
        let transposes = !self.half;
        let mut lower = vec![0u32; n];
        let outboxes: Vec<Vec<(u32, Entry)>> = if !transposes {
            vec![Vec::new(); pieces]
        } else {
            let parts = par::split_at_cuts(&mut lower, &piece_cuts);
            let per_chunk = &per_chunk;
            par::map(parts.into_iter().enumerate().collect(), |(p, part)| {
                let (lo, len) = rows_of(p);
                let mut outbox = Vec::new();
                let mut i = lo;
                for (counts, e) in &per_chunk[piece_chunks[p]..piece_chunks[p + 1]] {
                    let mut k = 0;
                    for &c in counts {
                        for x in &e[k..k + c as usize] {
                            let q = x.j.wrapping_sub(lo);
                            if q < len {
                                part[q as usize] += 1;
                            } else {
                                outbox.push((i, *x));
                            }
                        }
                        k += c as usize;
                        i += 1;
                    }
                }
                outbox
            })
        };
        for (_, x) in outboxes.iter().flatten() {
            lower[x.j as usize] += 1;
        }
        // The rows' offsets: each chunk's total first, then every chunk's rows from its first
        // place, in parallel (integers: the same for any split).
        let totals = par::map(
            per_chunk.iter().zip(cuts.windows(2)).collect(),
            |(pc, c)| {
                let (counts, _) = pc;
                counts.iter().map(|&k| k as u64).sum::<u64>()
                    + lower[c[0]..c[1]].iter().map(|&k| k as u64).sum::<u64>()
            },
        );
        let mut firsts = Vec::with_capacity(totals.len());
        let mut run = 0u64;
        for t in totals {
            firsts.push(run as u32);
            run += t;
        }
        assert!(
            run <= u32::MAX as u64,
            "a list of {run} entries overflows its u32 offsets"
        );
        let mut start = std::mem::take(&mut spare.start);
        let mut upper_end = std::mem::take(&mut spare.upper_end);
        start.clear();
        upper_end.clear();
        fit(&mut start, n + 1);
        fit(&mut upper_end, n);
        start.push(0u32);
        {
            let starts = par::split_at_cuts(&mut start.spare_capacity_mut()[..n], &cuts);
            let ends = par::split_at_cuts(&mut upper_end.spare_capacity_mut()[..n], &cuts);
            let items: Vec<_> = starts
                .into_iter()
                .zip(ends)
                .zip(per_chunk.iter().zip(cuts.windows(2)).zip(&firsts))
                .collect();
            let lower = &lower;
            par::for_each(items, |((st, en), ((pc, c), &first))| {
                assert_eq!(pc.0.len(), st.len(), "a chunk's counts, one per particle");
                let mut s0 = first;
                for (k, &cnt) in pc.0.iter().enumerate() {
                    en[k].write(s0 + cnt);
                    s0 += cnt + lower[c[0] + k];
                    st[k].write(s0);
                }
            });
        }
        // SAFETY: the chunks cover the n places after the first of `start` and the n of
        // `upper_end`, and each chunk wrote every one of its places (one per count, and a
        // chunk has a count per particle: asserted above; a panic there leaves the lengths).
        unsafe {
            start.set_len(n + 1);
            upper_end.set_len(n);
        }
        drop(lower);
        let total = *start.last().unwrap() as usize;
        let mut entries = std::mem::take(&mut spare.entries);
        entries.clear();
        fit(&mut entries, total);
        // Next free place of each row for a transpose (from its piece's first place).
        let mut fill: Vec<u32> = Vec::with_capacity(n);
        for (p, r) in piece_cuts.windows(2).enumerate() {
            let base = start[piece_cuts[p]];
            fill.extend(upper_end[r[0]..r[1]].iter().map(|&u| u - base));
        }
        {
            let e_cuts: Vec<usize> = piece_cuts.iter().map(|&i| start[i] as usize).collect();
            let fills = par::split_at_cuts(&mut fill, &piece_cuts);
            let slots = par::split_at_cuts(&mut entries.spare_capacity_mut()[..total], &e_cuts);
            let (per_chunk, start, outboxes) = (&per_chunk, &start, &outboxes);
            let items: Vec<_> = slots.into_iter().zip(fills).enumerate().collect();
            par::for_each(items, |(p, (out, fill))| {
                let (lo, len) = rows_of(p);
                let base = start[lo as usize];
                let mut written = 0usize;
                let transpose = |out: &mut [std::mem::MaybeUninit<Entry>],
                                 fill: &mut [u32],
                                 i: u32,
                                 x: &Entry| {
                    let f = &mut fill[(x.j - lo) as usize];
                    out[*f as usize].write(Entry {
                        j: i,
                        image: 26 - x.image,
                        touching: false,
                    });
                    *f += 1;
                };
                for (q, outbox) in outboxes.iter().enumerate() {
                    if q != p {
                        for (i, x) in outbox {
                            if x.j.wrapping_sub(lo) < len {
                                transpose(out, fill, *i, x);
                                written += 1;
                            }
                        }
                        continue;
                    }
                    let mut i = lo;
                    for (counts, e) in &per_chunk[piece_chunks[p]..piece_chunks[p + 1]] {
                        let mut k = 0;
                        for &c in counts {
                            let found = &e[k..k + c as usize];
                            let s0 = (start[i as usize] - base) as usize;
                            for (o, x) in out[s0..s0 + found.len()].iter_mut().zip(found) {
                                o.write(*x);
                            }
                            written += found.len();
                            for x in found.iter().filter(|_| transposes) {
                                if x.j.wrapping_sub(lo) < len {
                                    transpose(out, fill, i, x);
                                    written += 1;
                                }
                            }
                            k += c as usize;
                            i += 1;
                        }
                    }
                }
                // Every place of the piece once: its rows' own finds and exactly `lower`
                // transposes per row (counted above from the same finds).
                assert_eq!(
                    written,
                    out.len(),
                    "a piece of the list left places unwritten"
                );
            });
        }
        // SAFETY: the pieces cover the first `total` places and each wrote every one of its
        // places (asserted above; a panic there leaves the length at 0).
        unsafe { entries.set_len(total) };
        spare.chunks = per_chunk;
        let mut xi = std::mem::take(&mut spare.xi);
        xi.clear();
        if with_springs {
            fit(&mut xi, entries.len());
            xi.resize(entries.len(), [0.0; 3]);
        }

        if carry_history && self.start.len() == n + 1 {
            // Carry the contact history over, matching partners by j. A pair's state is in the
            // entry of the particle that found it (the users of the history evaluate each pair
            // once, from that side), which may be the other particle in the old list: its
            // spring is then seen from that side, the negative of this one's.
            let old = &*self;
            let upper_ref = &upper_end;
            let cuts_e: Vec<usize> = cuts.iter().map(|&i| start[i] as usize).collect();
            let e_parts = par::split_at_cuts(&mut entries, &cuts_e);
            let xi_parts: Vec<Option<&mut [Vec3]>> = if with_springs {
                par::split_at_cuts(&mut xi, &cuts_e)
                    .into_iter()
                    .map(Some)
                    .collect()
            } else {
                (0..e_parts.len()).map(|_| None).collect()
            };
            let work: Vec<_> = e_parts
                .into_iter()
                .zip(xi_parts)
                .zip(cuts.windows(2).map(|w| w[0]))
                .collect();
            let start_ref = &start;
            par::for_each(work, |((e_part, mut xi_part), first)| {
                let base = start_ref[first] as usize;
                let mut i = first;
                for k in 0..e_part.len() {
                    let global = base + k;
                    while start_ref[i + 1] as usize <= global {
                        i += 1;
                    }
                    if global >= upper_ref[i] as usize {
                        continue; // a transpose: its pair's state is in the finder's entry
                    }
                    let j = e_part[k].j as usize;
                    let own = |a: usize| old.start[a] as usize..old.upper_end[a] as usize;
                    let found = own(i)
                        .find(|&o| old.entries[o].j as usize == j)
                        .map(|o| (o, false))
                        .or_else(|| {
                            own(j)
                                .find(|&o| old.entries[o].j as usize == i)
                                .map(|o| (o, true))
                        });
                    if let Some((o, flip)) = found {
                        e_part[k].touching = old.entries[o].touching;
                        if let (Some(x), false) = (xi_part.as_deref_mut(), old.xi.is_empty()) {
                            x[k] = if flip {
                                vec3::neg(old.xi[o])
                            } else {
                                old.xi[o]
                            };
                        }
                    }
                }
            });
        }
        // The old CSR arrays become the next build's spares (their contents are dead).
        spare.start = std::mem::replace(&mut self.start, start);
        spare.upper_end = std::mem::replace(&mut self.upper_end, upper_end);
        spare.entries = std::mem::replace(&mut self.entries, entries);
        spare.xi = std::mem::replace(&mut self.xi, xi);
        self.spare = spare;
        // The positions of this build, copied in parallel (24 MB at 1e6 particles: 8 ms a
        // build on one thread).
        self.reference.clear();
        fit(&mut self.reference, n);
        {
            let parts = par::split_at_cuts(&mut self.reference.spare_capacity_mut()[..n], &cuts);
            par::for_each(
                parts.into_iter().zip(cuts.windows(2)).collect(),
                |(out, c)| {
                    for (o, &x) in out.iter_mut().zip(&positions[c[0]..c[1]]) {
                        o.write(x);
                    }
                },
            );
        }
        // SAFETY: the chunks cover the n places and each wrote every one of its places.
        unsafe { self.reference.set_len(n) };
        self.builds += 1;
    }

    /// Relabels the particles after their storage was permuted (`perm[new] = old`,
    /// `inv[old] = new`): rows move with their particles and partners are renamed, so that the
    /// next build carries the contact history over as before. `upper` keeps its meaning: each
    /// row's own finds still come first.
    pub fn permute(&mut self, perm: &[u32], inv: &[u32]) {
        if self.start.len() != perm.len() + 1 {
            return;
        }
        // Into the spare arrays of the next build, which then take the old rows' place.
        let sp = &mut self.spare;
        let (start, upper_end) = (&mut sp.start, &mut sp.upper_end);
        let (entries, xi) = (&mut sp.entries, &mut sp.xi);
        start.clear();
        upper_end.clear();
        entries.clear();
        xi.clear();
        fit(entries, self.entries.len());
        fit(xi, self.xi.len());
        start.push(0u32);
        for &old in perm {
            let (lo, hi) = (
                self.start[old as usize] as usize,
                self.start[old as usize + 1] as usize,
            );
            let own = self.upper_end[old as usize] as usize - lo;
            upper_end.push(entries.len() as u32 + own as u32);
            entries.extend(self.entries[lo..hi].iter().map(|e| Entry {
                j: inv[e.j as usize],
                ..*e
            }));
            if !self.xi.is_empty() {
                xi.extend_from_slice(&self.xi[lo..hi]);
            }
            start.push(entries.len() as u32);
        }
        std::mem::swap(&mut self.start, start);
        std::mem::swap(&mut self.upper_end, upper_end);
        std::mem::swap(&mut self.entries, entries);
        std::mem::swap(&mut self.xi, xi);
        crate::state::permute_in_place(&mut self.reference, perm, &mut Vec::new());
        // Its cells name the particles by their old places.
        self.reference_grid = None;
    }

    /// Largest squared displacement since the last build [m^2].
    pub fn max_displacement2(&self, positions: &[Vec3]) -> f64 {
        positions
            .iter()
            .zip(&self.reference)
            .map(|(x, r)| vec3::norm2(vec3::sub(*x, *r)))
            .fold(0.0, f64::max)
    }

    /// The unordered pairs `(i, j, image)` with i < j, for comparison with the oracle.
    pub fn pairs(&self) -> Vec<(u32, u32, u8)> {
        let mut out = Vec::new();
        for i in 0..self.start.len().saturating_sub(1) {
            for e in self.of(i) {
                if (i as u32) < e.j {
                    out.push((i as u32, e.j, e.image));
                }
            }
        }
        out.sort_unstable();
        out
    }
}

/// O(N^2) oracle: all pairs i < j (any periodic image) with surface gap below `skin`.
pub fn brute_force_pairs(
    positions: &[Vec3],
    radii: &[f64],
    domain: &Domain,
    skin: f64,
) -> Vec<(u32, u32, u8)> {
    let shifts = domain.image_shifts();
    let mut out = Vec::new();
    let n = positions.len();
    for i in 0..n {
        for j in i + 1..n {
            for (code, s) in shifts.iter().enumerate() {
                let o = crate::domain::image_offsets(code as u8);
                if (0..3).any(|k| o[k] != 0 && !domain.periodic[k]) {
                    continue;
                }
                let d = vec3::sub(vec3::add(positions[j], *s), positions[i]);
                let reach = radii[i] + radii[j] + skin;
                if vec3::norm2(d) < reach * reach {
                    out.push((i as u32, j as u32, code as u8));
                }
            }
        }
    }
    out.sort_unstable();
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `about` gives K entries from the start of a row: the row's, then the next rows', then
    /// the list's last one repeated; none for an empty list.
    #[test]
    fn about_reads_k_entries_from_the_row_start() {
        let entry = |j: u32| Entry {
            j,
            image: 13,
            touching: false,
        };
        let list = NeighborList {
            start: vec![0, 2, 2, 3],
            entries: vec![entry(10), entry(11), entry(12)],
            ..NeighborList::default()
        };
        let js = |i: usize| list.about::<4>(i).map(|e| e.j).collect::<Vec<_>>();
        assert_eq!(js(0), [10, 11, 12, 12]);
        assert_eq!(js(1), [12, 12, 12, 12]);
        assert_eq!(js(2), [12, 12, 12, 12]);
        let empty = NeighborList {
            start: vec![0, 0],
            ..NeighborList::default()
        };
        assert_eq!(empty.about::<4>(0).count(), 0);
    }

    /// The integer floor of `coords` puts every position in the cell of the floating-point
    /// formula it replaced (`floor`, `rem_euclid` and `clamp` on f64), on walled and periodic
    /// axes, at and next to cell faces, outside the grid and for non-finite values.
    #[test]
    fn cells_match_the_floating_point_floor() {
        let grid = CellGrid {
            origin: [-0.25, 0.0, 0.0],
            width: [0.1, 0.3, 1.0 / 3.0],
            dims: [7, 5, 3],
            periodic: [false, true, true],
            cell_start: Vec::new(),
            particles: Vec::new(),
            cell_of: Vec::new(),
            rank: Vec::new(),
        };
        let reference = |x: Vec3| {
            let mut c = [0usize; 3];
            for k in 0..3 {
                let f = ((x[k] - grid.origin[k]) / grid.width[k]).floor();
                let d = grid.dims[k] as f64;
                let f = if grid.periodic[k] { f.rem_euclid(d) } else { f };
                c[k] = f.clamp(0.0, d - 1.0) as usize;
            }
            c
        };
        // The neighbouring doubles (`f64::next_up` is newer than the crate's Rust version).
        let around = |v: f64| {
            let step = |up: bool| {
                if v == 0.0 {
                    f64::from_bits(1) * if up { 1.0 } else { -1.0 }
                } else if (v > 0.0) == up {
                    f64::from_bits(v.to_bits() + 1)
                } else {
                    f64::from_bits(v.to_bits() - 1)
                }
            };
            [v, step(true), step(false)]
        };
        let mut values = vec![f64::NAN, f64::INFINITY, f64::NEG_INFINITY, 0.0, -0.0, 1e300];
        for m in -40..=40 {
            // Faces of the cells of every axis and their neighbouring doubles.
            for w in [0.1, 0.3, 1.0 / 3.0] {
                let face = m as f64 * w;
                values.extend(around(face));
                values.extend(around(face - 0.25));
                values.push(face + 0.5 * w);
            }
        }
        for &a in &values {
            for &b in &[0.0, 0.45, -0.3, 1.5, 0.9, f64::NAN] {
                for x in [[a, b, b], [b, a, b], [b, b, a]] {
                    assert_eq!(grid.coords(x), reference(x), "x = {x:?}");
                }
            }
        }
    }
}
