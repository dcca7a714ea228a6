"""Command line: ``hybrid-dem run | validate | bench``.

The CLI reads options or a TOML case file, builds the simulation, runs it and writes results. It
owns no physics and no validation: every value goes to the engine, which checks it.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

import hybrid_dem as hd
from hybrid_dem import _core, lammps, output
from hybrid_dem.errors import ConfigError, HybridDemError, HybridDemWarning, NumericalError
from hybrid_dem.memory import set_malloc_mmap_threshold

#: CLI option -> (case-file section, key).
OVERRIDES = {
    "n": ("bounding_box", "n"),
    "solids_fraction": ("bounding_box", "solids_fraction"),
    "restitution": ("bounding_box", "restitution"),
    "stiffness": ("bounding_box", "stiffness"),
    "diameter": ("bounding_box", "diameter"),
    "density": ("bounding_box", "density"),
    "max_velocity": ("bounding_box", "max_velocity"),
    "friction": ("bounding_box", "friction"),
    "seed": ("bounding_box", "seed"),
    "size_ratio": ("bounding_box", "size_ratio"),
    "size_distribution": ("bounding_box", "size_distribution"),
    "scheme": ("run", "scheme"),
    "dt_factor": ("run", "dt_factor"),
    "end_time": ("run", "end_time"),
    "sample_every": ("run", "sample_every"),
    "threads": ("run", "threads"),
    "vtk_every": ("run", "vtk_every"),
    "n_sub": ("run", "n_sub"),
    "sort_every": ("run", "sort_every"),
    "gravity": ("run", "gravity"),
}


#: File name of the checkpoint in the output folder.
CHECKPOINT = "checkpoint.hdem"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hybrid-dem",
        description="Hybrid soft-sphere/hard-sphere DEM (Buist et al. 2017). SI units.",
    )
    p.add_argument("--version", action="version", version=f"hybrid-dem {hd.__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    run = sub.add_parser(
        "run",
        help="run a case (default: the paper's bounding box, N = 4000, phi = 0.4, e = 1, 0.1 s)",
        description="Run a case. With no arguments: the paper's bounding-box case. Options "
        "override the case file. Writes summary.json, trace.csv, energy.png (and VTU/PVD "
        "with --vtk-every) to --out.",
    )
    run.add_argument("case", nargs="?", type=Path, help="TOML case file (see docs/case-files.md)")
    run.add_argument(
        "--scheme",
        choices=["hybrid", "soft"],
        help="collision integration scheme (default hybrid)",
    )
    run.add_argument(
        "--n-sub",
        type=int,
        help="hybrid: sub-steps per step in clusters [-], >= 2 (more for strong damping; "
        "default 10)",
    )
    run.add_argument(
        "--sort-every",
        type=int,
        help="neighbour-list builds between spatial re-sorts of the particle storage "
        "(0 = never; default: every 10 from 16384 particles on)",
    )
    run.add_argument("--n", type=int, help="number of particles [-]")
    run.add_argument("--solids-fraction", type=float, help="solids fraction phi [-], (0, 0.6]")
    run.add_argument("--restitution", type=float, help="normal restitution e [-], (0, 1]")
    run.add_argument("--stiffness", type=float, help="normal stiffness k_n [N/m]")
    run.add_argument("--diameter", type=float, help="particle diameter [m]")
    run.add_argument("--density", type=float, help="particle density [kg/m^3]")
    run.add_argument("--max-velocity", type=float, help="velocity cap v_max [m/s]")
    run.add_argument("--friction", type=float, help="Coulomb friction mu [-]")
    run.add_argument(
        "--size-ratio", type=float, help="largest / smallest diameter [-], [1, 10]; 1: monodisperse"
    )
    run.add_argument(
        "--size-distribution",
        choices=["uniform", "bidisperse"],
        help="diameters evenly spread over [d, r d], or half d and half r d",
    )
    run.add_argument(
        "--gravity",
        type=float,
        nargs=3,
        metavar=("GX", "GY", "GZ"),
        help="uniform gravity [m/s^2] (default 0 0 0; e.g. 0 0 -9.81)",
    )
    run.add_argument("--end-time", type=float, help="simulated time [s] (default 0.1)")
    run.add_argument(
        "--dt-factor",
        type=float,
        help="soft-sphere steps per collision time [-], > pi/2 (more for strong damping; "
        "default 10)",
    )
    run.add_argument("--sample-every", type=float, help="diagnostics period [s]")
    run.add_argument("--seed", type=int, help="random seed of the initial state, >= 0")
    run.add_argument("--threads", type=int, help="worker threads (default: all cores)")
    run.add_argument("--out", type=Path, default=Path("hybrid-dem-out"), help="output folder")
    run.add_argument("--vtk-every", type=float, help="write VTU/PVD particle files every T [s]")
    run.add_argument("--quiet", action="store_true", help="no progress bar and no table")
    run.add_argument(
        "--checkpoint-every",
        type=float,
        help=f"write OUT/{CHECKPOINT} every T simulated seconds [s] (always on Ctrl-C)",
    )
    run.add_argument(
        "--lammps-data",
        type=Path,
        metavar="FILE",
        help="particles from a LAMMPS data file (atom_style sphere, units si) instead of the "
        "generated box; material and run settings from the case and options",
    )
    run.add_argument(
        "--dump-every",
        type=float,
        metavar="T",
        help="write LAMMPS dump custom frames to OUT/dump/ every T simulated seconds [s]",
    )
    run.add_argument(
        "--write-data",
        action="store_true",
        help="write the final state as a LAMMPS data file OUT/final.data",
    )
    run.add_argument(
        "--restart",
        type=Path,
        metavar="FILE",
        help="continue the run of a checkpoint (bit-identical to an uninterrupted run)",
    )

    val = sub.add_parser("validate", help="check a case file without running it")
    val.add_argument("case", type=Path)

    bench = sub.add_parser(
        "bench",
        help="measure particle-steps per second on the default case",
        description="Runs the bounding-box case for each N, scheme and thread count and prints "
        "wall time and particle-steps per second (setup excluded). Not a test: numbers depend "
        "on the machine.",
    )
    bench.add_argument(
        "--n", default="4000", help="comma-separated particle counts [-] (default 4000)"
    )
    bench.add_argument(
        "--scheme", default="soft,hybrid", help="comma-separated schemes (default soft,hybrid)"
    )
    bench.add_argument(
        "--threads", default="1", help="comma-separated worker thread counts (default 1)"
    )
    bench.add_argument(
        "--end-time", type=float, default=0.1, help="simulated time [s] (default 0.1)"
    )
    bench.add_argument(
        "--solids-fraction",
        type=float,
        default=0.4,
        help="solids fraction phi of the box [-], (0, 0.6] (default 0.4)",
    )
    bench.add_argument(
        "--repeat",
        type=int,
        default=1,
        help="rounds of all the runs of each N, in turn, every other round in reverse order "
        "(each row reports its fastest round, and each ratio its value per round and their "
        "median; on a shared machine a change of load then affects every run alike)",
    )
    bench.add_argument(
        "--warm-up",
        type=float,
        default=BENCH_WARM_UP,
        help="seconds [s] of busy waiting right before each timed run, so that it does not "
        f"start on an idle, slowly clocked core (default {BENCH_WARM_UP}; 0 for none)",
    )
    bench.add_argument("--json", type=Path, help="also write the table as JSON here")

    paper = sub.add_parser(
        "paper",
        help="regenerate the paper's figures and the studies beyond it (REPORT.md)",
        description="Runs the paper's studies (Figures 2 and 3, the scheme table) and two beyond "
        "it (accuracy at equal cost, Haff's law) from the same initial states, and writes "
        "DIR/REPORT.md with PNG figures, CSV files and results.json. Full mode takes about 6 "
        "minutes on 2 cores; --quick shrinks every study to finish in under two minutes.",
    )
    paper.add_argument("--quick", action="store_true", help="small sizes and short times (CI)")
    paper.add_argument("--out", type=Path, default=Path("hybrid-dem-paper"), help="report folder")
    paper.add_argument("--threads", type=int, help="worker threads (default: all cores)")
    return p


def _case_from_args(args: argparse.Namespace) -> dict[str, Any]:
    case = hd.load_case(args.case) if args.case else json.loads(_core.parse_case("", "defaults"))
    for opt, (section, key) in OVERRIDES.items():
        value = getattr(args, opt, None)
        if value is not None:
            case[section][key] = value
    return hd.validate_case(case, "command line")


def _summary(
    sim: hd.Simulation,
    case: dict[str, Any],
    layout: dict[str, Any],
    setup_time: float,
    status: str,
) -> dict[str, Any]:
    trace = sim.trace
    stats = sim.collision_statistics()
    bb = case["bounding_box"]
    steps = sim.steps
    e0 = float(trace.total_energy[0])
    dev = float(np.max(np.abs(trace.total_energy / e0 - 1.0))) if e0 != 0 else 0.0
    # Of a dissipative run the total falls by what is dissipated: total + dissipated is what
    # stays constant (up to the integrator's own error, see docs/validation.md).
    balance = (trace.total_energy + trace.dissipated_energy) / e0 - 1.0 if e0 != 0 else [0.0]
    balance_dev = float(np.max(np.abs(balance)))
    return {
        "status": status,
        "version": hd.__version__,
        "scheme": sim.scheme,
        "n": sim.n,
        "solids_fraction": layout.get("solids_fraction", bb["solids_fraction"]),
        "restitution": bb["restitution"],
        "stiffness": bb["stiffness"],
        "friction": bb["friction"],
        "diameter": layout.get("diameter", bb["diameter"]),
        "density": layout.get("density", bb["density"]),
        "source": layout.get("source", "bounding_box"),
        "max_velocity": bb["max_velocity"],
        "seed": bb["seed"],
        "box": layout["box"],
        "gravity": list(sim.gravity),
        "dt_factor": sim.dt_factor,
        "n_sub": sim.n_sub,
        "dt": sim.dt,
        "collision_time": sim.collision_time,
        "steps": steps,
        "simulated_time": sim.time,
        "wall_time": sim.wall_time,
        "setup_time": setup_time,
        "threads": sim.threads,
        "particle_steps_per_second": sim.n * steps / sim.wall_time if sim.wall_time > 0 else None,
        "neighbor_builds": sim.neighbor_builds,
        "sorts": sim.sorts,
        "near_checks": sim.near_checks,
        "kinetic_energy_initial": float(trace.kinetic_energy[0]),
        "kinetic_energy_final": float(trace.kinetic_energy[-1]),
        "total_energy_initial": e0,
        "total_energy_final": float(trace.total_energy[-1]),
        "total_energy_max_relative_deviation": dev,
        "elastic_energy_final": float(trace.elastic_energy[-1]),
        "dissipated_energy_final": float(trace.dissipated_energy[-1]),
        "energy_balance_max_relative_deviation": balance_dev,
        "collisions": {
            "binary": stats["binary"],
            "multibody": stats["multibody"],
            "per_particle": stats["collisions_per_particle"],
            "events_per_particle": stats["events_per_particle"],
            "multibody_per_particle": stats["multibody_per_particle"],
            "binary_share": stats["binary_share"],
            "particle_contacts": stats["particle_contacts"],
            "wall_contacts": stats["wall_contacts"],
            "open_events": stats["open_events"],
            "analytic_binaries": stats["analytic_binaries"],
            "clusters": stats["clusters"],
            "cluster_particle_step_share": stats["cluster_particle_step_share"],
            "sub_steps": stats["sub_steps"],
            "closure_restarts": stats["closure_restarts"],
            "demotions": stats["demotions"],
            "fallback_steps": stats["fallback_steps"],
            "fallback_entries": stats["fallback_entries"],
            "fallback_dense_entries": stats["fallback_dense_entries"],
        },
        "collision_order_histogram": {
            str(k): v for k, v in enumerate(stats["order_histogram"]) if k >= 2
        },
        "timings": _timings(sim),
        "packing": layout["packing"],
        "warnings": list(sim._sim.warnings),
        "machine": {
            "python": platform.python_version(),
            "platform": platform.platform(),
            "build_target": hd.BUILD_TARGET,
        },
    }


def _write_results(out: Path, sim: hd.Simulation, summary: dict[str, Any], title: str) -> None:
    output.write_json(out / "summary.json", summary)
    output.write_trace_csv(out / "trace.csv", sim.trace)
    output.plot_energy(out / "energy.png", sim.trace, title)


def _timings(sim: hd.Simulation) -> dict[str, float]:
    """Phase times [s] and ``other`` (the rest of the stepping wall time: Python, output)."""
    t = sim.timings()
    t["other"] = max(sim.wall_time - sum(t.values()), 0.0)
    return t


def _table(summary: dict[str, Any]) -> str:
    c = summary["collisions"]
    rows = [
        ("scheme", summary["scheme"]),
        ("particles", f"{summary['n']}"),
        ("time step", f"{summary['dt']:.4e} s  (t_coll = {summary['collision_time']:.4e} s)"),
        ("steps", f"{summary['steps']}"),
        ("simulated time", f"{summary['simulated_time']:.4g} s"),
        ("wall time", f"{summary['wall_time']:.3f} s  (setup {summary['setup_time']:.2f} s)"),
        ("particle-steps/s", f"{summary['particle_steps_per_second'] or 0:.3e}"),
        (
            "total energy",
            f"{summary['total_energy_final'] / summary['total_energy_initial']:.6f} of initial "
            f"(max deviation {summary['total_energy_max_relative_deviation']:.2e})",
        ),
        (
            "kinetic energy",
            f"{summary['kinetic_energy_final'] / summary['kinetic_energy_initial']:.6f} of initial",
        ),
        (
            "energy balance",
            f"total + dissipated within {summary['energy_balance_max_relative_deviation']:.2e} "
            "of initial",
        ),
        ("collisions/particle", f"{c['per_particle']:.2f}"),
        (
            "events",
            f"{c['binary']} binary, {c['multibody']} multi-body "
            f"({100 * c['binary_share']:.2f} % binary)",
        ),
    ]
    if summary["scheme"] == "hybrid":
        # Where the hybrid's steps went: analytic binaries, clusters, or the soft-sphere
        # fallback for dense states (whose particle-steps count as cluster particle-steps).
        rows.append(
            (
                "clusters",
                f"{100 * c['cluster_particle_step_share']:.1f} % of particle-steps; "
                f"soft-sphere fallback {c['fallback_steps']} of {summary['steps']} steps "
                f"({c['fallback_entries']} entries, {c['fallback_dense_entries']} at dense "
                "steps)",
            )
        )
    t = summary["timings"]
    total = sum(t.values())
    if total > 0:
        top = sorted(((v, k) for k, v in t.items() if v > 0), reverse=True)
        rows.append(
            (
                "time by phase",
                ", ".join(f"{k} {100 * v / total:.0f} %" for v, k in top if v >= 0.005 * total),
            )
        )
    w = max(len(k) for k, _ in rows)
    return "\n".join(f"  {k:<{w}}  {v}" for k, v in rows)


#: Options that ``--restart`` honours; every other option is refused (the checkpoint fixes it).
RESTART_OPTIONS = {
    "end_time",
    "sample_every",
    "threads",
    "vtk_every",
    "checkpoint_every",
    "dump_every",
    "write_data",
}


def _start(args: argparse.Namespace) -> tuple[hd.Simulation, dict[str, Any], dict[str, Any]]:
    """A new simulation from the case and the options: (sim, case, layout)."""
    case = _case_from_args(args)
    _prepare_out(args.out)
    run = case["run"]
    # --lammps-data before the case file's `lammps_data` (resolved against the case's folder).
    data = args.lammps_data if args.lammps_data is not None else run.get("lammps_data")
    if data is not None:
        return _from_lammps(Path(data), case)
    bb = case["bounding_box"]
    if not args.quiet and sys.stderr.isatty() and bb["n"] >= 100_000:
        # The packing of a large box takes a while (about 80 s at 1e6 on 2 cores): say so
        # before the progress bar of the run appears.
        print(
            f"hybrid-dem: packing {bb['n']} particles (overlap removal, then Monte-Carlo sweeps)",
            file=sys.stderr,
            flush=True,
        )
    box = hd.BoundingBox(**bb)
    sim = hd.Simulation.from_case(
        box,
        scheme=run["scheme"],
        dt_factor=run["dt_factor"],
        threads=run["threads"],
        gravity=tuple(run["gravity"]),
        skin=run["skin"],
        n_sub=run["n_sub"],
        sort_every=run["sort_every"],
    )
    return sim, case, {"box": list(box.box), "packing": box.packing}


def _from_lammps(
    path: Path, case: dict[str, Any]
) -> tuple[hd.Simulation, dict[str, Any], dict[str, Any]]:
    """The particles of a LAMMPS data file with the case's material and run settings."""
    bb, run = case["bounding_box"], case["run"]
    sim = hd.Simulation.from_lammps_data(
        path,
        stiffness=bb["stiffness"],
        restitution=bb["restitution"],
        periodic=tuple(bb["periodic"]),
        friction=bb["friction"],
        gravity=tuple(run["gravity"]),
        scheme=run["scheme"],
        dt_factor=run["dt_factor"],
        threads=run["threads"],
        skin=run["skin"],
        n_sub=run["n_sub"],
        sort_every=run["sort_every"],
    )
    box = sim.box
    assert box is not None
    r, m = sim.radii, sim.masses
    volume = 4.0 / 3.0 * np.pi * r**3
    layout = {
        "box": list(box),
        "packing": {},
        "source": f"lammps data file {path}",
        "solids_fraction": float(np.sum(volume) / (box[0] * box[1] * box[2])),
        "diameter": float(2.0 * np.mean(r)),
        "density": float(np.sum(m) / np.sum(volume)),
    }
    return sim, case, layout


