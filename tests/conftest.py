"""Shared pytest fixtures: seeded RNG, float64 default, and the optional real-data folder."""
import os
from pathlib import Path

# One BLAS thread, set before numpy loads OpenBLAS: the tests are small (threads only add overhead)
# and CHOLMOD's supernodal solves under multi-threaded OpenBLAS stall the joint Newton spider of
# test_newton_spider_matches_alternating_sweeps at |grad| ~ 5e-9 (single-threaded, cholespy and
# SciPy backends reach 1e-13) -- a known open problem of the CHOLMOD path, see the README.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402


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
