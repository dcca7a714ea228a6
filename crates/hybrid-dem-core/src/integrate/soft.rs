//! Classic soft-sphere DEM (the baseline of Buist et al. 2017, spec section 8).
//!
//! Step order (velocity Verlet, kick-drift-kick; spec A14):
//!
//! ```text
//! step(h):
//!   v += (F/m + g) h/2;  w += T/I h/2           # first half kick, with F, T from the last step
//!   x += v h                                    # drift; track max displacement, check finite
//!   if the two largest |x - x_ref| sum to > skin: rebuild Verlet list (cell list), carry contact history
//!   F, T = sum over contacts of E29-E31 at x(t+h), with the half-step velocities
//!          (dashpot and tangential spring use v(t+h/2), as LAMMPS nve/sphere); the normal
//!          dashpot is weighted by the share of the kick interval in contact (also for a gap
//!          that closes or opened within it) and matched to the discrete map (contact.rs)
//!   v += (F/m + g) h/2;  w += T/I h/2           # second half kick
//! ```
//!
//! Contacts start when the overlap becomes positive at a force evaluation and end when it
//! returns to zero or below; these instants feed the collision statistics.
//!
//! Each pair is evaluated once, by the particle that found it at the list build (its `upper`
//! entries, which also hold the pair's contact state): the force on the finder is summed at
//! once, the opposite force (and the partner's torque and share of the dissipation) is queued
//! as a [`Reaction`] and added to the partner after the pass, in the order of the finders. The
//! pass is parallel over fixed chunks of particles and the reactions are applied in that fixed
//! order, so the step is bit-identical for any thread count; the two forces of a pair are exact
//! opposites (momentum is conserved to round-off).

use crate::collisions::{Body, ContactChange};
use crate::contact::{
    dashpot_weight, effective_mass, gap_dashpot, soft_contact, spring_release, ContactLaw,
    DashpotCorrection,
};
use crate::domain::Wall;
use crate::neighbor::Entry;
use crate::vec3::{self, Vec3};

/// Force and torque on one particle [N], [N m].
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Load {
    pub force: Vec3,
    pub torque: Vec3,
}

/// A particle's position [m] and radius [m] side by side, 32-byte aligned: the force pass reads
/// them for every list partner, and at large N most partners' data is not in cache; packed, a
/// partner costs one cache line instead of two or three (position and radius apart).
#[repr(C, align(32))]
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Sphere {
    pub x: Vec3,
    pub r: f64,
}

/// Read-only inputs of the force kernel.
pub struct ForceInputs<'a> {
    /// Positions [m] and radii [m], packed (see [`Sphere`]).
    pub spheres: &'a [Sphere],
    pub velocities: &'a [Vec3],
    pub angular_velocities: &'a [Vec3],
    pub masses: &'a [f64],
    pub law: &'a ContactLaw,
    pub shifts: &'a [Vec3; 27],
    /// Box lengths [m] and which axes are walled.
    pub lengths: Vec3,
    pub walled: [bool; 3],
    /// Whether any axis is periodic (else every entry's image is the identity).
    pub periodic: bool,
    /// Wall planes per axis [m]: 0 and L on walled axes, -inf and +inf on the others.
    pub wall_lo: Vec3,
    pub wall_hi: Vec3,
    /// Step [s] over which springs grow and dissipation accrues.
    pub h: f64,
    /// Interval [s] over which this evaluation's forces act (the time step, also at t = 0).
    pub kick: f64,
    /// Gaps [m] below which the dashpot of a closing or opening contact can act within the kick
    /// interval: `kick` times the largest speed, or 0 without damping.
    pub band: f64,
    pub dashpot: &'a DashpotCorrection,
}

impl ForceInputs<'_> {
    /// Factor on the normal dashpot of a contact or gap `delta` [m] closing at `g_n` [m/s]
    /// (see [`dashpot_weight`] and [`DashpotCorrection`]).
    #[inline]
    fn eta_scale(&self, delta: f64, g_n: f64, m_eff: f64) -> f64 {
        if self.band == 0.0 {
            return 1.0;
        }
        let phi = self
            .dashpot
            .factor_for(m_eff, self.kick, self.law.stiffness);
        dashpot_weight(delta, g_n, self.kick) * phi
    }
}

/// The share of a pair's contact that goes to the partner of the particle that evaluated it:
/// added to the partner's load and dissipation after the force pass.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Reaction {
    /// The partner (storage index).
    pub j: u32,
    /// Force [N] and torque [N m] on the partner.
    pub load: Load,
    /// The partner's half of the pair's dissipation (normal, tangential) [J].
    pub dissipated: [f64; 2],
}