def _restart(args: argparse.Namespace) -> tuple[hd.Simulation, dict[str, Any], dict[str, Any]]:
    """A simulation read back from ``--restart FILE`` with its case: (sim, case, layout)."""
    fixed = [
        f"--{opt.replace('_', '-')}"
        for opt in [*OVERRIDES, "case"]
        if opt not in RESTART_OPTIONS and getattr(args, opt, None) is not None
    ]
    if fixed:
        raise ConfigError(
            f"invalid {fixed[0]} with --restart: the checkpoint fixes the case; only "
            "--end-time, --sample-every, --threads, --vtk-every, --checkpoint-every, "
            "--dump-every, --write-data, --out and --quiet may be given"
        )
    sim = hd.Simulation.load(args.restart, threads=args.threads)
    meta = sim.metadata
    if "case" not in meta:
        raise ConfigError(
            f"invalid --restart = {args.restart}: a checkpoint written by `hybrid-dem run` is "
            "needed (this one has no case); load it with hybrid_dem.Simulation.load instead"
        )
    case = meta["case"]
    for opt in ("end_time", "sample_every", "vtk_every"):
        value = getattr(args, opt, None)
        if value is not None:
            case["run"][opt] = value
    case = hd.validate_case(case, "command line")
    _prepare_out(args.out)
    return sim, case, meta["layout"]


