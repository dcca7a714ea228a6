//! Where the wall-clock time of a run goes, per phase, in the manner of LAMMPS's timing
//! breakdown. Measured with `Instant` around whole passes (a few reads per step, far below a
//! microsecond against steps of tens of microseconds or more), so it is always on.
//!
//! The timings are not part of the simulated state: they are not checkpointed and not
//! deterministic; nothing in the physics reads them.

use std::time::Instant;

/// Wall-clock time per phase since the simulation was created [s].
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Timings {
    /// Verlet-list builds (cell binning, pair search, history carried over) [s].
    pub neighbor: f64,
    /// Soft-sphere force passes and velocity-Verlet updates: the soft scheme, and the hybrid's
    /// global fallback for dense states [s].
    pub soft: f64,
    /// Hybrid: the swept pair and wall tests of every step (the contact graph, spec 5.2) [s].
    pub contact_graph: f64,
    /// Hybrid: components, classification into binaries and clusters, the tentative binary
    /// outcomes (E18-E25) and the closure of the cluster sets [s].
    pub classify: f64,
    /// Hybrid: pass 2, the neighbours of every tentative binary against its virtual path [s].
    pub pass2: f64,
    /// Hybrid: clusters integrated in soft-sphere sub-steps, closure restarts included [s].
    pub clusters: f64,
    /// Hybrid: committing binaries and clusters, free flight, closing windows [s].
    pub commit: f64,
    /// Hybrid: the per-step state checks (largest speed and displacement, non-finite values,
    /// particles outside the walls), and on one thread the contact events sorted and fed to
    /// the collision statistics (on more, that runs beside the next step's classification,
    /// within its phases' time) [s].
    pub bookkeeping: f64,
    /// Energy samples [s].
    pub sampling: f64,
}

impl Timings {
    /// Sum of all phases [s].
    pub fn total(&self) -> f64 {
        self.neighbor
            + self.soft
            + self.contact_graph
            + self.classify
            + self.pass2
            + self.clusters
            + self.commit
            + self.bookkeeping
            + self.sampling
    }

    /// Phase by phase sum of two breakdowns.
    pub fn plus(&self, o: &Timings) -> Timings {
        Timings {
            neighbor: self.neighbor + o.neighbor,
            soft: self.soft + o.soft,
            contact_graph: self.contact_graph + o.contact_graph,
            classify: self.classify + o.classify,
            pass2: self.pass2 + o.pass2,
            clusters: self.clusters + o.clusters,
            commit: self.commit + o.commit,
            bookkeeping: self.bookkeeping + o.bookkeeping,
            sampling: self.sampling + o.sampling,
        }
    }
}

/// Seconds since `*t`, and moves `*t` to now.
#[inline]
pub fn lap(t: &mut Instant) -> f64 {
    let now = Instant::now();
    let s = (now - *t).as_secs_f64();
    *t = now;
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn total_and_plus_cover_every_phase() {
        let a = Timings {
            neighbor: 1.0,
            soft: 2.0,
            contact_graph: 3.0,
            classify: 4.0,
            pass2: 5.0,
            clusters: 6.0,
            commit: 7.0,
            bookkeeping: 8.0,
            sampling: 9.0,
        };
        assert_eq!(a.total(), 45.0);
        assert_eq!(a.plus(&a).total(), 90.0);
        assert_eq!(a.plus(&Timings::default()), a);
    }

    #[test]
    fn lap_moves_the_mark() {
        let mut t = Instant::now();
        std::thread::sleep(std::time::Duration::from_millis(2));
        let first = lap(&mut t);
        assert!(first >= 0.002, "{first}");
        assert!(lap(&mut t) < first);
    }
}
