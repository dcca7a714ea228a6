"""Process memory settings for large runs.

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

from hybrid_dem.errors import ConfigError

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
