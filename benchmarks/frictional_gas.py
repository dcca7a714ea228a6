"""A frictional polydisperse granular gas: hybrid vs soft sphere, side by side.

    python benchmarks/frictional_gas.py [--n 4000] [--end-time 0.05] [--friction 0.3]
                                        [--phi 0.1 0.3 0.5] [--size-ratio 2] [--seeds 1 2]
                                        [--threads 1] [--out frictional_gas.json]

For each solids fraction and seed: the box case, periodic, diameters evenly spread over
[d, size_ratio d], e = 0.9, Coulomb friction, from the same initial state with both schemes.
Prints wall times, the hybrid/soft ratio, the share of particle-steps the hybrid spends in
soft-sphere clusters (its fallback included), the binary share, and the energy left at the end
(translational + rotational kinetic) as a fraction of the start for both schemes. Writes the rows
as JSON to --out. Not part of CI.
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
    ap.add_argument("--friction", type=float, default=0.3)
    ap.add_argument("--restitution", type=float, default=0.9)
    ap.add_argument("--phi", type=float, nargs="+", default=[0.1, 0.3, 0.5])
    ap.add_argument("--size-ratio", type=float, default=2.0)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, default=Path("frictional_gas.json"))
    a = ap.parse_args()
    rows = []
    print(
        f"{'phi':>5}{'seed':>5}{'soft [s]':>10}{'hybrid [s]':>12}{'hybrid/soft':>13}"
        f"{'in clusters':>13}{'binary':>9}{'E/E0 soft':>11}{'E/E0 hybrid':>13}",
        flush=True,
    )
    for phi in a.phi:
        for seed in a.seeds:
            case = hd.BoundingBox(
                n=a.n,
                solids_fraction=phi,
                restitution=a.restitution,
                friction=a.friction,
                size_ratio=a.size_ratio,
                size_distribution="uniform",
                periodic=(True, True, True),
                seed=seed,
            )
            res = {}
            for scheme in ("soft", "hybrid"):
                sim = hd.Simulation.from_case(case, scheme=scheme, threads=a.threads)
                trace = sim.run(a.end_time, sample_every=a.end_time / 10)
                res[scheme] = (
                    sim.wall_time,
                    sim.collision_statistics(),
                    float(trace.kinetic_energy[-1] / trace.kinetic_energy[0]),
                )
            (ws, _, es), (wh, st, eh) = res["soft"], res["hybrid"]
            row = {
                "solids_fraction": phi,
                "seed": seed,
                "soft_wall_time": ws,
                "hybrid_wall_time": wh,
                "speedup": ws / wh,
                "cluster_particle_step_share": st["cluster_particle_step_share"],
                "fallback_steps": st["fallback_steps"],
                "binary_share": st["binary_share"],
                "energy_left_soft": es,
                "energy_left_hybrid": eh,
            }
            rows.append(row)
            print(
                f"{phi:>5}{seed:>5}{ws:>10.3f}{wh:>12.3f}{ws / wh:>12.2f}x"
                f"{100 * row['cluster_particle_step_share']:>12.2f}%"
                f"{100 * row['binary_share']:>8.1f}%{es:>11.4f}{eh:>13.4f}",
                flush=True,
            )
    output.write_json(
        a.out,
        {
            "n": a.n,
            "end_time": a.end_time,
            "friction": a.friction,
            "restitution": a.restitution,
            "size_ratio": a.size_ratio,
            "threads": a.threads,
            "rows": rows,
        },
    )


if __name__ == "__main__":
    main()
