"""The allocator setting that returns large freed arrays to the OS (hybrid_dem.memory)."""

from __future__ import annotations

import os
import subprocess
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


def _lattice_run(huge_pages: bool) -> tuple[np.ndarray, np.ndarray]:
    """A gas of 110 592 spheres run 5 steps: its arrays of positions, velocities, forces and
    the packed spheres (2.7 - 3.5 MB) take the allocator's large-block path, advised when on."""
    previous = hd.set_huge_pages(huge_pages)
    try:
        k = 48  # spheres per edge
        d = 2e-3  # [m] lattice spacing, twice the radius: no contacts at the start
        g = (np.arange(k) + 0.5) * d
        x = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
        v = np.random.default_rng(7).normal(0.0, 0.05, x.shape)  # [m/s]
        sim = hd.Simulation(
            x,
            v,
            radius=0.5e-3,
            density=2500.0,
            stiffness=1e3,
            restitution=0.9,
            box=(k * d, k * d, k * d),
            scheme="soft",
        )
        sim.run(5 * sim.dt, sample_every=5 * sim.dt)
        return sim.positions, sim.velocities
    finally:
        hd.set_huge_pages(previous)


def test_huge_pages_change_no_result() -> None:
    # The advice concerns how memory is backed, never its contents: a wrong allocator (a block
    # moved or cut short) would show here.
    on, off = _lattice_run(True), _lattice_run(False)
    assert np.array_equal(on[0], off[0]) and np.array_equal(on[1], off[1])
    assert not np.array_equal(on[1], np.zeros_like(on[1]))


def test_set_huge_pages_returns_the_previous_setting() -> None:
    before = hd.set_huge_pages(False)
    try:
        assert hd.set_huge_pages(True) is False
        assert hd.set_huge_pages(True) is True
    finally:
        hd.set_huge_pages(before)
    with pytest.raises(hd.ConfigError, match="on"):
        hd.set_huge_pages("yes")  # type: ignore[arg-type]


def test_a_bad_environment_setting_warns_and_keeps_the_default() -> None:
    code = "import hybrid_dem as hd; print(hd.set_huge_pages(True))"
    env = {**os.environ, "HYBRID_DEM_HUGE_PAGES": "maybe"}
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
    )
    assert "HYBRID_DEM_HUGE_PAGES" in out.stderr and out.stdout.strip() == "True"
    env["HYBRID_DEM_HUGE_PAGES"] = "0"
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == "False"
