"""Shared fixtures: small, fast cases (the paper's case is run in full by test_cli)."""

from __future__ import annotations

import pytest

import hybrid_dem as hd


@pytest.fixture(scope="session")
def small_box() -> hd.BoundingBox:
    return hd.BoundingBox(n=300, equilibration_sweeps=50)
