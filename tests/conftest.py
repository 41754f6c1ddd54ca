import numpy as np
import pytest

from myocal.body.leg import load_leg


@pytest.fixture(scope="session")
def leg():
    return load_leg()


@pytest.fixture
def rng():
    return np.random.default_rng(20261214)