def _stops(now: float, end: float, every: float | None) -> list[float]:
    """Multiples of ``every`` [s] after ``now`` and up to ``end``."""
    if not every:
        return []
    k0 = int(np.floor(now / every + 1e-9)) + 1
    k1 = int(np.floor(end / every + 1e-9))
    return [k * every for k in range(k0, k1 + 1)]


def _prepare_out(out: Path) -> None:
    """Creates the output folder and checks that a file can be written there, once the case is
    valid and before the set-up, so that a run is refused at once rather than losing its
    results at the end."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".hybrid-dem-write-test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        reason = e.strerror or str(e)
        raise ConfigError(
            f"invalid --out = {str(out)!r}: cannot write the results there ({reason}); "
            "expected a folder that exists or can be created"
        ) from None


# Steps beyond which the CLI says how many a run takes before starting it.
MANY_STEPS = 10**8


def _check_periods(sim: hd.Simulation, periods: dict[str, float | None]) -> None:
    """Output periods [s] shorter than the time step cannot be honoured: refused, naming the
    option, before the first step."""
    for name, every in periods.items():
        if every is not None and every < sim.dt * (1.0 - 1e-12):
            raise ConfigError(
                f"invalid {name} = {every}: shorter than the time step dt = {sim.dt:.6g} s of "
                f"this run ({sim.scheme}); must be >= dt [s]"
            )


def cmd_run(args: argparse.Namespace) -> int:
    for opt in ("checkpoint_every", "dump_every"):
        value = getattr(args, opt)
        if value is not None and not (value > 0 and np.isfinite(value)):
            raise ConfigError(f"invalid --{opt.replace('_', '-')} = {value}: must be > 0 [s]")
    if args.seed is not None and args.seed < 0:
        raise ConfigError(f"invalid --seed = {args.seed}: must be an integer >= 0")
    if args.restart and args.lammps_data:
        raise ConfigError("invalid --lammps-data with --restart: the checkpoint has the particles")
    t0 = time.perf_counter()
    sim, case, layout = _restart(args) if args.restart else _start(args)
    setup_time = time.perf_counter() - t0
    run = case["run"]
    end = float(run["end_time"])
    if end < sim.time:
        raise ConfigError(
            f"invalid --end-time = {end}: the checkpoint is already at t = {sim.time:.6g} s"
        )
    _check_periods(
        sim,
        {
            "vtk_every": run["vtk_every"],
            "--checkpoint-every": args.checkpoint_every,
            "--dump-every": args.dump_every,
        },
    )
    steps = sim._sim.steps_until(end)
    if steps > MANY_STEPS:
        print(
            f"hybrid-dem: warning: reaching t = {end:g} s takes {steps:.3g} steps of dt = "
            f"{sim.dt:.3g} s for {sim.n} particles (the collision time of the lightest pair "
            "sets dt: small, light or stiff particles make it short)",
            file=sys.stderr,
        )
    sample_every = run["sample_every"] or end / 200
    ckpt = args.out / CHECKPOINT
    meta = {"case": case, "layout": layout}
    vtk = (
        output.VtkSeries(args.out / "vtk", resume_until=sim.time if args.restart else None)
        if run["vtk_every"]
        else None
    )
    vtk_at = set(_stops(sim.time, end, run["vtk_every"]))
    ckpt_at = set(_stops(sim.time, end, args.checkpoint_every))
    dump_at = set(_stops(sim.time, end, args.dump_every))
    stops = sorted(vtk_at | ckpt_at | dump_at | {end})

    def dump() -> None:
        lammps.write_dump(
            args.out / "dump" / f"particles.{sim.steps:010d}.lammpstrj", sim, sim.lammps_origin
        )

    show = not args.quiet and sys.stderr.isatty()
    bar = None
    if show:
        from tqdm import tqdm

        bar = tqdm(total=sim._sim.steps_until(end), unit="step", desc=f"{sim.scheme} N={sim.n}")
    status = "completed"
    code = 0
    try:
        if vtk and not args.restart:
            vtk.write(sim)
        if args.dump_every and not args.restart:
            dump()
        for t in stops:
            sim.run(t, sample_every=sample_every, progress=bar or False)
            if vtk and t in vtk_at:
                vtk.write(sim)
            if t in dump_at:
                dump()
            if t in ckpt_at:
                sim.save(ckpt, meta)
    except KeyboardInterrupt:
        status, code = "interrupted", 130
        print(
            f"hybrid-dem: interrupted at t = {sim.time:.6g} s; writing the results so far and "
            f"a checkpoint ({ckpt}; continue with `hybrid-dem run --restart {ckpt}`)",
            file=sys.stderr,
        )
        sim.save(ckpt, meta)
    except NumericalError as e:
        status, code = f"numerical error: {e}", 3
        print(f"hybrid-dem: error: {e}", file=sys.stderr)
    finally:
        if bar is not None:
            bar.close()
    summary = _summary(sim, case, layout, setup_time, status)
    if args.restart:
        summary["restarted_from"] = str(args.restart)
    _write_results(args.out, sim, summary, f"{sim.scheme}, N = {sim.n}, e = {sim.restitution}")
    if args.write_data:
        lammps.write_data(args.out / "final.data", sim, sim.lammps_origin)
    if not args.quiet:
        print(_table(summary))
        print(f"  results in {args.out}/")
    return code


def cmd_validate(args: argparse.Namespace) -> int:
    case = hd.load_case(args.case)
    # What a run of it would caution about, from the case alone (no particles needed).
    for w in _core.case_warnings(Path(args.case).read_text(), str(args.case)):
        print(f"hybrid-dem: warning: {w}", file=sys.stderr)
    bb, run = case["bounding_box"], case["run"]
    if run.get("lammps_data") is not None:
        # The particles come from the file: it must read (the geometry is checked by a run).
        d = lammps.read_data(run["lammps_data"])
        source = f"lammps data file {run['lammps_data']} N = {len(d['radii'])}"
    else:
        source = f"bounding box N = {bb['n']}, phi = {bb['solids_fraction']}"
    print(
        f"{args.case}: valid: {source}, e = {bb['restitution']}, scheme {run['scheme']}, "
        f"end time {run['end_time']} s"
    )
    return 0


def _list(text: str, kind: type) -> list[Any]:
    try:
        return [kind(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ConfigError(f"invalid list {text!r}: expected comma-separated values") from None


def _proc_status(key: str) -> float | None:
    """A memory figure of this process from /proc/self/status [MB] (Linux), else None."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


