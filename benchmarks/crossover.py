"""Where the hybrid stops paying: hybrid vs soft sphere across solids fractions.

    python benchmarks/crossover.py [--n 4000] [--end-time 0.05] [--restitution 0.9 0.7]
                                   [--phi 0.1 0.2 0.3 0.4 0.5 0.55] [--threads 1] [--out FILE]

For each solids fraction and restitution: the paper's box from the same initial state, run with
both schemes; prints wall times, the hybrid/soft ratio, the share of particle-steps the hybrid
spends in soft-sphere clusters and the binary share of collision events; the crossover is the
first phi where the ratio falls below 1. Writes the rows as JSON to --out. Not part of CI.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import hybrid_dem as hd
from hybrid_dem import output


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--n", type=int, default=4000)
    ap.add_argument("--end-time", type=float, default=0.05, help="[s]")
    ap.add_argument("--restitution", type=float, nargs="+", default=[0.9, 0.7])
    ap.add_argument("--phi", type=float, nargs="+", default=[0.1, 0.2, 0.3, 0.4, 0.5, 0.55])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, default=Path("crossover.json"))
    a = ap.parse_args()
    rows = []
    print(
        f"{'e':>5}{'phi':>6}{'soft [s]':>10}{'hybrid [s]':>12}{'hybrid/soft':>13}"
        f"{'in clusters':>13}{'binary':>9}",
        flush=True,
    )
    for e in a.restitution:
        for phi in a.phi:
            case = hd.BoundingBox(n=a.n, solids_fraction=phi, restitution=e)
            wall = {}
            for scheme in ("soft", "hybrid"):
                sim = hd.Simulation.from_case(case, scheme=scheme, threads=a.threads)
                sim.run(a.end_time, sample_every=a.end_time)
                wall[scheme] = sim.wall_time
                stats = sim.collision_statistics()
            row = {
                "restitution": e,
                "solids_fraction": phi,
                "soft_wall_time": wall["soft"],
                "hybrid_wall_time": wall["hybrid"],
                "speedup": wall["soft"] / wall["hybrid"],
                "cluster_particle_step_share": stats["cluster_particle_step_share"],
                "binary_share": stats["binary_share"],
            }
            rows.append(row)
            print(
                f"{e:>5}{phi:>6}{wall['soft']:>10.3f}{wall['hybrid']:>12.3f}"
                f"{row['speedup']:>12.2f}x{100 * row['cluster_particle_step_share']:>12.2f}%"
                f"{100 * row['binary_share']:>8.1f}%",
                flush=True,
            )
        slower = [r["solids_fraction"] for r in rows if r["restitution"] == e and r["speedup"] < 1]
        print(
            f"e = {e}: hybrid slower than soft from phi = {min(slower)}"
            if slower
            else f"e = {e}: hybrid faster at every phi up to {max(a.phi)}"
        )
    output.write_json(a.out, {"n": a.n, "end_time": a.end_time, "threads": a.threads, "rows": rows})


if __name__ == "__main__":
    main()
