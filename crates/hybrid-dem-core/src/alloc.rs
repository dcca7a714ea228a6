//! A global allocator that puts large arrays on transparent huge pages (Linux).
//!
//! At N = 1e6 the particle arrays span hundreds of MB, read partly in scattered order (the
//! partners of the force pass, the particles of the step's collisions). With 4 KiB pages a core's
//! TLB covers a few MB of them, and the arrays freed and allocated anew at every list build are
//! page-faulted in again 4 KiB at a time. Where the kernel's transparent huge pages are in
//! `madvise` mode (the default of Debian and Ubuntu), memory gets 2 MiB pages only where asked
//! for: this allocator places every block of at least [`HUGE_PAGE_MIN`] bytes on a 2 MiB
//! boundary and asks for them there (`madvise(MADV_HUGEPAGE)`, over the block's whole huge
//! pages), and otherwise is the system allocator. Nothing else changes: results are bit for bit
//! the same. Where huge pages are `always` on or `never` on, or the system is not Linux, the
//! advice has no effect (and large blocks are only aligned).
//!
//! The library declares no global allocator; a program opts in with
//! `#[global_allocator] static A: hybrid_dem_core::alloc::HugePageAlloc = HugePageAlloc;` (the
//! Python extension and the examples do), and [`set_huge_pages`] turns the advice off and on.
//!
//! Measured (AMD EPYC Zen 3, 2 cores, advice off and on alternated, five rounds, minima): N = 1e6,
//! the soft sphere's 100 steps on one thread 6.56 -> 6.23 s, the hybrid's 40 steps on two
//! threads 5.07 -> 4.54 s; N = 1e5, the soft sphere's 500 steps 4.45 -> 3.99 s; the 0.1 s run of
//! the hybrid at 1e6 on two threads (1071 steps) 139.2 -> 118.7 s at the same peak memory
//! (docs/performance-log.md, twenty-eighth session).

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicBool, Ordering};

/// Size of a transparent huge page on x86-64 and most aarch64 kernels [bytes].
const HUGE_PAGE: usize = 2 << 20;

/// Blocks of at least this many bytes are placed on a 2 MiB boundary and advised [bytes], over
/// the whole huge pages inside them (a block's tail past its last whole huge page keeps small
/// pages).
pub const HUGE_PAGE_MIN: usize = HUGE_PAGE;

static ENABLED: AtomicBool = AtomicBool::new(true);

/// Turns the huge-page advice of [`HugePageAlloc`] on or off for blocks allocated from now on
/// (on by default); returns the previous setting.
pub fn set_huge_pages(on: bool) -> bool {
    ENABLED.swap(on, Ordering::Relaxed)
}

/// Whether [`HugePageAlloc`] advises huge pages for new large blocks.
pub fn huge_pages() -> bool {
    ENABLED.load(Ordering::Relaxed)
}

/// The environment variable that turns the advice off (`0`) or on (`1`, the default).
pub const ENV_VAR: &str = "HYBRID_DEM_HUGE_PAGES";

/// Applies [`ENV_VAR`] if it is set: `0` turns the advice off, `1` on; any other value changes
/// nothing and is returned as the message to show.
pub fn huge_pages_from_environment() -> Result<(), String> {
    match std::env::var(ENV_VAR).as_deref() {
        Err(_) => Ok(()),
        Ok("0") => {
            set_huge_pages(false);
            Ok(())
        }
        Ok("1") => {
            set_huge_pages(true);
            Ok(())
        }
        Ok(other) => Err(format!(
            "ignored {ENV_VAR} = {other:?}: expected 0 (off) or 1 (on, the default); huge pages \
             stay as they were"
        )),
    }
}

/// The system allocator, with transparent huge pages asked for over large blocks (module docs).
#[derive(Debug, Clone, Copy, Default)]
pub struct HugePageAlloc;

