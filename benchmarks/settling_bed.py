"""A bed settling under gravity: hybrid vs soft sphere, side by side, over several seeds.

    python benchmarks/settling_bed.py [--n 1000] [--restitution 0.3] [--settle 0.45]
                                      [--hold 0.15] [--seeds 1 2 3 4] [--friction 0]
                                      [--threads 1]
                                      [--out settling_bed.json]

Each seed: the box case (phi = 0.2 gas, closed walls) with gravity -9.81 m/s^2 along z, run
with both schemes from the same initial state for `--settle` seconds, then `--hold` more seconds
sampled every 5 ms (`--friction`: Coulomb mu of particles and walls). Prints per run the wall
time, the share of particle-steps the hybrid spends in soft-sphere clusters (its global fallback
included) and its fallback steps, the bed's mean height at the end and the contact count
averaged over the hold (a frictionless bed keeps rearranging); then the seed means with their
standard errors and the hybrid/soft ratios.
Writes the rows as JSON to --out. Not part of CI (tests/hybrid_bed.rs checks one seed).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

import hybrid_dem as hd
from hybrid_dem import output


def mean_err(xs: list[float]) -> tuple[float, float]:
    m = float(np.mean(xs))
    return m, (float(np.std(xs, ddof=1)) / math.sqrt(len(xs)) if len(xs) > 1 else 0.0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--restitution", type=float, default=0.3)
    ap.add_argument("--friction", type=float, default=0.0)
    ap.add_argument("--settle", type=float, default=0.45, help="[s]")
    ap.add_argument("--hold", type=float, default=0.15, help="[s]")
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, default=Path("settling_bed.json"))
    a = ap.parse_args()
    rows = []
    print(
        f"{'seed':>5}{'scheme':>8}{'wall [s]':>10}{'in clusters':>13}{'fallback':>10}"
        f"{'height [mm]':>13}{'contacts':>10}",
        flush=True,
    )
    for seed in a.seeds:
        case = hd.BoundingBox(
            n=a.n, solids_fraction=0.2, restitution=a.restitution, friction=a.friction, seed=seed
        )
        for scheme in ("soft", "hybrid"):
            sim = hd.Simulation.from_case(
                case, scheme=scheme, threads=a.threads, gravity=(0.0, 0.0, -9.81)
            )
            sim.run(a.settle, sample_every=a.settle / 10)
            trace = sim.run(a.settle + a.hold, sample_every=0.005)
            wall = sim.wall_time  # both runs
            keep = trace.time > a.settle + 1e-9
            stats = sim.collision_statistics()
            row = {
                "seed": seed,
                "scheme": scheme,
                "wall_time": wall,
                "cluster_particle_step_share": stats["cluster_particle_step_share"],
                "fallback_steps": stats["fallback_steps"],
                "steps": sim.steps,
                "mean_height": float(sim.positions[:, 2].mean()),
                "contacts": float(trace.contacts[keep].mean()),
            }
            rows.append(row)
            print(
                f"{seed:>5}{scheme:>8}{wall:>10.2f}"
                f"{100 * row['cluster_particle_step_share']:>12.1f}%{row['fallback_steps']:>10}"
                f"{1e3 * row['mean_height']:>13.4f}{row['contacts']:>10.1f}",
                flush=True,
            )
    summary = {}
    for scheme in ("soft", "hybrid"):
        sel = [r for r in rows if r["scheme"] == scheme]
        summary[scheme] = {
            k: mean_err([r[k] for r in sel]) for k in ("wall_time", "mean_height", "contacts")
        }
    for k, unit, scale in (
        ("wall_time", "s", 1.0),
        ("mean_height", "mm", 1e3),
        ("contacts", "", 1.0),
    ):
        s, h = summary["soft"][k], summary["hybrid"][k]
        print(
            f"{k:>12}: soft {scale * s[0]:.4g} +- {scale * s[1]:.2g} {unit}, "
            f"hybrid {scale * h[0]:.4g} +- {scale * h[1]:.2g} {unit}, hybrid/soft {h[0] / s[0]:.4f}"
        )
    output.write_json(
        a.out,
        {
            "n": a.n,
            "restitution": a.restitution,
            "friction": a.friction,
            "settle": a.settle,
            "hold": a.hold,
            "threads": a.threads,
            "rows": rows,
            "summary": summary,
        },
    )


if __name__ == "__main__":
    main()
