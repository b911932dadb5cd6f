"""Shared fixtures: solvers are built once per test session (compiled code is cached on disk)."""

from __future__ import annotations

import os

import numpy as np
import pytest

from app.core.control.nmpc import Nmpc
from app.settings import Settings, load_settings

os.environ.setdefault("MPLBACKEND", "Agg")

_CONTRACT = os.path.join(os.path.dirname(__file__), "contract")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Everything in tests/contract runs on the wall clock (MAVSDK against ``rnav mock-px4``
    over UDP, the RealSense software device): marked ``realtime``, so that ``make test`` runs
    it alone, not beside the lock-step tests it would share the cores with."""
    for item in items:
        if str(item.path).startswith(_CONTRACT):
            item.add_marker(pytest.mark.realtime)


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