/// Mutable per-particle outputs of the force kernel.
pub struct ForceOutputs<'a> {
    /// Energy dissipated so far by this particle's contacts, (normal, tangential) [J]; a pair's
    /// loss is split half and half between its two particles.
    pub dissipated: &'a mut [f64; 2],
    /// The pairs this particle evaluates: the entries it found itself (`NeighborList::upper`).
    pub entries: &'a mut [Entry],
    /// Tangential springs of `entries`, as seen from this particle (empty slice when friction
    /// is off).
    pub xi: &'a mut [Vec3],
    /// Bit `2 axis + upper` set while touching that wall.
    pub wall_touching: &'a mut u8,
    /// Tangential spring of the wall contact on each axis (`None` when friction is off).
    pub wall_xi: Option<&'a mut [Vec3; 3]>,
    /// Contacts of this particle that started or ended (pairs with the lower index as
    /// `particle`).
    pub changes: &'a mut Vec<ContactChange>,
    /// The partners' shares of this particle's pair contacts.
    pub reactions: &'a mut Vec<Reaction>,
}

/// Sums the contact forces on particle `i` and updates its contact state (E29-E31); returns
/// the force and torque of its own pairs (the partners' reactions are added after the pass).
#[inline]
pub fn particle_forces(i: usize, inp: &ForceInputs, out: ForceOutputs) -> Load {
    // Without damping there is no gap band: a loop without its tests.
    if inp.band > 0.0 {
        forces_of::<true>(i, inp, out)
    } else {
        forces_of::<false>(i, inp, out)
    }
}

/// The running sums of one particle's force evaluation.
#[derive(Default)]
struct Sums {
    load: Load,
    /// Dissipated energy, (normal, tangential) [J].
    diss: [f64; 2],
}

#[inline(always)]
fn forces_of<const BAND: bool>(i: usize, inp: &ForceInputs, mut out: ForceOutputs) -> Load {
    let Sphere { x: xi_pos, r: r_i } = inp.spheres[i];
    let mut sums = Sums::default();
    // Most entries neither touch nor come within the gap band: the loop only measures them, and
    // the rare others take `pair_entry` (out of line, so that this loop keeps its few values in
    // registers). The sums are taken in entry order either way.
    let (spheres, shifts) = (inp.spheres, inp.shifts);
    let band = if BAND { inp.band } else { 0.0 };
    let periodic = inp.periodic;
    // Whether any contact (or gap band) was evaluated: most particles of a gas have none, and
    // then return zeros from registers. (Read back from `sums`, which the out-of-line calls
    // write through memory, the 48-byte load came from a zeroing stored in other widths: a
    // failed store-to-load forwarding at every particle, 10 % of a gas's force pass.)
    let mut touched = false;
    for k in 0..out.entries.len() {
        let e = out.entries[k];
        let Sphere { x: x_j, r: r_j } = spheres[e.j as usize];
        // Without periodic axes every image is the identity, whose shift is zero.
        let x_j = if periodic {
            vec3::add(x_j, shifts[e.image as usize])
        } else {
            x_j
        };
        let d = vec3::sub(x_j, xi_pos);
        let reach = r_i + r_j + band;
        if (vec3::norm2(d) < reach * reach) | e.touching {
            pair_entry::<BAND>(i, k, inp, &mut out, &mut sums);
            touched = true;
        }
    }
    // Most particles touch no wall: one branch-free test against the wall planes (infinitely far
    // on open axes) skips the per-wall bookkeeping.
    let (lo, hi) = (inp.wall_lo, inp.wall_hi);
    let r_b = if BAND { r_i + inp.band } else { r_i };
    let near = (xi_pos[0] - r_b < lo[0])
        | (xi_pos[0] + r_b > hi[0])
        | (xi_pos[1] - r_b < lo[1])
        | (xi_pos[1] + r_b > hi[1])
        | (xi_pos[2] - r_b < lo[2])
        | (xi_pos[2] + r_b > hi[2]);
    if near | (*out.wall_touching != 0) {
        wall_contacts::<BAND>(i, inp, &mut out, &mut sums);
        touched = true;
    }
    if !touched {
        return Load::default();
    }
    // Adding zero changes no sum (none is -0): most particles dissipate nothing.
    if sums.diss != [0.0; 2] {
        out.dissipated[0] += sums.diss[0];
        out.dissipated[1] += sums.diss[1];
    }
    sums.load
}

