"""Shared fixtures: the compiled planner library (built on demand) and the paper scenarios."""

import numpy as np
import pytest

from safecoop.models import scenario as scenarios
from safecoop.runtime.library import load_planner_library, load_robot_library, load_srb_library
from safecoop.runtime.srb import SrbParams


@pytest.fixture(scope="session")
def library():
    return load_planner_library()


@pytest.fixture(scope="session")
def paper_scenarios():
    return {name: scenarios.load(name) for name in ("paper-2", "paper-3", "paper-4")}


@pytest.fixture
def rng():
    return np.random.default_rng(20261214)


@pytest.fixture(scope="session")
def srb():
    return load_srb_library()


@pytest.fixture(scope="session")
def params(srb):
    return SrbParams.from_library(load_robot_library("a1"))