def _reset_peak() -> bool:
    """Returns freed heap to the OS (glibc malloc_trim) and resets the process's peak-RSS
    counter (Linux clear_refs), so that VmHWM then measures one run."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


#: Busy waiting [s] before each timed run of `hybrid-dem bench` and of
#: `benchmarks/lammps/compare.py`. On the shared machine measured here a run that starts on a
#: core that has been idle runs slowly for its first tens of milliseconds: the soft sphere's
#: 1071 steps at N = 1000 took 0.021 - 0.036 s instead of 0.016 - 0.018 s in seven of eight
#: processes that slept 0.3 s before them, in none of ten after 0.3 s of busy waiting on the
#: same core (a shell loop before each), and in two of eight after 0.2 s of it in the process.
BENCH_WARM_UP = 0.2


def warm_up(seconds: float = BENCH_WARM_UP) -> None:
    """Keeps the calling thread's core busy for `seconds` [s] (no effect for 0 or less): right
    before a timed run, so that the run does not start on an idle core still clocked down."""
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        pass


def _bench_run(
    box: Any, n: int, scheme: str, threads: int, end_time: float, warm: float = 0.0
) -> dict[str, Any]:
    """One benchmark run: wall time, speed and the run's own peak memory; `warm` [s] of busy
    waiting just before the timed run (see `warm_up`). On a terminal a progress bar shows the
    run's steps while it lasts (fed once per chunk of about a second of the engine's work, so
    it costs the timing nothing measurable) and is cleared when it ends."""
    measured = _reset_peak()
    before = _proc_status("VmRSS")
    sim = hd.Simulation.from_case(box, scheme=scheme, threads=threads)
    warm_up(warm)
    bar = None
    if sys.stderr.isatty():
        from tqdm import tqdm

        bar = tqdm(
            total=sim._sim.steps_until(end_time),
            unit="step",
            desc=f"{scheme} N={n} threads={threads}",
            leave=False,
        )
    try:
        sim.run(end_time, sample_every=end_time, progress=bar or False)
    finally:
        if bar is not None:
            bar.close()
    peak = _proc_status("VmHWM") if measured else None
    # The run's own memory: peak resident set during it minus what was resident before the
    # simulation was built (the case and the interpreter).
    own = None if peak is None or before is None else (peak - before) * 2**20 / n
    row = {
        "n": n,
        "scheme": scheme,
        "threads": threads,
        "steps": sim.steps,
        "wall_time": sim.wall_time,
        "particle_steps_per_second": n * sim.steps / sim.wall_time,
        "simulated_seconds_per_wall_second": sim.time / sim.wall_time,
        "peak_rss_mb": peak,
        "bytes_per_particle": own,
    }
    del sim
    return row


def _bench_line(r: dict[str, Any]) -> str:
    peak, own = r["peak_rss_mb"], r["bytes_per_particle"]
    return (
        f"{r['n']:>8} {r['scheme']:<7}{r['threads']:>7}{r['steps']:>8}{r['wall_time']:>10.3f}"
        f"{r['particle_steps_per_second']:>18.3e}{r['simulated_seconds_per_wall_second']:>13.4f}"
        f"{peak if peak is not None else float('nan'):>9.1f}"
        f"{own if own is not None else float('nan'):>11.0f}"
    )


def _round_ratios(r: dict[str, Any], base: dict[str, Any], name: str) -> str:
    """Stores the ratio of `base`'s wall time to `r`'s in each round, and their median, in `r`
    (as `name` + `_per_round` and `_median`); returns them as text for the table (empty for one
    round). The fastest runs of two kinds may come from rounds of different load; the ratios
    of one round compare runs made next to each other."""
    walls, base_walls = r.get("wall_times", []), base.get("wall_times", [])
    if len(walls) < 2 or len(walls) != len(base_walls):
        return ""
    ratios = [b / w for b, w in zip(base_walls, walls, strict=True)]
    r[f"{name}_per_round"] = ratios
    r[f"{name}_median"] = statistics.median(ratios)
    listed = ", ".join(f"{x:.2f}" for x in ratios)
    return f"; per round {listed}, median {r[f'{name}_median']:.2f}x"


def _bench_ratios(rows: list[dict[str, Any]]) -> None:
    """Adds to the rows of one N, and prints, the hybrid/soft ratio at each thread count and
    each scheme's speed-up over one thread (per round and their median when repeated)."""
    for r in rows:
        soft = [q for q in rows if q["threads"] == r["threads"] and q["scheme"] == "soft"]
        if r["scheme"] == "hybrid" and soft:
            r["speedup_over_soft"] = soft[0]["wall_time"] / r["wall_time"]
            rounds = _round_ratios(r, soft[0], "speedup_over_soft")
            print(
                f"N={r['n']:>8}  threads={r['threads']}  hybrid/soft speed-up: "
                f"{r['speedup_over_soft']:.2f}x (same initial state, same run){rounds}"
            )
    for r in rows:
        one = [q for q in rows if q["scheme"] == r["scheme"] and q["threads"] == 1]
        if r["threads"] > 1 and one:
            r["speedup_over_one_thread"] = one[0]["wall_time"] / r["wall_time"]
            rounds = _round_ratios(r, one[0], "speedup_over_one_thread")
            print(
                f"N={r['n']:>8}  {r['scheme']:<6} {r['threads']} threads vs 1: "
                f"{r['speedup_over_one_thread']:.2f}x{rounds}"
            )


