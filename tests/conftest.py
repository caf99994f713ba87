"""Shared pytest fixtures: seeded RNG, float64 default, and the optional real-data folder."""
import os
from pathlib import Path

import numpy as np
import pytest
import torch


def data_dir() -> Path:
    """The real data folder: $SHELLFIT_DATA or ../shared/data next to the repository."""
    env = os.environ.get("SHELLFIT_DATA")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture
def datadir() -> Path:
    d = data_dir()
    if not d.is_dir():
        pytest.fail(f"real data folder not found at {d} (set SHELLFIT_DATA)")
    return d


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    np.random.seed(0)
    yield
