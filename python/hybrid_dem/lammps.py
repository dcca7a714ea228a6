"""LAMMPS interoperability: data files (``atom_style sphere``) in and out, ``dump custom`` out.

A LAMMPS user can start hybrid-dem from a LAMMPS case (:func:`read_data`,
:meth:`hybrid_dem.Simulation.from_lammps_data`, ``hybrid-dem run --lammps-data FILE``) and open
hybrid-dem's state in LAMMPS, OVITO or VMD (:func:`write_data`, :func:`write_dump`,
``hybrid-dem run --dump-every T``). Units are SI (LAMMPS ``units si``): lengths [m], velocities
[m/s], angular velocities [rad/s], densities [kg/m^3], diameters [m].

Data file layout read and written (LAMMPS manual, ``read_data``)::

    <title line>
    N atoms
    1 atom types
    xlo xhi xlo xhi          (and y, z)
    Atoms # sphere
    id type diameter density x y z [ix iy iz]
    Velocities
    id vx vy vz wx wy wz

Our box spans [0, L] on each axis; a LAMMPS box starting elsewhere is shifted, and the shift is
returned (``origin``) so that :func:`write_data` can put it back.
"""

from __future__ import annotations

import io
import re
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from hybrid_dem import output
from hybrid_dem.errors import ConfigError

_HEADER = re.compile(
    r"^\s*(?P<a>[-+0-9.eE]+)\s+(?:(?P<b>[-+0-9.eE]+)\s+)?(?P<kw>atoms|atom types|"
    r"xlo xhi|ylo yhi|zlo zhi|xy xz yz)\s*$"
)
_SECTION = re.compile(
    r"^[ \t]*(Atoms|Velocities|Masses|Ellipsoids|Lines|Triangles|Bodies|Bonds|Angles|"
    r"Dihedrals|Impropers|Pair Coeffs|PairIJ Coeffs)[ \t]*(#[^\n]*)?$",
    re.M,
)


def _table(path: Path, name: str, body: str, columns: tuple[int, ...]) -> np.ndarray:
    """The numbers of a section, parsed by NumPy (no Python loop over atoms)."""
    expected = " or ".join(map(str, columns))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # an empty section is reported below
            t = np.loadtxt(io.StringIO(body), comments="#", ndmin=2)
    except ValueError as e:
        # NumPy's advice (its own `usecols` argument) means nothing to the file's author.
        reason = str(e).split("; use `usecols`")[0]
        raise ConfigError(
            f"invalid {path}: section {name}: {reason} (rows of {expected} numbers expected, "
            "atom_style sphere)"
        ) from None
    if t.shape[0] and t.shape[1] not in columns:
        raise ConfigError(
            f"invalid {path}: section {name}: rows of {t.shape[1]} columns; expected "
            f"{expected} (atom_style sphere)"
        )
    return t


