//! The step's contact graph (spec 5.2): the tests of the list's pairs and the walls on the
//! stored lines (with their line predictions carried over list builds), their outcomes replayed
//! in particle order into a union-find, and the components of the involved particles.

use super::*;

/// Union-find over particles.
#[derive(Debug, Clone, Default, serde::Serialize, serde::Deserialize)]
pub(super) struct UnionFind {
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
    pub(super) fn reset_some(&mut self, items: &[u32]) {
        for &i in items {
            self.parent[i as usize] = i;
        }
    }
    pub(super) fn find(&mut self, mut i: u32) -> u32 {
        while self.parent[i as usize] != i {
            let p = self.parent[i as usize];
            self.parent[i as usize] = self.parent[p as usize];
            i = p;
        }
        i
    }
    pub(super) fn union(&mut self, a: u32, b: u32) {
        let (ra, rb) = (self.find(a), self.find(b));
        if ra != rb {
            // The smaller index is the root: deterministic.
            let (lo, hi) = if ra < rb { (ra, rb) } else { (rb, ra) };
            self.parent[hi as usize] = lo;
        }
    }
}

/// Per-step classification flags of a union-find component.
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct Component {
    pub(super) particles: u32,
    pub(super) predicted_pp: u32,
    pub(super) walls: u32,
    /// A conflict, a SOFT particle or an existing overlap: always a cluster.
    pub(super) forced: bool,
    /// The predicted contact of a pp binary (first found).
    pub(super) pair: (u32, u32, f64, u8),
    pub(super) wall: (u32, u8, f64),
}

/// What the contact-graph pass found in one chunk of particles, in particle order.
#[derive(Debug, Default)]
pub(super) struct GraphChunk {
    /// Audit only: pairs skipped, and of those the ones the exact test accepts.
    audit: (u64, u64),
    unions: Vec<(u32, u32)>,
    forced: Vec<u32>,
    pp: Vec<(u32, u32, f64, u8)>,
    walls: Vec<(u32, u8, f64)>,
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
pub(super) struct Predictions {
    /// The hybrid's own step counter.
    pub(super) clock: u32,
    /// List build the records belong to (`None`: nothing is known).
    pub(super) builds: Option<u64>,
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
    pub(super) changed: Vec<u8>,
    /// The particles that may reach a wall before the list is rebuilt, ascending: those whose
    /// gap to a wall was below the skin at the build. (The list is rebuilt before any particle
    /// has moved by `skin - 4 v_max dt` since; within a step a particle comes closer to a
    /// wall by at most `v_max dt + lambda`, lambda <= 0.57 v_max dt (E28), so a particle
    /// farther at the build cannot touch a wall before the next build.) With each, the axes
    /// (bit k for axis k) of the walls it was that close to: the same bound holds per axis.
    wall_candidates: Vec<(u32, u8)>,
    /// Test hook: when set, every skipped pair is checked with the exact test; the counts of
    /// pairs skipped and of those the exact test would have accepted (must stay zero).
    pub(super) audit: Option<(u64, u64)>,
    /// Test hook, on with `audit`: neighbours that pass 2 skipped on their start positions, and
    /// of those the ones its exact test would have hit (must stay zero).
    pub(super) audit_pass2: (u64, u64),
}

/// `PairRecord::next` of a record without a prediction (due in every step).
const STALE: u32 = 0;

/// The bits of `Predictions::changed`: the line changed for this step's predictions, for the
/// next step's (shifted down at the end of each step).
pub(super) const NOW: u8 = 1;
pub(super) const NEXT: u8 = 2;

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
pub(super) struct HotExtra {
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

impl HybridState {
    /// Spec 5.2-5: the components of the involved particles (`involved`, ascending) over the
    /// step's edges, each numbered in the order of its root (its smallest particle), with its
    /// counts; window partners of particles outside binaries join their components, so
    /// `involved` grows by the partners not yet in it.
    pub(super) fn components(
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
    pub(super) fn contact_graph(&mut self, p: &Particles, nl: &NeighborList, ctx: &StepContext) {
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
    pub(super) fn replay_graph(
        &mut self,
    ) -> (Vec<u32>, Vec<(u32, u32, f64, u8)>, Vec<(u32, u8, f64)>) {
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
}
