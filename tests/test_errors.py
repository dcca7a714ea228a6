"""Every class of bad input gets a ConfigError naming the parameter, before any work; a run that
turns non-finite raises NumericalError naming the particle and the step."""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import numpy as np
import pytest

import hybrid_dem as hd

X2 = [[0.01, 0.01, 0.01], [0.015, 0.01, 0.01]]
V2 = [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
GOOD = dict(
    positions=X2,
    velocities=V2,
    radius=1e-3,
    density=2500.0,
    stiffness=1e4,
    restitution=0.9,
    box=(0.03, 0.03, 0.03),
)


def bad_sim(match: str, **changes: object) -> None:
    kwargs = {**GOOD, **changes}
    with pytest.raises(hd.ConfigError, match=match) as info:
        hd.Simulation(**kwargs)  # type: ignore[arg-type]
    assert isinstance(info.value, hd.HybridDemError) and isinstance(info.value, ValueError)


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"restitution": 0.0}, r"restitution = 0.*\(0, 1\]"),
        ({"restitution": 1.2}, r"restitution = 1.2.*\(0, 1\]"),
        ({"restitution": float("nan")}, r"restitution = NaN.*finite"),
        ({"stiffness": -1.0}, r"stiffness = -1.*> 0"),
        ({"stiffness": float("inf")}, r"stiffness = inf.*finite"),
        ({"radius": 0.0}, r"radius\[0\] = 0.*> 0"),
        ({"radius": [1e-3, -1e-3]}, r"radius\[1\] = -0.001.*> 0"),
        ({"density": 0.0}, r"density\[0\] = 0.*> 0"),
        ({"dt_factor": 0.0}, r"dt_factor = 0.*> 0"),
        # Velocity Verlet is unstable for a contact at pi / 2 or fewer steps per collision
        # time (e = 1), and at more for damped contacts (16.8 for e = 1e-6).
        ({"dt_factor": 1.5, "scheme": "soft", "restitution": 1.0}, r"dt_factor = 1.5.*> 1.571"),
        ({"dt_factor": 10, "scheme": "soft", "restitution": 1e-6}, r"dt_factor = 10.*> 16.80"),
        ({"n_sub": 1, "restitution": 1.0}, r"n_sub = 1.*>= 2"),
        ({"n_sub": 16, "restitution": 1e-6}, r"n_sub = 16.*>= 17"),
        ({"friction": -0.1}, r"friction = -0.1.*>= 0"),
        ({"positions": [[0.01, 0.01]]}, r"positions.*shape \[1, 2\].*\(N, 3\)"),
        ({"velocities": [[0, 0, 0]]}, r"velocities.*shape \[1, 3\].*\(2, 3\)"),
        ({"radius": [1e-3, 1e-3, 1e-3]}, r"radius.*\(2,\)"),
        # Overlaps below the smaller radius are accepted (a packed bed), not deeper ones.
        (
            {"positions": [[0.01, 0.01, 0.01], [0.0105, 0.01, 0.01]]},
            r"overlap by 1.500e-3 m.*below the smaller radius of the pair, 1.000e-3 m",
        ),
        (
            {"positions": [[0.01, 0.01, 0.01], [0.0105, 0.01, 0.01]], "scheme": "soft"},
            r"overlap by 1.500e-3 m.*below the smaller radius of the pair, 1.000e-3 m",
        ),
        (
            {"positions": [[-0.0001, 0.01, 0.01], [0.015, 0.01, 0.01]]},
            r"positions\[0\].*centre of a particle must lie inside the walls",
        ),
        (
            {"positions": [[np.nan, 0.01, 0.01], [0.015, 0.01, 0.01]]},
            r"positions\[0\]\[0\].*finite",
        ),
        ({"box": None, "periodic": (True, False, False)}, r"periodic.*needs a box"),
        ({"box": (0.03, 0.003, 0.03), "periodic": (False, True, False)}, r"box\[1\].*periodic"),
        ({"scheme": "fast"}, r"scheme.*\"soft\""),
        ({"threads": 0}, r"threads = 0"),
        ({"stiffness": "stiff"}, r"stiffness = 'stiff'.*number"),
        ({"gravity": (0, 0)}, r"gravity.*3 values"),
    ],
)
def test_bad_simulation_input(changes: dict[str, object], match: str) -> None:
    bad_sim(match, **changes)


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"n": 0}, r"n = 0.*>= 1"),
        ({"n": -4}, r"n = -4.*>= 1"),
        ({"n": 2.5}, r"n = 2.5.*integer"),
        ({"solids_fraction": 0.7}, r"solids_fraction = 0.7.*\(0, 0.6\]"),
        ({"solids_fraction": 0.0}, r"solids_fraction = 0.*\(0, 0.6\]"),
        ({"restitution": 1.01}, r"restitution"),
        ({"diameter": -3e-3}, r"diameter"),
        ({"density": float("nan")}, r"density = NaN"),
        ({"max_velocity": -1.0}, r"max_velocity"),
        ({"seed": -1}, r"seed = -1"),
    ],
)
def test_bad_bounding_box(changes: dict[str, object], match: str) -> None:
    with pytest.raises(hd.ConfigError, match=match):
        hd.BoundingBox(**changes)  # type: ignore[arg-type]