/// The layout a block is placed with: blocks of at least [`HUGE_PAGE_MIN`] bytes start on a
/// 2 MiB boundary, so that all their whole huge pages are usable from the first byte (at a
/// page-aligned start, a block of 3 MB spans a whole aligned 2 MiB page about half the time).
/// A function of the size alone, so that `dealloc` finds the layout `alloc` used whatever the
/// setting in between. The lead that alignment skips is address space, never touched.
#[inline]
fn placed(layout: Layout) -> Layout {
    if layout.size() >= HUGE_PAGE_MIN {
        // (Sizes below isize::MAX - 2 MiB: no request that large is ever made.)
        Layout::from_size_align(layout.size(), layout.align().max(HUGE_PAGE)).unwrap_or(layout)
    } else {
        layout
    }
}

/// Asks for huge pages over the whole 2 MiB pages inside `size` bytes at `ptr`.
#[inline]
fn advise(ptr: *mut u8, size: usize) {
    if size < HUGE_PAGE_MIN || ptr.is_null() || !ENABLED.load(Ordering::Relaxed) {
        return;
    }
    let start = (ptr as usize).next_multiple_of(HUGE_PAGE);
    let end = (ptr as usize + size) / HUGE_PAGE * HUGE_PAGE;
    if end > start {
        advise_range(start, end - start);
    }
}

#[cfg(target_os = "linux")]
fn advise_range(start: usize, len: usize) {
    // SAFETY: the range lies inside a block just handed out by the system allocator, which this
    // program owns; MADV_HUGEPAGE changes how its pages are backed, never their contents, and a
    // failure (a kernel without transparent huge pages) leaves everything as it was.
    unsafe {
        libc::madvise(start as *mut libc::c_void, len, libc::MADV_HUGEPAGE);
    }
}

#[cfg(not(target_os = "linux"))]
fn advise_range(_start: usize, _len: usize) {}

