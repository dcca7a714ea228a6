"""The Python face of the engine: :class:`Simulation` and its :class:`Trace`."""

from __future__ import annotations

import json
import time as _time
import warnings
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from hybrid_dem import _core
from hybrid_dem._convert import (
    per_particle,
    to_array,
    to_float,
    to_int,
    to_optional_int,
    to_triple,
)
from hybrid_dem.case import BoundingBox
from hybrid_dem.errors import HybridDemWarning

#: Samples per run when ``sample_every`` is not given.
DEFAULT_SAMPLES = 200
#: Wall time [s] that ``run`` aims for between two returns from the engine (Ctrl-C, progress).
CHUNK_SECONDS = 1.0


@dataclass(frozen=True)
class Trace:
    """Diagnostics sampled during the runs so far, one entry per sample (NumPy arrays).

    ``total_energy = kinetic_energy + elastic_energy + potential_energy``; for a scheme without
    integration error ``total_energy + dissipated_energy`` is constant.
    """

    #: Step counter at each sample.
    step: np.ndarray
    #: Simulated time [s].
    time: np.ndarray
    #: Kinetic energy, translational plus rotational [J].
    kinetic_energy: np.ndarray
    #: Translational kinetic energy sum 1/2 m v^2 [J].
    kinetic_translational: np.ndarray
    #: Rotational kinetic energy sum 1/2 I w^2 [J].
    kinetic_rotational: np.ndarray
    #: Elastic energy stored in contact springs, 1/2 k_n delta^2 + 1/2 k_t |xi|^2 [J].
    elastic_energy: np.ndarray
    #: Gravitational potential energy -sum m g.x [J].
    potential_energy: np.ndarray
    #: Kinetic + elastic + potential energy [J].
    total_energy: np.ndarray
    #: Energy dissipated since the start, normal + tangential [J].
    dissipated_energy: np.ndarray
    #: Energy dissipated by normal dashpots [J].
    dissipated_normal: np.ndarray
    #: Energy dissipated by tangential dashpots and Coulomb slip [J].
    dissipated_tangential: np.ndarray
    #: Open contacts, particle-particle + particle-wall [-].
    contacts: np.ndarray
    #: Open particle-particle contacts [-].
    particle_contacts: np.ndarray
    #: Open particle-wall contacts [-].
    wall_contacts: np.ndarray

    @classmethod
    def _from_samples(cls, s: dict[str, np.ndarray]) -> Trace:
        kin = s["kinetic_translational"] + s["kinetic_rotational"]
        return cls(
            step=s["step"],
            time=s["time"],
            kinetic_energy=kin,
            kinetic_translational=s["kinetic_translational"],
            kinetic_rotational=s["kinetic_rotational"],
            elastic_energy=s["elastic_energy"],
            potential_energy=s["potential_energy"],
            total_energy=kin + s["elastic_energy"] + s["potential_energy"],
            dissipated_energy=s["dissipated_normal"] + s["dissipated_tangential"],
            dissipated_normal=s["dissipated_normal"],
            dissipated_tangential=s["dissipated_tangential"],
            contacts=s["particle_contacts"] + s["wall_contacts"],
            particle_contacts=s["particle_contacts"],
            wall_contacts=s["wall_contacts"],
        )

    def columns(self) -> dict[str, np.ndarray]:
        """Every field by name, in declaration order."""
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def __len__(self) -> int:
        return len(self.time)