def test_jammed_packing_is_a_config_error() -> None:
    # phi = 0.6 is in the valid range, but a random packing of 300 spheres between walls jams
    # there: refused (not a panic, not a run to the iteration cap) with the overlaps left.
    with pytest.raises(
        hd.ConfigError, match=r"solids_fraction = 0.6000: the random packing jammed"
    ):
        hd.BoundingBox(n=300, solids_fraction=0.6, equilibration_sweeps=0)


def test_bad_run_arguments(small_box: hd.BoundingBox) -> None:
    sim = hd.Simulation.from_case(small_box)
    with pytest.raises(hd.ConfigError, match=r"end_time = -1.*> 0"):
        sim.run(-1.0)
    with pytest.raises(hd.ConfigError, match=r"end_time = NaN"):
        sim.run(float("nan"))
    with pytest.raises(hd.ConfigError, match=r"sample_every = 0"):
        sim.run(0.001, sample_every=0.0)
    assert sim.steps == 0, "nothing may run before the input is checked"


def test_case_file_errors(tmp_path) -> None:  # type: ignore[no-untyped-def]
    p = tmp_path / "case.toml"
    p.write_text("[bounding_box]\nn = 100\ncolour = 'red'\n")
    with pytest.raises(hd.ConfigError, match=r"line 3.*unknown field `colour`"):
        hd.load_case(p)
    p.write_text("[run]\nend_time = 'soon'\n")
    with pytest.raises(hd.ConfigError, match=r"end_time") as e:
        hd.load_case(p)
    assert (e.value.parameter, e.value.value) == ("end_time", "'soon'")
    p.write_text("[bounding_box]\nseed = -1\n")
    with pytest.raises(hd.ConfigError, match=r"seed = -1: line 2 of .*whole number >= 0"):
        hd.load_case(p)
    # An edited case dict: the setting and the origin, no lines of the TOML made from it.
    p.write_text("[bounding_box]\nn = 100\n")
    case = hd.load_case(p)
    case["run"]["threads"] = 1.5
    with pytest.raises(hd.ConfigError, match=r"^invalid threads = 1.5: .*number >= 0 \(case\)$"):
        hd.validate_case(case)
    p.write_text("[bounding_box]\nsolids_fraction = 0.9\n")
    with pytest.raises(hd.ConfigError, match=r"solids_fraction = 0.9"):
        hd.load_case(p)
    with pytest.raises(hd.ConfigError, match=r"cannot be read"):
        hd.load_case(tmp_path / "missing.toml")


def test_non_finite_run_raises_numerical_error() -> None:
    # A particle shot at a soft wall far faster than the stiffness can stop: it leaves the box.
    sim = hd.Simulation(
        positions=[[0.01, 0.01, 0.01]],
        velocities=[[-1e4, 0.0, 0.0]],
        radius=1e-3,
        density=2500.0,
        stiffness=1e-3,
        restitution=1.0,
        box=(0.02, 0.02, 0.02),
        dt_factor=1e6,
    )
    with pytest.raises(hd.NumericalError, match=r"particle 0.*left the box") as info:
        sim.run(1e-5)
    err = info.value
    assert err.particle == 0 and err.step is not None and err.step > 0
    assert len(sim.trace) >= 1, "the trace up to the failure stays readable"


