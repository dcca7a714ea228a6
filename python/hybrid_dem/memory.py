"""Process memory settings for large runs.

Huge pages: the engine asks the kernel for transparent huge pages (2 MiB) over every array of
at least 2 MiB it allocates (`madvise(MADV_HUGEPAGE)` on Linux, where the kernel's setting is
`madvise`, the default of Debian and Ubuntu; elsewhere nothing changes). At N = 1e5 - 1e6 the
particle arrays outgrow what a core's TLB covers with 4 KiB pages, and the arrays of every
neighbour-list rebuild are page-faulted in anew; with huge pages the steps there ran 1 - 11 %
faster in medians, up to 20 % in the fastest of alternated runs, and the hybrid's 0.1 s
run at 1e6 on two threads took 119 s against 139 s (docs/performance-log.md, twenty-eighth
session), results bit for bit the same.
`set_huge_pages(False)`, or `HYBRID_DEM_HUGE_PAGES=0` in the environment when the package is
imported, turns the advice off.

glibc's allocator keeps freed memory of large arrays in its heap, resident, and raises its
threshold for handing large blocks to the operating system each time one is freed. A DEM run
frees large arrays at every neighbour-list rebuild (the cell-sorted copy of the positions, the
search's finds, the carried-over line predictions), so without a fixed threshold those blocks
stay resident between rebuilds and the resident peak grows beyond what the run holds at once.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys
import warnings

from hybrid_dem import _core
from hybrid_dem.errors import ConfigError, HybridDemWarning

#: Blocks of at least this many bytes are mapped from and returned to the operating system
#: directly [bytes]. At N = 1e6 (hybrid, 0.1 s, 2 threads) the resident peak was 461 - 487 bytes
#: per particle with it against 564 without; at N = 1e5 the wall time did not change measurably.
DEFAULT_MMAP_THRESHOLD = 1 << 20

_M_MMAP_THRESHOLD = -3  # glibc's mallopt parameter


def set_malloc_mmap_threshold(nbytes: int = DEFAULT_MMAP_THRESHOLD) -> bool:
    """Fixes glibc's mmap threshold at `nbytes` [bytes] for this process, so that large
    arrays go back to the operating system when freed (see the module's doc).

    The setting is process-wide and lasts until the process ends. Returns True if it was
    applied, False where the C library is not glibc (other allocators return large blocks
    by themselves). The CLI applies it at start; scripts that run large systems can call it
    once before building their simulations.
    """
    if not 0 < nbytes <= 32 << 20:
        raise ConfigError(
            f"invalid nbytes = {nbytes}: expected 1 to {32 << 20} [bytes] (glibc's range)"
        )
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    return bool(mallopt(_M_MMAP_THRESHOLD, nbytes))


def set_huge_pages(on: bool = True) -> bool:
    """Turns the engine's transparent-huge-page advice for its large arrays (see the module's
    doc) on or off, for arrays allocated from then on; returns the previous setting. On by
    default; `HYBRID_DEM_HUGE_PAGES=0` in the environment turns it off at import."""
    if not isinstance(on, bool):
        raise ConfigError(f"invalid on = {on!r}: expected True or False")
    return bool(_core.set_huge_pages(on))


def _huge_pages_from_environment() -> None:
    # (The core reads the variable; a warning, not an error, for a value it ignores: a stray
    # setting must not make the package unimportable.)
    message = _core.huge_pages_from_environment()
    if message is not None:
        warnings.warn(message, HybridDemWarning, stacklevel=2)


_huge_pages_from_environment()
