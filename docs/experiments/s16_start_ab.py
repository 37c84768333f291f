"""Session 16: run()'s start (the first half-step and its criterion) done by the first
pooled launch's workers (``DEMEngine.pooled_start``) against the host's two launches
before it, pieces of run() taking turns on one engine (s15_common.pieces_ab). Each mode is
listed twice: the repeat is the A/A control. The results are the same bit for bit
(tests/test_dem.py::test_pooled_passes_equal_plain_passes); only the time differs.

    # particles, threads, steps a piece, pieces a block, blocks:
    python docs/experiments/s16_start_ab.py 10000 2 100 20 16
"""
import sys

from s15_common import pieces_ab, print_ab, warm_engine

N, threads, P, pieces, blocks = (int(a) for a in sys.argv[1:6])
e = warm_engine(N, threads)
modes = {"host": False, "pool": True, "host (A/A)": False, "pool (A/A)": True}


def use(v):
    e.pooled_start = v


ns = pieces_ab(e, modes, use, P, pieces, blocks)
print_ab(ns)
