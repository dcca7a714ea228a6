//! Collision statistics with the definition of the spec (`hybrid-scheme.md` section 5), the same
//! for both schemes.
//!
//! A *contact* is one interval of time during which two bodies overlap. Two contacts *interact*
//! if they share a body and their intervals overlap. A *collision event* is a connected
//! component of the graph of contacts and interactions; its *order* is the number of distinct
//! bodies in it, where a wall counts as one partner per particle (a particle bouncing off a wall
//! is a binary event). Order 2 is a binary collision, order >= 3 a multi-body collision (MBC).
//!
//! Intervals overlap exactly when one contact starts while the other is open, so the events can
//! be built online: a starting contact joins (and merges) the open events of its two bodies. An
//! event closes when its last contact ends; its order is then counted from its body list (sorted
//! and deduplicated, since a body may leave and rejoin an open event).

use serde::Serialize;

/// The other body of a contact.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize,
)]
pub enum Body {
    /// A particle, by storage index.
    Particle(u32),
    /// A wall, by [`crate::domain::Wall::index`].
    Wall(u8),
}

/// A contact that started or ended at the last force evaluation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct ContactChange {
    pub particle: u32,
    pub other: Body,
    pub started: bool,
}

#[derive(Debug, Clone, Default, serde::Serialize, serde::Deserialize)]
struct Event {
    open_contacts: u32,
    /// Contacts that joined the event so far.
    contacts: u64,
    /// Particles that joined, possibly repeated.
    particles: Vec<u32>,
    /// (particle, wall) bodies that joined, possibly repeated.
    walls: Vec<(u32, u8)>,
    /// Length of `particles` after the last deduplication (amortises compaction).
    compacted: usize,
}

impl Event {
    fn order(&mut self) -> usize {
        self.compact();
        self.particles.len() + self.walls.len()
    }
    fn compact(&mut self) {
        self.particles.sort_unstable();
        self.particles.dedup();
        self.walls.sort_unstable();
        self.walls.dedup();
        self.compacted = self.particles.len() + self.walls.len();
    }
    fn maybe_compact(&mut self) {
        if self.particles.len() + self.walls.len() > 2 * self.compacted + 64 {
            self.compact();
        }
    }
}

/// Online builder of collision events and their statistics.
#[derive(Debug, Clone, Default, serde::Serialize, serde::Deserialize)]
pub struct CollisionTracker {
    /// Open contacts of each particle.
    open_of: Vec<u32>,
    /// Open event of each particle (valid while `open_of > 0`).
    event_of: Vec<u32>,
    events: Vec<Event>,
    free: Vec<u32>,
    /// Closed events by order (index = order).
    histogram: Vec<u64>,
    contacts_pp: u64,
    contacts_pw: u64,
    open_pp: u64,
    open_pw: u64,
    multibody_contacts: u64,
    /// Scratch of [`CollisionTracker::apply_timed`]: the changes as sort keys.
    #[serde(skip)]
    keys: Vec<u128>,
}

/// Particles (storage indices below 2^31) for which [`change_key`] encodes every change.
const MAX_KEYED_PARTICLES: usize = 1 << 31;

/// A timed change as one integer whose order is that of (time by `f64::total_cmp`, started,
/// particle, other): the time's bits made monotonic in the high half, then `started`, the
/// particle (31 bits) and the other body (a wall flag, then the wall or the particle, 31 bits)
/// in the low half (`Body`'s order: every particle before every wall).
fn change_key(t: f64, c: ContactChange) -> u128 {
    let bits = t.to_bits();
    // total_cmp's map to a signed integer, then its sign bit flipped: the same order unsigned.
    let time = (bits ^ ((((bits as i64) >> 63) as u64) >> 1)) ^ (1 << 63);
    let other = match c.other {
        Body::Particle(b) => b as u64,
        Body::Wall(w) => 1 << 31 | w as u64,
    };
    let low = (c.started as u64) << 63 | (c.particle as u64) << 32 | other;
    (time as u128) << 64 | low as u128
}