/// Entry `k` of particle `i` that touches, has just stopped touching, or is within the gap
/// band.
#[inline(never)]
fn pair_entry<const BAND: bool>(
    i: usize,
    k: usize,
    inp: &ForceInputs,
    out: &mut ForceOutputs,
    sums: &mut Sums,
) {
    let e = &mut out.entries[k];
    let j = e.j as usize;
    let (s_i, s_j) = (inp.spheres[i], inp.spheres[j]);
    let d = vec3::sub(vec3::add(s_j.x, inp.shifts[e.image as usize]), s_i.x);
    let (r_i, r_j) = (s_i.r, s_j.r);
    let sigma = r_i + r_j;
    let dist2 = vec3::norm2(d);
    let v_i = inp.velocities[i];
    let m_i = inp.masses[i];
    let friction = inp.law.friction > 0.0;
    let reach = if BAND { sigma + inp.band } else { sigma };
    let near = dist2 < reach * reach;
    if near && (!BAND || dist2 < sigma * sigma) {
        let dist = dist2.sqrt();
        let n = vec3::scale(d, 1.0 / dist);
        let delta = sigma - dist;
        let g = vec3::sub(v_i, inp.velocities[j]);
        // Without friction no torque acts and every angular velocity stays zero: the partner's
        // (one more scattered load in a large bed) is not read.
        let g = if friction {
            let spin = vec3::add(
                vec3::scale(inp.angular_velocities[i], r_i),
                vec3::scale(inp.angular_velocities[j], r_j),
            );
            vec3::add(g, vec3::cross(spin, n))
        } else {
            g
        };
        let m_eff = effective_mass(m_i, inp.masses[j]);
        let mut scratch = vec3::ZERO;
        let spring = if friction {
            &mut out.xi[k]
        } else {
            &mut scratch
        };
        let scale = inp.eta_scale(delta, vec3::dot(g, n), m_eff);
        let cf = soft_contact(inp.law, n, delta, g, m_eff, spring, inp.h, scale);
        let load = &mut sums.load;
        load.force = vec3::add(load.force, cf.force);
        // E31: both torques are r (n x F_t) with the finder's n and F_t (the partner's n and
        // F_t are both negated).
        let t_n = vec3::cross(n, cf.tangential);
        if friction {
            load.torque = vec3::add(load.torque, vec3::scale(t_n, r_i));
        }
        let half = [0.5 * cf.dissipated_normal, 0.5 * cf.dissipated_tangential];
        sums.diss[0] += half[0];
        sums.diss[1] += half[1];
        out.reactions.push(Reaction {
            j: e.j,
            load: Load {
                force: vec3::neg(cf.force),
                torque: if friction {
                    vec3::scale(t_n, r_j)
                } else {
                    vec3::ZERO
                },
            },
            dissipated: half,
        });
        if !e.touching {
            e.touching = true;
            out.changes.push(pair_change(i, j, true));
        }
    } else {
        if e.touching {
            e.touching = false;
            if friction {
                // The spring's energy goes with the contact: dissipated (the dashpot's share of
                // a slip reset, -eta_t g_t / k_t, is stored there; left unbooked, a box at
                // phi = 0.4, e = 0.5, mu = 0.02 lost 3.6 % of its energy unaccounted over
                // 0.01 s at dt = t_coll/40, `tests/hybrid_friction.rs`).
                let n = vec3::scale(d, 1.0 / dist2.sqrt());
                let spin = vec3::add(
                    vec3::scale(inp.angular_velocities[i], r_i),
                    vec3::scale(inp.angular_velocities[j], r_j),
                );
                let g = vec3::add(vec3::sub(v_i, inp.velocities[j]), vec3::cross(spin, n));
                sums.diss[1] += spring_release(inp.law, out.xi[k], g, inp.h);
                out.xi[k] = vec3::ZERO;
            }
            out.changes.push(pair_change(i, j, false));
        }
        if BAND && near {
            let dist = dist2.sqrt();
            let n = vec3::scale(d, 1.0 / dist);
            let g_n = vec3::dot(vec3::sub(v_i, inp.velocities[j]), n);
            let m_eff = effective_mass(m_i, inp.masses[j]);
            let scale = inp.eta_scale(sigma - dist, g_n, m_eff);
            if scale > 0.0 {
                let cf = gap_dashpot(inp.law, n, g_n, m_eff, inp.h, scale);
                sums.load.force = vec3::add(sums.load.force, cf.force);
                let half = 0.5 * cf.dissipated_normal;
                sums.diss[0] += half;
                out.reactions.push(Reaction {
                    j: e.j,
                    load: Load {
                        force: vec3::neg(cf.force),
                        torque: vec3::ZERO,
                    },
                    dissipated: [half, 0.0],
                });
            }
        }
    }
}

