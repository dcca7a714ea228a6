"""Result files: summary.json, trace.csv, energy.png and VTU/PVD particle files for ParaView.

Every file is written atomically (to a temporary name in the same folder, then renamed), so an
interrupted run never leaves a half-written result; the PVD series is rewritten after every frame
and always lists complete VTU files only.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from hybrid_dem.simulation import Simulation, Trace

#: Units of the trace.csv columns.
TRACE_UNITS = {
    "step": "-",
    "time": "s",
    "kinetic_energy": "J",
    "kinetic_translational": "J",
    "kinetic_rotational": "J",
    "elastic_energy": "J",
    "potential_energy": "J",
    "total_energy": "J",
    "dissipated_energy": "J",
    "dissipated_normal": "J",
    "dissipated_tangential": "J",
    "contacts": "-",
    "particle_contacts": "-",
    "wall_contacts": "-",
}


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_UMASK = _umask()


def atomic_write(path: Path, write: Callable[[Path], None], suffix: str = ".tmp") -> None:
    """Calls ``write(tmp)`` for a temporary path next to ``path``, then renames it to ``path``.

    ``suffix`` is the temporary file's suffix, for writers that insist on an extension.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        write(tmp)
        os.chmod(tmp, 0o666 & ~_UMASK)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_text(path: Path, text: str) -> None:
    def write(p: Path) -> None:
        p.write_text(text)

    atomic_write(path, write)


def write_json(path: Path, data: dict[str, Any]) -> None:
    write_text(path, json.dumps(data, indent=2, allow_nan=False) + "\n")


def write_trace_csv(path: Path, trace: Trace) -> None:
    """One row per sample; the header names each column with its unit, e.g. ``time [s]``."""
    cols = trace.columns()
    header = ",".join(f"{k} [{TRACE_UNITS[k]}]" for k in cols)
    table = np.column_stack([np.asarray(v, dtype=np.float64) for v in cols.values()])
    ints = {k for k in cols if TRACE_UNITS[k] == "-"}
    fmt = ["%d" if k in ints else "%.17g" for k in cols]

    def write(p: Path) -> None:
        np.savetxt(p, table, delimiter=",", header=header, comments="", fmt=fmt)

    atomic_write(path, write)


def plot_energy(path: Path, trace: Trace, title: str) -> None:
    """Normalised energy vs time, as the paper's Figure 2 (left)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    e0 = trace.total_energy[0] if len(trace) and trace.total_energy[0] != 0 else 1.0
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=110)
    ax.plot(trace.time, trace.kinetic_energy / e0, label="kinetic")
    ax.plot(trace.time, trace.total_energy / e0, label="total (kinetic + elastic + potential)")
    if np.any(trace.dissipated_energy > 0):
        ax.plot(
            trace.time,
            (trace.total_energy + trace.dissipated_energy) / e0,
            "--",
            label="total + dissipated",
        )
    ax.set_xlabel("time [s]")
    ax.set_ylabel("energy / initial total energy [-]")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()

    def write(p: Path) -> None:
        fig.savefig(p, format="png")

    try:
        atomic_write(path, write)
    finally:
        plt.close(fig)


class VtkSeries:
    """VTU point files (one per frame) and a PVD collection that ParaView opens as a series.

    Point data: ``id``, ``radius`` [m], ``velocity`` [m/s], ``angular_velocity`` [rad/s],
    ``speed`` [m/s]. In ParaView use the "Point Gaussian" representation scaled by ``radius``
    (or a Glyph filter with sphere glyphs) to see the spheres.
    """

    def __init__(
        self, folder: Path, name: str = "particles", resume_until: float | None = None
    ) -> None:
        """``resume_until`` [s]: continue an existing series (a restarted run), keeping its
        frames up to that time; later ones are dropped and rewritten."""
        self.folder = folder
        self.name = name
        self.frames: list[tuple[float, str]] = []
        folder.mkdir(parents=True, exist_ok=True)
        pvd = folder / f"{name}.pvd"
        if resume_until is not None and pvd.is_file():
            import xml.etree.ElementTree as ET

            for ds in ET.parse(pvd).getroot().iter("DataSet"):
                t, f = float(ds.get("timestep", "nan")), Path(ds.get("file", "")).name
                if t <= resume_until * (1 + 1e-12) and (folder / f).is_file():
                    self.frames.append((t, f))

    def write(self, sim: Simulation) -> Path:
        from pyevtk.hl import pointsToVTK

        k = 1 + max((int(f[-10:-4]) for _, f in self.frames), default=-1)
        final = self.folder / f"{self.name}_{k:06d}.vtu"
        x = sim.positions
        v = sim.velocities
        w = sim.angular_velocities
        data = {
            "id": np.ascontiguousarray(sim.ids.astype(np.int64)),
            "radius": np.ascontiguousarray(sim.radii),
            "speed": np.ascontiguousarray(np.linalg.norm(v, axis=1)),
            "velocity": tuple(np.ascontiguousarray(v[:, i]) for i in range(3)),
            "angular_velocity": tuple(np.ascontiguousarray(w[:, i]) for i in range(3)),
        }

        def write(p: Path) -> None:
            stem = str(p)[: -len(".vtu")]
            pointsToVTK(
                stem,
                np.ascontiguousarray(x[:, 0]),
                np.ascontiguousarray(x[:, 1]),
                np.ascontiguousarray(x[:, 2]),
                data=data,
            )

        atomic_write(final, write, suffix=".vtu")
        self.frames.append((sim.time, final.name))
        self._write_pvd()
        return final

    def _write_pvd(self) -> None:
        from pyevtk.vtk import VtkGroup

        def write(p: Path) -> None:
            group = VtkGroup(str(p)[: -len(".pvd")])
            for t, f in self.frames:
                group.addFile(filepath=str(self.folder / f), sim_time=t)
            group.save()

        atomic_write(self.folder / f"{self.name}.pvd", write, suffix=".pvd")