/// The order of timed changes: by time (`f64::total_cmp`), then started, particle, other.
fn timed_order(a: &(f64, ContactChange), b: &(f64, ContactChange)) -> std::cmp::Ordering {
    a.0.total_cmp(&b.0)
        .then(a.1.started.cmp(&b.1.started))
        .then(a.1.particle.cmp(&b.1.particle))
        .then(a.1.other.cmp(&b.1.other))
}

/// The change of a [`change_key`] (its time is not needed once sorted).
fn key_change(key: u128) -> ContactChange {
    let low = key as u64;
    let other = low as u32;
    ContactChange {
        particle: (low >> 32) as u32 & 0x7fff_ffff,
        other: if other >> 31 == 1 {
            Body::Wall(other as u8)
        } else {
            Body::Particle(other)
        },
        started: low >> 63 == 1,
    }
}

/// Summary of the collision events so far.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CollisionStatistics {
    /// Binary events (order 2).
    pub binary: u64,
    /// Multi-body events (order >= 3).
    pub multibody: u64,
    /// Events by order: `order_histogram[k]` = number of events with k bodies (entries 0, 1 are 0).
    pub order_histogram: Vec<u64>,
    /// Particle-particle contacts started so far.
    pub particle_contacts: u64,
    /// Particle-wall contacts started so far.
    pub wall_contacts: u64,
    /// Contact participations per particle, (2 particle contacts + wall contacts) / N: the
    /// paper's "collisions per particle".
    pub collisions_per_particle: f64,
    /// Collision events per particle, events / N.
    pub events_per_particle: f64,
    /// Multi-body events per particle, multibody / N.
    pub multibody_per_particle: f64,
    /// Share of events that are binary [-].
    pub binary_share: f64,
    /// Share of contacts that belong to multi-body events [-].
    pub multibody_contact_share: f64,
    /// Events still open (counted above as they stand now).
    pub open_events: u64,
    /// Hybrid only (zero for the soft scheme): binary collisions solved analytically.
    pub analytic_binaries: u64,
    /// Hybrid only: clusters integrated (one per cluster and step).
    pub clusters: u64,
    /// Hybrid only: share of particle-steps spent in clusters [-].
    pub cluster_particle_step_share: f64,
    /// Hybrid only: particle sub-steps integrated in clusters.
    pub sub_steps: u64,
    /// Hybrid only: cluster restarts caused by the closure test.
    pub closure_restarts: u64,
    /// Hybrid only: tentative binaries demoted to clusters by the same-step re-check.
    pub demotions: u64,
    /// Hybrid only: steps spent in the global soft-sphere fallback for dense states (counted in
    /// `cluster_particle_step_share` too), and how often it was entered.
    pub fallback_steps: u64,
    pub fallback_entries: u64,
    /// Hybrid only: of `fallback_entries`, those made at a dense step, one whose clusters held
    /// more than half the particles (at least 64), handed to the fallback before they were
    /// integrated.
    pub fallback_dense_entries: u64,
}

impl CollisionTracker {
    pub fn new(n: usize) -> Self {
        CollisionTracker {
            open_of: vec![0; n],
            event_of: vec![0; n],
            ..Default::default()
        }
    }

    /// Relabels the particles after their storage was permuted (`perm[new] = old`,
    /// `inv[old] = new`); the events and the statistics do not depend on the labels.
    pub fn permute(&mut self, perm: &[u32], inv: &[u32]) {
        let mut done = Vec::new();
        crate::state::permute_in_place(&mut self.open_of, perm, &mut done);
        crate::state::permute_in_place(&mut self.event_of, perm, &mut done);
        for e in &mut self.events {
            for p in e.particles.iter_mut() {
                *p = inv[*p as usize];
            }
            for w in e.walls.iter_mut() {
                w.0 = inv[w.0 as usize];
            }
        }
    }

    fn new_event(&mut self) -> u32 {
        if let Some(e) = self.free.pop() {
            e
        } else {
            self.events.push(Event::default());
            (self.events.len() - 1) as u32
        }
    }

