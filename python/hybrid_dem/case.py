"""Initial states: the paper's bounding-box case and case files."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from hybrid_dem import _core
from hybrid_dem._convert import to_float, to_int, to_optional_int, to_triple


class BoundingBox:
    """The paper's test problem (Buist et al. 2017, Table 2; spec section 9).

    Monodisperse spheres at random, non-overlapping, equilibrated positions in a closed cubic box
    of edge ``L = (n pi d^3 / (6 phi))^(1/3)`` with random velocities: each component normal with
    standard deviation ``max_velocity / 2``, redrawn beyond ``+-max_velocity``, mean removed.

    Parameters
    ----------
    n : int
        Number of particles [-], >= 1.
    solids_fraction : float
        Solids volume fraction phi [-], in (0, 0.6].
    restitution : float
        Normal coefficient of restitution e [-], in (0, 1] (particles and walls).
    stiffness : float
        Normal spring stiffness k_n [N/m], > 0.
    diameter : float
        Particle diameter d [m], > 0.
    density : float
        Particle density rho [kg/m^3], > 0.
    max_velocity : float
        Velocity cap v_max [m/s], >= 0.
    seed : int
        Seed of the packing and, unless ``velocity_seed`` is given, of the velocities.
    velocity_seed : int, optional
        Separate seed of the velocities (same packing, other velocities).
    friction : float
        Coulomb friction coefficient mu [-] (the paper: 0).
    periodic : (bool, bool, bool)
        Periodic axes instead of walls (the paper: none).
    equilibration_sweeps : int
        Upper limit of hard-sphere Monte-Carlo sweeps that equilibrate the structure (they stop
        earlier once the near-contact excess has relaxed; see ``packing``).
    size_ratio : float
        Largest over smallest diameter [-], in [1, 10]; 1 = monodisperse (the paper). The
        diameters lie between ``diameter`` and ``size_ratio * diameter``; the box edge then
        holds the solids fraction: ``L = (sum pi d_i^3 / (6 phi))^(1/3)``.
    size_distribution : str
        ``"uniform"`` (diameters evenly spread by number over [d, r d]) or ``"bidisperse"``
        (half the particles d, half r d).

    Attributes
    ----------
    positions, velocities : ndarray (n, 3)
        [m], [m/s].
    radii, densities : ndarray (n,)
        [m], [kg/m^3].
    box : (float, float, float)
        Box edges [m]; the box spans [0, L] on each axis.
    packing : dict
        How the packing was made (iterations, sweeps, smallest gap, near-contact excess).
    """

    def __init__(
        self,
        n: int = 4000,
        solids_fraction: float = 0.4,
        restitution: float = 1.0,
        stiffness: float = 2e4,
        diameter: float = 3e-3,
        density: float = 2500.0,
        max_velocity: float = 0.15,
        seed: int = 1,
        *,
        velocity_seed: int | None = None,
        friction: float = 0.0,
        periodic: tuple[bool, bool, bool] = (False, False, False),
        equilibration_sweeps: int = 1000,
        size_ratio: float = 1.0,
        size_distribution: str = "uniform",
    ) -> None:
        self.config: dict[str, Any] = {
            "n": to_int("n", n),
            "solids_fraction": to_float("solids_fraction", solids_fraction),
            "restitution": to_float("restitution", restitution),
            "stiffness": to_float("stiffness", stiffness),
            "diameter": to_float("diameter", diameter),
            "density": to_float("density", density),
            "max_velocity": to_float("max_velocity", max_velocity),
            "seed": to_int("seed", seed),
            "velocity_seed": to_optional_int("velocity_seed", velocity_seed),
            "friction": to_float("friction", friction),
            "periodic": to_triple("periodic", periodic, bool),
            "equilibration_sweeps": to_int("equilibration_sweeps", equilibration_sweeps),
            "size_ratio": to_float("size_ratio", size_ratio),
            "size_distribution": str(size_distribution),
        }
        out = _core.generate_bounding_box(**self.config)
        self.positions: np.ndarray = out["positions"]
        self.velocities: np.ndarray = out["velocities"]
        self.radii: np.ndarray = out["radii"]
        self.densities: np.ndarray = out["densities"]
        self.box: tuple[float, float, float] = tuple(out["box"])
        self.packing: dict[str, Any] = json.loads(out["packing_json"])

    def __getattr__(self, name: str) -> Any:
        config = self.__dict__.get("config", {})
        if name in config:
            return config[name]
        raise AttributeError(name)

    @property
    def periodic_axes(self) -> tuple[bool, bool, bool]:
        return self.config["periodic"]

    @property
    def n_particles(self) -> int:
        return int(self.config["n"])

    def __repr__(self) -> str:
        keys = ", ".join(f"{k}={v!r}" for k, v in self.config.items())
        return f"BoundingBox({keys})"


def load_case(path: str | Path) -> dict[str, Any]:
    """Reads and validates a TOML case file.

    Returns the complete case with defaults filled in: ``{"bounding_box": {...}, "run": {...}}``
    with the keys of :class:`BoundingBox` and of the run (``scheme``, ``dt_factor``,
    ``end_time`` [s], ``sample_every`` [s], ``gravity`` [m/s^2], ``threads``, ``skin`` [m],
    ``vtk_every`` [s], ``n_sub``, ``sort_every``, ``lammps_data``: a LAMMPS data file of the
    particles, relative to the case file, returned as an absolute path). Unknown keys and wrong
    types raise :class:`ConfigError` naming the key.
    """
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        from hybrid_dem.errors import ConfigError

        raise ConfigError(
            f"invalid case file = {str(p)!r}: cannot be read ({e.strerror})"
        ) from None
    case = json.loads(_core.parse_case(text, str(p)))
    data = case["run"].get("lammps_data")
    if data is not None:
        case["run"]["lammps_data"] = str((p.parent / data).resolve())
    return case


def _toml_value(key: str, v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return (
            "nan"
            if v != v
            else ("inf" if v == float("inf") else "-inf" if v == -float("inf") else repr(v))
        )
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(key, x) for x in v) + "]"
    from hybrid_dem.errors import ConfigError

    raise ConfigError(f"invalid {key} = {v!r}: must be a number, boolean, string or list")


def case_to_toml(case: dict[str, Any]) -> str:
    """The TOML text of a case dict (``None`` values are left out: they mean the default)."""
    lines = []
    for section, values in case.items():
        if not isinstance(values, dict):
            lines.append(f"{section} = {_toml_value(section, values)}")
            continue
        lines.append(f"[{section}]")
        lines += [f"{k} = {_toml_value(k, v)}" for k, v in values.items() if v is not None]
    return "\n".join(lines) + "\n"


def validate_case(case: dict[str, Any], origin: str = "case") -> dict[str, Any]:
    """Validates a case dict (as :func:`load_case` returns, possibly edited) in the engine and
    returns it complete with defaults; raises :class:`ConfigError` naming the bad key."""
    return json.loads(_core.parse_case(case_to_toml(case), origin, generated=True))