def read_data(path: str | Path) -> dict[str, Any]:
    """Reads a LAMMPS data file with ``atom_style sphere``.

    Returns a dict with ``positions`` (N, 3) [m] shifted into [0, L], ``velocities`` (N, 3)
    [m/s], ``angular_velocities`` (N, 3) [rad/s], ``radii`` (N,) [m], ``densities`` (N,)
    [kg/m^3], ``ids`` and ``types`` (N,), ``images`` (N, 3), ``box`` (Lx, Ly, Lz) [m] and
    ``origin`` (xlo, ylo, zlo) [m]; atoms are sorted by id. Raises
    :class:`hybrid_dem.ConfigError` naming the file and what is wrong.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise ConfigError(f"invalid lammps data file {path}: {e.strerror}") from None
    found = list(_SECTION.finditer(text))
    first_line_end = text.find("\n") + 1  # the first line is a title
    head = text[first_line_end : found[0].start() if found else len(text)]
    header: dict[str, tuple[float, float]] = {}
    for raw in head.splitlines():
        m = _HEADER.match(raw.split("#", 1)[0].strip())
        if m:
            header[m["kw"]] = (float(m["a"]), float(m["b"] or 0.0))
    sections = {
        m[1]: text[m.end() : nxt.start() if nxt else len(text)]
        for m, nxt in zip(found, [*found[1:], None], strict=False)
    }
    if "atoms" not in header or "Atoms" not in sections:
        raise ConfigError(f"invalid {path}: not a LAMMPS data file (no atoms count or Atoms)")
    styles = [m[2] for m in found if m[1] == "Atoms" and m[2]]
    style = styles[0].lstrip("#").strip() if styles else "sphere"
    if style != "sphere":
        raise ConfigError(
            f"invalid {path}: Atoms # {style}: only atom_style sphere is read "
            "(id type diameter density x y z)"
        )
    if "xy xz yz" in header:
        raise ConfigError(f"invalid {path}: triclinic boxes are not supported (orthogonal only)")
    for kw in ("xlo xhi", "ylo yhi", "zlo zhi"):
        if kw not in header:
            raise ConfigError(f"invalid {path}: missing box bounds '{kw}'")
    n = int(header["atoms"][0])
    atoms = _table(path, "Atoms", sections["Atoms"], (7, 10))
    if atoms.shape[0] != n:
        raise ConfigError(f"invalid {path}: {atoms.shape[0]} Atoms rows for {n} atoms")
    order = np.argsort(atoms[:, 0], kind="stable")
    atoms = atoms[order]
    ids = atoms[:, 0].astype(np.int64)
    if np.any(np.diff(ids) == 0):
        raise ConfigError(f"invalid {path}: duplicate atom ids")
    lo = np.array([header[k][0] for k in ("xlo xhi", "ylo yhi", "zlo zhi")])
    hi = np.array([header[k][1] for k in ("xlo xhi", "ylo yhi", "zlo zhi")])
    v = np.zeros((n, 3))
    w = np.zeros((n, 3))
    if "Velocities" in sections:
        vel = _table(path, "Velocities", sections["Velocities"], (7,))
        vel = vel[np.argsort(vel[:, 0], kind="stable")]
        if vel.shape[0] != n or np.any(vel[:, 0].astype(np.int64) != ids):
            raise ConfigError(f"invalid {path}: Velocities rows do not match the Atoms ids")
        v, w = vel[:, 1:4], vel[:, 4:7]
    diameters = atoms[:, 2]
    if np.any(diameters <= 0):
        k = int(np.argmax(diameters <= 0))
        raise ConfigError(
            f"invalid {path}: atom {ids[k]} has diameter {diameters[k]}: point particles "
            "(diameter 0) are not spheres; diameter must be > 0 [m]"
        )
    return {
        "ids": ids,
        "types": atoms[:, 1].astype(np.int64),
        "radii": 0.5 * diameters,
        "densities": atoms[:, 3].copy(),
        "positions": atoms[:, 4:7] - lo,
        "images": atoms[:, 7:10].astype(np.int64)
        if atoms.shape[1] == 10
        else np.zeros((n, 3), dtype=np.int64),
        "velocities": np.ascontiguousarray(v),
        "angular_velocities": np.ascontiguousarray(w),
        "box": tuple(float(x) for x in hi - lo),
        "origin": tuple(float(x) for x in lo),
    }


def _state(sim: Any) -> dict[str, np.ndarray]:
    r = sim.radii
    return {
        "ids": sim.ids.astype(np.int64) + 1,
        "radii": r,
        "densities": sim.masses / (4.0 / 3.0 * np.pi * r**3),
        "positions": sim.positions,
        "images": np.rint(
            (sim.unwrapped_positions - sim.positions) / np.asarray(sim.box or 1.0)
        ).astype(np.int64)
        if sim.box
        else np.zeros((sim.n, 3), dtype=np.int64),
        "velocities": sim.velocities,
        "angular_velocities": sim.angular_velocities,
    }


def _bounds(sim: Any, origin: tuple[float, float, float]) -> np.ndarray:
    if sim.box is not None:
        lo = np.asarray(origin, dtype=float)
        return np.column_stack([lo, lo + np.asarray(sim.box)])
    x = sim.positions
    pad = float(np.max(sim.radii)) if sim.n else 0.0
    return np.column_stack([x.min(axis=0) - pad, x.max(axis=0) + pad]) + np.asarray(origin)[:, None]


def write_data(
    path: str | Path, sim: Any, origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
) -> None:
    """Writes the state of ``sim`` as a LAMMPS data file (``atom_style sphere``, ``units si``)
    with image flags and a Velocities section; ids are hybrid-dem's ids + 1. ``origin`` [m] is
    added to every coordinate (the ``origin`` that :func:`read_data` returned). Written
    atomically."""
    s = _state(sim)
    b = _bounds(sim, origin)
    head = [
        f"LAMMPS data file by hybrid-dem (atom_style sphere, units si), t = {sim.time:.17g} s",
        "",
        f"{sim.n} atoms",
        "1 atom types",
        "",
        *(f"{b[k, 0]:.17g} {b[k, 1]:.17g} {a}lo {a}hi" for k, a in enumerate("xyz")),
        "",
        "Atoms # sphere",
        "",
    ]
    atoms = np.column_stack(
        [
            s["ids"],
            np.ones(sim.n),
            2.0 * s["radii"],
            s["densities"],
            s["positions"] + np.asarray(origin),
            s["images"],
        ]
    )
    vel = np.column_stack([s["ids"], s["velocities"], s["angular_velocities"]])
    fmt_atoms = ["%d", "%d"] + ["%.17g"] * 5 + ["%d"] * 3
    fmt_vel = ["%d"] + ["%.17g"] * 6

    def write(p: Path) -> None:
        with open(p, "w") as f:
            f.write("\n".join(head) + "\n")
            np.savetxt(f, atoms, fmt=fmt_atoms)
            f.write("\nVelocities\n\n")
            np.savetxt(f, vel, fmt=fmt_vel)

    output.atomic_write(Path(path), write)


#: Columns of :func:`write_dump` (LAMMPS ``dump custom`` names).
DUMP_COLUMNS = (
    "id",
    "type",
    "radius",
    "x",
    "y",
    "z",
    "vx",
    "vy",
    "vz",
    "omegax",
    "omegay",
    "omegaz",
    "ix",
    "iy",
    "iz",
)


def write_dump(
    path: str | Path, sim: Any, origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
) -> None:
    """Writes one frame of LAMMPS ``dump custom`` text (columns :data:`DUMP_COLUMNS`, SI) at
    ``path``, atomically; OVITO and VMD read a numbered series of them as a trajectory."""
    s = _state(sim)
    b = _bounds(sim, origin)
    if sim.box is None:
        flags = "ss ss ss"
    else:
        flags = " ".join("pp" if p else "ff" for p in sim.periodic)
    head = (
        f"ITEM: TIMESTEP\n{sim.steps}\nITEM: TIME\n{sim.time:.17g}\nITEM: NUMBER OF ATOMS\n"
        f"{sim.n}\nITEM: BOX BOUNDS {flags}\n"
        + "".join(f"{b[k, 0]:.17g} {b[k, 1]:.17g}\n" for k in range(3))
        + "ITEM: ATOMS "
        + " ".join(DUMP_COLUMNS)
        + "\n"
    )
    table = np.column_stack(
        [
            s["ids"],
            np.ones(sim.n),
            s["radii"],
            s["positions"] + np.asarray(origin),
            s["velocities"],
            s["angular_velocities"],
            s["images"],
        ]
    )
    fmt = ["%d", "%d"] + ["%.17g"] * 10 + ["%d"] * 3

    def write(p: Path) -> None:
        with open(p, "w") as f:
            f.write(head)
            np.savetxt(f, table, fmt=fmt)

    output.atomic_write(Path(path), write)


def read_dump(path: str | Path) -> dict[str, Any]:
    """Reads one frame of a ``dump custom`` file: ``timestep``, ``bounds`` (3, 2) and one
    array per column."""
    lines = Path(path).read_text().splitlines()
    step = int(lines[lines.index("ITEM: TIMESTEP") + 1])
    k = next(i for i, ln in enumerate(lines) if ln.startswith("ITEM: BOX BOUNDS"))
    bounds = np.array([[float(x) for x in lines[k + 1 + a].split()[:2]] for a in range(3)])
    k = next(i for i, ln in enumerate(lines) if ln.startswith("ITEM: ATOMS"))
    names = lines[k].split()[2:]
    data = np.loadtxt(lines[k + 1 :], ndmin=2)
    return {"timestep": step, "bounds": bounds, **{c: data[:, i] for i, c in enumerate(names)}}