// SAFETY: every block comes from `System` with the layout `placed` gives for the caller's (the
// same size, an alignment at least the caller's) and goes back to it with that same layout; the
// advice only concerns the backing of memory within a block.
unsafe impl GlobalAlloc for HugePageAlloc {
    #[inline]
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        // SAFETY: `placed` keeps the size (non-zero by the caller's contract) and a valid
        // alignment.
        let p = unsafe { System.alloc(placed(layout)) };
        advise(p, layout.size());
        p
    }

    #[inline]
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        if layout.size() < HUGE_PAGE_MIN {
            // SAFETY: as `alloc` (placed as the caller's layout).
            return unsafe { System.alloc_zeroed(layout) };
        }
        // Advised before the zeroing touches the pages (the system's zeroed allocation at a
        // large alignment writes the zeros itself, which would fault the block in with small
        // pages first).
        // SAFETY: as `alloc`; the block holds `layout.size()` bytes.
        unsafe {
            let p = self.alloc(layout);
            if !p.is_null() {
                std::ptr::write_bytes(p, 0, layout.size());
            }
            p
        }
    }

    #[inline]
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` came from `alloc` (or `realloc`) with this layout, hence from `System`
        // with `placed(layout)`.
        unsafe { System.dealloc(ptr, placed(layout)) }
    }

    #[inline]
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if layout.size() < HUGE_PAGE_MIN && new_size < HUGE_PAGE_MIN {
            // SAFETY: small before and after: placed as the caller's layouts, the caller's
            // contract for `realloc` is `System::realloc`'s.
            return unsafe { System.realloc(ptr, layout, new_size) };
        }
        // A block that is or becomes large moves to a block placed for its new size (as the
        // system's realloc does for alignments above its own).
        // SAFETY: the caller guarantees a valid layout for `new_size` with this alignment.
        let new_layout = unsafe { Layout::from_size_align_unchecked(new_size, layout.align()) };
        // SAFETY: as `alloc`; the copy covers the bytes both blocks hold, and `ptr` is freed
        // with its own layout, once.
        unsafe {
            let q = self.alloc(new_layout);
            if !q.is_null() {
                std::ptr::copy_nonoverlapping(ptr, q, layout.size().min(new_size));
                self.dealloc(ptr, layout);
            }
            q
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Held by the tests that read or change the process-wide setting (tests run in parallel).
    static SETTING: std::sync::Mutex<()> = std::sync::Mutex::new(());

    #[test]
    fn blocks_keep_their_contents_through_the_advice() {
        let a = HugePageAlloc;
        for size in [64, HUGE_PAGE_MIN - 8, HUGE_PAGE_MIN, 3 * HUGE_PAGE + 24] {
            // (Growth from below the threshold to above, and from above to further above.)
            let layout = Layout::from_size_align(size, 8).unwrap();
            // SAFETY: a non-zero layout; the block is written and read within its size, then
            // grown, read again, shrunk, read again and freed with its layout.
            unsafe {
                let p = a.alloc_zeroed(layout);
                assert!(!p.is_null());
                if size >= HUGE_PAGE_MIN {
                    assert_eq!(
                        p as usize % HUGE_PAGE,
                        0,
                        "a large block on a 2 MiB boundary"
                    );
                }
                let bytes = std::slice::from_raw_parts_mut(p, size);
                assert!(bytes.iter().all(|&b| b == 0), "zeroed, size {size}");
                for (k, b) in bytes.iter_mut().enumerate() {
                    *b = (k % 251) as u8;
                }
                let q = a.realloc(p, layout, 2 * size);
                assert!(!q.is_null());
                let grown = std::slice::from_raw_parts(q, size);
                assert!(
                    grown.iter().enumerate().all(|(k, &b)| b == (k % 251) as u8),
                    "contents kept through realloc, size {size}"
                );
                // And back to a small block (from any size).
                let r = a.realloc(q, Layout::from_size_align(2 * size, 8).unwrap(), 40);
                assert!(!r.is_null());
                let kept = std::slice::from_raw_parts(r, 40);
                assert!(kept.iter().enumerate().all(|(k, &b)| b == (k % 251) as u8));
                a.dealloc(r, Layout::from_size_align(40, 8).unwrap());
            }
        }
    }

    /// The VmFlags of the mapping that holds `addr`, from /proc/self/smaps.
    #[cfg(target_os = "linux")]
    fn vm_flags_at(addr: usize) -> Option<String> {
        let smaps = std::fs::read_to_string("/proc/self/smaps").ok()?;
        let mut inside = false;
        for line in smaps.lines() {
            let range = line.split_whitespace().next().unwrap_or("");
            if let Some((lo, hi)) = range.split_once('-') {
                if let (Ok(lo), Ok(hi)) =
                    (usize::from_str_radix(lo, 16), usize::from_str_radix(hi, 16))
                {
                    inside = (lo..hi).contains(&addr);
                    continue;
                }
            }
            if inside {
                if let Some(flags) = line.strip_prefix("VmFlags:") {
                    return Some(flags.trim().to_string());
                }
            }
        }
        None
    }

    /// The advice reaches the kernel: the first huge page of a large block is in a mapping
    /// marked `hg` (advised for huge pages). (Whether the kernel then backs it with a huge page
    /// depends on its free memory; the mark does not.)
    #[cfg(target_os = "linux")]
    #[test]
    fn large_blocks_are_marked_for_huge_pages() {
        if !std::path::Path::new("/sys/kernel/mm/transparent_hugepage/enabled").exists() {
            eprintln!("no transparent huge pages in this kernel: nothing to check");
            return;
        }
        let _held = SETTING.lock().unwrap_or_else(|e| e.into_inner());
        let a = HugePageAlloc;
        let layout = Layout::from_size_align(8 * HUGE_PAGE, 64).unwrap();
        let inner = |p: *mut u8| (p as usize).next_multiple_of(HUGE_PAGE) + 4096;
        // SAFETY: a non-zero layout, freed with it below.
        let p = unsafe { a.alloc(layout) };
        assert!(!p.is_null());
        let flags = vm_flags_at(inner(p)).expect("the block's mapping in smaps");
        // SAFETY: as above.
        unsafe { a.dealloc(p, layout) };
        assert!(
            flags.split_whitespace().any(|f| f == "hg"),
            "a block of {} bytes not advised for huge pages: VmFlags {flags}",
            layout.size()
        );
    }

    #[test]
    fn the_advice_can_be_turned_off_and_on() {
        let _held = SETTING.lock().unwrap_or_else(|e| e.into_inner());
        let before = set_huge_pages(false);
        assert!(!huge_pages());
        set_huge_pages(true);
        assert!(huge_pages());
        set_huge_pages(before);
    }
}
