"""Soak run: a long hybrid run at large N with memory and energy accounting logged.

    python benchmarks/soak.py [--n 100000] [--steps 100000] [--restitution 0.98] [--threads 1]
                              [--max-wall 3600] [--out soak-out]

Every ``--every`` steps it records the wall time, the resident memory of the process [MB], the
total energy E and the dissipated energy D [J], and the closure (E + D)/E0 - 1, which stays
near zero when the energy accounting is exact (only the clusters' sub-stepping error remains).
Writes ``soak.csv`` and ``soak.json`` to ``--out`` and prints a line per record. Not part of CI.
"""

from __future__ import annotations

import argparse
import json
import resource
import time
from pathlib import Path

import numpy as np

import hybrid_dem as hd
from hybrid_dem import output


def rss_mb() -> float:
    """Resident set size of this process now [MB] (Linux /proc)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--every", type=int, default=1000, help="steps between records")
    ap.add_argument("--restitution", type=float, default=0.98)
    ap.add_argument("--solids-fraction", type=float, default=0.4)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--max-wall", type=float, default=3600.0, help="stop after this [s]")
    ap.add_argument("--out", type=Path, default=Path("soak-out"))
    a = ap.parse_args()

    case = hd.BoundingBox(n=a.n, solids_fraction=a.solids_fraction, restitution=a.restitution)
    sim = hd.Simulation.from_case(case, scheme="hybrid", threads=a.threads)
    e0 = sim.total_energy()
    rows = []
    start = time.perf_counter()
    while sim.steps < a.steps and time.perf_counter() - start < a.max_wall:
        target = min(sim.steps + a.every, a.steps)
        sim.run(target * sim.dt * (1 + 1e-12), sample_every=a.every * sim.dt)
        en = sim.energies()
        row = {
            "step": sim.steps,
            "time": sim.time,
            "wall": time.perf_counter() - start,
            "rss_mb": rss_mb(),
            "total": en["total_energy"],
            "dissipated": en["dissipated_energy"],
            "closure": (en["total_energy"] + en["dissipated_energy"]) / e0 - 1.0,
            "kinetic_over_e0": en["kinetic_energy"] / e0,
        }
        rows.append(row)
        print(
            f"step {row['step']:>7}  t = {row['time']:8.4f} s  wall {row['wall']:8.1f} s  "
            f"RSS {row['rss_mb']:7.1f} MB  KE/E0 {row['kinetic_over_e0']:.4e}  "
            f"(E+D)/E0-1 {row['closure']:+.3e}",
            flush=True,
        )
    cols = {k: np.array([r[k] for r in rows]) for k in rows[0]}
    header = ",".join(cols)
    output.atomic_write(
        a.out / "soak.csv",
        lambda p: np.savetxt(
            p,
            np.column_stack(list(cols.values())),
            delimiter=",",
            header=header,
            comments="",
            fmt="%.10g",
        ),
    )
    rss = cols["rss_mb"]
    summary = {
        "n": a.n,
        "restitution": a.restitution,
        "threads": a.threads,
        "steps": int(sim.steps),
        "simulated_time": sim.time,
        "wall_time": float(cols["wall"][-1]),
        "particle_steps_per_second": a.n * sim.steps / float(cols["wall"][-1]),
        "rss_first_record_mb": float(rss[0]),
        "rss_last_mb": float(rss[-1]),
        "rss_max_mb": float(rss.max()),
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "closure_final": float(cols["closure"][-1]),
        "closure_max_abs": float(np.max(np.abs(cols["closure"]))),
        "kinetic_over_e0_final": float(cols["kinetic_over_e0"][-1]),
        "collisions": sim.collision_statistics(),
    }
    output.write_json(a.out / "soak.json", summary)
    print(json.dumps({k: v for k, v in summary.items() if k != "collisions"}, indent=1))


if __name__ == "__main__":
    main()