    /// Merges event `b` into `a` (or the other way round, by size); returns the survivor.
    fn merge(&mut self, a: u32, b: u32) -> u32 {
        if a == b {
            return a;
        }
        let (big, small) =
            if self.events[a as usize].particles.len() >= self.events[b as usize].particles.len() {
                (a, b)
            } else {
                (b, a)
            };
        let s = std::mem::take(&mut self.events[small as usize]);
        for &p in &s.particles {
            if self.open_of[p as usize] > 0 && self.event_of[p as usize] == small {
                self.event_of[p as usize] = big;
            }
        }
        let e = &mut self.events[big as usize];
        e.open_contacts += s.open_contacts;
        e.contacts += s.contacts;
        e.particles.extend_from_slice(&s.particles);
        e.walls.extend_from_slice(&s.walls);
        e.maybe_compact();
        self.free.push(small);
        big
    }

    fn open_event(&self, p: u32) -> Option<u32> {
        (self.open_of[p as usize] > 0).then(|| self.event_of[p as usize])
    }

    fn contact_started(&mut self, a: u32, other: Body) {
        let ea = self.open_event(a);
        let eb = match other {
            Body::Particle(b) => self.open_event(b),
            Body::Wall(_) => None,
        };
        let ev = match (ea, eb) {
            (Some(x), Some(y)) => self.merge(x, y),
            (Some(x), None) | (None, Some(x)) => x,
            (None, None) => self.new_event(),
        };
        let e = &mut self.events[ev as usize];
        e.open_contacts += 1;
        e.contacts += 1;
        e.particles.push(a);
        self.open_of[a as usize] += 1;
        self.event_of[a as usize] = ev;
        match other {
            Body::Particle(b) => {
                e.particles.push(b);
                self.open_of[b as usize] += 1;
                self.event_of[b as usize] = ev;
                self.contacts_pp += 1;
                self.open_pp += 1;
            }
            Body::Wall(w) => {
                e.walls.push((a, w));
                self.contacts_pw += 1;
                self.open_pw += 1;
            }
        }
        self.events[ev as usize].maybe_compact();
    }

    fn contact_ended(&mut self, a: u32, other: Body) {
        let ev = self.event_of[a as usize];
        debug_assert!(self.open_of[a as usize] > 0);
        self.open_of[a as usize] -= 1;
        match other {
            Body::Particle(b) => {
                self.open_of[b as usize] -= 1;
                self.open_pp -= 1;
            }
            Body::Wall(_) => self.open_pw -= 1,
        }
        let e = &mut self.events[ev as usize];
        e.open_contacts -= 1;
        if e.open_contacts == 0 {
            let order = e.order();
            let mut done = std::mem::take(e);
            if order >= 3 {
                self.multibody_contacts += done.contacts;
            }
            if self.histogram.len() <= order {
                self.histogram.resize(order + 1, 0);
            }
            self.histogram[order] += 1;
            done.particles.clear();
            done.walls.clear();
            self.events[ev as usize] = Event {
                particles: done.particles,
                walls: done.walls,
                ..Default::default()
            };
            self.free.push(ev);
        }
    }

    /// Applies the changes of one force evaluation: all ends first, then all starts, since a
    /// contact that ended and one that started at the same evaluation never coexisted.
    pub fn apply(&mut self, changes: &[ContactChange]) {
        self.apply_batches(std::slice::from_ref(&changes));
    }

    /// As [`CollisionTracker::apply`] for the changes of one evaluation reported in batches
    /// (one per particle chunk): the ends of every batch go before any start.
    pub fn apply_batches<B: AsRef<[ContactChange]>>(&mut self, batches: &[B]) {
        for c in batches
            .iter()
            .flat_map(|b| b.as_ref())
            .filter(|c| !c.started)
        {
            self.contact_ended(c.particle, c.other);
        }
        for c in batches
            .iter()
            .flat_map(|b| b.as_ref())
            .filter(|c| c.started)
        {
            self.contact_started(c.particle, c.other);
        }
    }

