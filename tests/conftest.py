"""Shared fixtures."""
from __future__ import annotations

import numpy as np
import pytest

from polarmpc_core import MPCConfig


@pytest.fixture
def config() -> MPCConfig:
    return MPCConfig()


def random_states(n: int, seed: int = 0) -> np.ndarray:
    """Polar states as met in practice: rho in [0.01, 2], alpha in [-pi/2, pi/2], beta in (-pi, pi]."""
    rng = np.random.default_rng(seed)
    return np.stack(
        [rng.uniform(0.01, 2.0, n), rng.uniform(-np.pi / 2, np.pi / 2, n), rng.uniform(-np.pi, np.pi, n)], axis=1
    )
