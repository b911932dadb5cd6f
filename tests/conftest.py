"""Shared fixtures: solvers are built once per test session (compiled code is cached on disk)."""

from __future__ import annotations

import os

import numpy as np
import pytest

from app.core.control.nmpc import Nmpc
from app.settings import Settings, load_settings

os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.fixture(scope="session")
def settings() -> Settings:
    return Settings()


@pytest.fixture(scope="session")
def sim_settings() -> Settings:
    return load_settings("sim")


@pytest.fixture(scope="session")
def nmpc_rates(settings: Settings) -> Nmpc:
    """The default NMPC (K = 20 slots, the ``rates`` input model), compiled once for the session."""
    return Nmpc(settings.controller_quad(), settings.nmpc_config())


@pytest.fixture(scope="session")
def nmpc_motors(settings: Settings) -> Nmpc:
    """The paper's motor-thrust NMPC (K = 20 slots), compiled once for the session."""
    return Nmpc(settings.controller_quad(), settings.with_overrides({"nmpc": {"input_model": "motors"}}).nmpc_config())


@pytest.fixture()
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)
