"""The allocator setting that returns large freed arrays to the OS (hybrid_dem.memory)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

import hybrid_dem as hd


def _rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise AssertionError("no VmRSS")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's allocator (Linux)")
def test_freed_large_arrays_leave_the_resident_set() -> None:
    assert hd.set_malloc_mmap_threshold() is True
    # 16 MB: below glibc's largest dynamic threshold (32 MiB), so that without the fixed
    # threshold the second array would come from the heap and stay resident when freed.
    first = np.ones(2_000_000)
    del first
    second = np.ones(2_000_000)
    with_it = _rss_mb()
    del second
    assert with_it - _rss_mb() > 12.0  # [MB] of the 16 MB array's pages


@pytest.mark.parametrize("nbytes", [0, -1, (32 << 20) + 1])
def test_bad_threshold_is_a_config_error(nbytes: int) -> None:
    with pytest.raises(hd.ConfigError, match="nbytes"):
        hd.set_malloc_mmap_threshold(nbytes)
