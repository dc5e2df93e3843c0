"""Shared, module-independent fixtures: one model build per test session."""

from __future__ import annotations

import pytest

from psi0_jax.configs.envs import G1RobotConfig
from psi0_jax.envs.g1.model import build_g1_model


@pytest.fixture(scope="session")
def g1_model():
    return build_g1_model(G1RobotConfig())
