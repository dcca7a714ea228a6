"""LAMMPS and hybrid-dem side by side on the same initial state of the paper's box.

    bash benchmarks/lammps/setup.sh                      # once: LAMMPS from PyPI, own venv
    .venv/bin/python benchmarks/lammps/compare.py [--n 4000] [--end-time 0.1]
        [--solids-fraction 0.4] [--restitution 1.0] [--seed 1] [--repeat 3]
        [--gravity 0] [--settle 0] [--out benchmarks/lammps/out]

Exports the state as a LAMMPS data file, runs it in LAMMPS (gran/hooke with the same k_n,
wall/gran on the six walls, nve/sphere, dt = t_coll/10, skin 0.1 d, one rank, one thread) and in
hybrid-dem (soft sphere at dt = t_coll/10 and the hybrid, one thread each), and prints wall
times, particle-steps/s and the ratios, measured in the same run. With --repeat R the three
runs are repeated R times in turn (LAMMPS, soft, hybrid, LAMMPS, hybrid, soft, ...: hybrid-dem's
two in reverse order every other round), so that a change in the load of a shared machine
affects every code alike; the table gives each code's fastest run, and the ratios of every round
and their medians are printed too. The kinetic-energy curves of all three go to
OUT/kinetic_energy.png, the numbers to OUT/results.json. Not part of CI.

A settled bed (dense, enduring contacts: the soft sphere's home ground): `--gravity 9.81
--settle 0.3 --solids-fraction 0.2 --restitution 0.3` lets the box's gas fall onto the floor
for 0.3 s (hybrid-dem's soft sphere, not timed), writes that state, with its contacts, as the
data file and starts all three codes from it, with gravity [m/s^2] along -z (LAMMPS: `fix
gravity`); the hybrid starts a state with contacts in its soft-sphere fallback.

Damping for e < 1: LAMMPS's gran/hooke force is -m_eff gamma_n v_n, so gamma_n = 2 zeta omega_0
with omega_0 = sqrt(k_n / m_eff): particle pairs (m_eff = m/2) and walls (m_eff = m) need their
own gamma_n, which the pair style and wall/gran take separately (monodisperse boxes only).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
from pathlib import Path

import numpy as np

import hybrid_dem as hd
from hybrid_dem import lammps, output
from hybrid_dem.cli import BENCH_WARM_UP, warm_up

HERE = Path(__file__).resolve().parent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--n", type=int, default=4000)
    ap.add_argument("--end-time", type=float, default=0.1, help="[s]")
    ap.add_argument("--solids-fraction", type=float, default=0.4)
    ap.add_argument("--restitution", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--repeat", type=int, default=3, help="rounds of the three runs (>= 1)")
    ap.add_argument(
        "--warm-up",
        type=float,
        default=BENCH_WARM_UP,
        help=f"busy waiting [s] right before each code's timed run (default {BENCH_WARM_UP}; "
        "see hybrid_dem.cli.BENCH_WARM_UP)",
    )
    ap.add_argument("--gravity", type=float, default=0.0, help="[m/s^2] along -z")
    ap.add_argument(
        "--settle",
        type=float,
        default=0.0,
        help="[s] of settling under gravity before the timed runs (not timed)",
    )
    ap.add_argument("--out", type=Path, default=HERE / "out")
    a = ap.parse_args()
    if a.repeat < 1:
        ap.error(f"--repeat = {a.repeat}: must be at least 1")
    if not 0 <= a.warm_up <= 60:
        ap.error(f"--warm-up = {a.warm_up}: expected 0 to 60 [s]")
    if not 0 <= a.gravity <= 1e3:
        ap.error(f"--gravity = {a.gravity}: expected 0 to 1000 [m/s^2]")
    if not 0 <= a.settle <= 100:
        ap.error(f"--settle = {a.settle}: expected 0 to 100 [s]")
    if a.settle > 0 and a.gravity == 0:
        ap.error(f"--settle = {a.settle} needs --gravity > 0 (nothing settles without it)")
    py = HERE / ".venv" / "bin" / "python"
    if not py.exists():
        sys.exit("benchmarks/lammps/.venv is missing: run `bash benchmarks/lammps/setup.sh` first")
    a.out.mkdir(parents=True, exist_ok=True)

    case = hd.BoundingBox(
        n=a.n, solids_fraction=a.solids_fraction, restitution=a.restitution, seed=a.seed
    )
    k, d, rho = case.config["stiffness"], case.config["diameter"], case.config["density"]
    g = (0.0, 0.0, -a.gravity if a.gravity > 0 else 0.0)
    data = a.out / "box.data"

    def simulation(scheme: str) -> hd.Simulation:
        """A simulation of the timed runs' initial state (the settled bed's data file)."""
        if a.settle > 0:
            return hd.Simulation.from_lammps_data(
                data,
                stiffness=k,
                restitution=a.restitution,
                scheme=scheme,
                threads=1,
                gravity=g,
            )
        return hd.Simulation.from_case(case, scheme=scheme, threads=1, gravity=g)

    soft = hd.Simulation.from_case(case, scheme="soft", threads=1, gravity=g)
    if a.settle > 0:
        print(f"settling for {a.settle} s (hybrid-dem soft, not timed) ...", flush=True)
        soft.run(a.settle, sample_every=a.settle)
    # The one initial state of all three codes (the settled bed's, read back by `simulation`).
    lammps.write_data(data, soft)
    if a.settle > 0:
        soft = simulation("soft")
    dt, t_coll = soft.dt, soft.collision_time
    steps = soft._sim.steps_until(a.end_time)
    every = max(1, steps // 100)

    m = rho * math.pi * d**3 / 6.0
    e = a.restitution
    zeta = 0.0 if e == 1.0 else -math.log(e) / math.sqrt(math.pi**2 + math.log(e) ** 2)
    gamma_pp = 2 * zeta * math.sqrt(k / (m / 2))
    gamma_w = 2 * zeta * math.sqrt(k / m)
    env = {**os.environ, "LD_LIBRARY_PATH": str(HERE / ".venv" / "lib"), "OMP_NUM_THREADS": "1"}
    lmp_json = a.out / "lammps.json"
    rows: dict[str, dict] = {}
    curves: dict[str, np.ndarray] = {}
    rounds: list[dict[str, float]] = []
    for rnd in range(a.repeat):
        walls: dict[str, float] = {}
        tag = f" (round {rnd + 1} of {a.repeat})" if a.repeat > 1 else ""
        print(f"LAMMPS: N = {a.n}, {steps} steps of dt = {dt:.4e} s{tag} ...", flush=True)
        subprocess.run(
            [
                str(py),
                str(HERE / "lammps_box.py"),
                str(data),
                repr(k),
                repr(gamma_pp),
                repr(gamma_w),
                repr(dt),
                str(steps),
                str(every),
                repr(case.box[0]),
                repr(0.1 * d),
                str(lmp_json),
                repr(a.warm_up),
                repr(a.gravity),
            ],
            check=True,
            env=env,
        )
        lmp = json.loads(lmp_json.read_text())
        walls["lammps"] = lmp["wall_time"]
        rows.setdefault(
            "lammps", {"wall_time": math.inf, "steps": lmp["steps"], "version": lmp["version"]}
        )
        curves["lammps"] = np.array(lmp["series"])
        # Every other round in the reverse order (the first of two runs in a row was
        # repeatably the faster on the shared machine measured here: see `hybrid-dem bench`).
        for scheme in ("soft", "hybrid") if rnd % 2 == 0 else ("hybrid", "soft"):
            print(f"hybrid-dem {scheme}{tag} ...", flush=True)
            sim = soft if scheme == "soft" and rnd == 0 else simulation(scheme)
            warm_up(a.warm_up)
            sim.run(a.end_time, sample_every=every * dt)
            tr = sim.trace
            walls[scheme] = sim.wall_time
            rows.setdefault(scheme, {"wall_time": math.inf, "steps": sim.steps})
            curves[scheme] = np.column_stack([tr.time, tr.kinetic_energy])
        for name, w in walls.items():
            rows[name]["wall_time"] = min(rows[name]["wall_time"], w)
        rounds.append(walls)
    for r in rows.values():
        r["particle_steps_per_second"] = a.n * r["steps"] / r["wall_time"]
        r["speedup_over_lammps"] = rows["lammps"]["wall_time"] / r["wall_time"]
    rows["hybrid"]["speedup_over_soft"] = rows["soft"]["wall_time"] / rows["hybrid"]["wall_time"]
    # The ratios of each round compare runs made next to each other; their medians.
    medians = {
        name: statistics.median(rw[a_] / rw[b_] for rw in rounds)
        for name, a_, b_ in (
            ("soft/lammps", "lammps", "soft"),
            ("hybrid/lammps", "lammps", "hybrid"),
            ("hybrid/soft", "soft", "hybrid"),
        )
    }

    what = (
        f"a bed settled for {a.settle} s under {a.gravity} m/s^2"
        if a.settle > 0
        else f"phi = {a.solids_fraction}" + (f", gravity {a.gravity} m/s^2" if a.gravity else "")
    )
    print(
        f"\nN = {a.n}, {what}, e = {e}, {a.end_time} s, "
        f"t_coll = {t_coll:.4e} s, one thread each (same initial state, same run)"
    )
    print(f"{'code':<18}{'steps':>8}{'wall [s]':>10}{'particle-steps/s':>18}{'vs LAMMPS':>11}")
    for name, r in rows.items():
        label = {
            "lammps": f"LAMMPS {lmp['version']}",
            "soft": "hybrid-dem soft",
            "hybrid": "hybrid-dem hybrid",
        }[name]
        print(
            f"{label:<18}{r['steps']:>8}{r['wall_time']:>10.3f}"
            f"{r['particle_steps_per_second']:>18.3e}{r['speedup_over_lammps']:>10.2f}x"
        )
    print(f"hybrid / soft (hybrid-dem): {rows['hybrid']['speedup_over_soft']:.2f}x")
    if a.repeat > 1:
        print(f"(fastest of {a.repeat} rounds; each round's ratios below)")
        print(f"{'round':<7}{'soft/LAMMPS':>13}{'hybrid/LAMMPS':>15}{'hybrid/soft':>13}")
        for rnd, rw in enumerate(rounds):
            print(
                f"{rnd + 1:<7}{rw['lammps'] / rw['soft']:>12.2f}x"
                f"{rw['lammps'] / rw['hybrid']:>14.2f}x{rw['soft'] / rw['hybrid']:>12.2f}x"
            )
        print(
            f"{'median':<7}{medians['soft/lammps']:>12.2f}x"
            f"{medians['hybrid/lammps']:>14.2f}x{medians['hybrid/soft']:>12.2f}x"
        )

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=110)
    for name, style in (("lammps", "-"), ("soft", "--"), ("hybrid", ":")):
        c = curves[name]
        ax.plot(c[:, 0], c[:, 1] / c[0, 1], style, label=name)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("kinetic energy / initial [-]")
    title = "settled bed" if a.settle > 0 else "paper's box"
    ax.set_title(f"{title}, N = {a.n}, e = {e}: LAMMPS vs hybrid-dem")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    output.atomic_write(a.out / "kinetic_energy.png", lambda p: fig.savefig(p, format="png"))
    output.write_json(
        a.out / "results.json",
        {
            "n": a.n,
            "end_time": a.end_time,
            "restitution": e,
            "gravity": a.gravity,
            "settle": a.settle,
            "dt": dt,
            "rows": rows,
            "rounds": rounds,
            "median_ratios": medians,
            "curves": {k_: v.tolist() for k_, v in curves.items()},
        },
    )


if __name__ == "__main__":
    main()