class Simulation:
    """A DEM simulation of spheres with the linear spring-dashpot contact law.

    Parameters
    ----------
    positions : array (N, 3)
        Centre positions [m], inside the walls. Overlaps below the smaller radius of the pair
        (or the radius, with a wall) are accepted and start as contacts (a packed bed); the
        hybrid starts such a state in its soft-sphere fallback.
    velocities : array (N, 3)
        Velocities [m/s].
    radius : float or array (N,)
        Radii [m], > 0.
    density : float or array (N,)
        Densities [kg/m^3], > 0.
    stiffness : float
        Normal spring stiffness k_n [N/m], > 0 (particles and walls); k_t = 2/7 k_n.
    restitution : float
        Normal restitution e [-], in (0, 1]; sets the dashpot (spec E3-E4).
    box : (Lx, Ly, Lz), optional
        The box [0, Lx] x [0, Ly] x [0, Lz] [m], walled on non-periodic axes. None = unbounded.
    periodic : (bool, bool, bool)
        Periodic axes of the box.
    friction : float
        Coulomb friction coefficient mu [-], >= 0.
    gravity : (gx, gy, gz)
        Uniform gravity [m/s^2].
    scheme : str
        ``"hybrid"`` (default): the hybrid scheme of Buist et al., dt = t_coll, binary
        collisions solved analytically, multi-body clusters in ``n_sub`` soft-sphere sub-steps
        (with friction, spin and gravity; a soft-sphere fallback in dense states).
        ``"soft"``: classic soft sphere, velocity Verlet with dt = t_coll / dt_factor.
    dt_factor : float
        Soft-sphere steps per collision time [-] (the paper's baseline: 10). More than the
        stability limit of velocity Verlet for the contact, pi / 2 at e = 1, 2.0 at e = 0.5,
        8.6 at e = 1e-3 (``ConfigError`` below it); a ``HybridDemWarning`` where a head-on
        collision's restitution is more than 5 % off e, naming the dt_factor that suffices
        (docs/schemes.md, "Stability and accuracy of a step").
    threads : int, optional
        Worker threads; None = all cores. Results are bit-identical for any value.
    skin : float, optional
        Verlet-list skin [m]; None = 0.1 mean diameter (soft), 0.2 (hybrid; 0.1 in its
        soft-sphere fallback for dense states). A value given here is used throughout.
    n_sub : int
        Hybrid: soft-sphere sub-steps per step in multi-body clusters [-] (default 10; 20-40
        when energy accuracy matters), above the same stability limit (so >= 2) and with the
        same warning.
    angular_velocities : array (N, 3), optional
        Initial angular velocities [rad/s] (default: zero).
    sort_every : int, optional
        Neighbour-list builds between re-sorts of the particle storage along a Morton curve,
        for memory locality [-], >= 0 (0 = never); None = every 10 builds from 16384
        particles on, never below. Every array this class returns is in id order (the order
        of the input) whatever the storage order; results change by round-off only.
    """

    def __init__(
        self,
        positions: Any,
        velocities: Any,
        radius: Any,
        density: Any,
        stiffness: float,
        restitution: float,
        box: tuple[float, float, float] | None = None,
        periodic: tuple[bool, bool, bool] = (False, False, False),
        friction: float = 0.0,
        gravity: tuple[float, float, float] = (0.0, 0.0, 0.0),
        scheme: str = "hybrid",
        dt_factor: float = 10,
        threads: int | None = None,
        *,
        skin: float | None = None,
        n_sub: int = 10,
        angular_velocities: Any = None,
        sort_every: int | None = None,
    ) -> None:
        x = to_array("positions", positions)
        n = x.shape[0] if x.ndim >= 1 else 0
        self._sim = _core.Simulation(
            x,
            to_array("velocities", velocities),
            per_particle("radius", radius, n),
            per_particle("density", density, n),
            to_float("stiffness", stiffness),
            to_float("restitution", restitution),
            None if box is None else to_triple("box", box, float),
            to_triple("periodic", periodic, bool),
            to_float("friction", friction),
            to_triple("gravity", gravity, float),
            str(scheme),
            to_float("dt_factor", dt_factor),
            to_optional_int("threads", threads),
            None if skin is None else to_float("skin", skin),
            to_int("n_sub", n_sub),
            None
            if angular_velocities is None
            else to_array("angular_velocities", angular_velocities),
            to_optional_int("sort_every", sort_every),
        )
        self.stiffness = float(stiffness)
        self.restitution = float(restitution)
        self.friction = float(friction)
        self.gravity = tuple(float(g) for g in gravity)
        self.dt_factor = float(dt_factor)
        self.n_sub = int(n_sub)
        #: Wall-clock seconds spent in :meth:`run` so far [s].
        self.wall_time = 0.0
        for text in self._sim.warnings:
            warnings.warn(text, HybridDemWarning, stacklevel=2)
        #: Metadata of the checkpoint this simulation was loaded from (else empty).
        self.metadata: dict[str, Any] = {}
        #: Box origin of the LAMMPS data file this simulation was read from [m].
        self.lammps_origin: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @classmethod
    def from_case(
        cls,
        case: BoundingBox,
        scheme: str = "hybrid",
        dt_factor: float = 10,
        threads: int | None = None,
        *,
        gravity: tuple[float, float, float] = (0.0, 0.0, 0.0),
        skin: float | None = None,
        n_sub: int = 10,
        sort_every: int | None = None,
    ) -> Simulation:
        """A simulation of a generated case (e.g. :class:`BoundingBox`) with its material."""
        return cls(
            case.positions,
            case.velocities,
            case.radii,
            case.densities,
            stiffness=case.config["stiffness"],
            restitution=case.config["restitution"],
            box=case.box,
            periodic=case.config["periodic"],
            friction=case.config["friction"],
            gravity=gravity,
            scheme=scheme,
            dt_factor=dt_factor,
            threads=threads,
            skin=skin,
            n_sub=n_sub,
            sort_every=sort_every,
        )

    @classmethod
    def from_lammps_data(
        cls,
        path: str | Path,
        stiffness: float,
        restitution: float,
        periodic: tuple[bool, bool, bool] = (False, False, False),
        **kwargs: Any,
    ) -> Simulation:
        """A simulation of the particles of a LAMMPS data file (``atom_style sphere``, SI
        units): positions, velocities, angular velocities, diameters and densities, in the
        file's box (walls on the non-periodic axes). The material (``stiffness`` [N/m],
        ``restitution`` [-]) and every other keyword are as in the constructor. The file's
        angular velocities are kept; the file's box origin is in ``sim.lammps_origin`` [m].
        See :mod:`hybrid_dem.lammps`."""
        from hybrid_dem.lammps import read_data

        d = read_data(path)
        sim = cls(
            d["positions"],
            d["velocities"],
            d["radii"],
            d["densities"],
            stiffness,
            restitution,
            box=d["box"],
            periodic=periodic,
            angular_velocities=d["angular_velocities"],
            **kwargs,
        )
        sim.lammps_origin = d["origin"]
        return sim

    def save(self, path: str | Path, metadata: dict[str, Any] | None = None) -> None:
        """Writes a checkpoint of the complete state to ``path``.

        A run restarted from it with :meth:`load` continues bit-identically to an uninterrupted
        one, for both schemes: particles, contact history, open binary-collision windows, soft
        clusters, neighbour list, statistics, samples and the step counter are all stored. The
        file is written atomically (temporary file, then rename), so a crash mid-write leaves
        the previous checkpoint intact. ``metadata`` (JSON-serialisable) is stored with it and
        comes back as ``Simulation.load(path).metadata``.
        """
        meta = {
            "hybrid_dem": _core.__version__,
            "simulation": {
                "stiffness": self.stiffness,
                "restitution": self.restitution,
                "friction": self.friction,
                "gravity": list(self.gravity),
                "dt_factor": self.dt_factor,
                "n_sub": self.n_sub,
                "wall_time": self.wall_time,
            },
            "lammps_origin": list(self.lammps_origin),
            "user": metadata or {},
        }
        self._sim.save(Path(path), json.dumps(meta, allow_nan=False))

    @classmethod
    def load(cls, path: str | Path, threads: int | None = None) -> Simulation:
        """Reads a checkpoint written by :meth:`save`; ``threads`` as in the constructor.

        Raises :class:`hybrid_dem.CheckpointError` for a file that is not a checkpoint, is
        truncated or damaged, or has another format version (nothing is half-read).
        """
        inner, text = _core.Simulation.load(Path(path), to_optional_int("threads", threads))
        try:
            meta = json.loads(text)
            s = meta["simulation"]
            float(s["stiffness"]), float(s["wall_time"])
        except (ValueError, KeyError, TypeError):
            from hybrid_dem.errors import CheckpointError

            raise CheckpointError(
                f"{path}: not a usable checkpoint: its metadata was not written by "
                "hybrid_dem.Simulation.save"
            ) from None
        sim = cls.__new__(cls)
        sim._sim = inner
        sim.stiffness = float(s["stiffness"])
        sim.restitution = float(s["restitution"])
        sim.friction = float(s["friction"])
        sim.gravity = tuple(float(g) for g in s["gravity"])
        sim.dt_factor = float(s["dt_factor"])
        sim.n_sub = int(s["n_sub"])
        sim.wall_time = float(s["wall_time"])
        sim.lammps_origin = tuple(meta.get("lammps_origin", (0.0, 0.0, 0.0)))
        #: The ``metadata`` given to :meth:`save`.
        sim.metadata = meta["user"]
        return sim

    def run(
        self,
        end_time: float,
        sample_every: float | None = None,
        progress: Any = False,
    ) -> Trace:
        """Advances to the simulated time ``end_time`` [s] and returns the trace of all samples.

        ``sample_every`` [s] is the sampling period (default: the run's length / 200); a sample is
        always taken at the start and at the end. ``progress`` = True shows a tqdm progress bar
        with ETA; an object with an ``update(steps)`` method (a tqdm bar) is fed instead. The GIL
        is released while the engine runs, in
        chunks of about a second, so Ctrl-C interrupts within one chunk (the state
        and the trace stay consistent at the last completed step).
        """
        end_time = to_float("end_time", end_time)
        total = self._sim.steps_until(end_time)
        if sample_every is None:
            sample_every = max(end_time - self.time, self.dt) / DEFAULT_SAMPLES
        interval = self._sim.sample_interval(to_float("sample_every", sample_every))
        bar, own_bar = None, False
        if hasattr(progress, "update"):
            bar = progress
        elif progress:
            from tqdm import tqdm

            bar, own_bar = tqdm(total=total, unit="step", desc=f"{self.scheme} N={self.n}"), True
        done, chunk = 0, 16
        start = _time.perf_counter()
        try:
            while done < total:
                k = min(chunk, total - done)
                t0 = _time.perf_counter()
                self._sim.run_steps(k, interval)
                elapsed = _time.perf_counter() - t0
                done += k
                if bar is not None:
                    bar.update(k)
                # Aim for chunks of ~1 s of wall time: each call ends by feeding its last
                # step's contact events to the statistics on one thread (about 9 ms at 10^6
                # particles, a step's feed), which 0.25 s chunks paid every three or four steps.
                chunk = int(max(1, min(chunk * 4, k * CHUNK_SECONDS / max(elapsed, 1e-6))))
            self._sim.sample_now()
        finally:
            self.wall_time += _time.perf_counter() - start
            if own_bar and bar is not None:
                bar.close()
        return self.trace

    @property
    def trace(self) -> Trace:
        """All samples taken so far."""
        return Trace._from_samples(self._sim.samples())

    def collision_statistics(self) -> dict[str, Any]:
        """Collision events so far (spec section 5): ``binary``, ``multibody``,
        ``order_histogram`` (index = number of bodies), ``collisions_per_particle`` (contact
        participations per particle), ``events_per_particle``, ``multibody_per_particle``,
        ``binary_share``, ``multibody_contact_share``, ``particle_contacts``, ``wall_contacts``,
        ``open_events``; for the hybrid also ``analytic_binaries``, ``clusters``,
        ``cluster_particle_step_share``, ``sub_steps``, ``closure_restarts``, ``demotions``,
        ``fallback_steps`` and ``fallback_entries`` (steps in, and entries into, the global
        soft-sphere fallback for dense states) and ``fallback_dense_entries`` (of those entries,
        the ones at a dense step: clusters holding more than half the particles, at least 64,
        handed to the fallback before anything was committed) (zero for the soft scheme)."""
        return json.loads(self._sim.collision_statistics_json())

    def timings(self) -> dict[str, float]:
        """Wall-clock time per phase of the steps run so far in this process [s], like
        LAMMPS's timing breakdown: ``neighbor`` (Verlet-list builds), ``soft`` (soft-sphere
        force passes and updates: the soft scheme and the hybrid's fallback), for the hybrid
        ``contact_graph`` (swept pair and wall tests), ``classify`` (binaries vs clusters and
        the binary outcomes), ``pass2`` (re-checks of the binaries' virtual paths),
        ``clusters`` (sub-stepped soft integration), ``commit`` (binaries, clusters, free
        flight), then ``bookkeeping`` (contact events, per-step checks) and ``sampling``
        (energy samples). Not restored from a checkpoint."""
        return {k: float(v) for k, v in json.loads(self._sim.timings_json()).items()}

    def kinetic_energy(self) -> float:
        """Kinetic energy, translational + rotational [J]."""
        return float(self._sim.current()["kinetic_energy"])

    def total_energy(self) -> float:
        """Kinetic + elastic + potential energy [J]."""
        return float(self._sim.current()["total_energy"])

    def energies(self) -> dict[str, float]:
        """Every energy of the current state [J] and the number of open contacts."""
        return dict(self._sim.current())

    def momentum(self) -> np.ndarray:
        """Total linear momentum [kg m/s]."""
        return np.array(self._sim.momentum())

    @property
    def time(self) -> float:
        """Simulated time [s]."""
        return float(self._sim.time)

    @property
    def dt(self) -> float:
        """Global time step [s]."""
        return float(self._sim.dt)

    @property
    def collision_time(self) -> float:
        """Duration of a particle-particle contact t_coll = pi / omega_d [s] (lightest pair)."""
        return float(self._sim.collision_time)

    @property
    def steps(self) -> int:
        return int(self._sim.steps)

    @property
    def n(self) -> int:
        return int(self._sim.n)

    @property
    def scheme(self) -> str:
        return str(self._sim.scheme)

    @property
    def threads(self) -> int:
        return int(self._sim.threads)

    @property
    def neighbor_builds(self) -> int:
        return int(self._sim.neighbor_builds)

    @property
    def sorts(self) -> int:
        """Spatial re-sorts of the particle storage so far (see ``sort_every``)."""
        return int(self._sim.sorts)

    @property
    def near_checks(self) -> int:
        """Steps at which the hybrid checked its neighbour list pair by pair among near
        particles, because the two largest displacements since its build asked for a rebuild;
        those that found it still holding saved a build (the soft sphere makes none)."""
        return int(self._sim.near_checks)

    @property
    def positions(self) -> np.ndarray:
        """Centre positions (N, 3) [m] (wrapped into the box on periodic axes)."""
        return self._sim.positions

    @property
    def unwrapped_positions(self) -> np.ndarray:
        """Centre positions (N, 3) [m] with periodic images undone."""
        return self._sim.unwrapped_positions

    @property
    def velocities(self) -> np.ndarray:
        """Velocities (N, 3) [m/s]."""
        return self._sim.velocities

    @property
    def angular_velocities(self) -> np.ndarray:
        """Angular velocities (N, 3) [rad/s]."""
        return self._sim.angular_velocities

    @property
    def radii(self) -> np.ndarray:
        """Radii (N,) [m]."""
        return self._sim.radii

    @property
    def masses(self) -> np.ndarray:
        """Masses (N,) [kg]."""
        return self._sim.masses

    @property
    def ids(self) -> np.ndarray:
        """Stable particle ids (N,) (the index in the input arrays)."""
        return self._sim.ids

    @property
    def box(self) -> tuple[float, float, float] | None:
        """Box edges [m], or None when unbounded."""
        return self._sim.box_lengths

    @property
    def periodic(self) -> tuple[bool, bool, bool]:
        return self._sim.periodic

    def __repr__(self) -> str:
        return (
            f"Simulation(scheme={self.scheme!r}, n={self.n}, t={self.time:.6g} s, "
            f"dt={self.dt:.6g} s, t_coll={self.collision_time:.6g} s)"
        )
