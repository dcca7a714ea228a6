"""Property and fuzz tests (hypothesis): random binary collisions keep momentum, reproduce e and
never gain energy; random or mangled case files and command lines always end in a ConfigError
with a message or a valid run, never in a crash.

Tolerances: the hybrid's binaries are exact (round-off, 1e-9 relative); the soft sphere runs at
dt = t_coll/50, where the restitution's phase error is at most 1.5 % for e in [0.5, 1] (measured
over 100 contact phases), so head-on e is held to 3 % and the energy to 1 % of the impact
energy."""

from __future__ import annotations

import math
import string
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import hybrid_dem as hd
from hybrid_dem.cli import main

# derandomize: the same examples on every run, so CI is reproducible (a failure can be rerun).
FAST = settings(
    max_examples=40,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow],
)


def _unit(theta: float, phi: float) -> np.ndarray:
    return np.array(
        [math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi), math.cos(theta)]
    )


@st.composite
def collisions(draw: st.DrawFn, scheme: str) -> dict:
    mu = 0.0 if scheme == "hybrid" else draw(st.sampled_from([0.0, 0.1, 0.5]))
    spin = draw(st.floats(0, 200)) if mu > 0 else 0.0
    return {
        "r": (draw(st.floats(0.5e-3, 3e-3)), draw(st.floats(0.5e-3, 3e-3))),
        "rho": (draw(st.floats(500, 8000)), draw(st.floats(500, 8000))),
        # The soft dashpot's phase error grows as e falls (-4 % worst at e = 0.3, dt/50).
        "e": draw(st.floats(0.3 if scheme == "hybrid" else 0.5, 1.0)),
        "mu": mu,
        # Impact parameter / (r1 + r2); head-on half of the time.
        "b": draw(st.one_of(st.just(0.0), st.floats(0.0, 0.9))),
        "speed": draw(st.floats(0.01, 1.0)),
        "dir": (draw(st.floats(0, math.pi)), draw(st.floats(0, 2 * math.pi))),
        "spin": spin,
        "phase": draw(st.floats(0.0, 1.0)),
    }


def _collide(c: dict, scheme: str) -> dict:
    n = _unit(*c["dir"])
    t = np.cross(n, [1.0, 0, 0] if abs(n[0]) < 0.9 else [0, 1.0, 0])
    t /= np.linalg.norm(t)
    sigma = c["r"][0] + c["r"][1]
    u = c["speed"]
    common = dict(
        radius=np.array(c["r"]),
        density=np.array(c["rho"]),
        stiffness=2e4,
        restitution=c["e"],
        friction=c["mu"],
        scheme=scheme,
        dt_factor=50,
        threads=1,
    )
    probe = hd.Simulation([[0, 0, 0], [3 * sigma, 0, 0]], [[0, 0, 0], [0, 0, 0]], **common)
    gap = (2.0 + c["phase"]) * probe.dt * u
    # b sits beside the line of approach n: closest approach b * sigma < sigma, so they touch.
    x1 = -(sigma * math.sqrt(1 - c["b"] ** 2) + gap) * n + c["b"] * sigma * t
    w = np.array([0.0, 0.0, c["spin"]])
    sim = hd.Simulation([[0, 0, 0], x1], [[0, 0, 0], u * n], angular_velocities=[w, -w], **common)
    m = sim.masses
    v0 = sim.velocities.copy()
    # Normal at first contact: |r0 + w t| = sigma on the straight approach paths.
    r0, w_rel = x1 - 0.0, u * n
    bq, cq = float(np.dot(r0, w_rel)), float(np.dot(r0, r0)) - sigma**2
    tc = (-bq - math.sqrt(bq * bq - u * u * cq)) / (u * u)
    normal = (r0 + w_rel * tc) / sigma
    ke0 = sim.kinetic_energy()
    sim.run(gap / u + 4.0 * sim.collision_time, sample_every=1.0)
    stats = sim.collision_statistics()
    return {
        "sim": sim,
        "m": m,
        "v0": v0,
        "ke0": ke0,
        "normal": normal,
        "n_contacts": stats["particle_contacts"],
    }


def _check(c: dict, scheme: str) -> None:
    out = _collide(c, scheme)
    sim, m, v0 = out["sim"], out["m"], out["v0"]
    assert out["n_contacts"] == 1, "the set-up must give exactly one contact"
    v = sim.velocities
    p0, p1 = (m[:, None] * v0).sum(axis=0), (m[:, None] * v).sum(axis=0)
    assert np.allclose(p1, p0, rtol=0, atol=1e-12 * float(np.sum(m * np.linalg.norm(v0, axis=1))))
    # Normal relative speed before and after, along the normal at first contact (the hybrid's
    # impulse direction; the soft contact's normal turns slightly while it lasts).
    normal = out["normal"]
    g0 = -float(np.dot(v0[1] - v0[0], normal))
    g1 = float(np.dot(v[1] - v[0], normal))
    tol_e = 1e-9 if scheme == "hybrid" else 0.03
    tol_energy = 1e-9 if scheme == "hybrid" else 0.01
    assert sim.kinetic_energy() <= out["ke0"] * (1 + tol_energy), "energy gained"
    # The hybrid's impulse acts along the normal at first contact, for any impact parameter;
    # a soft contact's normal turns while it lasts (by up to 0.2 rad for slow, heavy, grazing
    # pairs), so there e is checked head-on only.
    if c["mu"] == 0.0 and (scheme == "hybrid" or c["b"] == 0.0):
        assert g1 / g0 == pytest.approx(c["e"], rel=tol_e)


