"""The paper's Figure 2 (left) from Python: normalised kinetic and total energy of the elastic box.

Run: python examples/energy_of_the_paper_box.py [N] [END_TIME]   (defaults 4000 and 0.1 s)
"""

from __future__ import annotations

import sys

import hybrid_dem as hd


def main(n: int = 4000, end_time: float = 0.1) -> dict[str, float]:
    case = hd.BoundingBox(n=n, solids_fraction=0.4, restitution=1.0)
    sim = hd.Simulation.from_case(case, scheme="soft", dt_factor=10)
    trace = sim.run(end_time, sample_every=end_time / 100)
    e0 = trace.total_energy[0]
    result = {
        "kinetic_min": float(trace.kinetic_energy.min() / e0),
        "total_max_deviation": float(abs(trace.total_energy / e0 - 1).max()),
        "collisions_per_particle": sim.collision_statistics()["collisions_per_particle"],
    }
    for k, v in result.items():
        print(f"{k:>24}: {v:.6g}")
    return result


if __name__ == "__main__":
    args = sys.argv[1:]
    main(int(args[0]) if args else 4000, float(args[1]) if len(args) > 1 else 0.1)