def _bench_growth(new: list[dict[str, Any]], earlier: list[dict[str, Any]]) -> None:
    """Adds to the rows of a new N, and prints, the cost per particle-step relative to the
    smallest N measured before with the same scheme and thread count (issue 5: at most 1.5x
    from 1e3 to 1e6), from the fastest rounds of each."""
    for r in new:
        base = [
            q
            for q in earlier
            if q["scheme"] == r["scheme"] and q["threads"] == r["threads"] and q["n"] < r["n"]
        ]
        if not base:
            continue
        b = min(base, key=lambda q: q["n"])
        growth = b["particle_steps_per_second"] / r["particle_steps_per_second"]
        r["cost_growth_over_smallest_n"] = growth
        r["smallest_n"] = b["n"]
        print(
            f"N={r['n']:>8}  {r['scheme']:<6} {r['threads']} thread(s): cost per particle-step "
            f"{growth:.2f}x that at N={b['n']}"
        )


def cmd_bench(args: argparse.Namespace) -> int:
    ns = _list(args.n, int)
    schemes = _list(args.scheme, str)
    thread_counts = _list(args.threads, int)
    for what, values in (("--n", ns), ("--scheme", schemes), ("--threads", thread_counts)):
        if not values:
            raise ConfigError(f"invalid {what} = '': expected at least one value")
    for scheme in schemes:
        if scheme not in ("soft", "hybrid"):
            raise ConfigError(f"invalid --scheme = {scheme!r}: expected soft and/or hybrid")
    if not args.end_time > 0:
        raise ConfigError(f"invalid --end-time = {args.end_time}: must be > 0 [s]")
    if args.repeat < 1:
        raise ConfigError(f"invalid --repeat = {args.repeat}: must be at least 1")
    if not 0 <= args.warm_up <= 60:
        raise ConfigError(f"invalid --warm-up = {args.warm_up}: expected 0 to 60 [s]")
    # Every combination is checked by the engine's case validation before the first run, so
    # that a bad value late in a list does not fail a long benchmark after its first runs.
    for n in ns:
        for threads in thread_counts:
            hd.validate_case(
                {
                    "bounding_box": {"n": n, "solids_fraction": args.solids_fraction},
                    "run": {"end_time": args.end_time, "threads": threads},
                },
                origin="hybrid-dem bench",
            )
    rows: list[dict[str, Any]] = []
    print(
        f"hybrid-dem {hd.__version__}, core compiled for {hd.BUILD_TARGET}, "
        f"{args.warm_up:g} s of busy waiting before each timed run",
        flush=True,
    )
    print(
        f"{'N':>8} {'scheme':<7}{'threads':>7}{'steps':>8}{'wall [s]':>10}"
        f"{'particle-steps/s':>18}{'sim s/wall s':>13}{'peak MB':>9}{'B/particle':>11}",
        flush=True,
    )
    try:
        for n in ns:
            _bench_n(args, n, schemes, thread_counts, rows)
    except KeyboardInterrupt:
        kept = f"; the finished particle counts are in {args.json}" if args.json and rows else ""
        print(f"hybrid-dem: bench interrupted{kept}", file=sys.stderr)
        return 130
    return 0


