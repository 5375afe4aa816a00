"""Shared fixtures: small seeded scenes, built once per test session."""

from __future__ import annotations

import numpy as np
import pytest

from scanner.parts import bundled_bolt


@pytest.fixture(scope="session")
def bolt():
    return bundled_bolt()


@pytest.fixture
def rng():
    return np.random.default_rng(0)
