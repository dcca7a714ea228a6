"""hybrid-dem: Discrete Element Method for granular flows with the hybrid soft-sphere /
hard-sphere collision scheme of Buist et al. (CFD2017) and the classic soft-sphere scheme.

SI units throughout. Quick start::

    import hybrid_dem as hd
    case = hd.BoundingBox()                 # the paper's box: N = 4000, phi = 0.4, e = 1
    sim = hd.Simulation.from_case(case)
    trace = sim.run(0.1)                    # [s]
    print(trace.total_energy / trace.total_energy[0])
"""

from __future__ import annotations

# First the check that this CPU runs the compiled core (see hybrid_dem/_build.py).
from hybrid_dem import _build  # noqa: F401
from hybrid_dem._core import BUILD_TARGET, __version__
from hybrid_dem.case import BoundingBox, load_case, validate_case
from hybrid_dem.errors import (
    CheckpointError,
    ConfigError,
    HybridDemError,
    HybridDemWarning,
    NumericalError,
)
from hybrid_dem.memory import set_huge_pages, set_malloc_mmap_threshold
from hybrid_dem.simulation import Simulation, Trace

__all__ = [
    "BUILD_TARGET",
    "BoundingBox",
    "CheckpointError",
    "ConfigError",
    "HybridDemError",
    "HybridDemWarning",
    "NumericalError",
    "Simulation",
    "Trace",
    "__version__",
    "load_case",
    "set_huge_pages",
    "set_malloc_mmap_threshold",
    "validate_case",
]