    /// Applies timed contact changes in the order of (time, started, particle, other): the
    /// order in which they happened, with ties (which a step can make: contacts of one time)
    /// ordered by the changes themselves, so that the result does not depend on the order given.
    pub fn apply_timed(&mut self, events: &[(f64, ContactChange)]) {
        let n = self.open_of.len();
        if n > MAX_KEYED_PARTICLES {
            let mut sorted = events.to_vec();
            sorted.sort_unstable_by(timed_order);
            return self.apply_ordered(sorted.iter().map(|e| e.1));
        }
        // Each change is one integer that sorts as the tuple does: a sort of primitive keys.
        // (With the comparison sort of the tuples and no prefetching, the statistics feed took
        // 0.011 - 0.012 s of 1071 steps at 4000 particles and 0.29 s of 40 steps at 1e6, one
        // thread; with both, 0.0075 - 0.0080 s and 0.14 s.)
        let mut keys = std::mem::take(&mut self.keys);
        keys.clear();
        keys.extend(events.iter().map(|&(t, c)| change_key(t, c)));
        keys.sort_unstable();
        // The bodies' entries are scattered over arrays larger than the caches at large N:
        // fetched some changes ahead (sorted by time, the particles are in no spatial order).
        const AHEAD: usize = 16;
        for k in 0..keys.len() {
            if let Some(&ahead) = keys.get(k + AHEAD) {
                let c = key_change(ahead);
                for q in std::iter::once(c.particle).chain(match c.other {
                    Body::Particle(b) => Some(b),
                    Body::Wall(_) => None,
                }) {
                    crate::par::prefetch(&self.open_of[q as usize]);
                    crate::par::prefetch(&self.event_of[q as usize]);
                }
            }
            // Then the event record of the particle (its index read from the entry fetched
            // above; a stale one only fetches a record in vain).
            if let Some(&ahead) = keys.get(k + AHEAD / 2) {
                let ev = self.event_of[key_change(ahead).particle as usize];
                if let Some(e) = self.events.get(ev as usize) {
                    crate::par::prefetch(e);
                }
            }
            self.apply_change(key_change(keys[k]));
        }
        self.keys = keys;
    }

    fn apply_change(&mut self, c: ContactChange) {
        if c.started {
            self.contact_started(c.particle, c.other);
        } else {
            self.contact_ended(c.particle, c.other);
        }
    }

    /// Applies contact changes in the given order (the caller sorts them by time).
    pub fn apply_ordered(&mut self, changes: impl IntoIterator<Item = ContactChange>) {
        for c in changes {
            self.apply_change(c);
        }
    }

    /// Open particle-particle and particle-wall contacts.
    pub fn open_contacts(&self) -> (u64, u64) {
        (self.open_pp, self.open_pw)
    }