def test_too_soft_for_the_speeds_is_refused_and_soft_ish_warned() -> None:
    x = [[0.002, 0.005, 0.005], [0.008, 0.005, 0.005]]
    v = [[0.5, 0, 0], [-0.5, 0, 0]]
    box = (0.01, 0.01, 0.01)
    with pytest.raises(hd.ConfigError, match="stiffness") as err:
        hd.Simulation(x, v, 1.5e-3, 2500.0, stiffness=1e-2, restitution=1.0, box=box)
    assert err.value.parameter == "stiffness"
    with pytest.warns(hd.HybridDemWarning, match="overlaps up to"):
        hd.Simulation(x, v, 1.5e-3, 2500.0, stiffness=20.0, restitution=1.0, box=box)
    with pytest.warns(hd.HybridDemWarning, match="skin"):
        hd.Simulation(x, v, 1.5e-3, 2500.0, 2e4, 1.0, box=box, skin=1e-6)


def test_case_with_bad_run_parameters_is_refused_before_any_work(tmp_path: Path) -> None:
    f = tmp_path / "c.toml"
    # A million particles: refusing after the packing would cost minutes.
    f.write_text(
        '[bounding_box]\nn = 1000000\nfriction = 0.3\n[run]\nscheme = "hybrid"\nn_sub = 0\n'
    )
    with pytest.raises(hd.ConfigError, match="n_sub") as err:
        hd.load_case(f)
    assert err.value.parameter == "n_sub"


def _head_on_restitution(e: float, **kwargs: object) -> tuple[float, list[str]]:
    """Restitution of one head-on collision of two 3 mm spheres (soft sphere unless `kwargs`
    say otherwise), and the simulation's warnings."""
    d, box = 3e-3, 0.05
    x = [[box / 2 - 0.6 * d, box / 2, box / 2], [box / 2 + 0.6 * d, box / 2, box / 2]]
    v = [[0.1, 0.0, 0.0], [-0.1, 0.0, 0.0]]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", hd.HybridDemWarning)
        sim = hd.Simulation(x, v, d / 2, 2500.0, 2e4, e, box=(box, box, box), **kwargs)  # type: ignore[arg-type]
    sim.run(0.02)
    u = sim.velocities
    return float((u[1, 0] - u[0, 0]) / 0.2), [str(w.message) for w in caught]


def test_a_step_missing_a_strong_dashpots_restitution_is_warned_with_one_that_does_not() -> None:
    # e = 0.01 at the default 10 steps per collision time: the collision restitutes about 0.019
    # (the dashpot lasts a few steps and jumps at both ends); the warning names the range over
    # start phases and the dt_factor that keeps it within 5 %, which a run at that factor meets.
    e_coarse, said = _head_on_restitution(0.01, scheme="soft")
    assert abs(e_coarse / 0.01 - 1) > 0.5
    (message,) = [m for m in said if "dt_factor = 10" in m]
    low, high, advised = re.search(
        r"restitution of ([\d.]+) to ([\d.]+) instead of e = 0.01.*dt_factor >= (\d+)", message
    ).groups()  # type: ignore[union-attr]
    assert float(low) <= e_coarse <= float(high)
    e_fine, said = _head_on_restitution(0.01, scheme="soft", dt_factor=int(advised))
    assert abs(e_fine / 0.01 - 1) <= 0.05 and not said
    # The hybrid's binaries are exact; its clusters' sub-steps draw the same caution.
    _, said = _head_on_restitution(0.01, scheme="hybrid")
    assert any("n_sub = 10" in m and "multi-body clusters" in m for m in said)
    # The paper's e = 1 and e = 0.5 at the default step are within 5 %: no warning.
    for e in (1.0, 0.5):
        assert not _head_on_restitution(e, scheme="soft")[1]