/// A pair contact of `i` and `j` that started or ended, reported with the lower index first.
#[inline]
fn pair_change(i: usize, j: usize, started: bool) -> ContactChange {
    ContactChange {
        particle: i.min(j) as u32,
        other: Body::Particle(i.max(j) as u32),
        started,
    }
}

/// The wall contacts of particle `i`, near a wall or touching one.
#[inline(never)]
fn wall_contacts<const BAND: bool>(
    i: usize,
    inp: &ForceInputs,
    out: &mut ForceOutputs,
    sums: &mut Sums,
) {
    let Sphere { x: xi_pos, r: r_i } = inp.spheres[i];
    let v_i = inp.velocities[i];
    let m_i = inp.masses[i];
    let friction = inp.law.friction > 0.0;
    let load = &mut sums.load;
    let diss = &mut sums.diss;
    for axis in 0..3 {
        if !inp.walled[axis] {
            continue;
        }
        for upper in [false, true] {
            let plane = Wall {
                axis: axis as u8,
                upper,
            };
            let gap = plane.gap(xi_pos, r_i, inp.lengths);
            let bit = 1u8 << plane.index();
            let was = *out.wall_touching & bit != 0;
            if gap >= inp.band && !was {
                continue;
            }
            let wall = Body::Wall(plane.index());
            if gap < 0.0 {
                let n = plane.normal();
                let g = if friction {
                    vec3::add(
                        v_i,
                        vec3::cross(vec3::scale(inp.angular_velocities[i], r_i), n),
                    )
                } else {
                    v_i
                };
                let mut scratch = vec3::ZERO;
                let spring = match out.wall_xi.as_deref_mut() {
                    Some(s) => &mut s[axis],
                    None => &mut scratch,
                };
                let scale = inp.eta_scale(-gap, vec3::dot(g, n), m_i);
                let cf = soft_contact(inp.law, n, -gap, g, m_i, spring, inp.h, scale);
                load.force = vec3::add(load.force, cf.force);
                if friction {
                    load.torque =
                        vec3::add(load.torque, vec3::scale(vec3::cross(n, cf.tangential), r_i));
                }
                diss[0] += cf.dissipated_normal;
                diss[1] += cf.dissipated_tangential;
                if !was {
                    *out.wall_touching |= bit;
                    out.changes.push(ContactChange {
                        particle: i as u32,
                        other: wall,
                        started: true,
                    });
                }
            } else {
                if was {
                    *out.wall_touching &= !bit;
                    if let Some(s) = out.wall_xi.as_deref_mut() {
                        // As a pair's: the spring's energy is dissipated.
                        let n = plane.normal();
                        let g = vec3::add(
                            v_i,
                            vec3::cross(vec3::scale(inp.angular_velocities[i], r_i), n),
                        );
                        diss[1] += spring_release(inp.law, s[axis], g, inp.h);
                        s[axis] = vec3::ZERO;
                    }
                    out.changes.push(ContactChange {
                        particle: i as u32,
                        other: wall,
                        started: false,
                    });
                }
                if BAND && gap < inp.band {
                    let n = plane.normal();
                    let g_n = vec3::dot(v_i, n);
                    let scale = inp.eta_scale(-gap, g_n, m_i);
                    if scale > 0.0 {
                        let cf = gap_dashpot(inp.law, n, g_n, m_i, inp.h, scale);
                        load.force = vec3::add(load.force, cf.force);
                        diss[0] += cf.dissipated_normal;
                    }
                }
            }
        }
    }
}

/// Half kick: `v += (F/m + g) h/2`, and `w += T/I h/2` when `rotate` (without friction every
/// torque is exactly zero, so the angular kick is skipped).
#[inline]
pub fn half_kick(
    v: &mut Vec3,
    w: &mut Vec3,
    force: &Vec3,
    torque: &Vec3,
    inv_m: f64,
    inv_i: f64,
    gravity: Vec3,
    h: f64,
    rotate: bool,
) {
    let hh = 0.5 * h;
    for k in 0..3 {
        v[k] += (force[k] * inv_m + gravity[k]) * hh;
    }
    if rotate {
        for k in 0..3 {
            w[k] += torque[k] * inv_i * hh;
        }
    }
}
