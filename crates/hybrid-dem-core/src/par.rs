//! Deterministic data-parallel helpers.
//!
//! Work is split into chunks of a fixed number of particles, independent of the thread count, and
//! every result is either written per particle or gathered in chunk order. No floating-point
//! reduction depends on how rayon schedules the chunks, so 1, 2 or N threads give bit-identical
//! results. Without the `parallel` feature the same chunks run in order on one thread.

#[cfg(feature = "parallel")]
use rayon::prelude::*;

/// Particles per work chunk.
pub const CHUNK: usize = 256;

/// Splits `slice` at the given ascending `cuts` (first 0, last `slice.len()`).
pub fn split_at_cuts<'a, T>(mut slice: &'a mut [T], cuts: &[usize]) -> Vec<&'a mut [T]> {
    let mut out = Vec::with_capacity(cuts.len().saturating_sub(1));
    for w in cuts.windows(2) {
        let (head, tail) = std::mem::take(&mut slice).split_at_mut(w[1] - w[0]);
        out.push(head);
        slice = tail;
    }
    out
}

/// Chunk boundaries `[0, CHUNK, 2 CHUNK, ..., n]` over `n` particles.
pub fn chunk_cuts(n: usize) -> Vec<usize> {
    let mut cuts: Vec<usize> = (0..n).step_by(CHUNK).collect();
    cuts.push(n);
    if n == 0 {
        cuts.insert(0, 0);
    }
    cuts
}

/// Runs `f` on every item, in parallel when the feature is on and the current pool has more than
/// one thread (on one thread the rayon dispatch costs more than it saves).
pub fn for_each<I, F>(items: Vec<I>, f: F)
where
    I: Send,
    F: Fn(I) + Sync + Send,
{
    #[cfg(feature = "parallel")]
    if rayon::current_num_threads() > 1 {
        return items.into_par_iter().for_each(f);
    }
    items.into_iter().for_each(f);
}

/// Maps every item and returns the results in item order.
pub fn map<I, R, F>(items: Vec<I>, f: F) -> Vec<R>
where
    I: Send,
    R: Send,
    F: Fn(I) -> R + Sync + Send,
{
    #[cfg(feature = "parallel")]
    if rayon::current_num_threads() > 1 {
        return items.into_par_iter().map(f).collect();
    }
    items.into_iter().map(f).collect()
}

/// Sorts `v` by `cmp`, in parallel when the feature is on and the current pool has more than
/// one thread. `cmp` must order every field of the items (items that compare equal are equal),
/// so that the unstable sorts of one and of several threads give the same slice.
pub fn sort_unstable_by<T, F>(v: &mut [T], cmp: F)
where
    T: Send,
    F: Fn(&T, &T) -> std::cmp::Ordering + Sync,
{
    #[cfg(feature = "parallel")]
    if rayon::current_num_threads() > 1 {
        return v.par_sort_unstable_by(cmp);
    }
    v.sort_unstable_by(cmp);
}

/// Runs `a` and `b`, potentially in parallel (rayon's `join`), and returns both results; on
/// one thread or without the feature, `a` then `b`.
pub fn join<A, B, RA, RB>(a: A, b: B) -> (RA, RB)
where
    A: FnOnce() -> RA + Send,
    B: FnOnce() -> RB + Send,
    RA: Send,
    RB: Send,
{
    #[cfg(feature = "parallel")]
    if rayon::current_num_threads() > 1 {
        return rayon::join(a, b);
    }
    let ra = a();
    (ra, b())
}

/// Runs `f` inside `pool` if one is given (fixed thread count), else on the global pool.
pub struct Threads {
    #[cfg(feature = "parallel")]
    pool: Option<rayon::ThreadPool>,
    count: usize,
}

impl Threads {
    /// `None` = all cores. Fails only if the OS cannot start threads.
    pub fn new(threads: Option<usize>) -> crate::Result<Self> {
        #[cfg(feature = "parallel")]
        {
            let pool = match threads {
                Some(k) => Some(
                    rayon::ThreadPoolBuilder::new()
                        .num_threads(k)
                        .build()
                        .map_err(|e| crate::Error::config("threads", k, e.to_string()))?,
                ),
                None => None,
            };
            let count = threads.unwrap_or_else(rayon::current_num_threads);
            Ok(Threads { pool, count })
        }
        #[cfg(not(feature = "parallel"))]
        Ok(Threads {
            count: threads.unwrap_or(1).min(1),
        })
    }

    pub fn count(&self) -> usize {
        self.count
    }

    pub fn install<R: Send>(&self, f: impl FnOnce() -> R + Send) -> R {
        #[cfg(feature = "parallel")]
        if let Some(p) = &self.pool {
            return p.install(f);
        }
        f()
    }
}

impl Default for Threads {
    /// The global pool (all cores).
    fn default() -> Self {
        Threads::new(None).expect("the global pool needs no new threads")
    }
}

impl std::fmt::Debug for Threads {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Threads({})", self.count)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn split_covers_everything() {
        let mut v: Vec<usize> = (0..1000).collect();
        let cuts = chunk_cuts(1000);
        let parts = split_at_cuts(&mut v, &cuts);
        assert_eq!(parts.len(), 4);
        assert_eq!(parts.iter().map(|p| p.len()).sum::<usize>(), 1000);
        assert_eq!(parts[3][0], 768);
    }
}