@FAST
@given(collisions("hybrid"))
def test_hybrid_binaries(c: dict) -> None:
    _check(c, "hybrid")


@FAST
@given(collisions("soft"))
def test_soft_binaries(c: dict) -> None:
    _check(c, "soft")


# ---- fuzzing of case files and command lines ------------------------------------------------

KEYS = {
    "bounding_box": [
        "n",
        "solids_fraction",
        "restitution",
        "stiffness",
        "diameter",
        "density",
        "max_velocity",
        "seed",
        "friction",
        "periodic",
        "equilibration_sweeps",
    ],
    "run": [
        "scheme",
        "dt_factor",
        "end_time",
        "sample_every",
        "gravity",
        "threads",
        "skin",
        "vtk_every",
        "n_sub",
    ],
}
VALUES = st.one_of(
    st.integers(-10, 300),
    st.floats(allow_nan=True, allow_infinity=True, width=64),
    st.sampled_from(["soft", "hybrid", "x", "", "1e-3"]),
    st.booleans(),
    st.lists(st.one_of(st.floats(-10, 10), st.booleans()), max_size=4),
)


def _toml(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return (
            "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
        )
    if isinstance(v, str):
        return '"' + v + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    return str(v)


@st.composite
def case_texts(draw: st.DrawFn) -> str:
    lines = []
    for section, keys in KEYS.items():
        lines.append(f"[{draw(st.sampled_from([section, section, section, 'extra']))}]")
        for key in draw(st.lists(st.sampled_from([*keys, "bogus"]), max_size=5, unique=True)):
            lines.append(f"{key} = {_toml(draw(VALUES))}")
    text = "\n".join(lines) + "\n"
    if draw(st.booleans()):  # mangle: drop or insert a character
        k = draw(st.integers(0, max(0, len(text) - 1)))
        ch = draw(st.sampled_from(list(string.printable)))
        text = text[:k] + (ch if draw(st.booleans()) else "") + text[k + 1 :]
    return text


def _small(case: dict) -> bool:
    bb, run = case["bounding_box"], case["run"]
    return bb["n"] <= 300 and run["end_time"] <= 2e-3 and bb["equilibration_sweeps"] <= 1000


@settings(max_examples=150, deadline=None, derandomize=True)
@given(case_texts())
def test_case_files_error_cleanly_or_run(
    tmp_path_factory: pytest.TempPathFactory, text: str
) -> None:
    f = tmp_path_factory.mktemp("fuzz") / "case.toml"
    f.write_text(text)
    try:
        case = hd.load_case(f)
    except hd.ConfigError as e:
        assert str(e).startswith("invalid "), str(e)
        return
    if _small(case):
        try:
            box = hd.BoundingBox(**case["bounding_box"])
            sim = hd.Simulation.from_case(box, scheme=case["run"]["scheme"])
            sim.run(case["run"]["end_time"])
        except hd.ConfigError as e:
            assert str(e).startswith("invalid "), str(e)


OPTIONS = [
    "--n",
    "--solids-fraction",
    "--restitution",
    "--stiffness",
    "--end-time",
    "--dt-factor",
    "--seed",
    "--threads",
    "--n-sub",
    "--checkpoint-every",
    "--scheme",
    "--sample-every",
    "--max-velocity",
    "--friction",
]
ARG_VALUES = st.sampled_from(
    ["-1", "0", "1", "2", "0.5", "1e-4", "nan", "inf", "-inf", "abc", "", "hybrid", "soft", "1e300"]
)


@settings(max_examples=80, deadline=None, derandomize=True)
@given(st.lists(st.tuples(st.sampled_from(OPTIONS), ARG_VALUES), max_size=4))
def test_command_lines_error_cleanly_or_run(
    tmp_path_factory: pytest.TempPathFactory, opts: list[tuple[str, str]]
) -> None:
    out = tmp_path_factory.mktemp("cli")
    argv = ["run", "--quiet", "--out", str(out), "--n", "30", "--end-time", "2e-4"]
    for k, v in opts:
        if k in ("--n", "--end-time") and v not in ("-1", "0", "nan", "inf", "-inf", "abc", ""):
            continue  # keep the run small: only invalid values may replace the defaults
        argv += [k, v]
    try:
        code = main(argv)
    except SystemExit as e:  # argparse: a value of the wrong type
        assert e.code == 2
        return
    assert code in (0, 2)
    if code == 0:
        assert (Path(out) / "summary.json").is_file()
