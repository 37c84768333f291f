"""Shared fixtures. Taichi is initialised here (and in entry points) only, never at import.

``arch`` runs a test on every Taichi arch this machine has (cpu always; cuda with a GPU).

The suite compiles in Taichi's ``fast`` mode (``TAICHI_SHOCK_COMPILE``, set here before any
runtime starts, so the commands the tests start inherit it): the kernels compile ~6x
faster, the DEM's give the same bits and the rest agree to rounding
(``tests/test_compile_modes.py`` checks both each time).
``TAICHI_SHOCK_COMPILE=full python -m pytest`` runs the suite as users' runs compile.
"""

import os
import shutil

os.environ.setdefault("TAICHI_SHOCK_COMPILE", "fast")

import pytest  # noqa: E402

from taichi_shock.engine.backend import available_arches, init_taichi  # noqa: E402

ARCHES = available_arches()


@pytest.fixture(params=ARCHES)
def arch(request):
    """Initialise Taichi (f64) on each available arch in turn; yields the arch name."""
    init_taichi(request.param, "f64")
    return request.param


@pytest.fixture
def cpu64():
    """Taichi on the CPU in f64 (for tests that are about numerics, not backends)."""
    init_taichi("cpu", "f64")
    return "cpu"


def liggghts_binary():
    return shutil.which(os.environ.get("LIGGGHTS", "liggghts"))


requires_liggghts = pytest.mark.skipif(liggghts_binary() is None,
                                       reason="LIGGGHTS binary not installed")
