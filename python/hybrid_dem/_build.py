"""The instruction set the Rust core is compiled for, and the check that this CPU has it.

``make setup`` compiles the core for x86-64-v3 (AVX2, FMA, BMI1/2, LZCNT, MOVBE: Intel CPUs from
2013, AMD from 2015) where the machine it builds on has those instructions (5 - 8 % faster steps
than the x86-64 baseline, results bit for bit the same; docs/guide.md, "Install"), and records the
target in ``_build_target`` beside this file. A core built so stops with "illegal instruction" on
an older CPU, for example a cluster node older than the machine it was built on: importing this
module (the package does, before it loads the core) refuses that with a message instead.

Run as a script, it prints the target to compile for on this machine (``x86-64-v3``, or nothing
for the baseline), for the Makefile.
"""

from __future__ import annotations

import platform
from pathlib import Path

#: /proc/cpuinfo's names of the instructions x86-64-v3 needs beyond the x86-64 baseline (v2's
#: cx16, lahf_lm, popcnt, pni = SSE3, ssse3, sse4_1, sse4_2, then v3's; abm is LZCNT).
X86_64_V3 = (
    "cx16",
    "lahf_lm",
    "popcnt",
    "pni",
    "ssse3",
    "sse4_1",
    "sse4_2",
    "avx",
    "avx2",
    "bmi1",
    "bmi2",
    "f16c",
    "fma",
    "abm",
    "movbe",
    "xsave",
)

#: Written by ``make setup``: the target the core was compiled for (empty: the baseline).
TARGET_FILE = Path(__file__).with_name("_build_target")


def cpu_flags() -> set[str] | None:
    """This CPU's instruction-set flags from /proc/cpuinfo; None where that cannot be read (not
    Linux, or not x86-64)."""
    if platform.machine().lower() not in ("x86_64", "amd64"):
        return None
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return None
    for line in text.splitlines():
        if line.startswith("flags"):
            return set(line.partition(":")[2].split())
    return None


def host_target() -> str:
    """``x86-64-v3`` where this CPU has every instruction of it, else ``""`` (the baseline)."""
    flags = cpu_flags()
    return "x86-64-v3" if flags is not None and flags.issuperset(X86_64_V3) else ""


def check_cpu() -> None:
    """Raises ImportError where the core was compiled for x86-64-v3 and this CPU lacks some of
    its instructions."""
    try:
        target = TARGET_FILE.read_text().strip()
    except OSError:
        return
    if target != "x86-64-v3":
        return
    flags = cpu_flags()
    if flags is None:
        return
    missing = [f for f in X86_64_V3 if f not in flags]
    if missing:
        raise ImportError(
            "hybrid-dem's Rust core was compiled for x86-64-v3 CPUs (on another machine) and this "
            f"CPU lacks {', '.join(missing)} (names as in /proc/cpuinfo): rebuild it here with "
            "`make setup`, or for any x86-64 CPU with `make setup PORTABLE=1`"
        )


if __name__ == "__main__":
    print(host_target())
else:
    check_cpu()
