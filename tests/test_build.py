"""The build's instruction set: the record `make setup` leaves, what the compiled core reports,
and the check that refuses a core compiled for x86-64-v3 on a CPU without it."""

from __future__ import annotations

import platform
from pathlib import Path

import pytest

import hybrid_dem as hd
from hybrid_dem import _build


def test_the_core_reports_a_known_target() -> None:
    if platform.machine().lower() in ("x86_64", "amd64"):
        assert hd.BUILD_TARGET in ("x86-64-v3", "x86-64-v2", "x86-64")
    else:
        assert "x86" not in hd.BUILD_TARGET


def test_the_record_matches_the_core() -> None:
    # Where make setup recorded x86-64-v3, the loaded core was compiled so (and the other way):
    # the record is what the CPU check trusts. Without a record (a plain pip install) the check
    # never refuses.
    if _build.TARGET_FILE.exists():
        recorded = _build.TARGET_FILE.read_text().strip()
        assert (recorded == "x86-64-v3") == (hd.BUILD_TARGET == "x86-64-v3"), (
            recorded,
            hd.BUILD_TARGET,
        )
    else:
        assert _build.check_cpu() is None


def test_host_target_needs_every_flag(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(_build, "cpu_flags", lambda: set(_build.X86_64_V3) | {"fpu", "sse2"})
    assert _build.host_target() == "x86-64-v3"
    for f in _build.X86_64_V3:
        monkeypatch.setattr(_build, "cpu_flags", lambda f=f: set(_build.X86_64_V3) - {f})
        assert _build.host_target() == "", f
    monkeypatch.setattr(_build, "cpu_flags", lambda: None)
    assert _build.host_target() == ""


def test_a_v3_core_on_an_older_cpu_is_refused_with_a_message(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    record = tmp_path / "_build_target"
    record.write_text("x86-64-v3\n")
    monkeypatch.setattr(_build, "TARGET_FILE", record)
    # A CPU of about 2010 (SSE4.2, no AVX).
    monkeypatch.setattr(
        _build, "cpu_flags", lambda: {"cx16", "lahf_lm", "popcnt", "pni", "ssse3", "sse4_1"}
    )
    with pytest.raises(ImportError, match=r"x86-64-v3.*lacks sse4_2, avx, avx2.*PORTABLE=1"):
        _build.check_cpu()
    # This CPU with every flag, a baseline record, or no record at all: no complaint.
    monkeypatch.setattr(_build, "cpu_flags", lambda: set(_build.X86_64_V3))
    _build.check_cpu()
    monkeypatch.setattr(_build, "cpu_flags", lambda: set())
    record.write_text("\n")
    _build.check_cpu()
    record.unlink()
    _build.check_cpu()
