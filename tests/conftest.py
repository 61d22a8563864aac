import numpy as np
import pytest

from magfg.core.rig import load_rig


@pytest.fixture(scope="session")
def rig():
    return load_rig()


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
