//! Binary collisions solved analytically (spec section 4): the 3-parameter impulse with e, mu and
//! beta (E18-E22), the tentative binaries of a step with their virtual paths (E23-E25), the
//! exact mid-collision state of open windows (E27), and the commit of the binaries that pass 2
//! kept.

use super::*;

/// Exact mid-collision state of an open pair window at time `t` (E27a-c, fixed-normal LSD with
/// the geometry-consistent normal n'). Returns (x_a, v_a, x_b, v_b, delta) with positions in each
/// particle's own coordinates, and the angular velocities (w_a, w_b). Uniform gravity `g`
/// [m/s^2] moves only the centre of mass. A tangential impulse (friction) is spread over the
/// contact like the normal one (the impulse fraction f of spec A12).
#[allow(clippy::too_many_arguments)]
pub(super) fn reconstruct_pair(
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
pub(super) fn reconstruct_wall(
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

/// A tentative analytic binary of this step.
#[derive(Debug, Clone, Copy)]
pub(super) struct Binary {
    pub(super) a: u32,
    /// Partner particle or `NONE` (wall).
    pub(super) b: u32,
    pub(super) wall: u8,
    /// Contact time relative to t_n [s].
    pub(super) t_c: f64,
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
    pub(super) lambda_a: f64,
    pub(super) lambda_b: f64,
    /// Energy lost [J] (E22), normal and tangential.
    loss: [f64; 2],
}

impl Binary {
    /// Drops the binary from the step (its particles joined a cluster): `a` = NONE, which the
    /// commit skips, and its particles no longer indexed in `binary_of`.
    pub(super) fn drop_from(&mut self, binary_of: &mut [u32]) {
        binary_of[self.a as usize] = 0;
        if self.b != NONE {
            binary_of[self.b as usize] = 0;
        }
        self.a = NONE;
    }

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
    pub(super) fn bounds(&self, p: &Particles, g: Vec3, dt: f64) -> (f64, f64, f64) {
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

impl HybridState {
    /// Points `binary_of` at `binaries` (and nowhere else: the entries set by the last call are
    /// cleared, so no per-step pass over every particle is needed).
    pub(super) fn index_binaries(&mut self, binaries: &[Binary]) {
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
    pub(super) fn margin(&self, q: usize, t_n: f64, binaries: &[Binary]) -> f64 {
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
    pub(super) fn path_of(&self, p: &Particles, binaries: &[Binary], i: usize) -> Path {
        match self.binary_of[i] {
            0 => Path::line(p.positions[i], p.velocities[i], self.gravity),
            k => binaries[k as usize - 1].path(p, i, self.gravity),
        }
    }

    /// Outcome of a particle-particle binary with contact at `t_c` after t_n (E18-E22, mu = 0).
    pub(super) fn binary_pp(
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
    pub(super) fn binary_pw(
        &self,
        p: &Particles,
        law: &ContactLaw,
        a: u32,
        wall: u8,
        t_c: f64,
    ) -> Binary {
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
    pub(super) fn commit_binaries(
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
}
