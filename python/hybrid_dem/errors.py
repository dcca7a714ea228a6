"""Exception hierarchy of hybrid-dem.

Every error raised by the engine derives from :class:`HybridDemError`. The binding crate maps the
core's error variants onto these classes in one place.
"""

from __future__ import annotations


class HybridDemError(Exception):
    """Base class of every hybrid-dem error."""


class ConfigError(HybridDemError, ValueError):
    """An input is invalid. ``parameter``, ``value`` and ``expected`` name what and why."""

    parameter: str | None = None
    value: str | None = None
    expected: str | None = None


class NumericalError(HybridDemError, ArithmeticError):
    """The run became non-finite or a particle left the domain.

    ``particle`` (stable id), ``step``, ``time`` [s] and ``position`` [m] say where.
    """

    particle: int | None = None
    step: int | None = None
    time: float | None = None
    position: list[float] | None = None


class CheckpointError(HybridDemError):
    """A checkpoint file is not one, is truncated or damaged, or has another format version."""


class HybridDemWarning(UserWarning):
    """A valid but doubtful input: e.g. a stiffness that lets contacts overlap by more than a
    tenth of a radius at the speeds present, or a skin that is crossed in about one step."""