def _bench_n(
    args: argparse.Namespace,
    n: int,
    schemes: list[str],
    thread_counts: list[int],
    rows: list[dict[str, Any]],
) -> None:
    """The rounds of every scheme and thread count at `n` particles: appends the fastest round
    of each to `rows` and writes them all to the JSON file."""
    if sys.stderr.isatty() and n >= 100_000:
        # As `run`: the packing of a large box takes a while (about 80 s at 1e6 on 2 cores).
        print(
            f"hybrid-dem: packing {n} particles (overlap removal, then Monte-Carlo sweeps)",
            file=sys.stderr,
            flush=True,
        )
    box = hd.BoundingBox(n=n, solids_fraction=args.solids_fraction)
    best: dict[tuple[str, int], dict[str, Any]] = {}
    combos = [(scheme, threads) for scheme in schemes for threads in thread_counts]
    for rnd in range(args.repeat):
        # Every other round in the reverse order: on the shared machine measured here the
        # first of two runs in a row was repeatably the faster (13 - 18 % in every phase of
        # the step, with two binaries that differ in one phase only), which alternation
        # cancels out of the medians of the per-round ratios.
        for scheme, threads in combos if rnd % 2 == 0 else combos[::-1]:
            row = _bench_run(box, n, scheme, threads, args.end_time, args.warm_up)
            tag = f"  (round {rnd + 1})" if args.repeat > 1 else ""
            print(_bench_line(row) + tag, flush=True)
            key = (scheme, threads)
            if key not in best:
                row["wall_times"] = [row["wall_time"]]
                best[key] = row
                continue
            b = best[key]
            walls = b["wall_times"] + [row["wall_time"]]
            peaks = [x for x in (b["peak_rss_mb"], row["peak_rss_mb"]) if x is not None]
            owns = [
                x for x in (b["bytes_per_particle"], row["bytes_per_particle"]) if x is not None
            ]
            if row["wall_time"] < b["wall_time"]:
                b = best[key] = row
            # The fastest round's speed, the largest memory of any round.
            b["wall_times"] = walls
            b["peak_rss_mb"] = max(peaks) if peaks else None
            b["bytes_per_particle"] = max(owns) if owns else None
    if args.repeat > 1:
        print(f"fastest of {args.repeat} rounds (memory: the largest of any round):")
        for row in best.values():
            print(_bench_line(row), flush=True)
    _bench_ratios(list(best.values()))
    _bench_growth(list(best.values()), rows)
    rows.extend(best.values())
    # Written after every N: a long benchmark stopped later keeps what it measured.
    if args.json:
        output.write_json(
            args.json,
            {
                "end_time": args.end_time,
                "warm_up": args.warm_up,
                "version": hd.__version__,
                "build_target": hd.BUILD_TARGET,
                "rows": rows,
            },
        )


def cmd_paper(args: argparse.Namespace) -> int:
    from hybrid_dem.paper import run_paper

    results = run_paper(args.out, quick=args.quick, threads=args.threads)
    print(f"hybrid-dem paper: report in {args.out / 'REPORT.md'} ({results['wall_time']:.1f} s)")
    return 0


def _show_warning(message: Any, category: Any, *args: Any, **kwargs: Any) -> None:
    print(f"hybrid-dem: warning: {message}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    # Large arrays freed at every list rebuild go back to the OS (see hybrid_dem.memory).
    set_malloc_mmap_threshold()
    try:
        with warnings.catch_warnings():
            warnings.showwarning = _show_warning
            warnings.simplefilter("always", HybridDemWarning)
            if args.command == "run":
                return cmd_run(args)
            if args.command == "validate":
                return cmd_validate(args)
            if args.command == "paper":
                return cmd_paper(args)
            return cmd_bench(args)
    except ConfigError as e:
        print(f"hybrid-dem: error: {e}", file=sys.stderr)
        return 2
    except HybridDemError as e:
        print(f"hybrid-dem: error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
