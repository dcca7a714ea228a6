//! Multi-body clusters (spec section 6): soft-sphere velocity Verlet in `n_sub` sub-steps for the
//! cluster's particles only, from the exact state, with closure against the other particles'
//! paths, and the commit of their end states with the contacts that persist.

use super::*;

/// Clusters per work item of a round of cluster integrations (a fixed grouping, so that the
/// work and its results do not depend on the thread count).
pub(super) const CLUSTER_GROUP: usize = 4;

/// Working arrays of a cluster integration, kept from one cluster to the next so that a
/// cluster allocates only what its outcome carries away.
#[derive(Debug, Clone, Default)]
pub(super) struct ClusterScratch {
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
    pub(super) shells: Vec<ClusterOutcome>,
    /// The group's results of a round, in cluster order (its clusters' indices).
    pub(super) done: Vec<(usize, std::result::Result<ClusterOutcome, Vec<u32>>)>,
}

/// The result of integrating one cluster over a step, not yet committed. Its arrays are reused
/// from step to step (see `ClusterScratch::shells`).
#[derive(Debug, Clone, Default)]
pub(super) struct ClusterOutcome {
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

impl HybridState {
    /// Integrates one cluster over the step (spec section 6) from the stored state (the exact
    /// one, reconstructed with E27 for open windows), in the working arrays of an earlier
    /// cluster. On a closure hit returns the bodies hit (the caller absorbs them and restarts);
    /// otherwise writes the outcome, to be committed, into `out` (an earlier outcome's arrays).
    /// Reads the state only.
    pub(super) fn integrate_cluster_in(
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
    pub(super) fn commit_clusters(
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
