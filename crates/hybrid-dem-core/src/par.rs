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

/// Threads of the current pool (1 without the `parallel` feature). For splits of work whose
/// result does not depend on the split (integers placed, nothing summed); everything else is
/// split into fixed chunks.
pub fn threads() -> usize {
    #[cfg(feature = "parallel")]
    return rayon::current_num_threads();
    #[cfg(not(feature = "parallel"))]
    1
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

/// Asks the cache for the line holding `r` ahead of its use (a hint: no effect on results).
/// For loops over a list of random indices, where the hardware prefetcher cannot guess the
/// next address but the loop can read it some iterations ahead.
#[inline(always)]
pub fn prefetch<T>(r: &T) {
    prefetch_ptr(r as *const T);
}

/// [`prefetch`] of every cache line that `r` spans (for records larger than a line that a pass
/// reads or writes whole).
#[inline(always)]
pub fn prefetch_all<T>(r: &T) {
    prefetch_span(r as *const T);
}

/// [`prefetch`] of the first and the last byte of `r`: both lines of a record that may
/// straddle two (a 24-byte `Vec3` in an array does so at one place in four), without a loop.
#[inline(always)]
pub fn prefetch_ends<T>(r: &T) {
    prefetch_ends_ptr(r as *const T);
}

/// [`prefetch_ends`] of an address (never dereferenced).
#[inline(always)]
fn prefetch_ends_ptr<T>(p: *const T) {
    let p = p as *const u8;
    prefetch_ptr(p);
    prefetch_ptr(p.wrapping_add(std::mem::size_of::<T>() - 1));
}

/// [`prefetch_all`] of an address (never dereferenced).
#[inline(always)]
fn prefetch_span<T>(p: *const T) {
    const LINE: usize = 64;
    let first = p as usize & !(LINE - 1);
    let end = p as usize + std::mem::size_of::<T>();
    for line in (first..end).step_by(LINE) {
        prefetch_ptr(line as *const u8);
    }
}

/// [`prefetch`] of an address (never dereferenced).
#[inline(always)]
fn prefetch_ptr<T>(p: *const T) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: SSE is part of the x86_64 baseline, and a prefetch of any address never faults.
    unsafe {
        std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>(p.cast::<i8>())
    };
    #[cfg(not(target_arch = "x86_64"))]
    let _ = p;
}

/// A mutable slice shared by the tasks of one parallel pass that access disjoint entries
/// (for scatters whose targets the chunking of the pass cannot express as sub-slices: the
/// particles of disjoint binaries, the cells of one checkerboard colour).
///
/// Safety contract, for every use: while the pass runs, an entry written by one task is neither
/// read nor written by any other. Indices are bounds-checked.
pub struct Shared<'a, T> {
    ptr: *mut T,
    len: usize,
    _borrow: std::marker::PhantomData<&'a mut [T]>,
}

// SAFETY: access is to disjoint entries only (the type's contract), so sharing the pointer
// across threads is sharing `&mut` to distinct `T: Send` values.
unsafe impl<T: Send> Sync for Shared<'_, T> {}
unsafe impl<T: Send> Send for Shared<'_, T> {}

impl<'a, T: Copy> Shared<'a, T> {
    /// Prefetches entry i (bounds-checked; see [`prefetch`]).
    #[inline(always)]
    pub fn prefetch(&self, i: usize) {
        assert!(i < self.len, "index {i} out of {}", self.len);
        prefetch_ptr(self.ptr.wrapping_add(i));
    }

    /// [`prefetch_ends`] of entry i (bounds-checked).
    #[inline(always)]
    pub fn prefetch_ends(&self, i: usize) {
        assert!(i < self.len, "index {i} out of {}", self.len);
        prefetch_ends_ptr(self.ptr.wrapping_add(i));
    }

    /// [`prefetch_all`] of entry i (bounds-checked).
    #[inline(always)]
    pub fn prefetch_all(&self, i: usize) {
        assert!(i < self.len, "index {i} out of {}", self.len);
        prefetch_span(self.ptr.wrapping_add(i));
    }

    /// Shares `slice` for the lifetime of the borrow.
    pub fn new(slice: &'a mut [T]) -> Self {
        Shared {
            ptr: slice.as_mut_ptr(),
            len: slice.len(),
            _borrow: std::marker::PhantomData,
        }
    }

    /// Entry `i`.
    ///
    /// # Safety
    /// No other task writes entry `i` during the pass (type docs).
    #[inline]
    pub unsafe fn get(&self, i: usize) -> T {
        assert!(i < self.len, "index {i} out of {}", self.len);
        // SAFETY: in bounds (checked) and not written concurrently (caller's contract).
        unsafe { *self.ptr.add(i) }
    }

    /// Writes entry `i`.
    ///
    /// # Safety
    /// No other task reads or writes entry `i` during the pass (type docs).
    #[inline]
    pub unsafe fn set(&self, i: usize, v: T) {
        assert!(i < self.len, "index {i} out of {}", self.len);
        // SAFETY: in bounds (checked) and accessed by this task alone (caller's contract).
        unsafe { *self.ptr.add(i) = v }
    }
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

    #[test]
    fn shared_scatter_to_disjoint_entries_matches_the_serial_one() {
        // Every chunk writes the entries of a disjoint, interleaved index set.
        let n = 5 * CHUNK + 17;
        let serial: Vec<u64> = (0..n as u64).map(|i| i * i + 1).collect();
        let mut v = vec![0u64; n];
        let shared = Shared::new(&mut v);
        let sets: Vec<Vec<usize>> = (0..7).map(|r| (r..n).step_by(7).collect()).collect();
        for_each(sets, |set| {
            for i in set {
                // SAFETY: the index sets are disjoint.
                unsafe { shared.set(i, (i as u64) * (i as u64) + 1) };
            }
        });
        assert_eq!(v, serial);
    }

    #[test]
    fn prefetch_leaves_values_alone_and_checks_bounds() {
        let mut v: Vec<u64> = (0..100).collect();
        let before = v.clone();
        v.iter().for_each(prefetch);
        let shared = Shared::new(&mut v);
        (0..100).for_each(|i| shared.prefetch(i));
        assert_eq!(v, before);
        let mut w = vec![0u8; 4];
        let shared = Shared::new(&mut w);
        let out_of_range = std::panic::catch_unwind(|| shared.prefetch(4));
        assert!(
            out_of_range.is_err(),
            "an index past the end must be refused"
        );
    }
}