    /// Statistics of closed events plus open events as they stand.
    pub fn statistics(&self) -> CollisionStatistics {
        let mut hist = self.histogram.clone();
        let mut open = 0;
        let mut mb_contacts = self.multibody_contacts;
        for e in &self.events {
            if e.open_contacts > 0 {
                let mut e = e.clone();
                let order = e.order();
                if hist.len() <= order {
                    hist.resize(order + 1, 0);
                }
                hist[order] += 1;
                if order >= 3 {
                    mb_contacts += e.contacts;
                }
                open += 1;
            }
        }
        if hist.len() < 3 {
            hist.resize(3, 0);
        }
        let binary = hist[2];
        let multibody: u64 = hist[3..].iter().sum();
        let n = self.open_of.len().max(1) as f64;
        let events = (binary + multibody).max(1) as f64;
        let contacts = (self.contacts_pp + self.contacts_pw).max(1) as f64;
        CollisionStatistics {
            binary,
            multibody,
            order_histogram: hist,
            particle_contacts: self.contacts_pp,
            wall_contacts: self.contacts_pw,
            collisions_per_particle: (2 * self.contacts_pp + self.contacts_pw) as f64 / n,
            events_per_particle: (binary + multibody) as f64 / n,
            multibody_per_particle: multibody as f64 / n,
            binary_share: binary as f64 / events,
            multibody_contact_share: (mb_contacts as f64 / contacts).min(1.0),
            open_events: open,
            analytic_binaries: 0,
            clusters: 0,
            cluster_particle_step_share: 0.0,
            sub_steps: 0,
            closure_restarts: 0,
            demotions: 0,
            fallback_steps: 0,
            fallback_entries: 0,
            fallback_dense_entries: 0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn start(a: u32, b: Body) -> ContactChange {
        ContactChange {
            particle: a,
            other: b,
            started: true,
        }
    }
    fn end(a: u32, b: Body) -> ContactChange {
        ContactChange {
            particle: a,
            other: b,
            started: false,
        }
    }

    #[test]
    fn binary_and_wall_events() {
        let mut t = CollisionTracker::new(4);
        t.apply(&[start(0, Body::Particle(1))]);
        t.apply(&[end(0, Body::Particle(1)), start(2, Body::Wall(0))]);
        t.apply(&[end(2, Body::Wall(0))]);
        let s = t.statistics();
        assert_eq!(s.binary, 2);
        assert_eq!(s.multibody, 0);
        assert_eq!(s.open_events, 0);
        assert_eq!(s.collisions_per_particle, 3.0 / 4.0);
    }

    #[test]
    fn chain_of_overlapping_contacts_is_one_event() {
        // 0-1 open, then 1-2 starts (shares 1): order 3; 0 leaves and rejoins via 0-2: still 3.
        let mut t = CollisionTracker::new(4);
        t.apply(&[start(0, Body::Particle(1))]);
        t.apply(&[start(1, Body::Particle(2))]);
        t.apply(&[end(0, Body::Particle(1))]);
        t.apply(&[start(0, Body::Particle(2))]);
        t.apply(&[end(1, Body::Particle(2)), end(0, Body::Particle(2))]);
        let s = t.statistics();
        assert_eq!(s.order_histogram, vec![0, 0, 0, 1]);
        assert_eq!(s.multibody, 1);
    }

    #[test]
    fn sequential_contacts_are_separate_and_merging_works() {
        let mut t = CollisionTracker::new(6);
        t.apply(&[start(0, Body::Particle(1)), start(2, Body::Particle(3))]);
        // 1-2 joins both open events: one event of order 4.
        t.apply(&[start(1, Body::Particle(2))]);
        t.apply(&[
            end(0, Body::Particle(1)),
            end(2, Body::Particle(3)),
            end(1, Body::Particle(2)),
        ]);
        // Particle 4 against a wall while touching 5: order 3.
        t.apply(&[start(4, Body::Particle(5)), start(4, Body::Wall(3))]);
        let s = t.statistics();
        assert_eq!(s.open_events, 1);
        assert_eq!(s.order_histogram, vec![0, 0, 0, 1, 1]);
    }

    /// A timed change drawn over every kind of field value: times of both signs, zeros, equal
    /// times, particles up to 2^31 - 1, every wall.
    fn timed_change() -> impl Strategy<Value = (f64, ContactChange)> {
        let time = prop_oneof![
            any::<f64>().prop_filter("not NaN", |t| !t.is_nan()),
            Just(0.0),
            Just(-0.0),
            (0u32..4).prop_map(|k| 1e-3 * k as f64),
        ];
        let particle = prop_oneof![0u32..8, Just((1 << 31) - 1)];
        let other = prop_oneof![
            particle.clone().prop_map(Body::Particle),
            any::<u8>().prop_map(Body::Wall)
        ];
        (time, particle, other, any::<bool>()).prop_map(|(t, particle, other, started)| {
            (
                t,
                ContactChange {
                    particle,
                    other,
                    started,
                },
            )
        })
    }

    proptest! {
        /// The keys sort as (time by total_cmp, started, particle, other) and give the change
        /// back.
        #[test]
        fn change_keys_sort_as_the_tuples(events in proptest::collection::vec(timed_change(), 0..60)) {
            let mut by_tuple = events.clone();
            by_tuple.sort_by(timed_order);
            let mut keys: Vec<u128> = events.iter().map(|&(t, c)| change_key(t, c)).collect();
            keys.sort_unstable();
            let by_key: Vec<ContactChange> = keys.into_iter().map(key_change).collect();
            let expected: Vec<ContactChange> = by_tuple.iter().map(|e| e.1).collect();
            prop_assert_eq!(by_key, expected);
        }
    }
}
