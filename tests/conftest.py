"""Shared fixtures. Taichi is initialised here (and in entry points) only, never at import.

``arch`` runs a test on every Taichi arch this machine has (cpu always; cuda with a GPU).
"""

import os
import shutil

import pytest

from taichi_shock.backend import available_arches, init_taichi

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
