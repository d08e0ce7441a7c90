"""Shared fixtures: the default paper scenario, simulated once per session."""

import numpy as np
import pytest

from onlinecal.model.config import Scenario
from onlinecal_sim import build_world, stream


@pytest.fixture(scope="session")
def paper_world():
    return build_world(Scenario())


@pytest.fixture(scope="session")
def paper_stream_2000(paper_world):
    """2,000 frames of the default scenario: (noisy, noise-free) sample lists."""
    noisy = list(stream(paper_world, samples=2000))
    clean = list(stream(paper_world, samples=2000, noise=False))
    return noisy, clean


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
